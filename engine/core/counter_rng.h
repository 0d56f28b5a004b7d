// A counter-based uniform generator shared by host and device code: the value of element `index`
// for `seed` depends on nothing else, so a CUDA kernel and a CPU loop fill identical tensors.
#pragma once

#include <cstdint>

#if defined(__CUDACC__)
#define VLA_HOST_DEVICE __host__ __device__
#else
#define VLA_HOST_DEVICE
#endif

namespace vla {

// splitmix64 finaliser of (seed, index).
VLA_HOST_DEVICE inline uint64_t CounterHash(uint64_t seed, uint64_t index) {
  uint64_t z = seed * 0x9E3779B97F4A7C15ull + index + 0x632BE59BD9B4E019ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// Uniform in [center - half_width, center + half_width), 24 random bits.
VLA_HOST_DEVICE inline float CounterUniform(uint64_t seed, uint64_t index, float center,
                                            float half_width) {
  const float u = static_cast<float>(CounterHash(seed, index) >> 40) * (1.0f / 16777216.0f);
  return center + half_width * (2.0f * u - 1.0f);
}

}  // namespace vla
