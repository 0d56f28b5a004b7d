// The reuse side of one Step, shared by the episode table (episodes.h), vla-bench and the
// tests: what a session keeps between steps (ReuseState), how a step's plan is made from it
// (PlanStep), and how the state moves on once the engine ran the step (CommitStep) or failed it
// (MarkStepFailed). Pure functions over plain structs: no gRPC, no threads, no backend calls.
//
// Invariants the episode table relies on (and tests/episode/reuse_exactness_test.cc checks):
//   - the state changes only in CommitStep / MarkStepFailed, so a step that fails before the
//     engine runs (selection error) or a retried timestep leaves it as it was;
//   - after MarkStepFailed the next plan is a full prefill (the KV cache may be partly
//     overwritten), so no reused K/V can come from a step that did not complete;
//   - prev_frame is the frame of the last committed step, the one the cache holds K/V for.
#pragma once

#include <array>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/openvla/pipeline.h"
#include "engine/openvla/reuse_plan.h"
#include "selection/policy.h"
#include "selection/token_plan.h"
#include "episode/episode_types.h"

namespace vla::episode {

struct ReuseState {
  int next_t = 0;           // the timestep the next new Step carries (= committed steps)
  bool force_full = false;  // the KV cache may be inconsistent (a failed step): recompute fully
  openvla::RgbImage prev_frame;  // 224x224 frame of the last committed step
  bool have_prev = false;
  openvla::AttentionStats prev_stats;  // the last committed step's captured statistics
  std::vector<double> prev_entropies;  // its per-layer entropies (layer-adaptive reuse)
  std::array<int, openvla::kNumVisualTokens> reuse_age{};  // consecutive steps reused
  // SparseVLM, previous-step variant: the last committed step's input embeddings (visual
  // 256 x hidden, text |W| x hidden); empty until a step captured them.
  std::vector<float> prev_visual_embeds, prev_text_embeds;
};

// Sizes of the model and prompt a plan is made for.
struct PlanShape {
  int num_layers = 0;  // decoder layers
  int num_text = 0;    // |W| = prompt length - 257
  int hidden = 0;      // LLM hidden size
};

struct StepPlan {
  selection::TokenPlan plan;          // what selection decided (diagnostics included)
  openvla::ReusePlan reuse;           // the engine's form of `plan`; empty: full prefill
  // What the prefill captures for the next step's plan (input_embeddings: SparseVLM's).
  openvla::AttentionCapture capture;
  // FastV / SparseVLM in-step (PruneAttention::kCurrentStep): `plan` has stages the engine
  // applies inside the prefill (MakeInStepPruning); `plan` and `reuse` then hold the drops.
  bool in_step = false;
};

// The plan of the step at timestep state.next_t on `frame` (224x224). t = 0 (also after a
// failed step) and the first frame give a full prefill for every cross-frame policy. The
// staleness cap (config.max_reuse_age > 0) recomputes tokens reused that many steps in a row.
// Errors: the selection module's (invalid params, missing statistics).
absl::StatusOr<StepPlan> PlanStep(const EpisodeConfig& config, const ReuseState& state,
                                  const openvla::RgbImage& frame, const PlanShape& shape);

// The engine hook of an in-step plan (plan.in_step): SparseVLM's raters from this step's input
// embeddings (ApplyInStepRaters), then after each decision layer ApplyInStepDecision on
// plan.plan with plan.reuse rewritten to match. The hook points into `plan`, which must stay
// where it is until the step ran.
openvla::InStepPruning MakeInStepPruning(StepPlan& plan);

// After the engine ran `plan` on `frame` and captured `stats` (StepResult::stats, with the
// input embeddings when plan.capture.input_embeddings): the frame, statistics and reuse ages
// move into `state`, next_t advances and force_full clears.
void CommitStep(const StepPlan& plan, openvla::AttentionStats stats, openvla::RgbImage frame,
                ReuseState& state);

// After the engine failed a step: the cache may be partly overwritten, so the next step runs
// full. Nothing else changes (the same timestep is expected again).
void MarkStepFailed(ReuseState& state);

// Visual token indices (ascending) that `plan` skips in at least one layer (reused or
// dropped): the reply's reused_indices.
std::vector<int> SkippedTokens(const selection::TokenPlan& plan);

}  // namespace vla::episode
