// Image preprocessing of the HF reference (openvla-spec.md §1.1-§1.2): PIL bicubic resize to
// 224x224 ("resize-naive") and the two normalisations stacked as 6 channel planes.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"

namespace vla::openvla {

inline constexpr int kImageSize = 224;

// An RGB uint8 image, HWC row-major, 3 channels.
struct RgbImage {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> pixels;  // height * width * 3
};

// Pillow's Image.resize(size, BICUBIC) for 8-bit RGB: separable, Keys a = -0.5, support scaled
// by the downscale factor, 22-bit fixed-point coefficients, horizontal pass first with an 8-bit
// clipped intermediate. Returns a copy when the size already matches.
absl::StatusOr<RgbImage> ResizeBicubicPil(const RgbImage& in, int out_width, int out_height);

// DINOv2 normalisation constants as the released preprocessor holds them (bf16-rounded).
inline constexpr float kDinoMean[3] = {0.484375f, 0.455078125f, 0.40625f};
inline constexpr float kDinoStd[3] = {0.228515625f, 0.2236328125f, 0.224609375f};
inline constexpr float kSiglipMean[3] = {0.5f, 0.5f, 0.5f};
inline constexpr float kSiglipStd[3] = {0.5f, 0.5f, 0.5f};

// 224x224 RGB → pixel values [6, 224, 224] (f32, plane-major): channels 0-2 DINOv2-normalised,
// 3-5 SigLIP-normalised, each (v/255 - mean)/std in float32 as torchvision computes it.
absl::StatusOr<std::vector<float>> NormalizeForTowers(const RgbImage& rgb224);

}  // namespace vla::openvla
