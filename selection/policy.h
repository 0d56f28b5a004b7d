// Reuse and pruning policies: (frames, previous-step statistics, t, params) -> TokenPlan.
#pragma once

#include <array>
#include <cstdint>
#include <span>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "selection/schedule.h"
#include "selection/token_plan.h"

namespace vla::selection {

enum class PolicyKind {
  kNone,              // full prefill every step
  kInfoEntropy,       // VLA-InfoEntropy (Part A), eq. 7 schedule
  kVisualEntropy,     // Table 2 ablation: visual entropy only (100, 0)
  kAttentionEntropy,  // Table 2 ablation: attention information only (0, 100)
  kStaticCombined,    // Table 2 ablation: fixed alpha = 0.5, (50, 50)
  kVlaCache,          // VLA-Cache (Part B)
  kFastV,             // FastV (C.1), in-step pruning
  kSparseVlm,         // SparseVLM v1.5 without recycling (C.2), in-step pruning
};

inline constexpr std::array<PolicyKind, 8> kAllPolicyKinds = {
    PolicyKind::kNone,           PolicyKind::kInfoEntropy,
    PolicyKind::kVisualEntropy,  PolicyKind::kAttentionEntropy,
    PolicyKind::kStaticCombined, PolicyKind::kVlaCache,
    PolicyKind::kFastV,          PolicyKind::kSparseVlm};

// "none", "infoentropy", "visual_entropy", "attention_entropy", "static_combined", "vla_cache",
// "fastv", "sparsevlm".
std::string_view PolicyName(PolicyKind kind);
// Inverse of PolicyName (exact, lower case). Error names the accepted values.
absl::StatusOr<PolicyKind> ParsePolicyKind(std::string_view name);

// True for the policies that reuse cached K/V across steps (need a previous frame and t >= 1).
bool IsReusePolicy(PolicyKind kind);

// Order in which the layer-adaptive rule hands reuse layers to the reuse set.
enum class ReuseOrder {
  kIndexAscending,        // VLA-Cache's order (B.5): top image rows first
  kSimilarityDescending,  // labelled deviation (A.9 item 12): most static first
};

// Where FastV / SparseVLM take the attention that ranks the tokens.
enum class PruneAttention {
  kCurrentStep,   // the papers: this step's prefill; the engine applies plan.stages in-step
  kPreviousStep,  // deviation: the previous step's per-layer matrices; plan decided up front
};

// Defaults are the papers' settings (Part A.8/A.9, B.3-B.5, C.1, C.2).
struct PolicyParams {
  // Static set (B.3): cosine similarity >= threshold, at most max_static tokens.
  float similarity_threshold = 0.996f;
  int max_static = 130;

  // InfoEntropy schedule (eq. 7).
  int k1 = 40;
  int k2 = 60;
  int T = 100;
  // Fixed splits of the Table 2 ablations (A.9 item 13).
  KSplit visual_entropy_split{100, 0};
  KSplit attention_entropy_split{0, 100};
  KSplit static_combined_split{50, 50};

  // VLA-Cache eviction (B.4): top-k by the previous step's text->vision attention at one layer.
  int vla_cache_top_k = 120;
  int vla_cache_relevance_layer = 15;

  // Reuse layers, for every reuse policy (vla_cache and the InfoEntropy family, A.9 item 12).
  // layer_adaptive = true (default, VLA-Cache's machinery B.5): layers 0-1 full, entropy-based
  // ratios at pruning_layers with growth damping, running-max prefix of the reuse list.
  // layer_adaptive = false: the whole reuse set is reused from reuse_start_layer on (2 keeps
  // layers 0-1 full as VLA-Cache does; 0 is eq. 1 read literally).
  bool layer_adaptive = true;
  std::vector<int> pruning_layers = {2, 6, 9, 11};
  double growth_factor = 0.55;
  ReuseOrder reuse_order = ReuseOrder::kIndexAscending;
  int reuse_start_layer = 2;

  // FastV (C.1): decide on layer K-1's last-token attention, drop floor(R * 256) from layer K.
  int fastv_k = 2;
  double fastv_drop_ratio = 0.5;

  // SparseVLM v1.5 (C.2): decide on the raters' attention at each layer, drop from layer + 1.
  // Budgets: the mildest published schedule (300, 200, 110 kept of 576, the "192" setting)
  // scaled by 256/576 and rounded: 133, 89, 49 kept of 256. Recycling (cluster-and-merge of the
  // deleted tokens into new tokens) is not done: a TokenPlan keeps every position fixed, as the
  // v2.0 mode does (original position ids, merging disabled).
  std::vector<int> sparsevlm_layers = {2, 6, 15};
  std::vector<int> sparsevlm_keep = {133, 89, 49};

  PruneAttention prune_attention = PruneAttention::kCurrentStep;
};

// OK, or InvalidArgument naming the first bad field, its value and the allowed range. Only the
// fields `kind` reads are checked.
absl::Status ValidatePolicyParams(PolicyKind kind, const PolicyParams& params);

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
