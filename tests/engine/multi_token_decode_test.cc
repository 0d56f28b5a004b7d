// The multi-token decode pass (DecodeItem::tokens): feeding k tokens in one pass must give, row
// by row, what k single-token passes give (same next tokens; logits of the last row within
// f32 re-association noise), and leave the same K/V in the cache.
#include <cmath>
#include <memory>
#include <vector>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

class MultiTokenDecodeTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::make_unique<vla::testing::ScopedTempDir>("multi_token_decode_test");
    ASSERT_TRUE(vla::tools::WriteTinyModel(dir_->path().string(), 5, 1).ok());
    PipelineOptions o;
    o.model_dir = dir_->path().string();
    o.kv_budget_bytes = 256LL << 20;
    auto p = Pipeline::Create(o, MakeCpuBackend());
    ASSERT_TRUE(p.ok()) << p.status();
    pipe_ = std::move(*p);
  }

  // A prefilled session: its cache holds the prompt, `first` is the prefill's next token.
  std::unique_ptr<Session> Prefilled(int* first) {
    auto s = pipe_->NewSession("pick up the red block", "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    if (!s.ok()) return nullptr;
    OpenVlaModel& m = pipe_->model();
    std::vector<float> px(6 * kImageSize * kImageSize);
    for (size_t i = 0; i < px.size(); ++i) px[i] = std::sin(0.001f * static_cast<float>(i));
    std::vector<const std::vector<float>*> pxs = {&px};
    auto visual = m.EncodeImages(pxs);
    EXPECT_TRUE(visual.ok());
    std::vector<PrefillItem> items(1);
    items[0].kv = (*s)->kv.get();
    items[0].visual = *visual;
    items[0].text_ids = (*s)->prompt_ids;
    EXPECT_TRUE(m.Prefill(items).ok());
    *first = items[0].next_token;
    return std::move(*s);
  }

  std::unique_ptr<vla::testing::ScopedTempDir> dir_;
  std::unique_ptr<Pipeline> pipe_;
};

TEST_F(MultiTokenDecodeTest, OnePassOverKTokensEqualsKSingleTokenPasses) {
  OpenVlaModel& m = pipe_->model();
  int first_a = 0, first_b = 0;
  auto a = Prefilled(&first_a), b = Prefilled(&first_b);
  ASSERT_NE(a, nullptr);
  ASSERT_NE(b, nullptr);
  ASSERT_EQ(first_a, first_b);
  const int N = a->prompt_length;

  // Sequential: greedy from the prefill's token, recording every input and next token.
  std::vector<int> inputs = {first_a}, sequential_next;
  std::vector<float> last_logits;
  for (int k = 0; k < 5; ++k) {
    std::vector<DecodeItem> it(1);
    it[0].kv = a->kv.get();
    it[0].token = inputs.back();
    it[0].position = N + k;
    it[0].want_logits = k == 4;
    ASSERT_TRUE(m.Decode(it).ok());
    sequential_next.push_back(it[0].next_token);
    if (k == 4) last_logits = it[0].logits;
    if (k < 4) inputs.push_back(it[0].next_token);
  }

  // One pass over the same 5 inputs.
  std::vector<DecodeItem> it(1);
  it[0].kv = b->kv.get();
  it[0].tokens = inputs;
  it[0].position = N;
  it[0].want_logits = true;
  ASSERT_TRUE(m.Decode(it).ok());
  EXPECT_EQ(it[0].next_tokens, sequential_next);
  EXPECT_EQ(it[0].next_token, sequential_next.back());
  ASSERT_EQ(it[0].logits.size(), last_logits.size());
  double diff = 0, ref = 0;
  for (size_t i = 0; i < last_logits.size(); ++i) {
    diff = std::max(diff, static_cast<double>(std::fabs(it[0].logits[i] - last_logits[i])));
    ref = std::max(ref, static_cast<double>(std::fabs(last_logits[i])));
  }
  EXPECT_LE(diff / ref, 1e-5) << "last row's logits, one pass vs five";

  // Same K/V rows for the fed positions, in every layer.
  Backend* be = m.backend();
  for (int l = 0; l < a->kv->num_layers(); ++l) {
    for (const bool keys : {true, false}) {
      const Tensor ta = (keys ? a->kv->k(l) : a->kv->v(l)).RowSlice(N, N + 5);
      const Tensor tb = (keys ? b->kv->k(l) : b->kv->v(l)).RowSlice(N, N + 5);
      std::vector<float> ha(ta.numel()), hb(tb.numel());
      ASSERT_TRUE(be->Download(ta, ha).ok());
      ASSERT_TRUE(be->Download(tb, hb).ok());
      for (size_t i = 0; i < ha.size(); ++i) {
        ASSERT_NEAR(ha[i], hb[i], 1e-5 * (1 + std::fabs(ha[i]))) << "layer " << l;
      }
    }
  }
}

TEST_F(MultiTokenDecodeTest, RejectsAPassThatRunsPastTheCache) {
  int first = 0;
  auto s = Prefilled(&first);
  ASSERT_NE(s, nullptr);
  std::vector<DecodeItem> it(1);
  it[0].kv = s->kv.get();
  it[0].tokens.assign(8, first);
  it[0].position = s->kv->capacity() - 4;
  const absl::Status st = pipe_->model().Decode(it);
  EXPECT_TRUE(absl::IsInvalidArgument(st)) << st;
}

}  // namespace
}  // namespace vla::openvla
