#include "selection/layer_reuse.h"

#include <algorithm>
#include <cmath>

namespace vla::selection {

int MapLayer(int layer, int num_layers) { return std::min(layer, num_layers - 1); }

std::vector<double> LayerReuseRatios(std::span<const double> layer_entropies,
                                     double growth_factor) {
  std::vector<double> r(layer_entropies.begin(), layer_entropies.end());
  if (r.empty()) return r;
  const auto [lo, hi] = std::minmax_element(r.begin(), r.end());
  const double min_e = *lo, range = *hi - *lo + 1e-10;
  for (double& v : r) v = 1.0 - (v - min_e) / range;
  for (std::size_t l = 1; l < r.size(); ++l) {
    if (r[l] > r[l - 1]) r[l] = r[l - 1] + growth_factor * (r[l] - r[l - 1]);
  }
  return r;
}

void AssignLayerAdaptiveReuse(std::span<const int> reuse_list, std::span<const double> ratios,
                              std::span<const int> pruning_layers, TokenPlan& plan) {
  const long long n = static_cast<long long>(reuse_list.size());
  if (n == 0) return;
  long long assigned = 0;
  for (int layer : pruning_layers) {
    const double r = ratios[static_cast<std::size_t>(layer)];
    const auto floor_rn = static_cast<long long>(std::floor(r * static_cast<double>(n)));
    const long long k = std::min(n, std::max(1LL, floor_rn));
    for (; assigned < k; ++assigned) {
      plan.Skip(reuse_list[static_cast<std::size_t>(assigned)], layer, SkipMode::kReuse);
    }
  }
}

}  // namespace vla::selection
