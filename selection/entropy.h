// Per-token scores of VLA-InfoEntropy: visual entropy (eqs. 2-3) and attention information
// (eqs. 4-6).
#pragma once

#include <array>
#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "selection/token_plan.h"

namespace vla::selection {

// PIL's convert("L") luma (ITU-R BT.601 in fixed point, A.9 item 10):
// Y = (19595 R + 38470 G + 7471 B + 32768) >> 16.
inline std::uint8_t PilLuma(std::uint8_t r, std::uint8_t g, std::uint8_t b) {
  const std::uint32_t y = 19595u * r + 38470u * g + 7471u * b + 0x8000u;
  return static_cast<std::uint8_t>(y >> 16);
}

// Grey image (kGreyBytes, row-major) of a 224x224x3 frame with PilLuma. Error: wrong size.
absl::StatusOr<std::vector<std::uint8_t>> GreyPil(std::span<const std::uint8_t> rgb224);

// Normalised grey-level entropy per 14x14 patch: H = -sum_g p(g) log2 p(g) over a 256-bin
// histogram of the patch's 196 pixels, divided by log2(256) = 8. Range [0, log2(196)/8].
// Error: wrong size.
absl::StatusOr<std::array<float, kNumVisualTokens>> VisualEntropyFromGrey(
    std::span<const std::uint8_t> grey224);
// The same from the RGB frame (GreyPil first).
absl::StatusOr<std::array<float, kNumVisualTokens>> VisualEntropy(
    std::span<const std::uint8_t> rgb224);

// Attention information per visual token (eqs. 4-6, A.9 item 8), evaluated in float64:
// `text_to_vision` is the |W| x 256 row-major fp32 matrix of the previous step's text->vision
// attention probabilities averaged over all layers and heads (row w = text position 257 + w).
// Per column i: q(w,i) = softmax over w of A[w,i] (the literal softmax of probabilities),
// H(i) = -sum_w q log2 q, I(i) = 1 - H(i) / log2 |W|. |W| = 1 has no spread to measure: I = 0.
// The result stays in double because I is ~1e-7 for real attention and its differences decide
// the ranking. Errors: num_text < 1, size != num_text * 256, a non-finite entry.
absl::StatusOr<std::array<double, kNumVisualTokens>> AttentionInformation(
    std::span<const float> text_to_vision, int num_text);

}  // namespace vla::selection
