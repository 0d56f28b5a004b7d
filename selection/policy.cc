#include "selection/policy.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "selection/entropy.h"
#include "selection/layer_reuse.h"
#include "selection/pruning.h"
#include "selection/similarity.h"

namespace vla::selection {
namespace {

// This absl build's string_view is its own type; StrCat takes absl::string_view.
absl::string_view Sv(std::string_view s) { return absl::string_view(s.data(), s.size()); }

// ------------------------------------------------------------ checks of non-scalar params ----

absl::Status CheckSplit(std::string_view field, KSplit split) {
  if (absl::Status s =
          CheckParamRange(absl::StrCat(Sv(field), ".k_vis"), split.k_vis, 0, kNumVisualTokens);
      !s.ok()) {
    return s;
  }
  return CheckParamRange(absl::StrCat(Sv(field), ".k_attn"), split.k_attn, 0, kNumVisualTokens);
}

absl::Status CheckLayerList(std::string_view field, const std::vector<int>& layers) {
  if (layers.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("policy param ", Sv(field), " is empty"));
  }
  for (std::size_t i = 0; i < layers.size(); ++i) {
    if (layers[i] < 0 || (i > 0 && layers[i] <= layers[i - 1])) {
      return absl::InvalidArgumentError(
          absl::StrCat("policy param ", Sv(field), " = {", absl::StrJoin(layers, ", "),
                       "} must be non-negative and strictly increasing"));
    }
  }
  return absl::OkStatus();
}

absl::Status CheckNothing(const PolicyParams&) { return absl::OkStatus(); }

// Every reuse policy: the layer-adaptive rule's layers.
absl::Status CheckReuseLayers(const PolicyParams& p) {
  return p.layer_adaptive ? CheckLayerList("pruning_layers", p.pruning_layers) : absl::OkStatus();
}

template <KSplit PolicyParams::*kSplit>
absl::Status CheckFixedSplit(const PolicyParams& p, std::string_view field) {
  if (absl::Status s = CheckSplit(field, p.*kSplit); !s.ok()) return s;
  return CheckReuseLayers(p);
}
absl::Status CheckVisualSplit(const PolicyParams& p) {
  return CheckFixedSplit<&PolicyParams::visual_entropy_split>(p, "visual_entropy_split");
}
absl::Status CheckAttentionSplit(const PolicyParams& p) {
  return CheckFixedSplit<&PolicyParams::attention_entropy_split>(p, "attention_entropy_split");
}
absl::Status CheckStaticSplit(const PolicyParams& p) {
  return CheckFixedSplit<&PolicyParams::static_combined_split>(p, "static_combined_split");
}

absl::Status CheckSparseVlm(const PolicyParams& p) {
  if (absl::Status s = CheckLayerList("sparsevlm_layers", p.sparsevlm_layers); !s.ok()) return s;
  if (p.sparsevlm_keep.size() != p.sparsevlm_layers.size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "policy param sparsevlm_keep has ", p.sparsevlm_keep.size(),
        " entries but sparsevlm_layers has ", p.sparsevlm_layers.size(), "; need one per layer"));
  }
  for (int k : p.sparsevlm_keep) {
    if (absl::Status s = CheckParamRange("sparsevlm_keep[]", k, 0, kNumVisualTokens); !s.ok()) {
      return s;
    }
  }
  return absl::OkStatus();
}

// ---------------------------------------------------------------------------- statistics ----

StatisticsRequest NoStatistics(const PolicyParams&, int) { return {}; }

// The InfoEntropy family: the all-layer mean when the attention part is used, and the
// per-layer entropies of the layer-adaptive rule.
StatisticsRequest EntropyStatistics(const PolicyParams& p, bool attention_used) {
  StatisticsRequest req;
  req.mean_text_to_vision = attention_used;
  req.layer_entropies = p.layer_adaptive;
  return req;
}
StatisticsRequest InfoEntropyStatistics(const PolicyParams& p, int) {
  return EntropyStatistics(p, std::max(p.k1, p.k2) > 0);
}
StatisticsRequest VisualEntropyStatistics(const PolicyParams& p, int) {
  return EntropyStatistics(p, p.visual_entropy_split.k_attn > 0);
}
StatisticsRequest AttentionEntropyStatistics(const PolicyParams& p, int) {
  return EntropyStatistics(p, p.attention_entropy_split.k_attn > 0);
}
StatisticsRequest StaticCombinedStatistics(const PolicyParams& p, int) {
  return EntropyStatistics(p, p.static_combined_split.k_attn > 0);
}

StatisticsRequest VlaCacheStatistics(const PolicyParams& p, int num_layers) {
  StatisticsRequest req;
  req.layer_entropies = p.layer_adaptive;
  if (p.vla_cache_top_k > 0) {
    req.layers.push_back(MapLayer(p.vla_cache_attention_layer, num_layers));
  }
  return req;
}

// FastV / SparseVLM: the decision layers' matrices, when they decide on the previous step.
void AddPruneLayers(const PolicyParams& p, const std::vector<PruneStage>& stages,
                    StatisticsRequest& req) {
  switch (p.prune_attention) {
    case PruneAttention::kCurrentStep:
      return;  // decided in-step from plan.stages
    case PruneAttention::kPreviousStep:
      for (const PruneStage& s : stages) req.layers.push_back(s.decision_layer);
      return;
  }
}
StatisticsRequest FastVStatistics(const PolicyParams& p, int num_layers) {
  StatisticsRequest req;
  if (num_layers >= 2) {
    AddPruneLayers(p, FastVStages(p.fastv_layer, p.fastv_ratio, num_layers), req);
  }
  return req;
}
StatisticsRequest SparseVlmStatistics(const PolicyParams& p, int num_layers) {
  StatisticsRequest req;
  req.input_embeddings = true;
  if (num_layers >= 2) {
    AddPruneLayers(p, SparseVlmStages(p.sparsevlm_layers, p.sparsevlm_keep, num_layers), req);
  }
  return req;
}

// --------------------------------------------------------------------------- reuse plans ----

// Eq. 8 for the InfoEntropy family: Top_{k_vis}(visual entropy) U Top_{k_attn}(information).
absl::StatusOr<std::vector<int>> EntropyImportant(PolicyKind kind, KSplit split,
                                                  const StepInputs& in, PlanDiagnostics& diag) {
  diag.k_vis = split.k_vis;
  diag.k_attn = split.k_attn;
  std::array<float, kNumVisualTokens> vis{};
  if (split.k_vis > 0) {
    absl::StatusOr<std::array<float, kNumVisualTokens>> v = VisualEntropy(in.cur_rgb);
    if (!v.ok()) return v.status();
    vis = *v;
  }
  std::array<double, kNumVisualTokens> info{};
  if (split.k_attn > 0) {
    if (in.mean_text_to_vision.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(Sv(PolicyName(kind)), " at t = ", in.t,
                       " needs mean_text_to_vision (|W| x 256) from the previous step"));
    }
    absl::StatusOr<std::array<double, kNumVisualTokens>> a =
        AttentionInformation(in.mean_text_to_vision, in.num_text);
    if (!a.ok()) return a.status();
    info = *a;
  }
  return ImportantSet(vis, info, split);
}

absl::StatusOr<std::span<const float>> FindLayer(const StepInputs& in, int layer,
                                                 absl::string_view who) {
  for (const LayerAttention& la : in.layer_text_to_vision) {
    if (la.layer != layer) continue;
    if (in.num_text < 1 ||
        la.text_to_vision.size() != static_cast<std::size_t>(in.num_text) * kNumVisualTokens) {
      return absl::InvalidArgumentError(
          absl::StrCat(who, ": layer ", layer, " attention must be num_text x 256 = ", in.num_text,
                       " x ", kNumVisualTokens, " floats, got ", la.text_to_vision.size()));
    }
    return la.text_to_vision;
  }
  return absl::InvalidArgumentError(
      absl::StrCat(who, " needs the previous step's text->vision attention of layer ", layer));
}

// VLA-Cache's task-relevant set (B.4): top-k by the mean over text rows of the previous step's
// head-mean attention at the relevance layer. Ascending index.
absl::StatusOr<std::vector<int>> VlaCacheImportant(const PolicyParams& p, const StepInputs& in) {
  if (p.vla_cache_top_k == 0) return std::vector<int>{};
  absl::StatusOr<std::span<const float>> m =
      FindLayer(in, MapLayer(p.vla_cache_attention_layer, in.num_layers), "vla_cache");
  if (!m.ok()) return m.status();
  std::array<double, kNumVisualTokens> relevance{};
  for (int w = 0; w < in.num_text; ++w) {
    for (int i = 0; i < kNumVisualTokens; ++i) {
      relevance[i] += (*m)[static_cast<std::size_t>(w) * kNumVisualTokens + i];
    }
  }
  for (double& r : relevance) r /= in.num_text;
  std::vector<int> top = TopK(relevance, p.vla_cache_top_k);
  std::sort(top.begin(), top.end());
  return top;
}

absl::Status AssignReuseLayers(const PolicyParams& p, const StepInputs& in,
                               std::span<const int> reuse, TokenPlan& plan) {
  if (!p.layer_adaptive) {
    const int layer = MapLayer(p.reuse_start_layer, in.num_layers);
    for (int i : reuse) plan.Skip(i, layer, SkipMode::kReuse);
    return absl::OkStatus();
  }
  if (in.layer_entropies.size() != static_cast<std::size_t>(in.num_layers)) {
    return absl::InvalidArgumentError(
        absl::StrCat("layer-adaptive reuse needs layer_entropies for all ", in.num_layers,
                     " layers from the previous step, got ", in.layer_entropies.size()));
  }
  for (double e : in.layer_entropies) {
    if (!std::isfinite(e))
      return absl::InvalidArgumentError("layer_entropies has a non-finite value");
  }
  const std::vector<double> ratios =
      LayerReuseRatios(in.layer_entropies, p.vla_cache_growth_factor);
  std::vector<int> layers;
  for (int l : p.pruning_layers) layers.push_back(MapLayer(l, in.num_layers));
  AssignLayerAdaptiveReuse(reuse, ratios, layers, plan);
  return absl::OkStatus();
}

// Static set minus `important` (computed by important_fn), then reuse layers.
template <typename ImportantFn>
absl::StatusOr<TokenPlan> ReusePlan(const PolicyParams& p, const StepInputs& in,
                                    ImportantFn important_fn) {
  TokenPlan plan;
  if (in.t <= 0 || in.prev_rgb.empty()) return plan;  // A.9 item 5: first step runs full
  absl::StatusOr<std::array<float, kNumVisualTokens>> sim =
      PatchSimilarity(in.prev_rgb, in.cur_rgb);
  if (!sim.ok()) return sim.status();
  PlanDiagnostics& diag = plan.diagnostics;
  diag.static_set = StaticSet(*sim, p.similarity_threshold, p.max_static_tokens);
  absl::StatusOr<std::vector<int>> important = important_fn(diag);
  if (!important.ok()) return important.status();
  diag.important_set = *std::move(important);
  diag.reuse_set = SetMinus(diag.static_set, diag.important_set);
  switch (p.reuse_order) {
    case ReuseOrder::kIndexAscending:
      std::sort(diag.reuse_set.begin(), diag.reuse_set.end());
      break;
    case ReuseOrder::kSimilarityDescending:
      break;  // the static set's order
  }
  if (absl::Status s = AssignReuseLayers(p, in, diag.reuse_set, plan); !s.ok()) return s;
  return plan;
}

// The InfoEntropy family with the split of this step.
absl::StatusOr<TokenPlan> EntropyPlan(PolicyKind kind, KSplit split, const PolicyParams& p,
                                      const StepInputs& in) {
  return ReusePlan(p, in,
                   [&](PlanDiagnostics& diag) { return EntropyImportant(kind, split, in, diag); });
}

absl::StatusOr<TokenPlan> FullPlan(const PolicyParams&, const StepInputs&) { return TokenPlan{}; }
absl::StatusOr<TokenPlan> InfoEntropyPlan(const PolicyParams& p, const StepInputs& in) {
  return EntropyPlan(PolicyKind::kInfoEntropy, Schedule(in.t, p.k1, p.k2, p.schedule_steps), p, in);
}
absl::StatusOr<TokenPlan> VisualEntropyPlan(const PolicyParams& p, const StepInputs& in) {
  return EntropyPlan(PolicyKind::kVisualEntropy, p.visual_entropy_split, p, in);
}
absl::StatusOr<TokenPlan> AttentionEntropyPlan(const PolicyParams& p, const StepInputs& in) {
  return EntropyPlan(PolicyKind::kAttentionEntropy, p.attention_entropy_split, p, in);
}
absl::StatusOr<TokenPlan> StaticCombinedPlan(const PolicyParams& p, const StepInputs& in) {
  return EntropyPlan(PolicyKind::kStaticCombined, p.static_combined_split, p, in);
}
absl::StatusOr<TokenPlan> VlaCachePlan(const PolicyParams& p, const StepInputs& in) {
  return ReusePlan(p, in, [&](PlanDiagnostics&) { return VlaCacheImportant(p, in); });
}

// --------------------------------------------------------------------------- prune plans ----

// FastV / SparseVLM: stages for the engine, or (kPreviousStep) applied to last step's matrices.
absl::StatusOr<TokenPlan> PrunePlan(PolicyKind kind, const PolicyParams& p, const StepInputs& in,
                                    std::vector<PruneStage> stages, std::vector<int> rows) {
  TokenPlan plan;
  switch (p.prune_attention) {
    case PruneAttention::kCurrentStep:
      plan.stages = std::move(stages);
      plan.decision_rows = std::move(rows);
      return plan;
    case PruneAttention::kPreviousStep:
      break;
  }
  if (in.t <= 0) return plan;  // no previous step
  plan.stages = std::move(stages);
  plan.decision_rows = std::move(rows);
  for (const PruneStage& stage : std::vector<PruneStage>(plan.stages)) {
    absl::StatusOr<std::span<const float>> m =
        FindLayer(in, stage.decision_layer, Sv(PolicyName(kind)));
    if (!m.ok()) return m.status();
    std::vector<float> picked;
    for (int r : plan.decision_rows) {
      const float* row = m->data() + static_cast<std::size_t>(r) * kNumVisualTokens;
      picked.insert(picked.end(), row, row + kNumVisualTokens);
    }
    if (absl::Status s = ApplyInStepDecision(stage.decision_layer, picked, plan); !s.ok()) {
      return s;
    }
  }
  return plan;
}

absl::Status CheckPruneInputs(PolicyKind kind, const StepInputs& in) {
  if (in.num_layers < 2) {
    return absl::InvalidArgumentError(
        absl::StrCat(Sv(PolicyName(kind)),
                     " needs at least 2 decoder layers (it decides on one layer and drops "
                     "from the next), got ",
                     in.num_layers));
  }
  if (in.num_text < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat(Sv(PolicyName(kind)), " needs num_text >= 1, got ", in.num_text));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<int>> Raters(const StepInputs& in) {
  const std::size_t h = static_cast<std::size_t>(std::max(in.hidden, 0));
  if (in.hidden < 1 || in.visual_embeds.size() != kNumVisualTokens * h ||
      in.text_embeds.size() != static_cast<std::size_t>(in.num_text) * h) {
    return absl::InvalidArgumentError(absl::StrCat(
        "sparsevlm needs input embeddings (the current step's, or with prune_attention = "
        "previous step the last step's): visual 256 x hidden and text num_text x hidden with "
        "hidden >= 1; got hidden ",
        in.hidden, ", visual ", in.visual_embeds.size(), ", text ", in.text_embeds.size(),
        " floats"));
  }
  return SparseVlmRaters(in.visual_embeds, in.text_embeds, in.num_text, in.hidden);
}

absl::StatusOr<TokenPlan> FastVPlan(const PolicyParams& p, const StepInputs& in) {
  if (absl::Status s = CheckPruneInputs(PolicyKind::kFastV, in); !s.ok()) return s;
  return PrunePlan(PolicyKind::kFastV, p, in,
                   FastVStages(p.fastv_layer, p.fastv_ratio, in.num_layers), {in.num_text - 1});
}

absl::StatusOr<TokenPlan> SparseVlmPlan(const PolicyParams& p, const StepInputs& in) {
  if (absl::Status s = CheckPruneInputs(PolicyKind::kSparseVlm, in); !s.ok()) return s;
  std::vector<PruneStage> stages =
      SparseVlmStages(p.sparsevlm_layers, p.sparsevlm_keep, in.num_layers);
  switch (p.prune_attention) {
    case PruneAttention::kCurrentStep:
      if (in.visual_embeds.empty() && in.text_embeds.empty()) {
        // The raters come from this step's input embeddings, which the engine has only
        // inside the prefill: it calls ApplyInStepRaters before the first stage.
        TokenPlan plan;
        plan.stages = std::move(stages);
        plan.raters_pending = true;
        return plan;
      }
      break;
    case PruneAttention::kPreviousStep:
      if (in.t <= 0) return TokenPlan{};  // no previous step: full prefill
      break;
  }
  absl::StatusOr<std::vector<int>> raters = Raters(in);
  if (!raters.ok()) return raters.status();
  return PrunePlan(PolicyKind::kSparseVlm, p, in, std::move(stages), *std::move(raters));
}

// ---------------------------------------------------------------------------- the table ----

using F = PolicyFamily;
using K = PolicyKind;
constexpr PolicyRow kPolicies[] = {
    {K::kNone, "none", "POLICY_NONE", F::kFull, &CheckNothing, &NoStatistics, &FullPlan},
    {K::kInfoEntropy, "infoentropy", "POLICY_INFOENTROPY", F::kReuse, &CheckReuseLayers,
     &InfoEntropyStatistics, &InfoEntropyPlan},
    {K::kVisualEntropy, "visual_entropy", "POLICY_VISUAL_ENTROPY", F::kReuse, &CheckVisualSplit,
     &VisualEntropyStatistics, &VisualEntropyPlan},
    {K::kAttentionEntropy, "attention_entropy", "POLICY_ATTENTION_ENTROPY", F::kReuse,
     &CheckAttentionSplit, &AttentionEntropyStatistics, &AttentionEntropyPlan},
    {K::kStaticCombined, "static_combined", "POLICY_STATIC_COMBINED", F::kReuse, &CheckStaticSplit,
     &StaticCombinedStatistics, &StaticCombinedPlan},
    {K::kVlaCache, "vla_cache", "POLICY_VLA_CACHE", F::kReuse, &CheckReuseLayers,
     &VlaCacheStatistics, &VlaCachePlan},
    {K::kFastV, "fastv", "POLICY_FASTV", F::kPrune, &CheckNothing, &FastVStatistics, &FastVPlan},
    {K::kSparseVlm, "sparsevlm", "POLICY_SPARSEVLM", F::kPrune, &CheckSparseVlm,
     &SparseVlmStatistics, &SparseVlmPlan},
};

// One row per kind, in the enum's order (Policy indexes by the enum's value).
constexpr bool RowsFollowTheEnum() {
  if (std::size(kPolicies) != kAllPolicyKinds.size()) return false;
  for (std::size_t i = 0; i < kAllPolicyKinds.size(); ++i) {
    if (kPolicies[i].kind != kAllPolicyKinds[i] ||
        static_cast<std::size_t>(kAllPolicyKinds[i]) != i) {
      return false;
    }
  }
  return true;
}
static_assert(RowsFollowTheEnum(), "kPolicies needs one row per PolicyKind, in enum order");

}  // namespace

const PolicyRow& Policy(PolicyKind kind) { return kPolicies[static_cast<std::size_t>(kind)]; }

std::string_view PolicyName(PolicyKind kind) { return Policy(kind).name; }

absl::StatusOr<PolicyKind> ParsePolicyKind(std::string_view name) {
  std::vector<std::string> names;
  for (const PolicyRow& row : kPolicies) {
    if (row.name == name) return row.kind;
    names.emplace_back(row.name);
  }
  return absl::InvalidArgumentError(absl::StrCat(
      "unknown policy \"", Sv(name), "\"; expected one of: ", absl::StrJoin(names, ", ")));
}

absl::StatusOr<PolicyKind> PolicyKindFromWireName(std::string_view wire_name) {
  for (const PolicyRow& row : kPolicies) {
    if (row.wire_name == wire_name) return row.kind;
  }
  return absl::NotFoundError(absl::StrCat("no policy is called ", Sv(wire_name), " on the wire"));
}

bool IsReusePolicy(PolicyKind kind) { return Policy(kind).family == PolicyFamily::kReuse; }

absl::Status ValidatePolicyParams(PolicyKind kind, const PolicyParams& p) {
  for (const PolicyKnob& knob : PolicyKnobs()) {
    if (knob.derived || !knob.ReadBy(kind, p)) continue;
    if (absl::Status s = knob.CheckRange(knob.get(p)); !s.ok()) return s;
  }
  return Policy(kind).check(p);
}

StatisticsRequest RequiredStatistics(PolicyKind kind, const PolicyParams& p, int num_layers) {
  if (num_layers < 1) return {};
  return Policy(kind).statistics(p, num_layers);
}

std::vector<int> RequiredAttentionLayers(PolicyKind kind, const PolicyParams& params,
                                         int num_layers) {
  return RequiredStatistics(kind, params, num_layers).layers;
}

absl::StatusOr<TokenPlan> MakeTokenPlan(PolicyKind kind, const PolicyParams& p,
                                        const StepInputs& in) {
  if (absl::Status s = ValidatePolicyParams(kind, p); !s.ok()) return s;
  if (in.num_layers < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("StepInputs.num_layers must be >= 1, got ", in.num_layers));
  }
  return Policy(kind).plan(p, in);
}

}  // namespace vla::selection
