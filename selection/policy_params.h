// The policies' parameters (PolicyParams) and their knobs: one row per scalar knob (its name,
// which is the member's name and the vla.v1.ReuseParams field's, its one range and the
// policies that read it). ValidatePolicyParams (policy.h), the transport's parsing and its
// echo of the parameters all iterate the same rows.
#pragma once

#include <cstdint>
#include <span>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "selection/policy_kind.h"
#include "selection/schedule.h"

namespace vla::selection {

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

// Defaults are the papers' settings (Part A.8/A.9, B.3-B.5, C.1, C.2). The range of every
// scalar knob is in PolicyKnobs() (policy_params.cc), beside its name.
struct PolicyParams {
  // Static set (B.3): cosine similarity >= threshold, at most max_static_tokens tokens.
  float similarity_threshold = 0.996f;
  int max_static_tokens = 130;

  // InfoEntropy schedule (eq. 7): k1, k2 and T = schedule_steps.
  int k1 = 40;
  int k2 = 60;
  int schedule_steps = 100;
  // Fixed splits of the Table 2 ablations (A.9 item 13).
  KSplit visual_entropy_split{100, 0};
  KSplit attention_entropy_split{0, 100};
  KSplit static_combined_split{50, 50};

  // VLA-Cache eviction (B.4): top-k by the previous step's text->vision attention at one layer.
  int vla_cache_top_k = 120;
  int vla_cache_attention_layer = 15;

  // Reuse layers, for every reuse policy (vla_cache and the InfoEntropy family, A.9 item 12).
  // layer_adaptive = true (default, VLA-Cache's machinery B.5): layers 0-1 full, entropy-based
  // ratios at pruning_layers with growth damping vla_cache_growth_factor, running-max prefix
  // of the reuse list. layer_adaptive = false: the whole reuse set is reused from
  // reuse_start_layer on (2 keeps layers 0-1 full as VLA-Cache does; 0 is eq. 1 read literally).
  bool layer_adaptive = true;
  std::vector<int> pruning_layers = {2, 6, 9, 11};
  double vla_cache_growth_factor = 0.55;
  ReuseOrder reuse_order = ReuseOrder::kIndexAscending;
  int reuse_start_layer = 2;

  // FastV (C.1): decide on layer K-1's last-token attention, drop floor(R * 256) from layer K
  // (K = fastv_layer, R = fastv_ratio).
  int fastv_layer = 2;
  double fastv_ratio = 0.5;

  // SparseVLM v1.5 (C.2): decide on the raters' attention at each layer, drop from layer + 1.
  // Budgets: the mildest published schedule (300, 200, 110 kept of 576, the "192" setting)
  // scaled by 256/576 and rounded: 133, 89, 49 kept of 256. Recycling (cluster-and-merge of the
  // deleted tokens into new tokens) is not done: a TokenPlan keeps every position fixed, as the
  // v2.0 mode does (original position ids, merging disabled).
  std::vector<int> sparsevlm_layers = {2, 6, 15};
  std::vector<int> sparsevlm_keep = {133, 89, 49};

  PruneAttention prune_attention = PruneAttention::kCurrentStep;
};

// OK, or InvalidArgument "policy param NAME = VALUE is outside [MIN, MAX]" (NaN is outside).
absl::Status CheckParamRange(std::string_view name, double value, double min, double max);

// One scalar knob of PolicyParams.
struct PolicyKnob {
  // The member's name, and the vla.v1.ReuseParams field's when `on_wire`.
  std::string_view name;
  double min = 0, max = 0;  // the one accepted range, inclusive (NaN is outside)
  PolicySet readers;        // the policies whose plans read it
  // When it is read: always, or only under one setting of layer_adaptive.
  enum class When { kAlways, kLayerAdaptive, kFixedLayer } when = When::kAlways;
  // A derived knob is a wire view of fields that are not scalars (static_alpha: the split of
  // static_combined_split; sparsevlm_keep_tokens: the last entry of sparsevlm_keep, the others
  // scaled along; prune_previous_step: prune_attention). Its range is checked when it is set;
  // ValidatePolicyParams checks the fields behind it instead.
  bool derived = false;
  bool on_wire = true;
  double (*get)(const PolicyParams&) = nullptr;
  // Sets the knob from a value inside [min, max].
  void (*set)(PolicyParams&, double) = nullptr;

  bool ReadBy(PolicyKind kind, const PolicyParams& p) const;
  absl::Status CheckRange(double value) const { return CheckParamRange(name, value, min, max); }
};

// Every knob, in declaration order of PolicyParams.
std::span<const PolicyKnob> PolicyKnobs();
// The knob called `name`, or nullptr.
const PolicyKnob* FindPolicyKnob(std::string_view name);

}  // namespace vla::selection
