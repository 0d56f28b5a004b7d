// Token ids → normalised bins → un-normalised actions (openvla-spec.md §6.2-§6.3).
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/checkpoint/model_config.h"

namespace vla::openvla {

// Normalised action of one token: k = clip(vocab - id - 1, 0, n_bins - 2), value = bin center k
// of linspace(-1, 1, n_bins). `vocab` is the action vocabulary (32000 for openvla-7b).
double TokenToNormalizedAction(int token_id, int vocab, int n_bins);

// a = 0.5 (a_norm + 1)(q99 - q01) + q01 where mask, else a_norm. Sizes must match the stats.
absl::StatusOr<std::vector<double>> UnnormalizeAction(const std::vector<double>& normalized,
                                                      const checkpoint::ActionStats& stats);

struct DecodedAction {
  std::vector<double> normalized;  // bin centres
  std::vector<double> action;      // un-normalised with the statistics
};

// Both steps for a whole action: one token per dimension, statistics norm_stats[unnorm_key]
// (NOT_FOUND naming the key when absent).
absl::StatusOr<DecodedAction> DecodeActionTokens(const std::vector<int>& tokens,
                                                 const checkpoint::OpenVlaConfig& config,
                                                 const std::string& unnorm_key);

}  // namespace vla::openvla
