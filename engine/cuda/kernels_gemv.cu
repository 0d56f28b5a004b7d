// Skinny GEMM for decode passes: y[M, N] = x[M, K] · w[N, K]ᵀ (+ bias) with M <= kMaxGemvRows.
//
// A decode pass is bound by streaming the weights once (13 GB at batch 1), so the kernel's job
// is to keep HBM busy: one warp per output column n reads w's row n with 16-byte loads, four in
// flight per lane, and multiplies it with all M rows of x (read through L1, shared by the
// block's warps). Bytes moved ≈ N·K·2 (+ M·K·2 per block from L2); FLOPs 2·M·N·K.
#include <cuda_bf16.h>

#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kWarpsPerBlock = 4;
constexpr int kUnroll = 4;  // 16-byte loads in flight per lane

__device__ inline void Accumulate(const uint4& wv, const uint4& xv, float& acc) {
  const __nv_bfloat162* w2 = reinterpret_cast<const __nv_bfloat162*>(&wv);
  const __nv_bfloat162* x2 = reinterpret_cast<const __nv_bfloat162*>(&xv);
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const float2 a = __bfloat1622float2(w2[i]);
    const float2 b = __bfloat1622float2(x2[i]);
    acc = fmaf(a.x, b.x, acc);
    acc = fmaf(a.y, b.y, acc);
  }
}

template <int M>
__global__ void __launch_bounds__(kWarpsPerBlock * 32)
    GemvKernel(const bf16* __restrict__ x, int64_t sx, const bf16* __restrict__ w, int64_t sw,
               const bf16* __restrict__ bias, bf16* __restrict__ y, int64_t sy, int64_t N,
               int64_t K, bool accumulate) {
  const int lane = threadIdx.x % 32;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * kWarpsPerBlock + threadIdx.x / 32;
  if (n >= N) return;
  const int64_t kv = K / 8;  // 16-byte vectors per row
  const uint4* wr = reinterpret_cast<const uint4*>(w + n * sw);
  float acc[M];
#pragma unroll
  for (int m = 0; m < M; ++m) acc[m] = 0.f;

  int64_t v = lane;
  for (; v + 32 * (kUnroll - 1) < kv; v += 32 * kUnroll) {
    uint4 wv[kUnroll];
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) wv[u] = __ldcs(wr + v + 32 * u);  // streamed once
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) {
#pragma unroll
      for (int m = 0; m < M; ++m) {
        const uint4 xv = __ldg(reinterpret_cast<const uint4*>(x + m * sx) + v + 32 * u);
        Accumulate(wv[u], xv, acc[m]);
      }
    }
  }
  for (; v < kv; v += 32) {
    const uint4 wv = __ldcs(wr + v);
#pragma unroll
    for (int m = 0; m < M; ++m) {
      Accumulate(wv, __ldg(reinterpret_cast<const uint4*>(x + m * sx) + v), acc[m]);
    }
  }
#pragma unroll
  for (int m = 0; m < M; ++m) {
    float s = acc[m];
    for (int o = 16; o > 0; o >>= 1) s += __shfl_xor_sync(0xffffffffu, s, o);
    acc[m] = s;
  }
  if (lane == 0) {
    const float b = bias != nullptr ? __bfloat162float(bias[n]) : 0.f;
#pragma unroll
    for (int m = 0; m < M; ++m) {
      const float old = accumulate ? __bfloat162float(y[m * sy + n]) : 0.f;
      y[m * sy + n] = __float2bfloat16_rn(acc[m] + b + old);
    }
  }
}

template <int M>
void LaunchGemv(const bf16* x, int64_t sx, const bf16* w, int64_t sw, const bf16* bias, bf16* y,
                int64_t sy, int64_t N, int64_t K, bool accumulate, cudaStream_t stream) {
  const unsigned blocks = static_cast<unsigned>((N + kWarpsPerBlock - 1) / kWarpsPerBlock);
  GemvKernel<M><<<blocks, kWarpsPerBlock * 32, 0, stream>>>(x, sx, w, sw, bias, y, sy, N, K,
                                                             accumulate);
}

bool Aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15u) == 0; }

}  // namespace

bool GemvSupports(const void* x, int64_t sx, const void* w, int64_t sw, int64_t M, int64_t K) {
  return M >= 1 && M <= kMaxGemvRows && K % 8 == 0 && sx % 8 == 0 && sw % 8 == 0 &&
         Aligned16(x) && Aligned16(w);
}

cudaError_t Gemv(const void* x, int64_t sx, const void* w, int64_t sw, const void* bias, void* y,
                 int64_t sy, int64_t M, int64_t N, int64_t K, bool accumulate,
                 cudaStream_t stream) {
  if (!GemvSupports(x, sx, w, sw, M, K)) return cudaErrorInvalidValue;
  const auto* xb = static_cast<const bf16*>(x);
  const auto* wb = static_cast<const bf16*>(w);
  const auto* bb = static_cast<const bf16*>(bias);
  auto* yb = static_cast<bf16*>(y);
  switch (M) {
    case 1: LaunchGemv<1>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 2: LaunchGemv<2>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 3: LaunchGemv<3>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 4: LaunchGemv<4>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 5: LaunchGemv<5>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 6: LaunchGemv<6>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    case 7: LaunchGemv<7>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
    default: LaunchGemv<8>(xb, sx, wb, sw, bb, yb, sy, N, K, accumulate, stream); break;
  }
  return cudaGetLastError();
}

}  // namespace vla::cuda
