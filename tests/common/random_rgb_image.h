// A 224 x 224 RGB image of uniform random bytes from `seed` (mt19937), for the tests that need
// some frame and do not care which.
#pragma once

#include <cstdint>
#include <random>

#include "engine/openvla/preprocess.h"

namespace vla::test {

inline openvla::RgbImage RandomImage(uint32_t seed) {
  std::mt19937 rng(seed);
  openvla::RgbImage im;
  im.width = im.height = openvla::kImageSize;
  im.pixels.resize(static_cast<size_t>(im.width) * im.height * 3);
  for (auto& p : im.pixels) p = static_cast<uint8_t>(rng() & 0xff);
  return im;
}

}  // namespace vla::test
