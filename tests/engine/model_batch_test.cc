// The tiny model through Pipeline::Step: batching, ReusePlan (reuse and drop) and attention
// capture (design.md §3).

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "engine/openvla/reuse_plan.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/random_rgb_image.h"
#include "tests/common/rel_diff.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

namespace fs = std::filesystem;

using test::RandomImage;

using test::RelDiff;

class ModelBatchTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new vla::testing::ScopedTempDir("model_batch_test");
    root_ = &dir_->path();
    ASSERT_TRUE(vla::tools::WriteTinyModel(root_->string(), 11, 1).ok());
    PipelineOptions o;
    o.model_dir = root_->string();
    o.kv_budget_bytes = 256LL << 20;
    auto p = Pipeline::Create(o, MakeCpuBackend());
    ASSERT_TRUE(p.ok()) << p.status();
    pipe_ = p->release();
  }
  static void TearDownTestSuite() {
    delete pipe_;
    pipe_ = nullptr;
    delete dir_;
    dir_ = nullptr;
    root_ = nullptr;
  }
  void SetUp() override { ASSERT_NE(pipe_, nullptr); }

  std::unique_ptr<Session> NewSession(const std::string& instruction) {
    auto s = pipe_->NewSession(instruction, "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    return s.ok() ? std::move(*s) : nullptr;
  }

  // Rows computed per layer when `skipped` visual tokens stop at layer `from`: n before it,
  // n - skipped from it on, for every layer of the model.
  std::vector<int> RowsPerLayer(int n, int skipped, int from) const {
    std::vector<int> rows(pipe_->info().llm_layers, n);
    for (int l = from; l < static_cast<int>(rows.size()); ++l) rows[l] = n - skipped;
    return rows;
  }

  StepResult Step1(Session* s, const RgbImage& im, const ReusePlan* plan = nullptr,
                   const AttentionCapture* cap = nullptr) {
    StepInput in{s, &im, plan, cap};
    StepResult r;
    const absl::Status st = pipe_->Step(std::span<const StepInput>(&in, 1), std::span<StepResult>(&r, 1),
                                        /*keep_logits=*/true);
    EXPECT_TRUE(st.ok()) << st;
    return r;
  }

  static ReusePlan Plan(int first, int last, int stop, uint8_t drop) {
    ReusePlan p;
    p.stop_layer.assign(kNumVisualTokens, kNeverStops);
    p.drop.assign(kNumVisualTokens, 0);
    for (int i = first; i <= last; ++i) {
      p.stop_layer[i] = stop;
      p.drop[i] = drop;
    }
    return p;
  }

  static vla::testing::ScopedTempDir* dir_;
  static const fs::path* root_;
  static Pipeline* pipe_;
};
vla::testing::ScopedTempDir* ModelBatchTest::dir_ = nullptr;
const fs::path* ModelBatchTest::root_ = nullptr;
Pipeline* ModelBatchTest::pipe_ = nullptr;

TEST_F(ModelBatchTest, BatchOfTwoEqualsTwoSingleCalls) {
  const RgbImage a = RandomImage(1), b = RandomImage(2);
  auto s1 = NewSession("pick up the red cup"), s2 = NewSession("open the top drawer slowly");
  ASSERT_TRUE(s1 && s2);
  ASSERT_NE(s1->prompt_length, s2->prompt_length) << "want prompts of different lengths";
  StepInput in[2] = {{s1.get(), &a, nullptr, nullptr}, {s2.get(), &b, nullptr, nullptr}};
  StepResult batch[2];
  ASSERT_TRUE(pipe_->Step(in, batch, true).ok());

  auto t1 = NewSession("pick up the red cup"), t2 = NewSession("open the top drawer slowly");
  const StepResult r1 = Step1(t1.get(), a), r2 = Step1(t2.get(), b);
  EXPECT_EQ(batch[0].tokens, r1.tokens);
  EXPECT_EQ(batch[1].tokens, r2.tokens);
  EXPECT_EQ(batch[0].action, r1.action);
  EXPECT_EQ(batch[1].action, r2.action);
  ASSERT_EQ(batch[0].prefill_logits.size(), static_cast<size_t>(pipe_->info().vocab));
  EXPECT_LE(RelDiff(batch[0].prefill_logits, r1.prefill_logits), 1e-5);
  EXPECT_LE(RelDiff(batch[1].prefill_logits, r2.prefill_logits), 1e-5);
  // The two items really differ (otherwise the comparison proves little).
  EXPECT_GT(RelDiff(r1.prefill_logits, r2.prefill_logits), 1e-3);
  EXPECT_EQ(batch[0].full_prefill_flops, r1.full_prefill_flops);
  EXPECT_EQ(batch[0].prefill_flops, batch[0].full_prefill_flops);
  // Every action token decodes to a finite value inside the statistics' range.
  for (double v : batch[0].action) EXPECT_TRUE(std::isfinite(v));
}

TEST_F(ModelBatchTest, EmptyPlanEqualsNullPlanBitForBit) {
  const RgbImage a = RandomImage(3);
  auto s1 = NewSession("wipe the table"), s2 = NewSession("wipe the table");
  const ReusePlan empty;
  const StepResult r1 = Step1(s1.get(), a, nullptr), r2 = Step1(s2.get(), a, &empty);
  EXPECT_EQ(r1.tokens, r2.tokens);
  EXPECT_EQ(r1.prefill_logits, r2.prefill_logits);
  EXPECT_EQ(r1.prefill_flops, r2.prefill_flops);
  EXPECT_EQ(r1.tokens_per_layer, r2.tokens_per_layer);
}

TEST_F(ModelBatchTest, ReuseOnIdenticalFrameMatchesFullRecompute) {
  const RgbImage a = RandomImage(4);
  auto s = NewSession("put the spoon in the pot");
  const StepResult first = Step1(s.get(), a);
  const ReusePlan plan = Plan(10, 99, /*stop=*/1, /*drop=*/0);
  ASSERT_EQ(plan.NumAffected(), 90);
  const StepResult reused = Step1(s.get(), a, &plan);
  auto f = NewSession("put the spoon in the pot");
  const StepResult full = Step1(f.get(), a);
  EXPECT_LE(RelDiff(reused.prefill_logits, full.prefill_logits), 1e-5);
  EXPECT_LE(RelDiff(first.prefill_logits, full.prefill_logits), 1e-5);
  EXPECT_EQ(reused.tokens, full.tokens);
  EXPECT_LT(reused.prefill_flops, reused.full_prefill_flops);
  EXPECT_EQ(full.prefill_flops, full.full_prefill_flops);
  // (e) rows computed per layer.
  const int n = s->prompt_length;
  EXPECT_EQ(reused.tokens_per_layer, RowsPerLayer(n, 90, 1));
  EXPECT_EQ(full.tokens_per_layer, RowsPerLayer(n, 0, 1));
}

TEST_F(ModelBatchTest, ReuseOfADifferentFrameIsNotARecompute) {
  // Guard for the test above: reusing K/V of another frame must change the logits, so matching
  // there is because the cached entries were right, not because they were ignored.
  const RgbImage a = RandomImage(5), b = RandomImage(6);
  auto s = NewSession("put the spoon in the pot");
  Step1(s.get(), a);
  const ReusePlan plan = Plan(10, 99, 1, 0);
  const StepResult reused = Step1(s.get(), b, &plan);
  auto f = NewSession("put the spoon in the pot");
  const StepResult full = Step1(f.get(), b);
  EXPECT_GT(RelDiff(reused.prefill_logits, full.prefill_logits), 1e-4);
}

TEST_F(ModelBatchTest, DropPlanChangesLogitsAndSavesFlops) {
  const RgbImage a = RandomImage(7);
  auto s = NewSession("stack the blocks");
  const StepResult full = Step1(s.get(), a);
  const ReusePlan plan = Plan(0, 127, /*stop=*/1, /*drop=*/1);
  auto s2 = NewSession("stack the blocks");
  const StepResult dropped = Step1(s2.get(), a, &plan);
  EXPECT_GT(RelDiff(dropped.prefill_logits, full.prefill_logits), 1e-4);
  EXPECT_LT(dropped.prefill_flops, full.prefill_flops);
  EXPECT_EQ(dropped.full_prefill_flops, full.prefill_flops);
  const int n = s->prompt_length;
  EXPECT_EQ(dropped.tokens_per_layer, RowsPerLayer(n, 128, 1));
}

TEST_F(ModelBatchTest, DecodeHidesTheKeysThePlanDropped) {
  // After a prefill that drops tokens 0..127 from layer 1, a decode pass given the plan must not
  // attend to them in layer 1, so its logits differ from the same pass given no plan (whose
  // queries then see the dropped positions' unwritten cache rows).
  const RgbImage a = RandomImage(9);
  auto s = NewSession("stack the blocks");
  const ReusePlan plan = Plan(0, 127, /*stop=*/1, /*drop=*/1);
  const StepResult r = Step1(s.get(), a, &plan);
  auto decode = [&](const ReusePlan* p) {
    std::vector<DecodeItem> d(1);
    d[0].kv = s->kv.get();
    d[0].token = r.tokens[0];
    d[0].position = s->prompt_length;
    d[0].want_logits = true;
    d[0].plan = p;
    EXPECT_TRUE(pipe_->model().Decode(d).ok());
    return d[0].logits;
  };
  const std::vector<float> masked = decode(&plan), unmasked = decode(nullptr);
  ASSERT_EQ(masked.size(), static_cast<size_t>(pipe_->info().vocab));
  EXPECT_GT(RelDiff(masked, unmasked), 1e-4);
  // The same masked pass again is deterministic (the pass rewrites only its own position).
  EXPECT_EQ(decode(&plan), masked);
}

TEST_F(ModelBatchTest, AttentionCaptureShapesAndRanges) {
  const RgbImage a = RandomImage(8);
  auto s = NewSession("close the microwave");
  AttentionCapture cap;
  cap.text_to_vision_mean = true;
  cap.layer_entropy = true;
  const StepResult r = Step1(s.get(), a, nullptr, &cap);
  const int num_text = static_cast<int>(s->prompt_ids.size()) - 1;  // text after BOS and image
  EXPECT_EQ(r.stats.num_text, num_text);
  ASSERT_EQ(r.stats.text_to_vision_mean.size(), static_cast<size_t>(num_text) * kNumVisualTokens);
  for (int t = 0; t < num_text; ++t) {
    double sum = 0;
    for (int j = 0; j < kNumVisualTokens; ++j) {
      const float v = r.stats.text_to_vision_mean[t * kNumVisualTokens + j];
      ASSERT_GE(v, 0.f) << t << "," << j;
      ASSERT_LE(v, 1.f) << t << "," << j;
      sum += v;
    }
    EXPECT_LE(sum, 1.0 + 1e-5) << "row " << t;
    EXPECT_GT(sum, 0.0) << "row " << t;
  }
  ASSERT_EQ(r.stats.layer_entropy.size(), static_cast<size_t>(pipe_->info().llm_layers));
  for (float e : r.stats.layer_entropy) {
    EXPECT_TRUE(std::isfinite(e));
    EXPECT_GE(e, 0.f);
    EXPECT_LE(e, std::log(static_cast<float>(s->prompt_length)) + 1e-4f);  // ≤ log(#keys)
  }
  // Capturing statistics does not change the result.
  auto s2 = NewSession("close the microwave");
  const StepResult plain = Step1(s2.get(), a);
  EXPECT_EQ(plain.tokens, r.tokens);
  EXPECT_LE(RelDiff(plain.prefill_logits, r.prefill_logits), 1e-6);
  EXPECT_TRUE(plain.stats.text_to_vision_mean.empty());
  EXPECT_TRUE(plain.stats.layer_entropy.empty());
}

}  // namespace
}  // namespace vla::openvla

namespace vla::openvla {
namespace {

// AttentionCapture::input_embeddings: each item's own input rows, as the debug dump of
// "llm.inputs_embeds" holds them, in a batch whose first item feeds a draft along (its rows
// come after the prompt's and are not part of the embeddings).
TEST_F(ModelBatchTest, InputEmbeddingsAreEachItemsOwnRows) {
  std::unique_ptr<Session> a = NewSession("pick up the bowl");
  std::unique_ptr<Session> b = NewSession("open the top drawer of the cabinet");
  a->decode_mode = DecodeMode::kVerifyInPrefill;
  const int vocab = pipe_->info().vocab;
  for (int k = 0; k < kActionTokens; ++k) a->previous_tokens.push_back(vocab - 1 - k);
  std::vector<float> dumped;
  int64_t hidden = 0;
  pipe_->model().set_dump([&](std::string_view name, const Tensor& t) {
    if (name != "llm.inputs_embeds") return;
    dumped.resize(static_cast<size_t>(t.numel()));
    hidden = t.cols();
    ASSERT_TRUE(pipe_->model().backend()->Download(t, dumped).ok());
  });
  const RgbImage im0 = RandomImage(21), im1 = RandomImage(22);
  AttentionCapture want;
  want.input_embeddings = true;
  const StepInput in[2] = {{a.get(), &im0, nullptr, &want}, {b.get(), &im1, nullptr, &want}};
  StepResult r[2];
  const absl::Status st = pipe_->Step(in, r);
  pipe_->model().set_dump(nullptr);
  ASSERT_TRUE(st.ok()) << st;
  ASSERT_EQ(hidden, pipe_->info().llm_hidden);
  const int64_t rows_a = a->prompt_length + kActionTokens - 1;  // the prompt and the draft
  const int64_t first_row[2] = {0, rows_a};
  const Session* sessions[2] = {a.get(), b.get()};
  for (int i = 0; i < 2; ++i) {
    const float* base = dumped.data() + first_row[i] * hidden;
    const std::vector<float> visual(base + hidden, base + (1 + kNumVisualTokens) * hidden);
    const std::vector<float> text(base + (1 + kNumVisualTokens) * hidden,
                                  base + sessions[i]->prompt_length * hidden);
    EXPECT_EQ(r[i].stats.visual_embeds, visual) << "item " << i;
    EXPECT_EQ(r[i].stats.text_embeds, text) << "item " << i;
  }
  EXPECT_EQ(dumped.size(),
            static_cast<size_t>((rows_a + b->prompt_length) * hidden));  // both items' rows

  const StepResult none = Step1(b.get(), im1, nullptr, nullptr);  // not asked: not kept
  EXPECT_TRUE(none.stats.visual_embeds.empty());
  EXPECT_TRUE(none.stats.text_embeds.empty());
}

}  // namespace
}  // namespace vla::openvla
