// In-step pruning (FastV C.1, SparseVLM C.2) through the episode planner (PlanStep,
// MakeInStepPruning) and the real engine on the embedded tiny model:
//   - FastV drops exactly the visual tokens that layer K-1's head-mean attention of the last
//     prompt row ranks lowest, in the same step (checked against a full prefill's capture of
//     that layer: the layers before K compute the same rows either way);
//   - the rows per layer and the FLOPs are those of the drops;
//   - the step equals one given the resulting plan up front: the same prefill logits and the
//     same K/V written by the decode passes, which therefore do not see the dropped keys;
//   - SparseVLM takes its raters from this step's input embeddings and drops in stages.
#include <gtest/gtest.h>

#include <algorithm>
#include <memory>
#include <numeric>
#include <string>
#include <vector>

#include "clients/synthetic_episode.h"
#include "engine/backend.h"
#include "engine/openvla/model.h"
#include "engine/openvla/pipeline.h"
#include "selection/policy.h"
#include "episode/step_planner.h"
#include "tests/common/synthetic_rgb_frame.h"
#include "tests/common/tiny_pipeline.h"

namespace vla::episode {
namespace {

using selection::PolicyKind;

constexpr char kInstruction[] = "pick up the black bowl and place it on the plate";
constexpr int kVisual = openvla::kNumVisualTokens;

using test::SyntheticRgbFrame;

class InStepPruningTest : public test::TinyPipelineTest {
 protected:

  std::unique_ptr<openvla::Session> NewSession() {
    auto s = pipe_->NewSession(kInstruction, "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    return s.ok() ? std::move(*s) : nullptr;
  }

  static PlanShape Shape(const openvla::Session& s) {
    return {pipe_->info().llm_layers, s.prompt_length - 1 - kVisual, pipe_->info().llm_hidden};
  }

  static openvla::StepResult RunStep(openvla::Session* s, const openvla::RgbImage& frame,
                                     const openvla::ReusePlan* plan,
                                     const openvla::AttentionCapture* capture,
                                     openvla::InStepPruning* pruning) {
    openvla::StepInput in{s, &frame, plan, capture, pruning};
    openvla::StepResult r;
    const absl::Status st = pipe_->Step(std::span<const openvla::StepInput>(&in, 1),
                                        std::span<openvla::StepResult>(&r, 1),
                                        /*keep_logits=*/true);
    EXPECT_TRUE(st.ok()) << st;
    return r;
  }

  // The step-0 in-step plan of `kind` for session `s`, run on `frame` through the hook.
  static StepPlan RunInStep(PolicyKind kind, openvla::Session* s, const openvla::RgbImage& frame,
                            openvla::StepResult* result) {
    EpisodeConfig config;
    config.policy = kind;  // prune_attention defaults to the in-step variant
    absl::StatusOr<StepPlan> plan = PlanStep(config, ReuseState{}, frame, Shape(*s));
    EXPECT_TRUE(plan.ok()) << plan.status();
    if (!plan.ok()) return {};
    StepPlan out = *std::move(plan);
    EXPECT_TRUE(out.in_step);
    EXPECT_TRUE(out.reuse.empty()) << "nothing is decided before the prefill";
    openvla::InStepPruning hook = MakeInStepPruning(out);
    *result = RunStep(s, frame, nullptr, &out.capture, &hook);
    return out;
  }

  // K and V rows [begin, end) of every layer of a session's cache, as host floats.
  static std::vector<float> CacheRows(const openvla::Session& s, int begin, int end) {
    std::vector<float> all;
    for (int l = 0; l < s.kv->num_layers(); ++l) {
      for (const Tensor& t : {s.kv->k(l), s.kv->v(l)}) {
        const Tensor rows = t.RowSlice(begin, end);
        std::vector<float> host(static_cast<size_t>(rows.numel()));
        EXPECT_TRUE(pipe_->model().backend()->Download(rows, host).ok());
        all.insert(all.end(), host.begin(), host.end());
      }
    }
    return all;
  }

};

TEST_F(InStepPruningTest, FastVDropsTheTokensLayerKMinus1RanksLowestInTheSameStep) {
  const openvla::RgbImage frame = SyntheticRgbFrame(3);
  auto s = NewSession();
  openvla::StepResult r;
  const StepPlan plan = RunInStep(PolicyKind::kFastV, s.get(), frame, &r);
  ASSERT_EQ(plan.plan.stages.size(), 1u);
  const selection::PruneStage& stage = plan.plan.stages[0];
  EXPECT_TRUE(stage.applied);
  const int k = stage.drop_layer;
  ASSERT_EQ(stage.decision_layer, k - 1);
  ASSERT_GE(k, 1);

  // Layer K-1's attention of the last prompt row from a full prefill of the same frame.
  auto full_session = NewSession();
  openvla::AttentionCapture cap;
  cap.layers = {k - 1};
  const openvla::StepResult full = RunStep(full_session.get(), frame, nullptr, &cap, nullptr);
  const int nt = full.stats.num_text;
  ASSERT_EQ(full.stats.layer_text_to_vision.size(), 1u);
  const float* last = full.stats.layer_text_to_vision[0].data() + (nt - 1) * kVisual;
  std::vector<int> order(kVisual);
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return last[a] > last[b]; });
  std::vector<int> expected_drop(order.begin() + stage.keep, order.end());
  std::sort(expected_drop.begin(), expected_drop.end());

  std::vector<int> dropped;
  ASSERT_FALSE(plan.reuse.empty());
  for (int i = 0; i < kVisual; ++i) {
    if (plan.reuse.stop_layer[i] != openvla::kNeverStops) {
      EXPECT_EQ(plan.reuse.stop_layer[i], k) << i;
      EXPECT_EQ(plan.reuse.drop[i], 1) << i;
      EXPECT_EQ(plan.plan.skip_from[i], k) << i;
      EXPECT_EQ(plan.plan.mode[i], selection::SkipMode::kDrop) << i;
      dropped.push_back(i);
    }
  }
  EXPECT_EQ(dropped, expected_drop);
  EXPECT_EQ(static_cast<int>(dropped.size()), kVisual - stage.keep);
  EXPECT_EQ(SkippedTokens(plan.plan), dropped);

  // Rows per layer and FLOPs follow the drops.
  const int n = s->prompt_length;
  ASSERT_EQ(static_cast<int>(r.tokens_per_layer.size()), pipe_->info().llm_layers);
  for (int l = 0; l < static_cast<int>(r.tokens_per_layer.size()); ++l) {
    EXPECT_EQ(r.tokens_per_layer[l], l < k ? n : n - static_cast<int>(dropped.size())) << l;
  }
  EXPECT_LT(r.prefill_flops, r.full_prefill_flops);
  EXPECT_EQ(full.prefill_flops, full.full_prefill_flops);
}

TEST_F(InStepPruningTest, EqualsTheSameDropsGivenUpFrontAlsoInTheDecodePasses) {
  for (PolicyKind kind : {PolicyKind::kFastV, PolicyKind::kSparseVlm}) {
    SCOPED_TRACE(std::string(selection::PolicyName(kind)));
    const openvla::RgbImage frame = SyntheticRgbFrame(5);
    // The in-step session first runs another frame in full, so the cache rows of the tokens
    // dropped later hold stale K/V that a decode pass seeing them would read.
    auto s = NewSession();
    RunStep(s.get(), SyntheticRgbFrame(0), nullptr, nullptr, nullptr);
    openvla::StepResult r;
    const StepPlan plan = RunInStep(kind, s.get(), frame, &r);
    ASSERT_GT(plan.reuse.NumAffected(), 0);
    for (const selection::PruneStage& st : plan.plan.stages) EXPECT_TRUE(st.applied);
    EXPECT_FALSE(plan.plan.raters_pending);
    EXPECT_FALSE(plan.plan.decision_rows.empty());

    auto up_front_session = NewSession();
    const openvla::StepResult u =
        RunStep(up_front_session.get(), frame, &plan.reuse, nullptr, nullptr);
    EXPECT_EQ(r.prefill_logits, u.prefill_logits);
    EXPECT_EQ(r.tokens, u.tokens);
    EXPECT_EQ(r.tokens_per_layer, u.tokens_per_layer);
    EXPECT_EQ(r.prefill_flops, u.prefill_flops);
    // The decode passes wrote positions n .. n + 5 with the same K/V in every layer.
    const int n = s->prompt_length;
    EXPECT_EQ(CacheRows(*s, n, n + openvla::kActionTokens - 1),
              CacheRows(*up_front_session, n, n + openvla::kActionTokens - 1));
  }
}

TEST_F(InStepPruningTest, SparseVlmRatersComeFromThisStepsEmbeddings) {
  const openvla::RgbImage frame = SyntheticRgbFrame(2);
  auto s = NewSession();
  openvla::StepResult r;
  const StepPlan plan = RunInStep(PolicyKind::kSparseVlm, s.get(), frame, &r);
  const int nt = Shape(*s).num_text;
  for (int w : plan.plan.decision_rows) {
    EXPECT_GE(w, 0);
    EXPECT_LT(w, nt);
  }
  // Every stage keeps its budget among the tokens still computed: the last stage's keep remain.
  ASSERT_FALSE(plan.plan.stages.empty());
  EXPECT_EQ(kVisual - plan.reuse.NumAffected(), plan.plan.stages.back().keep);
  const int first_drop = plan.plan.stages.front().drop_layer;
  for (int l = 0; l < first_drop; ++l) EXPECT_EQ(r.tokens_per_layer[l], s->prompt_length) << l;
  EXPECT_EQ(r.tokens_per_layer.back(), s->prompt_length - plan.reuse.NumAffected());
}

TEST_F(InStepPruningTest, AHookChangingTheLayersAlreadyComputedIsAnError) {
  const openvla::RgbImage frame = SyntheticRgbFrame(1);
  auto s = NewSession();
  openvla::ReusePlan plan;
  openvla::InStepPruning hook;
  hook.plan = &plan;
  hook.decision_layers = {1};
  hook.decision_rows = {Shape(*s).num_text - 1};
  hook.on_decision = [](int layer, std::span<const float> attention, openvla::ReusePlan& p) {
    p.stop_layer.assign(kVisual, openvla::kNeverStops);
    p.drop.assign(kVisual, 0);
    p.stop_layer[7] = layer;  // too early: layer `layer` has already computed token 7
    p.drop[7] = 1;
    return absl::OkStatus();
  };
  openvla::StepInput in{s.get(), &frame, nullptr, nullptr, &hook};
  openvla::StepResult r;
  const absl::Status st = pipe_->Step(std::span<const openvla::StepInput>(&in, 1),
                                      std::span<openvla::StepResult>(&r, 1));
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
}

}  // namespace
}  // namespace vla::episode
