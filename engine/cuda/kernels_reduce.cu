// Row reductions of the CUDA backend: LayerNorm, RMSNorm, argmax (contracts: kernels.h).
// One block per row; f32 partial sums reduced through warp shuffles and shared memory.
#include <cuda_bf16.h>

#include <algorithm>
#include <cfloat>

#include "engine/cuda/bf16_vector.cuh"
#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kThreads = 256;

// Sum over the block; every thread gets the result.
__device__ float BlockSum(float v) {
  __shared__ float part[kThreads / 32];
  __shared__ float total;
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  if (threadIdx.x % 32 == 0) part[threadIdx.x / 32] = v;
  __syncthreads();
  if (threadIdx.x == 0) {
    float s = 0.f;
    for (int w = 0; w < kThreads / 32; ++w) s += part[w];
    total = s;
  }
  __syncthreads();
  const float r = total;
  __syncthreads();  // `part` and `total` may be reused by the next call
  return r;
}

// A row sum for the norms (of x - shift, or of its square), 8 columns per load where the row is
// 16-byte aligned and cols % 8 == 0 (kVec), else one column per load.
template <bool kVec>
__device__ float RowSum(const bf16* xr, int64_t cols, float shift, bool square) {
  float s = 0.f;
  if constexpr (kVec) {
    for (int64_t c = threadIdx.x * int64_t{8}; c < cols; c += kThreads * int64_t{8}) {
      float v[8];
      Load8(xr + c, v);
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        const float d = v[i] - shift;
        s += square ? d * d : d;
      }
    }
  } else {
    for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
      const float d = __bfloat162float(xr[c]) - shift;
      s += square ? d * d : d;
    }
  }
  return BlockSum(s);
}

// y = (x - shift) * inv * w (+ b), rounded to bf16 once.
template <bool kVec>
__device__ void RowScale(const bf16* xr, const bf16* w, const bf16* b, float shift, float inv,
                         bf16* yr, int64_t cols) {
  if constexpr (kVec) {
    for (int64_t c = threadIdx.x * int64_t{8}; c < cols; c += kThreads * int64_t{8}) {
      float v[8], g[8], o[8];
      Load8(xr + c, v);
      Load8(w + c, g);
      if (b != nullptr) {
        Load8(b + c, o);
      } else {
#pragma unroll
        for (int i = 0; i < 8; ++i) o[i] = 0.f;
      }
#pragma unroll
      for (int i = 0; i < 8; ++i) o[i] += (v[i] - shift) * inv * g[i];
      Store8(yr + c, o);
    }
  } else {
    for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
      const float o = (__bfloat162float(xr[c]) - shift) * inv * __bfloat162float(w[c]) +
                      (b != nullptr ? __bfloat162float(b[c]) : 0.f);
      yr[c] = __float2bfloat16_rn(o);
    }
  }
}

template <bool kVec>
__global__ void LayerNormKernel(const bf16* x, int64_t sx, const bf16* w, const bf16* b, float eps,
                                bf16* y, int64_t sy, int64_t cols) {
  const bf16* xr = x + blockIdx.x * sx;
  const float mean = RowSum<kVec>(xr, cols, 0.f, false) / static_cast<float>(cols);
  const float inv = rsqrtf(RowSum<kVec>(xr, cols, mean, true) / static_cast<float>(cols) + eps);
  RowScale<kVec>(xr, w, b, mean, inv, y + blockIdx.x * sy, cols);
}

template <bool kVec>
__global__ void RmsNormKernel(const bf16* x, int64_t sx, const bf16* w, float eps, bf16* y,
                              int64_t sy, int64_t cols) {
  const bf16* xr = x + blockIdx.x * sx;
  const float inv = rsqrtf(RowSum<kVec>(xr, cols, 0.f, true) / static_cast<float>(cols) + eps);
  RowScale<kVec>(xr, w, nullptr, 0.f, inv, y + blockIdx.x * sy, cols);
}

// The vector path of a norm: every row and weight 16-byte aligned, cols and strides % 8 == 0.
bool NormVec(const void* x, int64_t sx, const void* w, const void* b, const void* y, int64_t sy,
             int64_t cols) {
  return cols % 8 == 0 && sx % 8 == 0 && sy % 8 == 0 && Aligned16(x) && Aligned16(w) &&
         Aligned16(y) && (b == nullptr || Aligned16(b));
}

// (value, index) maximum; the lower index wins ties, NaN never wins.
__device__ inline void TakeBetter(float& bv, int& bi, float v, int i) {
  if (v > bv || (v == bv && i < bi)) {
    bv = v;
    bi = i;
  }
}

__global__ void ArgmaxKernel(const bf16* x, int64_t sx, int64_t cols, int32_t* out) {
  const bf16* xr = x + blockIdx.x * sx;
  float bv = -FLT_MAX;
  int bi = INT_MAX;
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    TakeBetter(bv, bi, __bfloat162float(xr[c]), static_cast<int>(c));
  }
  for (int o = 16; o > 0; o >>= 1) {
    TakeBetter(bv, bi, __shfl_xor_sync(0xffffffffu, bv, o), __shfl_xor_sync(0xffffffffu, bi, o));
  }
  __shared__ float vs[kThreads / 32];
  __shared__ int is[kThreads / 32];
  if (threadIdx.x % 32 == 0) {
    vs[threadIdx.x / 32] = bv;
    is[threadIdx.x / 32] = bi;
  }
  __syncthreads();
  if (threadIdx.x == 0) {
    for (int w = 1; w < kThreads / 32; ++w) TakeBetter(bv, bi, vs[w], is[w]);
    // -inf everywhere (or only NaN): index 0, as the CPU backend answers.
    out[blockIdx.x] = bi == INT_MAX ? 0 : bi;
  }
}

__global__ void RowEntropyKernel(const bf16* x, int64_t sx, int64_t cols, bf16* out) {
  const bf16* xr = x + blockIdx.x * sx;
  float e = 0.f;
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    const float v = __bfloat162float(xr[c]);
    e -= v * logf(v + 1e-10f);
  }
  e = BlockSum(e);
  if (threadIdx.x == 0) out[blockIdx.x] = __float2bfloat16_rn(e);
}

__global__ void HeadMeanKernel(const bf16* probs, int64_t sp, int heads, bf16* mean, int64_t sm,
                               int64_t rows, int64_t cols) {
  const int64_t n = rows * cols;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int64_t w = i / cols, j = i % cols;
    float s = 0.f;
#pragma unroll 8
    for (int h = 0; h < heads; ++h) s += __bfloat162float(probs[(w * heads + h) * sp + j]);
    mean[w * sm + j] = __float2bfloat16_rn(s / static_cast<float>(heads));
  }
}

}  // namespace

cudaError_t HeadMean(const void* probs, int64_t sp, int num_heads, void* mean, int64_t sm,
                     int64_t rows, int64_t cols, cudaStream_t stream) {
  const int64_t n = rows * cols;
  if (n > 0) {
    const unsigned blocks = static_cast<unsigned>(std::min<int64_t>((n + 255) / 256, 65535 * 8));
    HeadMeanKernel<<<blocks, 256, 0, stream>>>(static_cast<const bf16*>(probs), sp, num_heads,
                                               static_cast<bf16*>(mean), sm, rows, cols);
  }
  return cudaGetLastError();
}

cudaError_t RowEntropy(const void* x, int64_t sx, int64_t rows, int64_t cols, void* out,
                       cudaStream_t stream) {
  if (rows > 0) {
    RowEntropyKernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(
        static_cast<const bf16*>(x), sx, cols, static_cast<bf16*>(out));
  }
  return cudaGetLastError();
}

cudaError_t LayerNorm(const void* x, int64_t sx, const void* w, const void* b, float eps,
                      void* y, int64_t sy, int64_t rows, int64_t cols, cudaStream_t stream) {
  if (rows > 0) {
    auto* kernel =
        NormVec(x, sx, w, b, y, sy, cols) ? LayerNormKernel<true> : LayerNormKernel<false>;
    kernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(
        static_cast<const bf16*>(x), sx, static_cast<const bf16*>(w), static_cast<const bf16*>(b),
        eps, static_cast<bf16*>(y), sy, cols);
  }
  return cudaGetLastError();
}

cudaError_t RmsNorm(const void* x, int64_t sx, const void* w, float eps, void* y, int64_t sy,
                    int64_t rows, int64_t cols, cudaStream_t stream) {
  if (rows > 0) {
    auto* kernel =
        NormVec(x, sx, w, nullptr, y, sy, cols) ? RmsNormKernel<true> : RmsNormKernel<false>;
    kernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(static_cast<const bf16*>(x), sx,
                                                                 static_cast<const bf16*>(w), eps,
                                                                 static_cast<bf16*>(y), sy, cols);
  }
  return cudaGetLastError();
}

cudaError_t ArgmaxRows(const void* x, int64_t sx, int64_t rows, int64_t cols, int32_t* out,
                       cudaStream_t stream) {
  if (rows > 0) {
    ArgmaxKernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(
        static_cast<const bf16*>(x), sx, cols, out);
  }
  return cudaGetLastError();
}

}  // namespace vla::cuda
