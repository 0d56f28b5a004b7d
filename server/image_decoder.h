// Turns a wire image (encoded JPEG/PNG bytes or raw RGB) into a 224x224 RGB frame, checking
// everything before any large allocation: magic bytes, the dimensions read from the header
// (capped), and OpenCV's decode wrapped so that its exceptions become INVALID_ARGUMENT.
#pragma once

#include <cstdint>
#include <string_view>

#include "absl/status/statusor.h"
#include "engine/openvla/preprocess.h"

namespace vla::server {

struct ImageLimits {
  int max_side = 4096;                 // either dimension
  int64_t max_pixels = 4096LL * 4096;  // width * height
};

enum class ImageFormat { kPng, kJpeg };

struct ImageHeader {
  ImageFormat format;
  int width = 0;
  int height = 0;
};

// Reads format and size from the header bytes alone. INVALID_ARGUMENT for anything that is not
// a well-formed PNG (IHDR) or JPEG (a SOFn marker) header.
absl::StatusOr<ImageHeader> ReadImageHeader(std::string_view bytes);

// Encoded bytes → RGB at native size, after checking the header against `limits`.
absl::StatusOr<openvla::RgbImage> DecodeImage(std::string_view bytes, const ImageLimits& limits);

// Raw RGB → RgbImage after checking the size fields against the buffer and the limits.
absl::StatusOr<openvla::RgbImage> RawImage(std::string_view rgb, int width, int height,
                                           const ImageLimits& limits);

}  // namespace vla::server
