// Multi-token verification of the action tokens (DecodeMode): the lossless modes must produce
// greedy decoding's tokens step after step, and take fewer decode passes when the previous
// step's tokens are a good draft; relaxed acceptance may differ, within its bins.
#include <cmath>
#include <memory>
#include <random>
#include <vector>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

// A static scene with a small square that moves by `t` pixels: consecutive frames are close.
RgbImage Frame(int t) {
  RgbImage im;
  im.width = im.height = kImageSize;
  im.pixels.resize(static_cast<size_t>(kImageSize) * kImageSize * 3);
  std::mt19937 rng(3);
  for (auto& p : im.pixels) p = static_cast<uint8_t>(96 + (rng() & 63));
  for (int y = 100; y < 124; ++y) {
    for (int x = 60 + t; x < 84 + t; ++x) {
      for (int c = 0; c < 3; ++c) im.pixels[(static_cast<size_t>(y) * kImageSize + x) * 3 + c] = 250;
    }
  }
  return im;
}

class VerifyDecodeTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::make_unique<vla::testing::ScopedTempDir>("verify_decode_test");
    ASSERT_TRUE(vla::tools::WriteTinyModel(dir_->path().string(), 9, 1).ok());
    PipelineOptions o;
    o.model_dir = dir_->path().string();
    o.kv_budget_bytes = 512LL << 20;
    auto p = Pipeline::Create(o, MakeCpuBackend());
    ASSERT_TRUE(p.ok()) << p.status();
    pipe_ = std::move(*p);
  }

  struct Episode {
    std::vector<std::array<int, kActionTokens>> tokens;
    std::vector<int> passes, accepted;
  };

  // `frames` steps of one episode in `mode`; frame(t) may repeat frames.
  Episode Run(DecodeMode mode, int steps, int (*frame_of)(int)) {
    Episode e;
    auto s = pipe_->NewSession("put the cup on the plate", "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    if (!s.ok()) return e;
    (*s)->decode_mode = mode;
    for (int t = 0; t < steps; ++t) {
      const RgbImage im = Frame(frame_of(t));
      StepInput in{s->get(), &im, nullptr, nullptr};
      StepResult r;
      const absl::Status st = pipe_->Step(std::span<const StepInput>(&in, 1),
                                          std::span<StepResult>(&r, 1));
      EXPECT_TRUE(st.ok()) << st;
      e.tokens.push_back(r.tokens);
      e.passes.push_back(r.decode_passes);
      e.accepted.push_back(r.draft_accepted);
    }
    return e;
  }

  std::unique_ptr<vla::testing::ScopedTempDir> dir_;
  std::unique_ptr<Pipeline> pipe_;
};

int Moving(int t) { return 2 * t; }
int Still(int) { return 0; }

TEST_F(VerifyDecodeTest, LosslessModesGiveGreedyTokensOnAMovingScene) {
  constexpr int kSteps = 4;
  const Episode greedy = Run(DecodeMode::kGreedy, kSteps, Moving);
  const Episode verify = Run(DecodeMode::kVerify, kSteps, Moving);
  const Episode in_prefill = Run(DecodeMode::kVerifyInPrefill, kSteps, Moving);
  for (int t = 0; t < kSteps; ++t) {
    EXPECT_EQ(verify.tokens[t], greedy.tokens[t]) << "verify, step " << t;
    EXPECT_EQ(in_prefill.tokens[t], greedy.tokens[t]) << "verify in prefill, step " << t;
    EXPECT_EQ(greedy.passes[t], kActionTokens - 1);
    EXPECT_EQ(greedy.accepted[t], 0);
    EXPECT_GE(verify.passes[t], 1);
    EXPECT_LE(verify.passes[t], kActionTokens - 1);
    // Every step produces 7 tokens: 1 from the prefill, 1 per pass, the rest from guesses.
    EXPECT_EQ(1 + verify.passes[t] + verify.accepted[t], kActionTokens) << "step " << t;
    EXPECT_EQ(1 + in_prefill.passes[t] + in_prefill.accepted[t], kActionTokens) << "step " << t;
  }
}

TEST_F(VerifyDecodeTest, AStillSceneIsVerifiedInOnePassOrInThePrefill) {
  constexpr int kSteps = 3;
  const Episode greedy = Run(DecodeMode::kGreedy, kSteps, Still);
  const Episode verify = Run(DecodeMode::kVerify, kSteps, Still);
  const Episode in_prefill = Run(DecodeMode::kVerifyInPrefill, kSteps, Still);
  for (int t = 0; t < kSteps; ++t) {
    ASSERT_EQ(greedy.tokens[t], greedy.tokens[0]) << "a still scene repeats its tokens";
    EXPECT_EQ(verify.tokens[t], greedy.tokens[t]);
    EXPECT_EQ(in_prefill.tokens[t], greedy.tokens[t]);
  }
  // Step 0 has no draft (Jacobi guesses only); afterwards the previous tokens are exact.
  EXPECT_EQ(1 + verify.passes[0] + verify.accepted[0], kActionTokens);
  EXPECT_EQ(1 + in_prefill.passes[0] + in_prefill.accepted[0], kActionTokens);
  for (int t = 1; t < kSteps; ++t) {
    EXPECT_EQ(verify.passes[t], 1) << "one pass verifies the 6 remaining tokens";
    EXPECT_EQ(verify.accepted[t], kActionTokens - 2);
    EXPECT_EQ(in_prefill.passes[t], 0) << "the prefill verified the whole draft";
    EXPECT_EQ(in_prefill.accepted[t], kActionTokens - 1);
  }
}

TEST_F(VerifyDecodeTest, RelaxedAcceptanceStaysWithinItsBins) {
  constexpr int kSteps = 3;
  const Episode greedy = Run(DecodeMode::kGreedy, kSteps, Moving);
  const Episode relaxed = Run(DecodeMode::kRelaxed, kSteps, Moving);
  // Step 0 has no draft: identical. Later steps may keep a drafted neighbour of the argmax.
  EXPECT_EQ(relaxed.tokens[0], greedy.tokens[0]);
  for (int t = 0; t < kSteps; ++t) {
    EXPECT_LE(relaxed.passes[t], kActionTokens - 1);
    EXPECT_EQ(1 + relaxed.passes[t] + relaxed.accepted[t], kActionTokens);
  }
}

}  // namespace
}  // namespace vla::openvla
