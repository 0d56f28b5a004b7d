// TokenPlan bookkeeping and prefill FLOPs: per-layer token counts and the hand-countable formula.
#include "selection/flops.h"

#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAre;

TEST(TokenPlanTest, SkipKeepsTheEarliestLayer) {
  TokenPlan plan;
  EXPECT_TRUE(plan.IsFull());
  plan.Skip(5, 3, SkipMode::kReuse);
  plan.Skip(5, 7, SkipMode::kDrop);  // later layer: no effect
  EXPECT_EQ(plan.skip_from[5], 3);
  EXPECT_EQ(plan.mode[5], SkipMode::kReuse);
  plan.Skip(5, 1, SkipMode::kDrop);  // earlier layer wins
  EXPECT_EQ(plan.skip_from[5], 1);
  EXPECT_EQ(plan.mode[5], SkipMode::kDrop);
  EXPECT_EQ(plan.NumSkipped(), 1);
  EXPECT_EQ(plan.NumSkippedAt(0, SkipMode::kDrop), 0);
  EXPECT_EQ(plan.NumSkippedAt(1, SkipMode::kDrop), 1);
  EXPECT_FALSE(plan.IsFull());
  TokenPlan pending;
  pending.stages.push_back(PruneStage{.decision_layer = 1, .drop_layer = 2, .keep = 10});
  EXPECT_FALSE(pending.IsFull());
  pending.stages[0].applied = true;
  EXPECT_TRUE(pending.IsFull());
}

TEST(TokensPerLayerTest, FullPrefillIsTheCausalTriangle) {
  absl::StatusOr<std::vector<LayerTokens>> t = TokensPerLayer(TokenPlan{}, 260, 2);
  ASSERT_TRUE(t.ok());
  // 260 queries; pairs = 1 + 2 + ... + 260 = 260 * 261 / 2 = 33930.
  EXPECT_THAT(*t, ElementsAre(LayerTokens{260, 33930}, LayerTokens{260, 33930}));
}

TEST(TokensPerLayerTest, ReusedTokensStayKeysDroppedOnesDoNot) {
  // N = 260: BOS, visual 1..256, text 257..259. Token 0 (position 1) reused from layer 1,
  // token 1 (position 2) dropped from layer 1.
  TokenPlan plan;
  plan.Skip(0, 1, SkipMode::kReuse);
  plan.Skip(1, 1, SkipMode::kDrop);
  absl::StatusOr<std::vector<LayerTokens>> t = TokensPerLayer(plan, 260, 2);
  ASSERT_TRUE(t.ok());
  // Layer 1: queries = 260 - 2 = 258. Query 0 sees 1 key; query p = 3..259 sees the p + 1 keys
  // at 0..p minus the dropped position 2: p keys. Pairs = 1 + (3 + ... + 259)
  // = 1 + (259 * 260 / 2 - 3) = 33668.
  EXPECT_THAT(*t, ElementsAre(LayerTokens{260, 33930}, LayerTokens{258, 33668}));
}

TEST(TokensPerLayerTest, RejectsBadShapes) {
  EXPECT_FALSE(TokensPerLayer(TokenPlan{}, 257, 2).ok());
  EXPECT_FALSE(TokensPerLayer(TokenPlan{}, 260, 0).ok());
}

TEST(PrefillFlopsTest, HandCount) {
  // d = 4, m = 8. Per layer 8 n d^2 + 4 a d + 6 n d m.
  // Layer 0 (n 260, a 33930): 33280 + 542880 + 49920 = 626080.
  // Layer 1 (n 258, a 33668): 33024 + 538688 + 49536 = 621248.
  const std::vector<LayerTokens> t = {{260, 33930}, {258, 33668}};
  absl::StatusOr<double> f = PrefillFlops(2, 4, 8, t);
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(*f, 626080.0 + 621248.0);
  EXPECT_FALSE(PrefillFlops(3, 4, 8, t).ok());
  EXPECT_FALSE(PrefillFlops(2, 0, 8, t).ok());
}

TEST(PaperPrefillMacsTest, ReproducesTheBaselineScale) {
  // OpenVLA-7B, N = 285, full: per layer 4*285*4096^2 + 2*285^2*4096 + 3*285*4096*11008
  // = 19126026240 + 665395200 + 38550896640 = 58342318080; x 32 = 1866954178560 (~1.864 T with
  // the tables' n = 284.5).
  absl::StatusOr<std::vector<LayerTokens>> t = TokensPerLayer(TokenPlan{}, 285, 32);
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(PaperPrefillMacs(4096, 11008, *t), 1866954178560.0);
}

}  // namespace
}  // namespace vla::selection
