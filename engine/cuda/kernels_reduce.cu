// Row reductions of the CUDA backend: LayerNorm, RMSNorm, argmax (contracts: kernels.h).
// One block per row; f32 partial sums reduced through warp shuffles and shared memory.
#include <cuda_bf16.h>

#include <algorithm>
#include <cfloat>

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

__global__ void LayerNormKernel(const bf16* x, int64_t sx, const bf16* w, const bf16* b,
                                float eps, bf16* y, int64_t sy, int64_t cols) {
  const bf16* xr = x + blockIdx.x * sx;
  bf16* yr = y + blockIdx.x * sy;
  float s = 0.f;
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) s += __bfloat162float(xr[c]);
  const float mean = BlockSum(s) / static_cast<float>(cols);
  float v = 0.f;
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    const float d = __bfloat162float(xr[c]) - mean;
    v += d * d;
  }
  const float inv = rsqrtf(BlockSum(v) / static_cast<float>(cols) + eps);
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    const float o = (__bfloat162float(xr[c]) - mean) * inv * __bfloat162float(w[c]) +
                    (b != nullptr ? __bfloat162float(b[c]) : 0.f);
    yr[c] = __float2bfloat16_rn(o);
  }
}

__global__ void RmsNormKernel(const bf16* x, int64_t sx, const bf16* w, float eps, bf16* y,
                              int64_t sy, int64_t cols) {
  const bf16* xr = x + blockIdx.x * sx;
  bf16* yr = y + blockIdx.x * sy;
  float s = 0.f;
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    const float v = __bfloat162float(xr[c]);
    s += v * v;
  }
  const float inv = rsqrtf(BlockSum(s) / static_cast<float>(cols) + eps);
  for (int64_t c = threadIdx.x; c < cols; c += kThreads) {
    yr[c] = __float2bfloat16_rn(__bfloat162float(xr[c]) * inv * __bfloat162float(w[c]));
  }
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
    LayerNormKernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(
        static_cast<const bf16*>(x), sx, static_cast<const bf16*>(w),
        static_cast<const bf16*>(b), eps, static_cast<bf16*>(y), sy, cols);
  }
  return cudaGetLastError();
}

cudaError_t RmsNorm(const void* x, int64_t sx, const void* w, float eps, void* y, int64_t sy,
                    int64_t rows, int64_t cols, cudaStream_t stream) {
  if (rows > 0) {
    RmsNormKernel<<<static_cast<unsigned>(rows), kThreads, 0, stream>>>(
        static_cast<const bf16*>(x), sx, static_cast<const bf16*>(w), eps,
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
