// Element-wise, row-copy, RoPE and patchify kernels of the CUDA backend (contracts: kernels.h).
#include <cuda_bf16.h>

#include "engine/core/counter_rng.h"
#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;

constexpr int kThreads = 256;

// Grid for a grid-stride loop over n elements.
dim3 GridFor(int64_t n) {
  int64_t blocks = (n + kThreads - 1) / kThreads;
  if (blocks > 65535LL * 8) blocks = 65535LL * 8;
  if (blocks < 1) blocks = 1;
  return dim3(static_cast<unsigned>(blocks));
}

__device__ inline float Ld(const bf16* p) { return __bfloat162float(*p); }
__device__ inline void St(bf16* p, float v) { *p = __float2bfloat16_rn(v); }

__global__ void RandomFillKernel(bf16* dst, int64_t n, float center, float half_width,
                                 uint64_t seed) {
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    St(dst + i, CounterUniform(seed, static_cast<uint64_t>(i), center, half_width));
  }
}

__global__ void TrapKernel() { __trap(); }

__global__ void GeluKernel(bf16* x, int64_t sx, int64_t rows, int64_t cols) {
  const int64_t n = rows * cols;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    bf16* p = x + (i / cols) * sx + i % cols;
    const float v = Ld(p);
    St(p, 0.5f * v * (1.0f + erff(v * 0.70710678118654752f)));
  }
}

__global__ void SiluMulKernel(const bf16* g, int64_t sg, const bf16* u, int64_t su, bf16* o,
                              int64_t so, int64_t rows, int64_t cols) {
  const int64_t n = rows * cols;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int64_t r = i / cols, c = i % cols;
    const float gv = Ld(g + r * sg + c);
    St(o + r * so + c, gv / (1.0f + expf(-gv)) * Ld(u + r * su + c));
  }
}

__global__ void AddKernel(bf16* x, int64_t sx, const bf16* y, int64_t sy, int64_t rows,
                          int64_t cols) {
  const int64_t n = rows * cols;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int64_t r = i / cols, c = i % cols;
    bf16* p = x + r * sx + c;
    St(p, Ld(p) + Ld(y + r * sy + c));
  }
}

__global__ void MulColumnsKernel(bf16* x, int64_t sx, const bf16* scale, int64_t rows,
                                 int64_t cols) {
  const int64_t n = rows * cols;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int64_t r = i / cols, c = i % cols;
    bf16* p = x + r * sx + c;
    St(p, Ld(p) * Ld(scale + c));
  }
}

// One block row per output row; `gather` selects which side the index applies to.
__global__ void RowMoveKernel(const bf16* src, int64_t ss, const int32_t* idx, bf16* dst,
                              int64_t sd, int64_t cols, bool gather) {
  const int64_t i = blockIdx.x;
  const int64_t from = gather ? idx[i] : i, to = gather ? i : idx[i];
  const bf16* s = src + from * ss;
  bf16* d = dst + to * sd;
  for (int64_t c = threadIdx.x; c < cols; c += blockDim.x) d[c] = s[c];
}

__global__ void RopeKernel(bf16* x, int64_t sx, const int32_t* pos, int64_t rows, int64_t cols,
                           int head_dim, float theta) {
  const int half = head_dim / 2;
  const int64_t heads = cols / head_dim;
  const int64_t n = rows * heads * half;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int j = static_cast<int>(i % half);
    const int64_t h = (i / half) % heads, r = i / (half * heads);
    // Same f32 formula as the CPU backend: 1 / theta^(2j/hd), angle = pos * inv_freq.
    const float inv_freq = 1.0f / powf(theta, static_cast<float>(2 * j) / head_dim);
    const float f = static_cast<float>(pos[r]) * inv_freq;
    const float c = cosf(f), s = sinf(f);
    bf16* v = x + r * sx + h * head_dim;
    const float a = Ld(v + j), b = Ld(v + j + half);
    St(v + j, a * c - b * s);
    St(v + j + half, b * c + a * s);
  }
}

__global__ void PatchifyKernel(const bf16* img, int64_t si, int height, int width, int patch,
                               bf16* out, int64_t so) {
  const int gw = width / patch;
  const int64_t per = 3LL * patch * patch;
  const int64_t n = static_cast<int64_t>(height / patch) * gw * per;
  for (int64_t i = blockIdx.x * int64_t{blockDim.x} + threadIdx.x; i < n;
       i += int64_t{gridDim.x} * blockDim.x) {
    const int64_t row = i / per, e = i % per;
    const int c = static_cast<int>(e / (patch * patch));
    const int ky = static_cast<int>((e / patch) % patch), kx = static_cast<int>(e % patch);
    const int py = static_cast<int>(row / gw), px = static_cast<int>(row % gw);
    out[row * so + e] = img[(static_cast<int64_t>(c) * height + py * patch + ky) * si +
                            px * patch + kx];
  }
}

}  // namespace

cudaError_t RandomFill(void* dst, int64_t n, float center, float half_width, uint64_t seed,
                       cudaStream_t stream) {
  if (n > 0) {
    RandomFillKernel<<<GridFor(n), kThreads, 0, stream>>>(static_cast<bf16*>(dst), n, center,
                                                          half_width, seed);
  }
  return cudaGetLastError();
}

cudaError_t Gelu(void* x, int64_t sx, int64_t rows, int64_t cols, cudaStream_t stream) {
  if (rows * cols > 0) {
    GeluKernel<<<GridFor(rows * cols), kThreads, 0, stream>>>(static_cast<bf16*>(x), sx, rows,
                                                               cols);
  }
  return cudaGetLastError();
}

cudaError_t SiluMul(const void* gate, int64_t sg, const void* up, int64_t su, void* out,
                    int64_t so, int64_t rows, int64_t cols, cudaStream_t stream) {
  if (rows * cols > 0) {
    SiluMulKernel<<<GridFor(rows * cols), kThreads, 0, stream>>>(
        static_cast<const bf16*>(gate), sg, static_cast<const bf16*>(up), su,
        static_cast<bf16*>(out), so, rows, cols);
  }
  return cudaGetLastError();
}

cudaError_t Add(void* x, int64_t sx, const void* y, int64_t sy, int64_t rows, int64_t cols,
                cudaStream_t stream) {
  if (rows * cols > 0) {
    AddKernel<<<GridFor(rows * cols), kThreads, 0, stream>>>(
        static_cast<bf16*>(x), sx, static_cast<const bf16*>(y), sy, rows, cols);
  }
  return cudaGetLastError();
}

cudaError_t MulColumns(void* x, int64_t sx, const void* scale, int64_t rows, int64_t cols,
                       cudaStream_t stream) {
  if (rows * cols > 0) {
    MulColumnsKernel<<<GridFor(rows * cols), kThreads, 0, stream>>>(
        static_cast<bf16*>(x), sx, static_cast<const bf16*>(scale), rows, cols);
  }
  return cudaGetLastError();
}

cudaError_t GatherRows(const void* src, int64_t ss, const int32_t* idx, void* out, int64_t so,
                       int64_t n, int64_t cols, cudaStream_t stream) {
  if (n > 0 && cols > 0) {
    RowMoveKernel<<<static_cast<unsigned>(n), 128, 0, stream>>>(
        static_cast<const bf16*>(src), ss, idx, static_cast<bf16*>(out), so, cols, true);
  }
  return cudaGetLastError();
}

cudaError_t ScatterRows(const void* src, int64_t ss, const int32_t* idx, void* dst, int64_t sd,
                        int64_t n, int64_t cols, cudaStream_t stream) {
  if (n > 0 && cols > 0) {
    RowMoveKernel<<<static_cast<unsigned>(n), 128, 0, stream>>>(
        static_cast<const bf16*>(src), ss, idx, static_cast<bf16*>(dst), sd, cols, false);
  }
  return cudaGetLastError();
}

cudaError_t Trap(cudaStream_t stream) {
  TrapKernel<<<1, 1, 0, stream>>>();
  return cudaGetLastError();
}

cudaError_t Rope(void* x, int64_t sx, const int32_t* pos, int64_t rows, int64_t cols,
                 int head_dim, float theta, cudaStream_t stream) {
  const int64_t n = rows * (cols / head_dim) * (head_dim / 2);
  if (n > 0) {
    RopeKernel<<<GridFor(n), kThreads, 0, stream>>>(static_cast<bf16*>(x), sx, pos, rows, cols,
                                                     head_dim, theta);
  }
  return cudaGetLastError();
}

cudaError_t Patchify(const void* image, int64_t si, int height, int width, int patch,
                     void* patches, int64_t sp, cudaStream_t stream) {
  const int64_t n = static_cast<int64_t>(height / patch) * (width / patch) * 3 * patch * patch;
  if (n > 0) {
    PatchifyKernel<<<GridFor(n), kThreads, 0, stream>>>(static_cast<const bf16*>(image), si,
                                                         height, width, patch,
                                                         static_cast<bf16*>(patches), sp);
  }
  return cudaGetLastError();
}

}  // namespace vla::cuda
