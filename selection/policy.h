// Reuse and pruning policies: (frames, previous-step statistics, t, params) -> TokenPlan.
//
// Every policy kind is one row of one table (policy.cc): its name, its vla.v1.ReusePolicy
// value's name, its family, the checks of its non-scalar parameters, the statistics it reads
// from the previous step and its plan function. The functions below read that table; nothing
// else switches on the kind.
#pragma once

#include <cstdint>
#include <span>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "selection/policy_kind.h"
#include "selection/policy_params.h"
#include "selection/schedule.h"
#include "selection/token_plan.h"

namespace vla::selection {

// A per-layer head-mean text->vision matrix of the previous step's prefill.
struct LayerAttention {
  int layer = 0;                          // 0-based decoder layer (already mapped)
  std::span<const float> text_to_vision;  // |W| x 256 row-major probabilities
};

// Everything a policy step may read. Spans are borrowed for the duration of the call.
struct StepInputs {
  // VLA calls since the start of the episode (A.9 item 6); 0 = first call -> reuse policies
  // return a full plan (A.9 item 5).
  int t = 0;
  // Processed 224x224x3 uint8 frames (kFrameBytes). prev_rgb may be empty (no previous frame):
  // reuse policies then return a full plan.
  std::span<const std::uint8_t> prev_rgb;
  std::span<const std::uint8_t> cur_rgb;
  int num_layers = 0;  // decoder layers of the LLM (32 for OpenVLA-7B)
  int num_text = 0;    // |W| = N - 257 text positions

  // Previous step's statistics (see RequiredStatistics for which a policy reads):
  // |W| x 256, text->vision probabilities averaged over all layers and heads (eq. 4's A-bar).
  std::span<const float> mean_text_to_vision;
  // Head-mean |W| x 256 matrices for the layers RequiredAttentionLayers names.
  std::vector<LayerAttention> layer_text_to_vision;
  // num_layers values: per-layer mean row entropy of the head-averaged attention (B.5 step 2,
  // natural log, +1e-10). Labelled deviation: our engine averages over the text query rows
  // only, VLA-Cache over every query row of the prefill.
  std::span<const double> layer_entropies;

  // Input embeddings for SparseVLM's raters: 256 x hidden visual (projector output) and
  // |W| x hidden text (embedding rows), row-major. With PruneAttention::kCurrentStep they are
  // this step's, or both empty: the plan then leaves the raters to the engine
  // (TokenPlan::raters_pending, ApplyInStepRaters). With kPreviousStep they are the last
  // step's (labelled deviation: the text rows are the same every step, the visual rows are
  // the previous frame's); unused at t = 0.
  std::span<const float> visual_embeds;
  std::span<const float> text_embeds;
  int hidden = 0;
};

// What the engine must capture in every prefill of an episode running `kind`, for the next step.
struct StatisticsRequest {
  bool mean_text_to_vision = false;  // StepInputs::mean_text_to_vision
  bool layer_entropies = false;      // StepInputs::layer_entropies
  std::vector<int> layers;           // StepInputs::layer_text_to_vision, ascending, mapped
  bool input_embeddings = false;     // StepInputs::visual_embeds / text_embeds: kCurrentStep
                                     // this step's (in-step), kPreviousStep the last step's
};

enum class PolicyFamily {
  kFull,   // computes every token (none)
  kReuse,  // reuses cached K/V across steps: needs a previous frame and t >= 1
  kPrune,  // drops tokens inside the step (FastV, SparseVLM)
};

// One row of the policy table.
struct PolicyRow {
  PolicyKind kind;
  std::string_view name;       // flags, logs and metric labels: "vla_cache"
  std::string_view wire_name;  // the name of its vla.v1.ReusePolicy value: "POLICY_VLA_CACHE"
  PolicyFamily family;
  // Checks of the parameters that are no scalar knob (splits, layer lists) this kind reads.
  absl::Status (*check)(const PolicyParams& params);
  StatisticsRequest (*statistics)(const PolicyParams& params, int num_layers);
  // The plan; params valid and inputs.num_layers >= 1 (MakeTokenPlan checks both first).
  absl::StatusOr<TokenPlan> (*plan)(const PolicyParams& params, const StepInputs& inputs);
};

// The row of `kind`.
const PolicyRow& Policy(PolicyKind kind);

// "none", "infoentropy", "visual_entropy", "attention_entropy", "static_combined", "vla_cache",
// "fastv", "sparsevlm".
std::string_view PolicyName(PolicyKind kind);
// Inverse of PolicyName (exact, lower case). Error names the accepted values.
absl::StatusOr<PolicyKind> ParsePolicyKind(std::string_view name);
// The kind whose wire_name is `wire_name`, or NotFound.
absl::StatusOr<PolicyKind> PolicyKindFromWireName(std::string_view wire_name);

// True for the policies that reuse cached K/V across steps (need a previous frame and t >= 1).
bool IsReusePolicy(PolicyKind kind);

// OK, or InvalidArgument naming the first bad field, its value and the allowed range. Only the
// fields `kind` reads are checked: the scalar knobs it reads (PolicyKnobs(), their one range
// each), then its row's checks.
absl::Status ValidatePolicyParams(PolicyKind kind, const PolicyParams& params);

StatisticsRequest RequiredStatistics(PolicyKind kind, const PolicyParams& params, int num_layers);
// The `layers` of RequiredStatistics.
std::vector<int> RequiredAttentionLayers(PolicyKind kind, const PolicyParams& params,
                                         int num_layers);

// The plan for one step. Reuse policies (t >= 1 and a previous frame): static set (B.3) minus
// the important set (eq. 8, or VLA-Cache's top-120) -> reuse set -> reuse layers (see
// PolicyParams::layer_adaptive); an empty reuse set gives a full plan. FastV / SparseVLM: plan
// with in-step stages (kCurrentStep; also at t = 0, they are single-frame methods; SparseVLM
// without embeddings leaves its raters pending) or with the drops already applied from the
// previous step's matrices (kPreviousStep; full at t = 0).
// Errors: invalid params, missing or mis-sized inputs the policy needs.
absl::StatusOr<TokenPlan> MakeTokenPlan(PolicyKind kind, const PolicyParams& params,
                                        const StepInputs& inputs);

}  // namespace vla::selection
