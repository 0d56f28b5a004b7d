#include "selection/policy_params.h"

#include <algorithm>
#include <cmath>
#include <type_traits>

#include "absl/strings/str_cat.h"
#include "selection/token_plan.h"

namespace vla::selection {
namespace {

using When = PolicyKnob::When;

// get / set of a member that is the knob itself.
template <auto kMember>
double GetMember(const PolicyParams& p) {
  return static_cast<double>(p.*kMember);
}
template <auto kMember>
void SetMember(PolicyParams& p, double value) {
  using T = std::remove_reference_t<decltype(p.*kMember)>;
  p.*kMember = static_cast<T>(value);
}

// static_alpha: the visual share of static_combined_split, its total kept.
double GetStaticAlpha(const PolicyParams& p) {
  const int total = p.static_combined_split.k_vis + p.static_combined_split.k_attn;
  return total > 0 ? static_cast<double>(p.static_combined_split.k_vis) / total : 0.5;
}
void SetStaticAlpha(PolicyParams& p, double alpha) {
  const int total = p.static_combined_split.k_vis + p.static_combined_split.k_attn;
  p.static_combined_split.k_vis = static_cast<int>(std::lround(alpha * total));
  p.static_combined_split.k_attn = total - p.static_combined_split.k_vis;
}

// sparsevlm_keep_tokens: the last stage's budget; the schedule is scaled to end there.
double GetSparseVlmKeep(const PolicyParams& p) {
  return p.sparsevlm_keep.empty() ? 0 : p.sparsevlm_keep.back();
}
void SetSparseVlmKeep(PolicyParams& p, double keep) {
  const double f = keep / p.sparsevlm_keep.back();
  for (int& k : p.sparsevlm_keep) {
    k = std::clamp(static_cast<int>(std::lround(k * f)), 1, kNumVisualTokens);
  }
}

double GetPrunePrevious(const PolicyParams& p) {
  return p.prune_attention == PruneAttention::kPreviousStep ? 1 : 0;
}
void SetPrunePrevious(PolicyParams& p, double previous) {
  p.prune_attention = previous != 0 ? PruneAttention::kPreviousStep : PruneAttention::kCurrentStep;
}

// Layer numbers are the papers' (of 32 layers), mapped onto the model's depth (MapLayer).
constexpr double kMaxLayer = 1e6;
constexpr double kMaxSteps = 1e9;
constexpr double kTokens = kNumVisualTokens;

template <auto kMember>
constexpr PolicyKnob MemberKnob(std::string_view name, double min, double max, PolicySet readers,
                                When when = When::kAlways, bool on_wire = true) {
  PolicyKnob knob{name, min, max, readers, when};
  knob.on_wire = on_wire;
  knob.get = &GetMember<kMember>;
  knob.set = &SetMember<kMember>;
  return knob;
}
constexpr PolicyKnob DerivedKnob(std::string_view name, double min, double max, PolicySet readers,
                                 double (*get)(const PolicyParams&),
                                 void (*set)(PolicyParams&, double)) {
  PolicyKnob knob{name, min, max, readers};
  knob.derived = true;
  knob.get = get;
  knob.set = set;
  return knob;
}
// The knob named as its member (so the two cannot drift apart).
#define VLA_KNOB(member, ...) MemberKnob<&PolicyParams::member>(#member, __VA_ARGS__)

constexpr PolicySet kInfoEntropyOnly = {PolicyKind::kInfoEntropy};
constexpr PolicySet kVlaCacheOnly = {PolicyKind::kVlaCache};
constexpr PolicySet kFastVOnly = {PolicyKind::kFastV};

const PolicyKnob kKnobs[] = {
    VLA_KNOB(similarity_threshold, 1e-9, 1, kReusePolicies),
    VLA_KNOB(max_static_tokens, 0, kTokens, kReusePolicies),
    VLA_KNOB(k1, 0, kTokens, kInfoEntropyOnly),
    VLA_KNOB(k2, 0, kTokens, kInfoEntropyOnly),
    VLA_KNOB(schedule_steps, 1, kMaxSteps, kInfoEntropyOnly),
    DerivedKnob("static_alpha", 0, 1, {PolicyKind::kStaticCombined}, &GetStaticAlpha,
                &SetStaticAlpha),
    VLA_KNOB(vla_cache_top_k, 0, kTokens, kVlaCacheOnly),
    VLA_KNOB(vla_cache_attention_layer, 0, kMaxLayer, kVlaCacheOnly),
    VLA_KNOB(vla_cache_growth_factor, 0, 1, kReusePolicies, When::kLayerAdaptive),
    VLA_KNOB(reuse_start_layer, 0, kMaxLayer, kReusePolicies, When::kFixedLayer,
             /*on_wire=*/false),
    VLA_KNOB(fastv_layer, 1, kMaxLayer, kFastVOnly),
    VLA_KNOB(fastv_ratio, 0, 1, kFastVOnly),
    DerivedKnob("sparsevlm_keep_tokens", 1, kTokens, {PolicyKind::kSparseVlm}, &GetSparseVlmKeep,
                &SetSparseVlmKeep),
    DerivedKnob("prune_previous_step", 0, 1, {PolicyKind::kFastV, PolicyKind::kSparseVlm},
                &GetPrunePrevious, &SetPrunePrevious),
};
#undef VLA_KNOB

}  // namespace

bool PolicyKnob::ReadBy(PolicyKind kind, const PolicyParams& p) const {
  if (!readers.contains(kind)) return false;
  switch (when) {
    case When::kAlways:
      return true;
    case When::kLayerAdaptive:
      return p.layer_adaptive;
    case When::kFixedLayer:
      return !p.layer_adaptive;
  }
  return true;
}

absl::Status CheckParamRange(std::string_view name, double value, double min, double max) {
  if (value >= min && value <= max) return absl::OkStatus();  // NaN fails
  return absl::InvalidArgumentError(absl::StrCat("policy param ",
                                                 absl::string_view(name.data(), name.size()), " = ",
                                                 value, " is outside [", min, ", ", max, "]"));
}

std::span<const PolicyKnob> PolicyKnobs() { return kKnobs; }

const PolicyKnob* FindPolicyKnob(std::string_view name) {
  for (const PolicyKnob& k : kKnobs) {
    if (k.name == name) return &k;
  }
  return nullptr;
}

}  // namespace vla::selection
