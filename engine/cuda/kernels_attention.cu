// Attention of the CUDA backend (contracts: kernels.h).
//
// One block of kWarps warps per (query row, head). The keys of the row are split over the warps
// (key j goes to warp j % kWarps), so a single decode query still keeps kWarps warps busy per
// head; each warp runs an online softmax over its keys with the head dimension spread over the
// lanes (element d on lane d % 32), and the warps' partial (max, sum, accumulator) are merged
// through shared memory at the end. f32 throughout; bf16 only on load and store.
#include <cuda_bf16.h>

#include <cfloat>

#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kWarps = 4;
constexpr int kPerLane = kMaxHeadDim / 32;

__device__ inline float WarpSum(float v) {
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// Keys [0, n) a query at `pos` may see.
__device__ inline int64_t KeyCount(const AttentionArgs& a, int64_t i) {
  if (!a.causal) return a.num_k;
  const int64_t n = static_cast<int64_t>(a.q_pos[i]) + 1;
  return n < a.num_k ? n : a.num_k;
}

// One (query row, head) of softmax attention over keys [0, nk) of k/v (rows sk/sv apart, already
// offset to the head's columns), keys with vis[j] == 0 skipped (vis may be null). Called by the
// whole block; writes hd outputs to o.
__device__ void AttendRow(const bf16* q, const bf16* k, int64_t sk, const bf16* v, int64_t sv,
                          int64_t nk, const uint8_t* vis, int hd, float scale, bf16* o) {
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  float qr[kPerLane], acc[kPerLane];
#pragma unroll
  for (int e = 0; e < kPerLane; ++e) {
    const int d = lane + 32 * e;
    qr[e] = d < hd ? __bfloat162float(q[d]) * scale : 0.f;
    acc[e] = 0.f;
  }
  float m = -FLT_MAX, l = 0.f;
  for (int64_t j = warp; j < nk; j += kWarps) {
    if (vis != nullptr && vis[j] == 0) continue;
    const bf16* kj = k + j * sk;
    float dot = 0.f;
#pragma unroll
    for (int e = 0; e < kPerLane; ++e) {
      const int d = lane + 32 * e;
      if (d < hd) dot += qr[e] * __bfloat162float(kj[d]);
    }
    const float s = WarpSum(dot);
    const float m_new = fmaxf(m, s);
    const float corr = __expf(m - m_new), p = __expf(s - m_new);
    l = l * corr + p;
    const bf16* vj = v + j * sv;
#pragma unroll
    for (int e = 0; e < kPerLane; ++e) {
      const int d = lane + 32 * e;
      acc[e] = acc[e] * corr + (d < hd ? p * __bfloat162float(vj[d]) : 0.f);
    }
    m = m_new;
  }

  __shared__ float sm[kWarps], sl[kWarps];
  __shared__ float sacc[kWarps][kMaxHeadDim];
  if (lane == 0) {
    sm[warp] = m;
    sl[warp] = l;
  }
#pragma unroll
  for (int e = 0; e < kPerLane; ++e) {
    const int d = lane + 32 * e;
    if (d < hd) sacc[warp][d] = acc[e];
  }
  __syncthreads();
  float gm = -FLT_MAX;
  for (int w = 0; w < kWarps; ++w) gm = fmaxf(gm, sm[w]);
  float gl = 0.f, f[kWarps];
  for (int w = 0; w < kWarps; ++w) {
    f[w] = sl[w] > 0.f ? __expf(sm[w] - gm) : 0.f;
    gl += sl[w] * f[w];
  }
  const float inv = gl > 0.f ? 1.f / gl : 0.f;  // no visible key: zeros, as on the CPU
  for (int d = threadIdx.x; d < hd; d += kWarps * 32) {
    float s = 0.f;
    for (int w = 0; w < kWarps; ++w) s += sacc[w][d] * f[w];
    o[d] = __float2bfloat16_rn(s * inv);
  }
}

__global__ void __launch_bounds__(kWarps * 32) AttentionKernel(AttentionArgs a, bf16* out,
                                                               int64_t so) {
  const int64_t i = blockIdx.x;
  const int h = blockIdx.y;
  const int kvh = h / (a.num_heads / a.num_kv_heads);
  const int hd = a.head_dim;
  AttendRow(static_cast<const bf16*>(a.q) + i * a.sq + h * hd,
            static_cast<const bf16*>(a.k) + kvh * hd, a.sk,
            static_cast<const bf16*>(a.v) + kvh * hd, a.sv, KeyCount(a, i), a.key_visible, hd,
            a.scale, out + i * so + h * hd);
}

// Writes session b's new K/V row at its position (grid: sessions).
__global__ void DecodeWriteKernel(const bf16* k_new, int64_t sk_new, const bf16* v_new,
                                  int64_t sv_new, const DecodeSlot* __restrict__ slots,
                                  int64_t cols) {
  const DecodeSlot s = slots[blockIdx.x];
  const bf16* kn = k_new + blockIdx.x * sk_new;
  const bf16* vn = v_new + blockIdx.x * sv_new;
  bf16* kd = static_cast<bf16*>(s.k) + s.position * s.sk;
  bf16* vd = static_cast<bf16*>(s.v) + s.position * s.sv;
  for (int64_t c = threadIdx.x; c < cols; c += blockDim.x) {
    kd[c] = kn[c];
    vd[c] = vn[c];
  }
}

// Query b, head h over keys [0, position_b] of session b's cache (grid: sessions x heads).
__global__ void __launch_bounds__(kWarps * 32)
    DecodeAttentionKernel(const bf16* q, int64_t sq, const DecodeSlot* __restrict__ slots,
                          int num_heads, int num_kv_heads, int hd, float scale, bf16* out,
                          int64_t so) {
  const DecodeSlot s = slots[blockIdx.x];
  const int h = blockIdx.y;
  const int kvh = h / (num_heads / num_kv_heads);
  AttendRow(q + blockIdx.x * sq + h * hd, static_cast<const bf16*>(s.k) + kvh * hd, s.sk,
            static_cast<const bf16*>(s.v) + kvh * hd, s.sv, int64_t{s.position} + 1,
            s.key_visible, hd, scale, out + blockIdx.x * so + h * hd);
}

// Scores of all keys in dynamic shared memory, then one block-wide softmax.
__global__ void __launch_bounds__(kWarps * 32) AttentionProbsKernel(AttentionArgs a, bf16* probs,
                                                                    int64_t sp) {
  extern __shared__ float score[];  // [num_k]
  __shared__ float red[kWarps];
  const int64_t i = blockIdx.x;
  const int h = blockIdx.y;
  const int kvh = h / (a.num_heads / a.num_kv_heads);
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  const int hd = a.head_dim;
  const bf16* q = static_cast<const bf16*>(a.q) + i * a.sq + h * hd;
  const bf16* k = static_cast<const bf16*>(a.k) + kvh * hd;
  float qr[kPerLane];
#pragma unroll
  for (int e = 0; e < kPerLane; ++e) {
    const int d = lane + 32 * e;
    qr[e] = d < hd ? __bfloat162float(q[d]) * a.scale : 0.f;
  }
  const int64_t nk = KeyCount(a, i);
  float m = -FLT_MAX;
  for (int64_t j = warp; j < a.num_k; j += kWarps) {
    float s = -INFINITY;
    if (j < nk && (a.key_visible == nullptr || a.key_visible[j] != 0)) {
      const bf16* kj = k + j * a.sk;
      float dot = 0.f;
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) {
        const int d = lane + 32 * e;
        if (d < hd) dot += qr[e] * __bfloat162float(kj[d]);
      }
      s = WarpSum(dot);
      m = fmaxf(m, s);
    }
    if (lane == 0) score[j] = s;
  }
  if (lane == 0) red[warp] = m;
  __syncthreads();
  float gm = -FLT_MAX;
  for (int w = 0; w < kWarps; ++w) gm = fmaxf(gm, red[w]);
  __syncthreads();
  float part = 0.f;
  for (int64_t j = threadIdx.x; j < a.num_k; j += kWarps * 32) {
    const float e = score[j] == -INFINITY ? 0.f : __expf(score[j] - gm);
    score[j] = e;
    part += e;
  }
  part = WarpSum(part);
  if (lane == 0) red[warp] = part;
  __syncthreads();
  float sum = 0.f;
  for (int w = 0; w < kWarps; ++w) sum += red[w];
  const float inv = sum > 0.f ? 1.f / sum : 0.f;
  bf16* row = probs + (i * a.num_heads + h) * sp;
  for (int64_t j = threadIdx.x; j < a.num_k; j += kWarps * 32) {
    row[j] = __float2bfloat16_rn(score[j] * inv);
  }
}

bool Valid(const AttentionArgs& a) {
  return a.head_dim > 0 && a.head_dim <= kMaxHeadDim && a.num_kv_heads > 0 &&
         a.num_heads % a.num_kv_heads == 0;
}

}  // namespace

cudaError_t Attention(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream) {
  if (!Valid(a)) return cudaErrorInvalidValue;
  if (a.num_q > 0) {
    const dim3 grid(static_cast<unsigned>(a.num_q), static_cast<unsigned>(a.num_heads));
    AttentionKernel<<<grid, kWarps * 32, 0, stream>>>(a, static_cast<bf16*>(out), so);
  }
  return cudaGetLastError();
}

cudaError_t DecodeAttention(const void* q, int64_t sq, const void* k_new, int64_t sk_new,
                            const void* v_new, int64_t sv_new, const DecodeSlot* slots,
                            int num_sessions, int num_heads, int num_kv_heads, int head_dim,
                            float scale, void* out, int64_t so, cudaStream_t stream) {
  if (head_dim <= 0 || head_dim > kMaxHeadDim || num_kv_heads <= 0 ||
      num_heads % num_kv_heads != 0 || (num_sessions > 0 && slots == nullptr)) {
    return cudaErrorInvalidValue;
  }
  if (num_sessions > 0) {
    const unsigned b = static_cast<unsigned>(num_sessions);
    DecodeWriteKernel<<<b, 256, 0, stream>>>(static_cast<const bf16*>(k_new), sk_new,
                                             static_cast<const bf16*>(v_new), sv_new, slots,
                                             int64_t{num_kv_heads} * head_dim);
    DecodeAttentionKernel<<<dim3(b, static_cast<unsigned>(num_heads)), kWarps * 32, 0, stream>>>(
        static_cast<const bf16*>(q), sq, slots, num_heads, num_kv_heads, head_dim, scale,
        static_cast<bf16*>(out), so);
  }
  return cudaGetLastError();
}

cudaError_t AttentionProbs(const AttentionArgs& a, void* probs, int64_t sp, cudaStream_t stream) {
  if (!Valid(a)) return cudaErrorInvalidValue;
  if (a.num_q > 0 && a.num_k > 0) {
    const size_t smem = static_cast<size_t>(a.num_k) * sizeof(float);
    if (smem > 48 * 1024) {
      cudaError_t e = cudaFuncSetAttribute(AttentionProbsKernel,
                                           cudaFuncAttributeMaxDynamicSharedMemorySize,
                                           static_cast<int>(smem));
      if (e != cudaSuccess) return e;
    }
    const dim3 grid(static_cast<unsigned>(a.num_q), static_cast<unsigned>(a.num_heads));
    AttentionProbsKernel<<<grid, kWarps * 32, smem, stream>>>(a, static_cast<bf16*>(probs), sp);
  }
  return cudaGetLastError();
}

}  // namespace vla::cuda
