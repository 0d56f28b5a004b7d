#include "selection/similarity.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace vla::selection {

absl::StatusOr<std::array<float, kNumVisualTokens>> PatchSimilarity(
    std::span<const std::uint8_t> prev_rgb, std::span<const std::uint8_t> cur_rgb) {
  if (prev_rgb.size() != kFrameBytes || cur_rgb.size() != kFrameBytes) {
    return absl::InvalidArgumentError(
        absl::StrCat("PatchSimilarity: frames must be 224x224x3 = ", kFrameBytes,
                     " bytes, got prev ", prev_rgb.size(), " and cur ", cur_rgb.size()));
  }
  std::array<float, kNumVisualTokens> out{};
  for (int k = 0; k < kNumVisualTokens; ++k) {
    const int row0 = (k / kGridSide) * kPatchSide;
    const int col0 = (k % kGridSide) * kPatchSide;
    // 32-bit sums are exact: at most 14·14·3 · 255² = 38,232,900 < 2³¹ (and they vectorize).
    std::int32_t dot = 0, aa = 0, bb = 0;
    for (int y = row0; y < row0 + kPatchSide; ++y) {
      const std::size_t base = (std::size_t{static_cast<unsigned>(y)} * kImageSide + col0) * 3;
      for (std::size_t j = base; j < base + kPatchSide * 3; ++j) {
        const std::int32_t a = prev_rgb[j], b = cur_rgb[j];
        dot += a * b;
        aa += a * a;
        bb += b * b;
      }
    }
    const double denom =
        std::sqrt(static_cast<double>(aa)) * std::sqrt(static_cast<double>(bb)) + 1e-8;
    out[k] = static_cast<float>(static_cast<double>(dot) / denom);
  }
  return out;
}

std::vector<int> StaticSet(std::span<const float> similarity, float threshold, int max_static) {
  std::vector<int> idx;
  for (int i = 0; i < static_cast<int>(similarity.size()); ++i) {
    if (similarity[i] >= threshold) idx.push_back(i);
  }
  std::stable_sort(idx.begin(), idx.end(),
                   [&](int a, int b) { return similarity[a] > similarity[b]; });
  idx.resize(std::min<std::size_t>(idx.size(), static_cast<std::size_t>(std::max(max_static, 0))));
  return idx;
}

}  // namespace vla::selection
