// In-step pruning (FastV C.1, SparseVLM C.2): the visual tokens to drop are ranked by the
// attention of the step being computed, so the decision is taken inside the prefill.
//
// Engine protocol: MakeTokenPlan returns a plan with `stages` and `decision_rows`. If
// plan.raters_pending (SparseVLM without embeddings up front), the engine first calls
// ApplyInStepRaters with this step's input embeddings, once they are assembled (before layer 0).
// While running the prefill, after computing decoder layer l for which some stage has
// decision_layer == l, the engine computes, for each text row in plan.decision_rows (LLM
// position 257 + row), that layer's attention probabilities (softmax of QK^T/sqrt(head_dim)
// over all keys the row sees, causal, dropped keys excluded), averaged over heads, keeps the
// 256 visual columns, and calls ApplyInStepDecision. From layer l + 1 on it leaves out every
// token the plan now marks kDrop.
#pragma once

#include <span>
#include <vector>

#include "absl/status/status.h"
#include "selection/token_plan.h"

namespace vla::selection {

// Applies every pending stage of `plan` whose decision_layer == layer. `attention` is the
// decision_rows.size() x 256 row-major head-mean attention (row order of plan.decision_rows);
// columns of tokens already dropped are ignored. Score per visual token = mean over the rows;
// among the tokens still computed, the top `keep` (ties to the lower index) stay and the others
// become kDrop from the stage's drop_layer. Errors: no pending stage at `layer`, wrong size.
absl::Status ApplyInStepDecision(int layer, std::span<const float> attention, TokenPlan& plan);

// Sets plan.decision_rows to SparseVlmRaters(visual_embeds, text_embeds, num_text, hidden) and
// clears plan.raters_pending. Errors: no raters pending, sizes that do not match
// 256 x hidden / num_text x hidden (hidden, num_text >= 1).
absl::Status ApplyInStepRaters(std::span<const float> visual_embeds,
                               std::span<const float> text_embeds, int num_text, int hidden,
                               TokenPlan& plan);

// FastV (C.1): one stage deciding on layer K-1's attention of the last prompt token and
// dropping floor(drop_ratio * 256) visual tokens from layer K; with K mapped by MapLayer.
// Needs num_layers >= 2 and K >= 1 (validated by ValidatePolicyParams / MakeTokenPlan).
std::vector<PruneStage> FastVStages(int k, double drop_ratio, int num_layers);

// SparseVLM v1.5 (C.2): a stage per layer l of `layers` deciding on layer l's attention and
// dropping from l + 1 (mapped by MapLayer, decision = mapped drop layer - 1). keep_s =
// min(budget_s, alive_{s-1} - 1) with alive_0 = 256, as in the reference top-k. Stages that map
// to the same layer are merged into the last of them (the smallest keep).
std::vector<PruneStage> SparseVlmStages(std::span<const int> layers, std::span<const int> keep,
                                        int num_layers);

// SparseVLM's text raters (C.2), from the current step's input embeddings: M = V T^T for the
// 256 x hidden visual embeddings V and |W| x hidden text embeddings T, softmax over the text
// axis per visual row, mean over visual rows; the raters are the text rows whose score is above
// the mean score, ascending. If none is (all scores equal), every text row rates: the reference
// would average over an empty set. Computed in double. Sizes are checked by MakeTokenPlan.
std::vector<int> SparseVlmRaters(std::span<const float> visual_embeds,
                                 std::span<const float> text_embeds, int num_text, int hidden);

}  // namespace vla::selection
