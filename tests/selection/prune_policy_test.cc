// In-step pruning policies: FastV (C.1) and SparseVLM (C.2).
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "selection/policy.h"
#include "selection/pruning.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

PruneStage Stage(int decision, int drop, int keep) {
  return PruneStage{.decision_layer = decision, .drop_layer = drop, .keep = keep};
}

// One attention row per decision row, every row scoring token i with f(i).
template <typename F>
std::vector<float> Rows(int rows, F f) {
  std::vector<float> a(static_cast<std::size_t>(rows) * 256);
  for (int r = 0; r < rows; ++r) {
    for (int i = 0; i < 256; ++i) a[r * 256 + i] = static_cast<float>(f(i));
  }
  return a;
}

TEST(FastVStagesTest, DecideOnLayerKMinusOneDropFromK) {
  EXPECT_THAT(FastVStages(2, 0.5, 32), ElementsAre(Stage(1, 2, 128)));
  EXPECT_THAT(FastVStages(2, 0.25, 4), ElementsAre(Stage(1, 2, 192)));
  EXPECT_THAT(FastVStages(2, 0.875, 2), ElementsAre(Stage(0, 1, 32)));  // K mapped to 1
}

TEST(FastVTest, InStepDropsTheLeastAttendedHalf) {
  StepInputs in;
  in.t = 0;  // single-frame method: prunes on the first step too
  in.num_layers = 32;
  in.num_text = 5;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kFastV, PolicyParams{}, in);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_FALSE(plan->IsFull());
  EXPECT_THAT(plan->stages, ElementsAre(Stage(1, 2, 128)));
  EXPECT_THAT(plan->decision_rows, ElementsAre(4));  // the last prompt position
  EXPECT_EQ(plan->NumSkipped(), 0);

  // The engine, after layer 1: last-token attention 255 - i -> tokens 128..255 are the lowest.
  ASSERT_TRUE(ApplyInStepDecision(1, Rows(1, [](int i) { return 255 - i; }), *plan).ok());
  for (int i = 0; i < 256; ++i) {
    EXPECT_EQ(plan->skip_from[i], i < 128 ? kNever : 2) << "token " << i;
    if (i >= 128) EXPECT_EQ(plan->mode[i], SkipMode::kDrop);
  }
  EXPECT_TRUE(plan->stages[0].applied);
  EXPECT_EQ(plan->NumSkippedAt(1, SkipMode::kDrop), 0);
  EXPECT_EQ(plan->NumSkippedAt(2, SkipMode::kDrop), 128);

  // Applied once only.
  EXPECT_EQ(ApplyInStepDecision(1, Rows(1, [](int) { return 0; }), *plan).code(),
            absl::StatusCode::kFailedPrecondition);
}

TEST(FastVTest, TiesKeepTheLowerIndicesAndErrorsAreReported) {
  StepInputs in;
  in.num_layers = 4;
  in.num_text = 2;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kFastV, PolicyParams{}, in);
  ASSERT_TRUE(plan.ok());
  EXPECT_EQ(ApplyInStepDecision(3, Rows(1, [](int) { return 0.1; }), *plan).code(),
            absl::StatusCode::kFailedPrecondition);  // no stage at layer 3
  EXPECT_EQ(ApplyInStepDecision(1, Rows(2, [](int) { return 0.1; }), *plan).code(),
            absl::StatusCode::kInvalidArgument);  // 2 rows given, 1 expected
  ASSERT_TRUE(ApplyInStepDecision(1, Rows(1, [](int) { return 0.1; }), *plan).ok());
  EXPECT_EQ(plan->skip_from[127], kNever);
  EXPECT_EQ(plan->skip_from[128], 2);

  in.num_layers = 1;
  absl::Status s = MakeTokenPlan(PolicyKind::kFastV, PolicyParams{}, in).status();
  EXPECT_THAT(std::string(s.message()), HasSubstr("at least 2 decoder layers"));
}

TEST(FastVTest, PreviousStepDeviationUsesLastStepsLastRow) {
  PolicyParams p;
  p.prune_attention = PruneAttention::kPreviousStep;
  StepInputs in;
  in.num_layers = 32;
  in.num_text = 3;
  in.t = 0;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kFastV, p, in);
  ASSERT_TRUE(plan.ok());
  EXPECT_TRUE(plan->IsFull());  // nothing from a previous step yet

  // Rows 0-1 favour low indices, the last row (2) favours high ones: only row 2 counts.
  std::vector<float> layer1(3 * 256);
  for (int i = 0; i < 256; ++i) {
    layer1[i] = layer1[256 + i] = static_cast<float>(255 - i);
    layer1[512 + i] = static_cast<float>(i);
  }
  in.t = 1;
  EXPECT_FALSE(MakeTokenPlan(PolicyKind::kFastV, p, in).ok());  // layer 1 missing
  in.layer_text_to_vision = {{1, layer1}};
  plan = MakeTokenPlan(PolicyKind::kFastV, p, in);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_FALSE(plan->IsFull());
  for (int i = 0; i < 256; ++i) EXPECT_EQ(plan->skip_from[i], i < 128 ? 2 : kNever);
}

TEST(SparseVlmStagesTest, ScaledBudgetsAndMapping) {
  const std::vector<int> layers = {2, 6, 15}, keep = {133, 89, 49};
  EXPECT_THAT(SparseVlmStages(layers, keep, 32),
              ElementsAre(Stage(2, 3, 133), Stage(6, 7, 89), Stage(15, 16, 49)));
  // 4 layers: drop layers 3, 7, 16 all map to 3 -> one stage with the last budget.
  EXPECT_THAT(SparseVlmStages(layers, keep, 4), ElementsAre(Stage(2, 3, 49)));
  EXPECT_THAT(SparseVlmStages(layers, keep, 2), ElementsAre(Stage(0, 1, 49)));
  // keep_s = min(budget_s, alive - 1) as in the reference top-k.
  const std::vector<int> big = {300, 255, 10};
  EXPECT_THAT(SparseVlmStages(layers, big, 32),
              ElementsAre(Stage(2, 3, 255), Stage(6, 7, 254), Stage(15, 16, 10)));
}

TEST(SparseVlmRatersTest, HandComputed) {
  // hidden 2. Visual rows: 128 of (1, 0), 128 of (0, 1). Text: t0 = (1, 0), t1 = (0, 1),
  // t2 = (0, 0). Softmax per visual row over text logits: (1,0,0) -> (e, 1, 1)/(e + 2) and
  // (0,1,0) -> (1, e, 1)/(e + 2). Mean: ((e+1)/2, (e+1)/2, 1)/(e+2) = (0.394, 0.394, 0.212);
  // the mean score is 1/3, so the raters are rows 0 and 1.
  std::vector<float> v(256 * 2), t = {1, 0, 0, 1, 0, 0};
  for (int i = 0; i < 256; ++i) v[2 * i + (i < 128 ? 0 : 1)] = 1.0f;
  EXPECT_THAT(SparseVlmRaters(v, t, 3, 2), ElementsAre(0, 1));
  // Only t0 aligned: (e, 1, 1)/(e+2) for every row -> rater {0}.
  std::vector<float> v0(256 * 2);
  for (int i = 0; i < 256; ++i) v0[2 * i] = 1.0f;
  EXPECT_THAT(SparseVlmRaters(v0, t, 3, 2), ElementsAre(0));
  // All text rows equal: nobody is above the mean -> every row rates.
  const std::vector<float> same = {1, 1, 1, 1, 1, 1};
  EXPECT_THAT(SparseVlmRaters(v, same, 3, 2), ElementsAre(0, 1, 2));
}

class SparseVlmTest : public ::testing::Test {
 protected:
  SparseVlmTest() : visual_(256 * 2), text_({1, 0, 0, 1, 0, 0}) {
    for (int i = 0; i < 256; ++i) visual_[2 * i + (i < 128 ? 0 : 1)] = 1.0f;
    in_.num_layers = 32;
    in_.num_text = 3;
    in_.hidden = 2;
    in_.visual_embeds = visual_;
    in_.text_embeds = text_;
  }
  std::vector<float> visual_, text_;
  StepInputs in_;
};

TEST_F(SparseVlmTest, ThreeStagesOn32Layers) {
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kSparseVlm, PolicyParams{}, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_THAT(plan->decision_rows, ElementsAre(0, 1));
  ASSERT_EQ(plan->stages.size(), 3u);
  // Score i: stage 1 keeps 133 -> drops 0..122 from layer 3; stage 2 keeps 89 of 123..255 ->
  // drops 123..166 from 7; stage 3 keeps 49 -> drops 167..206 from 16. From stage 2 on the
  // columns of the dropped tokens hold garbage (1000), which must be ignored.
  ASSERT_TRUE(ApplyInStepDecision(2, Rows(2, [](int i) { return i; }), *plan).ok());
  auto later = Rows(2, [](int i) { return i < 123 ? 1000 : i; });
  ASSERT_TRUE(ApplyInStepDecision(6, later, *plan).ok());
  ASSERT_TRUE(ApplyInStepDecision(15, later, *plan).ok());
  for (int i = 0; i < 256; ++i) {
    const int expected = i < 123 ? 3 : i < 167 ? 7 : i < 207 ? 16 : kNever;
    EXPECT_EQ(plan->skip_from[i], expected) << "token " << i;
    if (expected != kNever) EXPECT_EQ(plan->mode[i], SkipMode::kDrop);
  }
  EXPECT_EQ(256 - plan->NumSkipped(), 49);
}

TEST_F(SparseVlmTest, ScoreIsTheMeanOverRaterRows) {
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kSparseVlm, PolicyParams{}, in_);
  ASSERT_TRUE(plan.ok());
  // Row 0: 1 on tokens < 128; row 1: 3 on tokens >= 200. Mean: 0.5 / 0 / 1.5. Keep 133:
  // 200..255 (56), then 77 of the 0.5 tokens, lowest index first: 0..76.
  std::vector<float> a(2 * 256, 0.0f);
  for (int i = 0; i < 128; ++i) a[i] = 1.0f;
  for (int i = 200; i < 256; ++i) a[256 + i] = 3.0f;
  ASSERT_TRUE(ApplyInStepDecision(2, a, *plan).ok());
  for (int i = 0; i < 256; ++i) {
    const bool kept = i < 77 || i >= 200;
    EXPECT_EQ(plan->skip_from[i], kept ? kNever : 3) << "token " << i;
  }
}

TEST_F(SparseVlmTest, InStepWithoutEmbeddingsLeavesTheRatersToTheEngine) {
  in_.visual_embeds = {};
  in_.text_embeds = {};
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kSparseVlm, PolicyParams{}, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_TRUE(plan->raters_pending);
  EXPECT_TRUE(plan->decision_rows.empty());
  EXPECT_EQ(plan->stages.size(), 3u);
  EXPECT_FALSE(plan->IsFull());
  // A decision before the raters is refused; the engine supplies them first.
  EXPECT_EQ(ApplyInStepDecision(2, Rows(2, [](int i) { return i; }), *plan).code(),
            absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(ApplyInStepRaters(visual_, text_, 3, 3, *plan).code(),
            absl::StatusCode::kInvalidArgument);  // hidden 3 does not match the sizes
  ASSERT_TRUE(ApplyInStepRaters(visual_, text_, 3, 2, *plan).ok());
  EXPECT_FALSE(plan->raters_pending);
  EXPECT_THAT(plan->decision_rows, ElementsAre(0, 1));  // as SparseVlmRaters (HandComputed)
  EXPECT_EQ(ApplyInStepRaters(visual_, text_, 3, 2, *plan).code(),
            absl::StatusCode::kFailedPrecondition);  // once only
  ASSERT_TRUE(ApplyInStepDecision(2, Rows(2, [](int i) { return i; }), *plan).ok());
  EXPECT_EQ(plan->NumSkippedAt(3, SkipMode::kDrop), 256 - 133);
}

TEST_F(SparseVlmTest, PreviousStepVariantIsFullAtTZeroAndUsesTheLastStepsEmbeddings) {
  PolicyParams p;
  p.prune_attention = PruneAttention::kPreviousStep;
  in_.t = 0;
  in_.visual_embeds = {};  // nothing captured yet
  in_.text_embeds = {};
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kSparseVlm, p, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_TRUE(plan->IsFull());
  // t = 1: the raters from the (last step's) embeddings rank by the last step's attention.
  in_.t = 1;
  in_.visual_embeds = visual_;
  in_.text_embeds = text_;
  const std::vector<float> layer2 = Rows(3, [](int i) { return i; });  // all 3 text rows
  const std::vector<float> later = Rows(3, [](int i) { return i; });
  in_.layer_text_to_vision = {{2, layer2}, {6, later}, {15, later}};
  plan = MakeTokenPlan(PolicyKind::kSparseVlm, p, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  EXPECT_THAT(plan->decision_rows, ElementsAre(0, 1));
  EXPECT_FALSE(plan->raters_pending);
  for (const PruneStage& s : plan->stages) EXPECT_TRUE(s.applied);
  EXPECT_EQ(256 - plan->NumSkipped(), 49);
  for (int i = 0; i < 256; ++i) EXPECT_EQ(plan->skip_from[i] == kNever, i >= 207) << i;
  // Missing embeddings at t >= 1 are an error naming them.
  in_.visual_embeds = {};
  absl::Status s = MakeTokenPlan(PolicyKind::kSparseVlm, p, in_).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()), HasSubstr("input embeddings"));
}

TEST_F(SparseVlmTest, SmallModelAndMissingEmbeddings) {
  in_.num_layers = 4;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kSparseVlm, PolicyParams{}, in_);
  ASSERT_TRUE(plan.ok());
  EXPECT_THAT(plan->stages, ElementsAre(Stage(2, 3, 49)));
  in_.text_embeds = {};
  absl::Status s = MakeTokenPlan(PolicyKind::kSparseVlm, PolicyParams{}, in_).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()), HasSubstr("input embeddings"));
}

}  // namespace
}  // namespace vla::selection
