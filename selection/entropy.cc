#include "selection/entropy.h"

#include <bit>
#include <cmath>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace vla::selection {

absl::StatusOr<std::vector<std::uint8_t>> GreyPil(std::span<const std::uint8_t> rgb224) {
  if (rgb224.size() != kFrameBytes) {
    return absl::InvalidArgumentError(absl::StrCat(
        "GreyPil: frame must be 224x224x3 = ", kFrameBytes, " bytes, got ", rgb224.size()));
  }
  std::vector<std::uint8_t> grey(kGreyBytes);
  for (std::size_t p = 0; p < kGreyBytes; ++p) {
    grey[p] = PilLuma(rgb224[3 * p], rgb224[3 * p + 1], rgb224[3 * p + 2]);
  }
  return grey;
}

absl::StatusOr<std::array<float, kNumVisualTokens>> VisualEntropyFromGrey(
    std::span<const std::uint8_t> grey224) {
  if (grey224.size() != kGreyBytes) {
    return absl::InvalidArgumentError(absl::StrCat("VisualEntropy: grey image must be 224x224 = ",
                                                   kGreyBytes, " bytes, got ", grey224.size()));
  }
  // -p·log2(p) of a bin holding `count` of a patch's pixels (the same double expression per
  // term, so the sums below are bit-identical to computing it in the loop).
  struct Terms {
    double v[kPatchPixels + 1];
    Terms() {
      v[0] = 0.0;  // 0 log 0 := 0
      for (int count = 1; count <= kPatchPixels; ++count) {
        const double p = static_cast<double>(count) / kPatchPixels;
        v[count] = -(p * std::log2(p));
      }
    }
  };
  static const Terms* const terms = new Terms();
  std::array<float, kNumVisualTokens> out{};
  // Only the bins a patch touches are summed, in ascending bin order as a full scan would, so
  // the result is bit-identical; `seen` marks them and the sum clears them for the next patch.
  std::array<int, 256> hist{};
  for (int k = 0; k < kNumVisualTokens; ++k) {
    std::uint64_t seen[4] = {0, 0, 0, 0};
    const int row0 = (k / kGridSide) * kPatchSide;
    const int col0 = (k % kGridSide) * kPatchSide;
    for (int y = row0; y < row0 + kPatchSide; ++y) {
      const std::uint8_t* row = grey224.data() + static_cast<std::size_t>(y) * kImageSide + col0;
      for (int x = 0; x < kPatchSide; ++x) {
        const int v = row[x];
        ++hist[v];
        seen[v >> 6] |= std::uint64_t{1} << (v & 63);
      }
    }
    double h = 0.0;
    for (int w = 0; w < 4; ++w) {
      for (std::uint64_t bits = seen[w]; bits != 0; bits &= bits - 1) {
        const int v = w * 64 + std::countr_zero(bits);
        h += terms->v[hist[v]];
        hist[v] = 0;
      }
    }
    out[k] = static_cast<float>(h / 8.0);  // log2(G) with G = 256
  }
  return out;
}

absl::StatusOr<std::array<float, kNumVisualTokens>> VisualEntropy(
    std::span<const std::uint8_t> rgb224) {
  absl::StatusOr<std::vector<std::uint8_t>> grey = GreyPil(rgb224);
  if (!grey.ok()) return grey.status();
  return VisualEntropyFromGrey(*grey);
}

absl::StatusOr<std::array<double, kNumVisualTokens>> AttentionInformation(
    std::span<const float> text_to_vision, int num_text) {
  if (num_text < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("AttentionInformation: need at least one text row, got ", num_text));
  }
  if (text_to_vision.size() != static_cast<std::size_t>(num_text) * kNumVisualTokens) {
    return absl::InvalidArgumentError(
        absl::StrCat("AttentionInformation: matrix must be ", num_text, " x ", kNumVisualTokens,
                     " = ", static_cast<std::size_t>(num_text) * kNumVisualTokens, " floats, got ",
                     text_to_vision.size()));
  }
  for (std::size_t j = 0; j < text_to_vision.size(); ++j) {
    if (!std::isfinite(text_to_vision[j])) {
      return absl::InvalidArgumentError(
          absl::StrCat("AttentionInformation: non-finite value at row ", j / kNumVisualTokens,
                       ", column ", j % kNumVisualTokens));
    }
  }
  std::array<double, kNumVisualTokens> out{};
  if (num_text == 1) return out;  // a single text token: q = 1, H = 0 = log2 1; defined as 0
  const double log2_w = std::log2(static_cast<double>(num_text));
  for (int i = 0; i < kNumVisualTokens; ++i) {
    auto a = [&](int w) {
      return static_cast<double>(
          text_to_vision[static_cast<std::size_t>(w) * kNumVisualTokens + i]);
    };
    double max_a = a(0);
    for (int w = 1; w < num_text; ++w) max_a = std::max(max_a, a(w));
    double sum = 0.0;
    for (int w = 0; w < num_text; ++w) sum += std::exp(a(w) - max_a);
    double h = 0.0;
    for (int w = 0; w < num_text; ++w) {
      const double q = std::exp(a(w) - max_a) / sum;
      if (q > 0.0) h -= q * std::log2(q);
    }
    out[i] = 1.0 - h / log2_w;
  }
  return out;
}

}  // namespace vla::selection
