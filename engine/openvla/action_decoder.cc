#include "engine/openvla/action_decoder.h"

#include <algorithm>

#include "absl/strings/str_cat.h"

namespace vla::openvla {

double TokenToNormalizedAction(int token_id, int vocab, int n_bins) {
  const int k = std::clamp(vocab - token_id - 1, 0, n_bins - 2);
  // numpy: bins = linspace(-1, 1, n); centers = (bins[:-1] + bins[1:]) / 2.
  auto bin = [n_bins](int i) {
    return i == n_bins - 1 ? 1.0 : -1.0 + 2.0 * static_cast<double>(i) / (n_bins - 1);
  };
  return (bin(k) + bin(k + 1)) / 2.0;
}

absl::StatusOr<std::vector<double>> UnnormalizeAction(const std::vector<double>& normalized,
                                                      const checkpoint::ActionStats& stats) {
  if (normalized.size() != stats.q01.size() || stats.q99.size() != stats.q01.size() ||
      stats.mask.size() != stats.q01.size()) {
    return absl::InvalidArgumentError(absl::StrCat("action has ", normalized.size(),
                                                   " dimensions but the statistics have ",
                                                   stats.q01.size()));
  }
  std::vector<double> out(normalized.size());
  for (size_t i = 0; i < normalized.size(); ++i) {
    out[i] = stats.mask[i]
                 ? 0.5 * (normalized[i] + 1.0) * (stats.q99[i] - stats.q01[i]) + stats.q01[i]
                 : normalized[i];
  }
  return out;
}

absl::StatusOr<DecodedAction> DecodeActionTokens(const std::vector<int>& tokens,
                                                 const checkpoint::OpenVlaConfig& config,
                                                 const std::string& unnorm_key) {
  auto stats = config.norm_stats.find(unnorm_key);
  if (stats == config.norm_stats.end()) {
    return absl::NotFoundError(absl::StrCat("no statistics for unnorm_key \"", unnorm_key, "\""));
  }
  DecodedAction out;
  for (int id : tokens) {
    out.normalized.push_back(
        TokenToNormalizedAction(id, config.action_vocab_size(), config.n_action_bins));
  }
  absl::StatusOr<std::vector<double>> action = UnnormalizeAction(out.normalized, stats->second);
  if (!action.ok()) return action.status();
  out.action = std::move(*action);
  return out;
}

}  // namespace vla::openvla
