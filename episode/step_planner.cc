#include "episode/step_planner.h"

#include <algorithm>
#include <utility>

#include "selection/pruning.h"

namespace vla::episode {
namespace {

// The engine's form of a TokenPlan: empty when it skips nothing.
void ToReusePlan(const selection::TokenPlan& plan, openvla::ReusePlan& reuse) {
  reuse = openvla::ReusePlan{};
  if (plan.NumSkipped() == 0) return;
  reuse.stop_layer.assign(plan.skip_from.begin(), plan.skip_from.end());
  reuse.drop.resize(openvla::kNumVisualTokens);
  for (int i = 0; i < openvla::kNumVisualTokens; ++i) {
    reuse.drop[i] = plan.mode[i] == selection::SkipMode::kDrop;
  }
}

}  // namespace

absl::StatusOr<StepPlan> PlanStep(const EpisodeConfig& config, const ReuseState& state,
                                  const openvla::RgbImage& frame, const PlanShape& shape) {
  selection::StepInputs in;
  in.t = state.force_full ? 0 : state.next_t;
  if (state.have_prev) in.prev_rgb = state.prev_frame.pixels;
  in.cur_rgb = frame.pixels;
  in.num_layers = shape.num_layers;
  in.num_text = shape.num_text;
  in.mean_text_to_vision = state.prev_stats.text_to_vision_mean;
  for (size_t i = 0;
       i < state.prev_stats.layers.size() && i < state.prev_stats.layer_text_to_vision.size();
       ++i) {
    in.layer_text_to_vision.push_back(
        {state.prev_stats.layers[i], state.prev_stats.layer_text_to_vision[i]});
  }
  in.layer_entropies = state.prev_entropies;
  if (!state.prev_visual_embeds.empty() || !state.prev_text_embeds.empty()) {
    in.visual_embeds = state.prev_visual_embeds;
    in.text_embeds = state.prev_text_embeds;
    in.hidden = shape.hidden;
  }
  absl::StatusOr<selection::TokenPlan> plan =
      selection::MakeTokenPlan(config.policy, config.params, in);
  if (!plan.ok()) return plan.status();

  StepPlan out;
  out.plan = *std::move(plan);
  // Staleness cap: a token reused for max_reuse_age consecutive steps is recomputed.
  if (config.max_reuse_age > 0) {
    for (int i = 0; i < openvla::kNumVisualTokens; ++i) {
      if (out.plan.skip_from[i] != selection::kNever &&
          out.plan.mode[i] == selection::SkipMode::kReuse &&
          state.reuse_age[i] >= config.max_reuse_age) {
        out.plan.skip_from[i] = selection::kNever;
      }
    }
  }
  // In-step stages (PruneAttention::kCurrentStep): the engine decides inside the prefill.
  out.in_step = out.plan.raters_pending;
  for (const selection::PruneStage& s : out.plan.stages) out.in_step = out.in_step || !s.applied;
  ToReusePlan(out.plan, out.reuse);
  const selection::StatisticsRequest req =
      selection::RequiredStatistics(config.policy, config.params, shape.num_layers);
  out.capture.text_to_vision_mean = req.mean_text_to_vision;
  out.capture.layers = req.layers;
  out.capture.layer_entropy = req.layer_entropies;
  out.capture.input_embeddings = req.input_embeddings;
  return out;
}

openvla::InStepPruning MakeInStepPruning(StepPlan& plan) {
  openvla::InStepPruning h;
  h.plan = &plan.reuse;
  for (const selection::PruneStage& s : plan.plan.stages) {
    if (!s.applied && std::find(h.decision_layers.begin(), h.decision_layers.end(),
                                s.decision_layer) == h.decision_layers.end()) {
      h.decision_layers.push_back(s.decision_layer);
    }
  }
  h.decision_rows = plan.plan.decision_rows;
  selection::TokenPlan* tp = &plan.plan;
  if (tp->raters_pending) {
    h.on_inputs = [tp](std::span<const float> visual, std::span<const float> text, int num_text,
                       int hidden) -> absl::StatusOr<std::vector<int>> {
      if (absl::Status s = selection::ApplyInStepRaters(visual, text, num_text, hidden, *tp);
          !s.ok()) {
        return s;
      }
      return tp->decision_rows;
    };
  }
  h.on_decision = [tp](int layer, std::span<const float> attention,
                       openvla::ReusePlan& reuse) -> absl::Status {
    if (absl::Status s = selection::ApplyInStepDecision(layer, attention, *tp); !s.ok()) return s;
    ToReusePlan(*tp, reuse);
    return absl::OkStatus();
  };
  return h;
}

void CommitStep(const StepPlan& plan, openvla::AttentionStats stats, openvla::RgbImage frame,
                ReuseState& state) {
  for (int i = 0; i < openvla::kNumVisualTokens; ++i) {
    const bool reused = plan.plan.skip_from[i] != selection::kNever &&
                        plan.plan.mode[i] == selection::SkipMode::kReuse;
    state.reuse_age[i] = reused ? state.reuse_age[i] + 1 : 0;
  }
  state.prev_frame = std::move(frame);
  state.have_prev = true;
  state.prev_entropies.assign(stats.layer_entropy.begin(), stats.layer_entropy.end());
  if (plan.capture.input_embeddings) {
    state.prev_visual_embeds = std::move(stats.visual_embeds);
    state.prev_text_embeds = std::move(stats.text_embeds);
  } else {
    state.prev_visual_embeds.clear();
    state.prev_text_embeds.clear();
  }
  stats.visual_embeds.clear();  // kept once, above
  stats.text_embeds.clear();
  state.prev_stats = std::move(stats);
  state.next_t++;
  state.force_full = false;
}

void MarkStepFailed(ReuseState& state) { state.force_full = true; }

std::vector<int> SkippedTokens(const selection::TokenPlan& plan) {
  std::vector<int> out;
  for (int i = 0; i < openvla::kNumVisualTokens; ++i) {
    if (plan.skip_from[i] != selection::kNever) out.push_back(i);
  }
  return out;
}

}  // namespace vla::episode
