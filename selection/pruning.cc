#include "selection/pruning.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "selection/layer_reuse.h"
#include "selection/schedule.h"

namespace vla::selection {

absl::Status ApplyInStepRaters(std::span<const float> visual_embeds,
                               std::span<const float> text_embeds, int num_text, int hidden,
                               TokenPlan& plan) {
  if (!plan.raters_pending) {
    return absl::FailedPreconditionError("ApplyInStepRaters: the plan has no pending raters");
  }
  if (hidden < 1 || num_text < 1 ||
      visual_embeds.size() != static_cast<std::size_t>(kNumVisualTokens) * hidden ||
      text_embeds.size() != static_cast<std::size_t>(num_text) * hidden) {
    return absl::InvalidArgumentError(absl::StrCat(
        "ApplyInStepRaters: need 256 x hidden visual and num_text x hidden text embeddings with "
        "hidden, num_text >= 1; got hidden ", hidden, ", num_text ", num_text, ", visual ",
        visual_embeds.size(), ", text ", text_embeds.size(), " floats"));
  }
  plan.decision_rows = SparseVlmRaters(visual_embeds, text_embeds, num_text, hidden);
  plan.raters_pending = false;
  return absl::OkStatus();
}

absl::Status ApplyInStepDecision(int layer, std::span<const float> attention, TokenPlan& plan) {
  if (plan.raters_pending) {
    return absl::FailedPreconditionError(
        "ApplyInStepDecision: the SparseVLM raters are still pending (ApplyInStepRaters first)");
  }
  const std::size_t rows = plan.decision_rows.size();
  if (rows == 0 || attention.size() != rows * kNumVisualTokens) {
    return absl::InvalidArgumentError(
        absl::StrCat("ApplyInStepDecision: attention must be ", rows, " x ", kNumVisualTokens,
                     " floats (decision rows x visual tokens), got ", attention.size()));
  }
  bool any = false;
  for (PruneStage& stage : plan.stages) {
    if (stage.decision_layer != layer || stage.applied) continue;
    any = true;
    // Tokens still computed at the decision layer, scored by the mean over the decision rows.
    std::vector<int> alive;
    std::vector<double> score;
    for (int i = 0; i < kNumVisualTokens; ++i) {
      if (plan.skip_from[i] <= layer) continue;
      double s = 0.0;
      for (std::size_t r = 0; r < rows; ++r) s += attention[r * kNumVisualTokens + i];
      alive.push_back(i);
      score.push_back(s / static_cast<double>(rows));
    }
    std::vector<bool> kept(alive.size(), false);
    for (int j : TopK(std::span<const double>(score), stage.keep)) kept[j] = true;
    for (std::size_t j = 0; j < alive.size(); ++j) {
      if (!kept[j]) plan.Skip(alive[j], stage.drop_layer, SkipMode::kDrop);
    }
    stage.applied = true;
  }
  if (!any) {
    return absl::FailedPreconditionError(
        absl::StrCat("ApplyInStepDecision: no pending pruning stage at layer ", layer));
  }
  return absl::OkStatus();
}

std::vector<PruneStage> FastVStages(int k, double drop_ratio, int num_layers) {
  const int drop_layer = MapLayer(k, num_layers);
  const int dropped = static_cast<int>(std::floor(drop_ratio * kNumVisualTokens));
  return {PruneStage{.decision_layer = drop_layer - 1,
                     .drop_layer = drop_layer,
                     .keep = kNumVisualTokens - dropped}};
}

std::vector<PruneStage> SparseVlmStages(std::span<const int> layers, std::span<const int> keep,
                                        int num_layers) {
  std::vector<PruneStage> stages;
  int alive = kNumVisualTokens;
  for (std::size_t s = 0; s < layers.size() && s < keep.size(); ++s) {
    const int drop_layer = MapLayer(layers[s] + 1, num_layers);
    const int k = std::max(0, std::min(keep[s], alive - 1));
    alive = k;
    PruneStage stage{.decision_layer = drop_layer - 1, .drop_layer = drop_layer, .keep = k};
    if (!stages.empty() && stages.back().drop_layer == drop_layer) {
      stages.back() = stage;
    } else {
      stages.push_back(stage);
    }
  }
  return stages;
}

std::vector<int> SparseVlmRaters(std::span<const float> visual_embeds,
                                 std::span<const float> text_embeds, int num_text, int hidden) {
  std::vector<double> score(static_cast<std::size_t>(num_text), 0.0);
  std::vector<double> logits(static_cast<std::size_t>(num_text));
  for (int v = 0; v < kNumVisualTokens; ++v) {
    const float* vrow = visual_embeds.data() + static_cast<std::size_t>(v) * hidden;
    for (int w = 0; w < num_text; ++w) {
      const float* trow = text_embeds.data() + static_cast<std::size_t>(w) * hidden;
      double dot = 0.0;
      for (int c = 0; c < hidden; ++c) dot += static_cast<double>(vrow[c]) * trow[c];
      logits[w] = dot;
    }
    const double mx = *std::max_element(logits.begin(), logits.end());
    double sum = 0.0;
    for (double& l : logits) sum += (l = std::exp(l - mx));
    for (int w = 0; w < num_text; ++w) score[w] += logits[w] / sum;
  }
  double mean = 0.0;
  for (double& s : score) mean += (s /= kNumVisualTokens);
  mean /= num_text;
  std::vector<int> raters;
  for (int w = 0; w < num_text; ++w) {
    if (score[w] > mean) raters.push_back(w);
  }
  if (raters.empty()) {
    for (int w = 0; w < num_text; ++w) raters.push_back(w);
  }
  return raters;
}

}  // namespace vla::selection
