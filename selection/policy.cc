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

absl::Status OutOfRange(absl::string_view field, double value, double lo, double hi) {
  return absl::InvalidArgumentError(
      absl::StrCat("policy param ", field, " = ", value, " is outside [", lo, ", ", hi, "]"));
}

absl::Status CheckInt(absl::string_view field, int value, int lo, int hi) {
  if (value < lo || value > hi) return OutOfRange(field, value, lo, hi);
  return absl::OkStatus();
}

absl::Status CheckReal(absl::string_view field, double value, double lo, double hi) {
  if (!(value >= lo && value <= hi)) return OutOfRange(field, value, lo, hi);  // NaN fails
  return absl::OkStatus();
}

absl::Status CheckSplit(absl::string_view field, KSplit split) {
  if (absl::Status s = CheckInt(absl::StrCat(field, ".k_vis"), split.k_vis, 0, kNumVisualTokens);
      !s.ok()) {
    return s;
  }
  return CheckInt(absl::StrCat(field, ".k_attn"), split.k_attn, 0, kNumVisualTokens);
}

absl::Status CheckLayerList(absl::string_view field, const std::vector<int>& layers) {
  if (layers.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("policy param ", field, " is empty"));
  }
  for (std::size_t i = 0; i < layers.size(); ++i) {
    if (layers[i] < 0 || (i > 0 && layers[i] <= layers[i - 1])) {
      return absl::InvalidArgumentError(
          absl::StrCat("policy param ", field, " = {", absl::StrJoin(layers, ", "),
                       "} must be non-negative and strictly increasing"));
    }
  }
  return absl::OkStatus();
}

// Fields read by every reuse policy: the static set and the reuse-layer rule.
absl::Status CheckReuseCommon(const PolicyParams& p) {
  if (absl::Status s = CheckReal("similarity_threshold", p.similarity_threshold, -1.0, 1.0);
      !s.ok()) {
    return s;
  }
  if (absl::Status s = CheckInt("max_static", p.max_static, 0, kNumVisualTokens); !s.ok()) {
    return s;
  }
  if (!p.layer_adaptive) return CheckInt("reuse_start_layer", p.reuse_start_layer, 0, 1 << 20);
  if (absl::Status s = CheckLayerList("pruning_layers", p.pruning_layers); !s.ok()) return s;
  return CheckReal("growth_factor", p.growth_factor, 0.0, 1.0);
}

absl::Status CheckSchedule(const PolicyParams& p) {
  if (absl::Status s = CheckInt("k1", p.k1, 0, kNumVisualTokens); !s.ok()) return s;
  if (absl::Status s = CheckInt("k2", p.k2, 0, kNumVisualTokens); !s.ok()) return s;
  return CheckInt("T", p.T, 1, 1 << 30);
}

absl::Status CheckSparseVlm(const PolicyParams& p) {
  if (absl::Status s = CheckLayerList("sparsevlm_layers", p.sparsevlm_layers); !s.ok()) return s;
  if (p.sparsevlm_keep.size() != p.sparsevlm_layers.size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "policy param sparsevlm_keep has ", p.sparsevlm_keep.size(),
        " entries but sparsevlm_layers has ", p.sparsevlm_layers.size(), "; need one per layer"));
  }
  for (int k : p.sparsevlm_keep) {
    if (absl::Status s = CheckInt("sparsevlm_keep[]", k, 0, kNumVisualTokens); !s.ok()) return s;
  }
  return absl::OkStatus();
}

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
      FindLayer(in, MapLayer(p.vla_cache_relevance_layer, in.num_layers), "vla_cache");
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
  const std::vector<double> ratios = LayerReuseRatios(in.layer_entropies, p.growth_factor);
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
  diag.static_set = StaticSet(*sim, p.similarity_threshold, p.max_static);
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

}  // namespace

std::string_view PolicyName(PolicyKind kind) {
  switch (kind) {
    case PolicyKind::kNone:
      return "none";
    case PolicyKind::kInfoEntropy:
      return "infoentropy";
    case PolicyKind::kVisualEntropy:
      return "visual_entropy";
    case PolicyKind::kAttentionEntropy:
      return "attention_entropy";
    case PolicyKind::kStaticCombined:
      return "static_combined";
    case PolicyKind::kVlaCache:
      return "vla_cache";
    case PolicyKind::kFastV:
      return "fastv";
    case PolicyKind::kSparseVlm:
      return "sparsevlm";
  }
  return "unknown";  // not reached: the switch is exhaustive
}

absl::StatusOr<PolicyKind> ParsePolicyKind(std::string_view name) {
  std::vector<std::string> names;
  for (PolicyKind k : kAllPolicyKinds) {
    if (PolicyName(k) == name) return k;
    names.emplace_back(PolicyName(k));
  }
  return absl::InvalidArgumentError(absl::StrCat(
      "unknown policy \"", Sv(name), "\"; expected one of: ", absl::StrJoin(names, ", ")));
}

bool IsReusePolicy(PolicyKind kind) {
  switch (kind) {
    case PolicyKind::kInfoEntropy:
    case PolicyKind::kVisualEntropy:
    case PolicyKind::kAttentionEntropy:
    case PolicyKind::kStaticCombined:
    case PolicyKind::kVlaCache:
      return true;
    case PolicyKind::kNone:
    case PolicyKind::kFastV:
    case PolicyKind::kSparseVlm:
      return false;
  }
  return false;
}

absl::Status ValidatePolicyParams(PolicyKind kind, const PolicyParams& p) {
  switch (kind) {
    case PolicyKind::kNone:
      return absl::OkStatus();
    case PolicyKind::kInfoEntropy:
      if (absl::Status s = CheckSchedule(p); !s.ok()) return s;
      return CheckReuseCommon(p);
    case PolicyKind::kVisualEntropy:
      if (absl::Status s = CheckSplit("visual_entropy_split", p.visual_entropy_split); !s.ok()) {
        return s;
      }
      return CheckReuseCommon(p);
    case PolicyKind::kAttentionEntropy:
      if (absl::Status s = CheckSplit("attention_entropy_split", p.attention_entropy_split);
          !s.ok()) {
        return s;
      }
      return CheckReuseCommon(p);
    case PolicyKind::kStaticCombined:
      if (absl::Status s = CheckSplit("static_combined_split", p.static_combined_split); !s.ok()) {
        return s;
      }
      return CheckReuseCommon(p);
    case PolicyKind::kVlaCache:
      if (absl::Status s = CheckInt("vla_cache_top_k", p.vla_cache_top_k, 0, kNumVisualTokens);
          !s.ok()) {
        return s;
      }
      if (absl::Status s =
              CheckInt("vla_cache_relevance_layer", p.vla_cache_relevance_layer, 0, 1 << 20);
          !s.ok()) {
        return s;
      }
      return CheckReuseCommon(p);
    case PolicyKind::kFastV:
      if (absl::Status s = CheckInt("fastv_k", p.fastv_k, 1, 1 << 20); !s.ok()) return s;
      return CheckReal("fastv_drop_ratio", p.fastv_drop_ratio, 0.0, 1.0);
    case PolicyKind::kSparseVlm:
      return CheckSparseVlm(p);
  }
  return absl::InternalError("unhandled PolicyKind");
}

StatisticsRequest RequiredStatistics(PolicyKind kind, const PolicyParams& p, int num_layers) {
  StatisticsRequest req;
  if (num_layers < 1) return req;
  auto entropy_family = [&](bool attention_used) {
    req.mean_text_to_vision = attention_used;
    req.layer_entropies = p.layer_adaptive;
  };
  auto prune_layers = [&](const std::vector<PruneStage>& stages) {
    switch (p.prune_attention) {
      case PruneAttention::kCurrentStep:
        return;  // decided in-step from plan.stages
      case PruneAttention::kPreviousStep:
        for (const PruneStage& s : stages) req.layers.push_back(s.decision_layer);
        return;
    }
  };
  switch (kind) {
    case PolicyKind::kNone:
      break;
    case PolicyKind::kInfoEntropy:
      entropy_family(std::max(p.k1, p.k2) > 0);
      break;
    case PolicyKind::kVisualEntropy:
      entropy_family(p.visual_entropy_split.k_attn > 0);
      break;
    case PolicyKind::kAttentionEntropy:
      entropy_family(p.attention_entropy_split.k_attn > 0);
      break;
    case PolicyKind::kStaticCombined:
      entropy_family(p.static_combined_split.k_attn > 0);
      break;
    case PolicyKind::kVlaCache:
      req.layer_entropies = p.layer_adaptive;
      if (p.vla_cache_top_k > 0) {
        req.layers.push_back(MapLayer(p.vla_cache_relevance_layer, num_layers));
      }
      break;
    case PolicyKind::kFastV:
      if (num_layers >= 2) prune_layers(FastVStages(p.fastv_k, p.fastv_drop_ratio, num_layers));
      break;
    case PolicyKind::kSparseVlm:
      req.input_embeddings = true;
      if (num_layers >= 2) {
        prune_layers(SparseVlmStages(p.sparsevlm_layers, p.sparsevlm_keep, num_layers));
      }
      break;
  }
  return req;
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
  auto entropy = [&](KSplit split) {
    return ReusePlan(p, in, [&, split](PlanDiagnostics& diag) {
      return EntropyImportant(kind, split, in, diag);
    });
  };
  switch (kind) {
    case PolicyKind::kNone:
      return TokenPlan{};
    case PolicyKind::kInfoEntropy:
      return entropy(Schedule(in.t, p.k1, p.k2, p.T));
    case PolicyKind::kVisualEntropy:
      return entropy(p.visual_entropy_split);
    case PolicyKind::kAttentionEntropy:
      return entropy(p.attention_entropy_split);
    case PolicyKind::kStaticCombined:
      return entropy(p.static_combined_split);
    case PolicyKind::kVlaCache:
      return ReusePlan(p, in, [&](PlanDiagnostics&) { return VlaCacheImportant(p, in); });
    case PolicyKind::kFastV: {
      if (absl::Status s = CheckPruneInputs(kind, in); !s.ok()) return s;
      return PrunePlan(kind, p, in, FastVStages(p.fastv_k, p.fastv_drop_ratio, in.num_layers),
                       {in.num_text - 1});
    }
    case PolicyKind::kSparseVlm: {
      if (absl::Status s = CheckPruneInputs(kind, in); !s.ok()) return s;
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
      return PrunePlan(kind, p, in, std::move(stages), *std::move(raters));
    }
  }
  return absl::InternalError("unhandled PolicyKind");
}

}  // namespace vla::selection
