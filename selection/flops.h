// FLOPs of the LLM prefill for the tokens actually computed (stats and metrics).
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "selection/token_plan.h"

namespace vla::selection {

// Work of one decoder layer in the prefill.
struct LayerTokens {
  std::int64_t queries = 0;  // n_l: positions computed at the layer (Q/K/V/O, MLP, norms)
  std::int64_t pairs = 0;    // a_l: causal query-key pairs, sum over computed queries at
                             // position p of the keys at positions <= p the layer attends to
  bool operator==(const LayerTokens&) const = default;
};

// Per-layer work of a prefill over an N-position prompt ([BOS | 256 visual | N - 257 text])
// under `plan` (pending in-step stages are not counted; apply them first). At layer l a visual
// token with skip_from <= l is not a query; if its mode is kDrop it is not a key either, while
// a kReuse token stays a key (its cached K/V are read). BOS and text are always computed.
// Errors: N < 258 (no text position), num_layers < 1.
absl::StatusOr<std::vector<LayerTokens>> TokensPerLayer(const TokenPlan& plan, int prompt_length,
                                                        int num_layers);

// Matmul FLOPs (1 multiply-add = 2 FLOPs) of the decoder layers for MHA Llama with hidden d and
// MLP width m, summed over layers:
//   Q, K, V, O projections   2 * 4 * n_l * d^2
//   QK^T and P V             2 * 2 * a_l * d     (exact causal pairs, all heads together)
//   gate, up, down (SwiGLU)  2 * 3 * n_l * d * m
// Not counted: norms, RoPE, softmax, residual adds, the final norm and the LM head.
// Errors: tokens_per_layer.size() != num_layers, hidden or intermediate < 1.
absl::StatusOr<double> PrefillFlops(int num_layers, int hidden, int intermediate,
                                    std::span<const LayerTokens> tokens_per_layer);

// The count the VLA-Cache / SparseVLM code and the papers' tables use (a MAC count, with the
// full n^2 attention square): sum over layers of 4 n d^2 + 2 n^2 d + 3 n d m with n = n_l.
// For comparison with the published 1.864 "TFLOPs" only.
double PaperPrefillMacs(int hidden, int intermediate,
                        std::span<const LayerTokens> tokens_per_layer);

}  // namespace vla::selection
