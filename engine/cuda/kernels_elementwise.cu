// Element-wise, row-copy, RoPE and patchify kernels of the CUDA backend (contracts: kernels.h).
#include <cuda_bf16.h>

#include "engine/core/counter_rng.h"
#include "engine/cuda/bf16_vector.cuh"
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

// ---- Row-wise element kernels ----
//
// Grid: x covers a row's units (8 columns when every operand is 16-byte aligned with a row stride
// and a column count that are multiples of 8 — the vector path, one uint4 per operand — else 1
// column), y walks the rows (grid-stride beyond 65535). No 64-bit division per element.
struct RowGridShape {
  dim3 grid;
  int64_t units;  // per row
};

RowGridShape RowGrid(int64_t rows, int64_t cols, bool vec) {
  const int64_t units = vec ? cols / 8 : cols;
  const int64_t bx = (units + kThreads - 1) / kThreads;
  const int64_t by = rows < 65535 ? rows : 65535;
  return {dim3(static_cast<unsigned>(bx < 1 ? 1 : bx), static_cast<unsigned>(by < 1 ? 1 : by)),
          units};
}

// The vector path's condition for one operand (a broadcast row's stride 0 passes).
bool VecOk(const void* p, int64_t stride) { return Aligned16(p) && stride % 8 == 0; }

// Applies op.Apply<kVec>(r, c) to unit u of row r: columns [c, c + 8) (vector) or column c.
template <bool kVec, class Op>
__global__ void __launch_bounds__(kThreads) RowwiseKernel(Op op, int64_t rows, int64_t units) {
  const int64_t u = blockIdx.x * int64_t{kThreads} + threadIdx.x;
  if (u >= units) return;
  for (int64_t r = blockIdx.y; r < rows; r += gridDim.y) {
    op.template Apply<kVec>(r, kVec ? u * 8 : u);
  }
}

template <class Op>
cudaError_t LaunchRowwise(const Op& op, int64_t rows, int64_t cols, bool vec, cudaStream_t stream) {
  if (rows <= 0 || cols <= 0) return cudaGetLastError();
  const RowGridShape g = RowGrid(rows, cols, vec);
  if (vec) {
    RowwiseKernel<true><<<g.grid, kThreads, 0, stream>>>(op, rows, g.units);
  } else {
    RowwiseKernel<false><<<g.grid, kThreads, 0, stream>>>(op, rows, g.units);
  }
  return cudaGetLastError();
}

// x = F(x) in place, column by column.
template <class F>
struct MapOp {
  bf16* x;
  int64_t sx;
  template <bool kVec>
  __device__ void Apply(int64_t r, int64_t c) const {
    bf16* p = x + r * sx + c;
    if constexpr (kVec) {
      float v[8];
      Load8(p, v);
#pragma unroll
      for (int i = 0; i < 8; ++i) v[i] = F::Of(v[i]);
      Store8(p, v);
    } else {
      St(p, F::Of(Ld(p)));
    }
  }
};
struct ExactGelu {
  __device__ static float Of(float v) { return 0.5f * v * (1.0f + erff(v * 0.70710678118654752f)); }
};

// out = F(a, b) column by column; b's stride 0 broadcasts its one row (Add's broadcast row,
// MulColumns' scale). out may alias a.
template <class F>
struct ZipOp {
  const bf16* a;
  int64_t sa;
  const bf16* b;
  int64_t sb;
  bf16* out;
  int64_t so;
  template <bool kVec>
  __device__ void Apply(int64_t r, int64_t c) const {
    const bf16* pa = a + r * sa + c;
    const bf16* pb = b + r * sb + c;
    bf16* po = out + r * so + c;
    if constexpr (kVec) {
      float va[8], vb[8];
      Load8(pa, va);
      Load8(pb, vb);
#pragma unroll
      for (int i = 0; i < 8; ++i) va[i] = F::Of(va[i], vb[i]);
      Store8(po, va);
    } else {
      St(po, F::Of(Ld(pa), Ld(pb)));
    }
  }
};
struct SiluTimes {
  __device__ static float Of(float g, float u) { return g / (1.0f + expf(-g)) * u; }
};
struct Plus {
  __device__ static float Of(float x, float y) { return x + y; }
};
struct Times {
  __device__ static float Of(float x, float y) { return x * y; }
};

// Row r of the output is row idx[r] of the source (gather), or row r of the source goes to row
// idx[r] of the output (scatter).
struct RowMoveOp {
  const bf16* src;
  int64_t ss;
  const int32_t* idx;
  bf16* dst;
  int64_t sd;
  bool gather;
  template <bool kVec>
  __device__ void Apply(int64_t r, int64_t c) const {
    const int64_t from = gather ? idx[r] : r, to = gather ? r : idx[r];
    if constexpr (kVec) {
      *reinterpret_cast<uint4*>(dst + to * sd + c) =
          *reinterpret_cast<const uint4*>(src + from * ss + c);
    } else {
      dst[to * sd + c] = src[from * ss + c];
    }
  }
};

// Rotate-half RoPE, the same f32 formula as the CPU backend: inv_freq = 1 / theta^(2j/hd),
// angle = pos * inv_freq. Grid: x covers a row's (head, j) pairs, y the rows; each block first
// tabulates inv_freq for every j.
__global__ void __launch_bounds__(kThreads)
    RopeKernel(bf16* x, int64_t sx, const int32_t* pos, int64_t rows, int heads, int head_dim,
               float theta) {
  __shared__ float inv_freq[kMaxHeadDim / 2];
  const int half = head_dim / 2;
  for (int j = threadIdx.x; j < half; j += kThreads) {
    inv_freq[j] = 1.0f / powf(theta, static_cast<float>(2 * j) / head_dim);
  }
  __syncthreads();
  const int u = blockIdx.x * kThreads + threadIdx.x;
  if (u >= heads * half) return;
  const int h = u / half, j = u % half;
  for (int64_t r = blockIdx.y; r < rows; r += gridDim.y) {
    float s, c;
    sincosf(static_cast<float>(pos[r]) * inv_freq[j], &s, &c);
    bf16* v = x + r * sx + int64_t{h} * head_dim;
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
  const bool vec = cols % 8 == 0 && VecOk(x, sx);
  return LaunchRowwise(MapOp<ExactGelu>{static_cast<bf16*>(x), sx}, rows, cols, vec, stream);
}

cudaError_t SiluMul(const void* gate, int64_t sg, const void* up, int64_t su, void* out,
                    int64_t so, int64_t rows, int64_t cols, cudaStream_t stream) {
  const bool vec = cols % 8 == 0 && VecOk(gate, sg) && VecOk(up, su) && VecOk(out, so);
  const ZipOp<SiluTimes> op{static_cast<const bf16*>(gate), sg, static_cast<const bf16*>(up), su,
                            static_cast<bf16*>(out),        so};
  return LaunchRowwise(op, rows, cols, vec, stream);
}

cudaError_t Add(void* x, int64_t sx, const void* y, int64_t sy, int64_t rows, int64_t cols,
                cudaStream_t stream) {
  const bool vec = cols % 8 == 0 && VecOk(x, sx) && VecOk(y, sy);
  const ZipOp<Plus> op{static_cast<const bf16*>(x), sx, static_cast<const bf16*>(y), sy,
                       static_cast<bf16*>(x),       sx};
  return LaunchRowwise(op, rows, cols, vec, stream);
}

cudaError_t MulColumns(void* x, int64_t sx, const void* scale, int64_t rows, int64_t cols,
                       cudaStream_t stream) {
  const bool vec = cols % 8 == 0 && VecOk(x, sx) && Aligned16(scale);
  const ZipOp<Times> op{static_cast<const bf16*>(x), sx, static_cast<const bf16*>(scale), 0,
                        static_cast<bf16*>(x),       sx};  // scale: one row, broadcast
  return LaunchRowwise(op, rows, cols, vec, stream);
}

cudaError_t GatherRows(const void* src, int64_t ss, const int32_t* idx, void* out, int64_t so,
                       int64_t n, int64_t cols, cudaStream_t stream) {
  const bool vec = cols % 8 == 0 && VecOk(src, ss) && VecOk(out, so);
  const RowMoveOp op{static_cast<const bf16*>(src), ss, idx, static_cast<bf16*>(out), so, true};
  return LaunchRowwise(op, n, cols, vec, stream);
}

cudaError_t ScatterRows(const void* src, int64_t ss, const int32_t* idx, void* dst, int64_t sd,
                        int64_t n, int64_t cols, cudaStream_t stream) {
  const bool vec = cols % 8 == 0 && VecOk(src, ss) && VecOk(dst, sd);
  const RowMoveOp op{static_cast<const bf16*>(src), ss, idx, static_cast<bf16*>(dst), sd, false};
  return LaunchRowwise(op, n, cols, vec, stream);
}

cudaError_t Trap(cudaStream_t stream) {
  TrapKernel<<<1, 1, 0, stream>>>();
  return cudaGetLastError();
}

cudaError_t Rope(void* x, int64_t sx, const int32_t* pos, int64_t rows, int64_t cols,
                 int head_dim, float theta, cudaStream_t stream) {
  if (head_dim <= 0 || head_dim > kMaxHeadDim || head_dim % 2 != 0) return cudaErrorInvalidValue;
  const int heads = static_cast<int>(cols / head_dim);
  const int pairs = heads * (head_dim / 2);
  if (rows > 0 && pairs > 0) {
    const dim3 grid(static_cast<unsigned>((pairs + kThreads - 1) / kThreads),
                    static_cast<unsigned>(rows < 65535 ? rows : 65535));
    RopeKernel<<<grid, kThreads, 0, stream>>>(static_cast<bf16*>(x), sx, pos, rows, heads, head_dim,
                                              theta);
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
