// Static-token detection (VLA-Cache B.3, VLA-InfoEntropy A.9 item 1).
#pragma once

#include <array>
#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "selection/token_plan.h"

namespace vla::selection {

// Per-patch cosine similarity between two processed frames (kFrameBytes each, 224x224x3 uint8
// HWC row-major). Each 14x14x3 patch is flattened to 588 raw values cast to float;
// s = dot / (|a| * |b| + 1e-8). The sums are exact (integers); the division is done in double
// and rounded to float. An all-zero patch in either frame gives 0, so black patches are never
// static (as in the reference). Error: a frame of the wrong size.
absl::StatusOr<std::array<float, kNumVisualTokens>> PatchSimilarity(
    std::span<const std::uint8_t> prev_rgb, std::span<const std::uint8_t> cur_rgb);

// Indices with similarity >= threshold, sorted by descending similarity (ties: lower index
// first), at most max_static of them (max_static < 0 counts as 0). NaN is never static.
std::vector<int> StaticSet(std::span<const float> similarity, float threshold = 0.996f,
                           int max_static = 130);

}  // namespace vla::selection
