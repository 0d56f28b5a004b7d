// Tensor-core attention for the prefill and the vision towers (contracts: kernels.h), in the
// manner of FlashAttention-2.
//
// One block of kMmaWarps warps per (64 query rows, head); each warp owns 16 query rows. The
// block's queries are loaded once into shared memory and from there into registers as mma
// A-fragments. Keys and values stream through shared memory in tiles of 64 rows, double-buffered
// with cp.async (the next tile loads while the current one is multiplied). Per tile each warp
// computes S = Q·Kᵀ with mma.sync m16n8k16 (bf16 in, f32 accumulate), masks it (key range,
// key_visible, causal by absolute position), updates its rows' online softmax in registers, and
// adds P·V with P converted in registers from the S accumulators to A-fragments (no trip through
// shared memory). Keys that are masked or out of range load as zeros (cp.async's zero fill), so
// a NaN in an unwritten cache row never reaches the arithmetic.
//
// Head dims up to 128 that are multiples of 8 are supported by padding to 32, 64, 80 or 128
// (the padding loads as zeros); row strides must be multiples of 8 elements and q/k/v 16-byte
// aligned (cp.async moves 16 bytes). P is rounded to bf16 before P·V, as in FlashAttention.
#include <cuda_bf16.h>

#include <climits>
#include <cstdint>

#include "engine/cuda/kernels.h"

namespace vla::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kMmaWarps = 4;
constexpr int kMmaThreads = 32 * kMmaWarps;
constexpr int kBlockQ = 16 * kMmaWarps;  // query rows per block
constexpr int kBlockK = 64;              // keys per tile
constexpr float kLog2e = 1.4426950408889634f;

__device__ inline uint32_t SmemAddress(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

// 16 bytes global → shared, asynchronously; `valid` false writes 16 zero bytes (src unread).
__device__ inline void CpAsync16(void* dst, const void* src, bool valid) {
  const int src_bytes = valid ? 16 : 0;
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(SmemAddress(dst)), "l"(src),
               "r"(src_bytes));
}
__device__ inline void CpAsyncCommit() { asm volatile("cp.async.commit_group;\n" ::); }
__device__ inline void CpAsyncWaitAll() { asm volatile("cp.async.wait_group 0;\n" ::); }

// Four 8x8 bf16 matrices from shared memory; lanes 8i..8i+7 give the row addresses of matrix i.
__device__ inline void Ldmatrix4(uint32_t (&r)[4], const void* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(SmemAddress(p)));
}
__device__ inline void Ldmatrix4Trans(uint32_t (&r)[4], const void* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(SmemAddress(p)));
}

// c += a · b for one m16n8k16 tile (a: 16x16 row-major A-fragment, b: 16x8 B-fragment).
__device__ inline void Mma16816(float (&c)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, "
      "{%8, %9}, {%0, %1, %2, %3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// Two floats as one bf16 pair, `lo` in the low half (the lower column of a fragment).
__device__ inline uint32_t PackBf16(float lo, float hi) {
  const __nv_bfloat162 v = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&v);
}

__device__ inline float QuadMax(float v) {
  v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, 1));
  return fmaxf(v, __shfl_xor_sync(0xffffffffu, v, 2));
}
__device__ inline float QuadSum(float v) {
  v += __shfl_xor_sync(0xffffffffu, v, 1);
  return v + __shfl_xor_sync(0xffffffffu, v, 2);
}

// Shared memory rows hold HD + 8 bf16: the 16-byte pad shifts consecutive rows by 4 banks, so
// the 8 row addresses of an ldmatrix hit distinct banks.
template <int HD>
constexpr int kRowStride = HD + 8;

template <int HD>
constexpr size_t MmaSmemBytes() {
  return sizeof(bf16) * kRowStride<HD> * (kBlockQ + 4 * kBlockK);  // q, k[2], v[2]
}

// One thread's two query rows (g and g + 8 of its warp's 16): running max and sum of the online
// softmax (the sum is this thread's share; the quad's four shares add up at the end).
struct RowState {
  float m = -INFINITY, l = 0.f;
};

// Masks one tile's scores (scaled to log2 units) in place, updates the rows' softmax state and
// returns the correction factors for the rows' accumulators. key_ok[c]: key column c (of the 64)
// is in range and visible; pos_a / pos_b: the rows' positions (-1: the row sees no key).
__device__ inline void SoftmaxTile(float (&s)[8][4], const uint8_t* key_ok, int64_t k0, int t,
                                   int pos_a, int pos_b, float scale_log2, RowState& ra,
                                   RowState& rb, float& corr_a, float& corr_b) {
  float mx_a = -INFINITY, mx_b = -INFINITY;
#pragma unroll
  for (int nc = 0; nc < 8; ++nc) {
#pragma unroll
    for (int e = 0; e < 2; ++e) {
      const int col = nc * 8 + 2 * t + e;
      const int64_t j = k0 + col;
      const bool ok = key_ok[col] != 0;
      s[nc][e] = ok && j <= pos_a ? s[nc][e] * scale_log2 : -INFINITY;
      s[nc][2 + e] = ok && j <= pos_b ? s[nc][2 + e] * scale_log2 : -INFINITY;
      mx_a = fmaxf(mx_a, s[nc][e]);
      mx_b = fmaxf(mx_b, s[nc][2 + e]);
    }
  }
  const float m_a = fmaxf(ra.m, QuadMax(mx_a)), m_b = fmaxf(rb.m, QuadMax(mx_b));
  corr_a = ra.m == -INFINITY ? 0.f : exp2f(ra.m - m_a);
  corr_b = rb.m == -INFINITY ? 0.f : exp2f(rb.m - m_b);
  float sum_a = 0.f, sum_b = 0.f;
#pragma unroll
  for (int nc = 0; nc < 8; ++nc) {
#pragma unroll
    for (int e = 0; e < 2; ++e) {
      s[nc][e] = s[nc][e] == -INFINITY ? 0.f : exp2f(s[nc][e] - m_a);
      s[nc][2 + e] = s[nc][2 + e] == -INFINITY ? 0.f : exp2f(s[nc][2 + e] - m_b);
      sum_a += s[nc][e];
      sum_b += s[nc][2 + e];
    }
  }
  ra.l = ra.l * corr_a + sum_a;
  rb.l = rb.l * corr_b + sum_b;
  ra.m = m_a;
  rb.m = m_b;
}

template <int HD>
__global__ void __launch_bounds__(kMmaThreads)
    AttentionMmaKernel(AttentionArgs a, bf16* out, int64_t so) {
  constexpr int kStride = kRowStride<HD>;
  constexpr int kDimChunks = HD / 16;  // k-steps of Q·Kᵀ
  constexpr int kOutChunks = HD / 8;   // n-tiles of P·V
  constexpr int kVecs = HD / 8;        // 16-byte vectors per row
  extern __shared__ __align__(16) unsigned char smem[];
  bf16* qs = reinterpret_cast<bf16*>(smem);  // [kBlockQ][kStride]
  bf16* ks = qs + kBlockQ * kStride;         // [2][kBlockK][kStride]
  bf16* vs = ks + 2 * kBlockK * kStride;     // [2][kBlockK][kStride]
  __shared__ uint8_t key_ok[2][kBlockK];     // key visible and in range, per tile buffer

  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  const int g = lane / 4, t = lane % 4;
  const int64_t q0 = int64_t{blockIdx.x} * kBlockQ;
  const int h = blockIdx.y;
  const int kvh = h / (a.num_heads / a.num_kv_heads);
  const int hd = a.head_dim;
  const int nq = static_cast<int>(a.num_q - q0 < kBlockQ ? a.num_q - q0 : kBlockQ);
  const int64_t item = blockIdx.z;
  const bf16* qg = static_cast<const bf16*>(a.q) + item * a.batch_stride_q + h * hd;
  const bf16* kg = static_cast<const bf16*>(a.k) + item * a.batch_stride_k + kvh * hd;
  const bf16* vg = static_cast<const bf16*>(a.v) + item * a.batch_stride_v + kvh * hd;
  out += item * a.batch_stride_out;

  // Keys past every row's position are hidden from the whole block.
  int64_t key_end = a.num_k;
  if (a.causal) {
    int last = -1;
    for (int r = 0; r < nq; ++r) last = max(last, a.q_pos[q0 + r]);
    key_end = last + 1 < a.num_k ? last + 1 : a.num_k;
  }
  const int num_tiles = static_cast<int>((key_end + kBlockK - 1) / kBlockK);

  for (int i = tid; i < kBlockQ * kVecs; i += kMmaThreads) {
    const int r = i / kVecs, c = (i % kVecs) * 8;
    const bool ok = r < nq && c < hd;
    CpAsync16(qs + r * kStride + c, ok ? qg + (q0 + r) * a.sq + c : qg, ok);
  }
  auto load_tile = [&](int tile, int buf) {
    const int64_t k0 = int64_t{tile} * kBlockK;
    for (int i = tid; i < kBlockK * kVecs; i += kMmaThreads) {
      const int r = i / kVecs, c = (i % kVecs) * 8;
      const int64_t j = k0 + r;
      const bool ok = j < key_end && c < hd && (a.key_visible == nullptr || a.key_visible[j] != 0);
      CpAsync16(ks + (buf * kBlockK + r) * kStride + c, ok ? kg + j * a.sk + c : kg, ok);
      CpAsync16(vs + (buf * kBlockK + r) * kStride + c, ok ? vg + j * a.sv + c : vg, ok);
    }
    if (tid < kBlockK) {
      const int64_t j = k0 + tid;
      key_ok[buf][tid] = j < key_end && (a.key_visible == nullptr || a.key_visible[j] != 0);
    }
    CpAsyncCommit();
  };
  if (num_tiles > 0) load_tile(0, 0);
  CpAsyncCommit();  // the queries (when no tile is loaded, their own group)
  CpAsyncWaitAll();
  __syncthreads();

  // The warp's 16 query rows as A-fragments: matrix i of each ldmatrix is rows (i % 2) * 8..+7,
  // dims (i / 2) * 8..+7 of the 16x16 chunk.
  uint32_t qf[kDimChunks][4];
#pragma unroll
  for (int kc = 0; kc < kDimChunks; ++kc) {
    const int row = warp * 16 + lane % 8 + ((lane / 8) % 2) * 8;
    Ldmatrix4(qf[kc], qs + row * kStride + kc * 16 + (lane / 16) * 8);
  }
  const int row_a = warp * 16 + g, row_b = row_a + 8;
  const auto position_of = [&](int row) {
    if (row >= nq) return -1;  // padding rows see no key
    return a.causal ? a.q_pos[q0 + row] : INT_MAX;
  };
  const int pos_a = position_of(row_a), pos_b = position_of(row_b);
  const float scale_log2 = a.scale * kLog2e;

  float o[kOutChunks][4];
#pragma unroll
  for (int n = 0; n < kOutChunks; ++n) o[n][0] = o[n][1] = o[n][2] = o[n][3] = 0.f;
  RowState ra, rb;

  for (int tile = 0; tile < num_tiles; ++tile) {
    const int buf = tile % 2;
    if (tile + 1 < num_tiles) load_tile(tile + 1, 1 - buf);  // overlaps this tile's math
    const bf16* kt = ks + buf * kBlockK * kStride;
    const bf16* vt = vs + buf * kBlockK * kStride;

    // S = Q·Kᵀ over 64 keys: n-tiles 2p, 2p + 1 are keys 16p..16p+15. Matrix i of the ldmatrix is
    // keys (i / 2) * 8..+7, dims (i % 2) * 8..+7: registers 0, 1 are n-tile 2p's B-fragment.
    float s[8][4];
#pragma unroll
    for (int n = 0; n < 8; ++n) s[n][0] = s[n][1] = s[n][2] = s[n][3] = 0.f;
#pragma unroll
    for (int kc = 0; kc < kDimChunks; ++kc) {
#pragma unroll
      for (int p = 0; p < 4; ++p) {
        uint32_t b[4];
        const int key = p * 16 + lane % 8 + (lane / 16) * 8;
        Ldmatrix4(b, kt + key * kStride + kc * 16 + ((lane / 8) % 2) * 8);
        Mma16816(s[2 * p], qf[kc], b[0], b[1]);
        Mma16816(s[2 * p + 1], qf[kc], b[2], b[3]);
      }
    }

    float corr_a, corr_b;
    SoftmaxTile(s, key_ok[buf], int64_t{tile} * kBlockK, t, pos_a, pos_b, scale_log2, ra, rb,
                corr_a, corr_b);
#pragma unroll
    for (int n = 0; n < kOutChunks; ++n) {
      o[n][0] *= corr_a;
      o[n][1] *= corr_a;
      o[n][2] *= corr_b;
      o[n][3] *= corr_b;
    }

    // O += P·V: P's keys 16kk..16kk+15 are S n-tiles 2kk, 2kk + 1, already in A-fragment order.
    // Matrix i of the transposed ldmatrix is keys (i % 2) * 8..+7, dims (i / 2) * 8..+7.
#pragma unroll
    for (int kk = 0; kk < 4; ++kk) {
      const uint32_t pa[4] = {PackBf16(s[2 * kk][0], s[2 * kk][1]),
                              PackBf16(s[2 * kk][2], s[2 * kk][3]),
                              PackBf16(s[2 * kk + 1][0], s[2 * kk + 1][1]),
                              PackBf16(s[2 * kk + 1][2], s[2 * kk + 1][3])};
#pragma unroll
      for (int p = 0; p < kOutChunks / 2; ++p) {
        uint32_t b[4];
        const int key = kk * 16 + lane % 8 + ((lane / 8) % 2) * 8;
        Ldmatrix4Trans(b, vt + key * kStride + p * 16 + (lane / 16) * 8);
        Mma16816(o[2 * p], pa, b[0], b[1]);
        Mma16816(o[2 * p + 1], pa, b[2], b[3]);
      }
    }
    CpAsyncWaitAll();  // the next tile has landed ...
    __syncthreads();   // ... for every thread, and nobody reads this tile's buffer any more
  }

  const float l_a = QuadSum(ra.l), l_b = QuadSum(rb.l);
  const float inv_a = l_a > 0.f ? 1.f / l_a : 0.f;  // no visible key: zeros, as on the CPU
  const float inv_b = l_b > 0.f ? 1.f / l_b : 0.f;
#pragma unroll
  for (int n = 0; n < kOutChunks; ++n) {
    const int d = n * 8 + 2 * t;
    if (d >= hd) continue;  // hd % 8 == 0: d + 1 < hd too
    if (row_a < nq) {
      *reinterpret_cast<uint32_t*>(out + (q0 + row_a) * so + h * hd + d) =
          PackBf16(o[n][0] * inv_a, o[n][1] * inv_a);
    }
    if (row_b < nq) {
      *reinterpret_cast<uint32_t*>(out + (q0 + row_b) * so + h * hd + d) =
          PackBf16(o[n][2] * inv_b, o[n][3] * inv_b);
    }
  }
}

template <int HD>
cudaError_t LaunchMma(const AttentionArgs& a, bf16* out, int64_t so, cudaStream_t stream) {
  constexpr size_t smem = MmaSmemBytes<HD>();
  if constexpr (smem > 48 * 1024) {
    const cudaError_t e =
        cudaFuncSetAttribute(AttentionMmaKernel<HD>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                             static_cast<int>(smem));
    if (e != cudaSuccess) return e;
  }
  const dim3 grid(static_cast<unsigned>((a.num_q + kBlockQ - 1) / kBlockQ),
                  static_cast<unsigned>(a.num_heads), static_cast<unsigned>(a.num_batches));
  AttentionMmaKernel<HD><<<grid, kMmaThreads, smem, stream>>>(a, out, so);
  return cudaGetLastError();
}

bool Aligned(const void* p, uintptr_t bytes) { return reinterpret_cast<uintptr_t>(p) % bytes == 0; }

}  // namespace

bool AttentionMmaSupports(const AttentionArgs& a, const void* out, int64_t so) {
  return a.head_dim > 0 && a.head_dim <= kMaxMmaHeadDim && a.head_dim % 8 == 0 &&
         a.num_kv_heads > 0 && a.num_heads % a.num_kv_heads == 0 && a.sq % 8 == 0 &&
         a.sk % 8 == 0 && a.sv % 8 == 0 && so % 2 == 0 && Aligned(a.q, 16) && Aligned(a.k, 16) &&
         Aligned(a.v, 16) && Aligned(out, 4) && (!a.causal || a.q_pos != nullptr) &&
         a.num_batches >= 1 && a.num_batches <= 65535 && a.batch_stride_q % 8 == 0 &&
         a.batch_stride_k % 8 == 0 && a.batch_stride_v % 8 == 0 && a.batch_stride_out % 2 == 0;
}

cudaError_t AttentionMma(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream) {
  if (!AttentionMmaSupports(a, out, so)) return cudaErrorInvalidValue;
  if (a.num_q == 0) return cudaSuccess;
  auto* o = static_cast<bf16*>(out);
  if (a.head_dim <= 32) return LaunchMma<32>(a, o, so, stream);
  if (a.head_dim <= 64) return LaunchMma<64>(a, o, so, stream);
  if (a.head_dim <= 80) return LaunchMma<80>(a, o, so, stream);
  return LaunchMma<128>(a, o, so, stream);
}

}  // namespace vla::cuda
