// VLA-Cache's layer machinery (B.5, B.6), shared by vla_cache and the InfoEntropy family
// (A.9 item 12), and the rule that maps the papers' 32-layer indices onto smaller models.
#pragma once

#include <span>
#include <vector>

#include "selection/token_plan.h"

namespace vla::selection {

// Layer indices in the papers refer to the 32-layer Llama-2-7B. On a model with num_layers
// layers (the embedded tiny model has 16) a layer index l is used as min(l, num_layers - 1):
// the identity on the 7B model, and on a small model every method still acts on its last
// layer(s) instead of silently doing nothing. Statistics layers (VLA-Cache's relevance layer 15)
// and first-skipped layers (pruning layers {2, 6, 9, 11}, FastV's K, SparseVLM's layer + 1) are
// mapped this way; decision layers of in-step pruning are derived as (mapped skip layer) - 1.
// Precondition: num_layers >= 1.
int MapLayer(int layer, int num_layers);

// Per-layer reuse proportions r[l] from the previous step's per-layer mean attention entropy
// E[l] (B.5 steps 3-4): N = (E - min E) / (max E - min E + 1e-10), r = 1 - N, then for
// l = 1..L-1 in order: if r[l] > r[l-1], r[l] = r[l-1] + growth_factor * (r[l] - r[l-1]) (with
// the already damped r[l-1]). Entropies are taken as given (the engine computes them); empty
// input gives an empty result.
std::vector<double> LayerReuseRatios(std::span<const double> layer_entropies, double growth_factor);

// VLA-Cache's running-max prefix rule (B.5): visiting pruning_layers in order (each already
// mapped, non-decreasing), k = max(1, floor(r[layer] * n)) with n = reuse_list.size(), capped at
// n; the first k entries of reuse_list not yet assigned are reused (kReuse) from that layer on.
// The count therefore never decreases with depth. Nothing happens when reuse_list is empty.
void AssignLayerAdaptiveReuse(std::span<const int> reuse_list, std::span<const double> ratios,
                              std::span<const int> pruning_layers, TokenPlan& plan);

}  // namespace vla::selection
