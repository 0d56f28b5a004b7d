// Skinny GEMM for decode passes: y[M, N] = x[M, K] · w[N, K]ᵀ (+ bias) with M <= kMaxGemvRows,
// and its two fused forms (contracts: kernels.h).
//
// A decode pass is bound by streaming the weights once (13 GB at batch 1), so the kernel's job
// is to keep HBM busy: one warp per output column n reads w's row n with 16-byte loads, four in
// flight per lane, and multiplies it with all M rows of x (read through L1, shared by the
// block's warps). Bytes moved ≈ N·K·2 (+ M·K·2 per block from L2); FLOPs 2·M·N·K.
//
// The fused forms do the small kernels around a Llama layer's products inside the product:
// - RMSNorm prologue: the warp reads all of x[m] anyway, so it also sums x² and multiplies by the
//   norm weight on the fly; the row's rsqrt(mean(x²) + eps) scales the dot product at the end
//   (the normalized row never exists in memory, and is never rounded to bf16).
// - SiLU·mul pair epilogue: a warp reads two rows of the stacked [gate; up] weight (n and N + n)
//   and writes silu(gate) · up, so the [M, 2N] intermediate never exists.
#include <cuda_bf16.h>

#include "engine/cuda/bf16_vector.cuh"
#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kWarpsPerBlock = 4;
constexpr int kUnroll = 4;  // 16-byte loads in flight per lane and weight row

__device__ inline float Dot8(const float (&a)[8], const float (&b)[8], float acc) {
#pragma unroll
  for (int i = 0; i < 8; ++i) acc = fmaf(a[i], b[i], acc);
  return acc;
}

__device__ inline float WarpSum(float v) {
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// What a GemvKernel does besides y = x · wᵀ (compile-time, so each form is its own kernel).
struct PlainForm {  // y = x·wᵀ (+ bias) (+ y)
  static constexpr bool kNorm = false, kPair = false;
};
struct NormForm {  // y = RmsNorm(x, g)·wᵀ
  static constexpr bool kNorm = true, kPair = false;
};
struct NormPairForm {  // y = silu(RmsNorm(x, g)·w[0:N]ᵀ) * (RmsNorm(x, g)·w[N:2N]ᵀ)
  static constexpr bool kNorm = true, kPair = true;
};

struct GemvArgs {
  const bf16* x;
  int64_t sx;
  const bf16* norm_w;  // [K] (norm forms)
  float eps;
  const bf16* w;
  int64_t sw;
  const bf16* bias;  // [N] or null (plain form)
  bf16* y;
  int64_t sy;
  int64_t N, K;
  bool accumulate;  // plain form: y += ...
};

// Per lane: the products of one 16-byte vector v of the weight row(s) with the M rows of x.
template <int M, class Form>
__device__ inline void AccumulateVector(const GemvArgs& a, int64_t v, const uint4& w0,
                                        const uint4& w1, float (&acc0)[M], float (&acc1)[M],
                                        float (&ss)[M]) {
  float wf0[8], wf1[8], g[8];
  Unpack8(w0, wf0);
  if constexpr (Form::kPair) Unpack8(w1, wf1);
  if constexpr (Form::kNorm) Unpack8(__ldg(reinterpret_cast<const uint4*>(a.norm_w) + v), g);
#pragma unroll
  for (int m = 0; m < M; ++m) {
    float xf[8];
    Unpack8(__ldg(reinterpret_cast<const uint4*>(a.x + m * a.sx) + v), xf);
    if constexpr (Form::kNorm) {
      ss[m] = Dot8(xf, xf, ss[m]);
#pragma unroll
      for (int i = 0; i < 8; ++i) xf[i] *= g[i];
    }
    acc0[m] = Dot8(wf0, xf, acc0[m]);
    if constexpr (Form::kPair) acc1[m] = Dot8(wf1, xf, acc1[m]);
  }
}

template <int M, class Form>
__global__ void __launch_bounds__(kWarpsPerBlock * 32) GemvKernel(GemvArgs a) {
  const int lane = threadIdx.x % 32;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * kWarpsPerBlock + threadIdx.x / 32;
  if (n >= a.N) return;
  const int64_t kv = a.K / 8;  // 16-byte vectors per row
  const uint4* wr0 = reinterpret_cast<const uint4*>(a.w + n * a.sw);
  const uint4* wr1 = Form::kPair ? reinterpret_cast<const uint4*>(a.w + (a.N + n) * a.sw) : wr0;
  float acc0[M], acc1[M], ss[M];
#pragma unroll
  for (int m = 0; m < M; ++m) acc0[m] = acc1[m] = ss[m] = 0.f;

  int64_t v = lane;
  for (; v + 32 * (kUnroll - 1) < kv; v += 32 * kUnroll) {
    uint4 w0[kUnroll], w1[kUnroll];
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) {
      w0[u] = __ldcs(wr0 + v + 32 * u);  // streamed once
      if constexpr (Form::kPair) w1[u] = __ldcs(wr1 + v + 32 * u);
    }
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) {
      AccumulateVector<M, Form>(a, v + 32 * u, w0[u], Form::kPair ? w1[u] : w0[u], acc0, acc1, ss);
    }
  }
  for (; v < kv; v += 32) {
    const uint4 w0 = __ldcs(wr0 + v);
    const uint4 w1 = Form::kPair ? __ldcs(wr1 + v) : w0;
    AccumulateVector<M, Form>(a, v, w0, w1, acc0, acc1, ss);
  }
#pragma unroll
  for (int m = 0; m < M; ++m) {
    acc0[m] = WarpSum(acc0[m]);
    if constexpr (Form::kPair) acc1[m] = WarpSum(acc1[m]);
    if constexpr (Form::kNorm) ss[m] = WarpSum(ss[m]);
  }
  if (lane != 0) return;
  const float b = !Form::kNorm && a.bias != nullptr ? __bfloat162float(a.bias[n]) : 0.f;
#pragma unroll
  for (int m = 0; m < M; ++m) {
    bf16* out = a.y + m * a.sy + n;
    if constexpr (Form::kNorm) {
      const float scale = rsqrtf(ss[m] / static_cast<float>(a.K) + a.eps);
      float r = acc0[m] * scale;
      if constexpr (Form::kPair) {
        const float up = acc1[m] * scale;
        r = r / (1.0f + expf(-r)) * up;
      }
      *out = __float2bfloat16_rn(r);
    } else {
      const float old = a.accumulate ? __bfloat162float(*out) : 0.f;
      *out = __float2bfloat16_rn(acc0[m] + b + old);
    }
  }
}

template <class Form>
cudaError_t LaunchGemv(const GemvArgs& a, int64_t M, cudaStream_t stream) {
  const unsigned blocks = static_cast<unsigned>((a.N + kWarpsPerBlock - 1) / kWarpsPerBlock);
  constexpr unsigned kThreads = kWarpsPerBlock * 32;
  switch (M) {
    case 1:
      GemvKernel<1, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 2:
      GemvKernel<2, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 3:
      GemvKernel<3, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 4:
      GemvKernel<4, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 5:
      GemvKernel<5, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 6:
      GemvKernel<6, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    case 7:
      GemvKernel<7, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
    default:
      GemvKernel<8, Form><<<blocks, kThreads, 0, stream>>>(a);
      break;
  }
  return cudaGetLastError();
}

}  // namespace

bool GemvSupports(const void* x, int64_t sx, const void* w, int64_t sw, int64_t M, int64_t K) {
  return M >= 1 && M <= kMaxGemvRows && K % 8 == 0 && sx % 8 == 0 && sw % 8 == 0 &&
         Aligned16(x) && Aligned16(w);
}

cudaError_t Gemv(const void* x, int64_t sx, const void* w, int64_t sw, const void* bias, void* y,
                 int64_t sy, int64_t M, int64_t N, int64_t K, bool accumulate,
                 cudaStream_t stream) {
  if (!GemvSupports(x, sx, w, sw, M, K)) return cudaErrorInvalidValue;
  const GemvArgs a{static_cast<const bf16*>(x),
                   sx,
                   nullptr,
                   0.f,
                   static_cast<const bf16*>(w),
                   sw,
                   static_cast<const bf16*>(bias),
                   static_cast<bf16*>(y),
                   sy,
                   N,
                   K,
                   accumulate};
  return LaunchGemv<PlainForm>(a, M, stream);
}

cudaError_t GemvRmsNorm(const void* x, int64_t sx, const void* norm_w, float eps, const void* w,
                        int64_t sw, void* y, int64_t sy, int64_t M, int64_t N, int64_t K,
                        bool silu_pair, cudaStream_t stream) {
  if (!GemvSupports(x, sx, w, sw, M, K) || !Aligned16(norm_w)) return cudaErrorInvalidValue;
  const GemvArgs a{static_cast<const bf16*>(x),
                   sx,
                   static_cast<const bf16*>(norm_w),
                   eps,
                   static_cast<const bf16*>(w),
                   sw,
                   nullptr,
                   static_cast<bf16*>(y),
                   sy,
                   N,
                   K,
                   false};
  return silu_pair ? LaunchGemv<NormPairForm>(a, M, stream) : LaunchGemv<NormForm>(a, M, stream);
}

}  // namespace vla::cuda
