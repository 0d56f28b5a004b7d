#include "selection/flops.h"

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace vla::selection {

absl::StatusOr<std::vector<LayerTokens>> TokensPerLayer(const TokenPlan& plan, int prompt_length,
                                                        int num_layers) {
  if (prompt_length <= kFirstTextPosition) {
    return absl::InvalidArgumentError(absl::StrCat("TokensPerLayer: prompt length must be > ",
                                                   kFirstTextPosition, ", got ", prompt_length));
  }
  if (num_layers < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("TokensPerLayer: num_layers must be >= 1, got ", num_layers));
  }
  std::vector<LayerTokens> out(static_cast<std::size_t>(num_layers));
  for (int l = 0; l < num_layers; ++l) {
    LayerTokens& lt = out[static_cast<std::size_t>(l)];
    std::int64_t keys_so_far = 0;  // keys at positions <= p
    for (int p = 0; p < prompt_length; ++p) {
      bool query = true, key = true;
      const int v = p - kFirstVisualPosition;
      if (v >= 0 && v < kNumVisualTokens && plan.skip_from[v] <= l) {
        query = false;
        key = plan.mode[v] == SkipMode::kReuse;
      }
      if (key) ++keys_so_far;
      if (query) {
        ++lt.queries;
        lt.pairs += keys_so_far;
      }
    }
  }
  return out;
}

absl::StatusOr<double> PrefillFlops(int num_layers, int hidden, int intermediate,
                                    std::span<const LayerTokens> tokens_per_layer) {
  if (num_layers < 1 || tokens_per_layer.size() != static_cast<std::size_t>(num_layers)) {
    return absl::InvalidArgumentError(
        absl::StrCat("PrefillFlops: need one LayerTokens per layer for ", num_layers,
                     " layers, got ", tokens_per_layer.size()));
  }
  if (hidden < 1 || intermediate < 1) {
    return absl::InvalidArgumentError(absl::StrCat(
        "PrefillFlops: hidden = ", hidden, " and intermediate = ", intermediate, " must be >= 1"));
  }
  const double d = hidden, m = intermediate;
  double total = 0.0;
  for (const LayerTokens& lt : tokens_per_layer) {
    const double n = static_cast<double>(lt.queries), a = static_cast<double>(lt.pairs);
    total += 2.0 * 4.0 * n * d * d + 2.0 * 2.0 * a * d + 2.0 * 3.0 * n * d * m;
  }
  return total;
}

double PaperPrefillMacs(int hidden, int intermediate,
                        std::span<const LayerTokens> tokens_per_layer) {
  const double d = hidden, m = intermediate;
  double total = 0.0;
  for (const LayerTokens& lt : tokens_per_layer) {
    const double n = static_cast<double>(lt.queries);
    total += 4.0 * n * d * d + 2.0 * n * n * d + 3.0 * n * d * m;
  }
  return total;
}

}  // namespace vla::selection
