// Eight bf16 at a time (one 16-byte load or store) as floats: the vector paths of the CUDA
// kernels. Pointers must be 16-byte aligned.
#pragma once

#include <cuda_bf16.h>

#include <cstdint>

namespace vla::cuda {

// The 8 bf16 of a 16-byte vector as floats.
__device__ inline void Unpack8(const uint4& v, float (&f)[8]) {
  const __nv_bfloat162* h = reinterpret_cast<const __nv_bfloat162*>(&v);
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const float2 t = __bfloat1622float2(h[i]);
    f[2 * i] = t.x;
    f[2 * i + 1] = t.y;
  }
}

__device__ inline void Load8(const __nv_bfloat16* p, float (&f)[8]) {
  Unpack8(*reinterpret_cast<const uint4*>(p), f);
}

// Rounds to bf16 once (round to nearest even) and stores 16 bytes.
__device__ inline void Store8(__nv_bfloat16* p, const float (&f)[8]) {
  uint4 v;
  __nv_bfloat162* h = reinterpret_cast<__nv_bfloat162*>(&v);
#pragma unroll
  for (int i = 0; i < 4; ++i) h[i] = __floats2bfloat162_rn(f[2 * i], f[2 * i + 1]);
  *reinterpret_cast<uint4*>(p) = v;
}

inline bool Aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15u) == 0; }

}  // namespace vla::cuda
