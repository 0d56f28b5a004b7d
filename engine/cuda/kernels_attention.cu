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

// Session b's new row (grid: sessions): with rope_theta > 0 its q and k heads are first rotated
// in place (rotate-half RoPE at the position, the same f32 formula as the Rope kernel), then the
// K/V row is written at the position of the session's caches.
__global__ void DecodeWriteKernel(bf16* q, int64_t sq, bf16* k_new, int64_t sk_new,
                                  const bf16* v_new, int64_t sv_new,
                                  const DecodeSlot* __restrict__ slots, int num_heads,
                                  int num_kv_heads, int hd, float rope_theta) {
  const DecodeSlot s = slots[blockIdx.x];
  bf16* qr = q + blockIdx.x * sq;
  bf16* kn = k_new + blockIdx.x * sk_new;
  const bf16* vn = v_new + blockIdx.x * sv_new;
  if (rope_theta > 0.f) {
    const int half = hd / 2;
    for (int i = threadIdx.x; i < (num_heads + num_kv_heads) * half; i += blockDim.x) {
      const int head = i / half, j = i % half;
      bf16* x = head < num_heads ? qr + head * hd : kn + (head - num_heads) * hd;
      const float inv_freq = 1.0f / powf(rope_theta, static_cast<float>(2 * j) / hd);
      const float f = static_cast<float>(s.position) * inv_freq;
      const float c = cosf(f), sn = sinf(f);
      const float a = __bfloat162float(x[j]), b = __bfloat162float(x[j + half]);
      x[j] = __float2bfloat16_rn(a * c - b * sn);
      x[j + half] = __float2bfloat16_rn(b * c + a * sn);
    }
    __syncthreads();  // the rotated k row is read below by other threads
  }
  bf16* kd = static_cast<bf16*>(s.k) + s.position * s.sk;
  bf16* vd = static_cast<bf16*>(s.v) + s.position * s.sv;
  const int64_t cols = int64_t{num_kv_heads} * hd;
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

// ---- Key-split decode attention (flash-decoding) ----
//
// Grid (rows, heads, splits): block z of (row b, head h) takes keys [z·c, (z+1)·c) of the row's [0,
// position] with c = ⌈(position+1) / splits⌉, so one session's 32 heads still fill the GPU. The
// block walks its keys in tiles of kSplitThreads, one key per thread for the score (the thread
// reads the key's whole head row; the block's tile stays in L1), an online softmax over tiles, and
// P·V with each thread owning two adjacent dims of one key group (coalesced V rows). One split
// writes the output directly; several write (m, l, acc[hd]) partials that DecodeCombineKernel
// merges.
constexpr int kSplitThreads = 128;
constexpr int kSplitWarps = kSplitThreads / 32;

__device__ inline float WarpMax(float v) {
  for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

// Block-wide max / sum of one value per thread (`red` holds kSplitWarps floats; every thread gets
// the result; contains the __syncthreads it needs, so all threads must call it).
__device__ inline float BlockMax(float v, float* red) {
  v = WarpMax(v);
  if (threadIdx.x % 32 == 0) red[threadIdx.x / 32] = v;
  __syncthreads();
  float r = red[0];
  for (int w = 1; w < kSplitWarps; ++w) r = fmaxf(r, red[w]);
  __syncthreads();
  return r;
}
__device__ inline float BlockSum(float v, float* red) {
  v = WarpSum(v);
  if (threadIdx.x % 32 == 0) red[threadIdx.x / 32] = v;
  __syncthreads();
  float r = 0.f;
  for (int w = 0; w < kSplitWarps; ++w) r += red[w];
  __syncthreads();
  return r;
}

// q·k of one key row (hd elements) against the scaled query in shared memory; kVec: 16-byte loads
// (row 16-byte aligned, hd % 8 == 0).
template <bool kVec>
__device__ inline float KeyDot(const bf16* kj, const float* qs, int hd) {
  float dot = 0.f;
  if constexpr (kVec) {
    for (int d = 0; d < hd; d += 8) {
      const uint4 raw = *reinterpret_cast<const uint4*>(kj + d);
      const __nv_bfloat162* pr = reinterpret_cast<const __nv_bfloat162*>(&raw);
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const float2 f = __bfloat1622float2(pr[e]);
        dot += qs[d + 2 * e] * f.x + qs[d + 2 * e + 1] * f.y;
      }
    }
  } else {
    for (int d = 0; d < hd; ++d) dot += qs[d] * __bfloat162float(kj[d]);
  }
  return dot;
}

template <bool kVec>
__device__ void DecodeSplitBody(const bf16* q, const bf16* k, int64_t sk, const bf16* v, int64_t sv,
                                int64_t k0, int64_t k1, const uint8_t* vis, int hd, float scale,
                                float* m_out, float* l_out, float* acc_out) {
  __shared__ float qs[kMaxHeadDim];
  __shared__ float ps[kSplitThreads];
  __shared__ float red[kSplitWarps];
  __shared__ float accs[2 * kSplitThreads];
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) qs[d] = __bfloat162float(q[d]) * scale;
  const int pairs = hd / 2;
  const int groups = kSplitThreads / pairs;  // >= 1 (hd <= 256)
  const int pair = threadIdx.x % pairs, group = threadIdx.x / pairs;
  const bool pv_thread = group < groups;
  float acc0 = 0.f, acc1 = 0.f, m = -INFINITY, l = 0.f;
  __syncthreads();
  for (int64_t t0 = k0; t0 < k1; t0 += kSplitThreads) {
    const int64_t j = t0 + threadIdx.x;
    float sc = -INFINITY;
    if (j < k1 && (vis == nullptr || vis[j] != 0)) sc = KeyDot<kVec>(k + j * sk, qs, hd);
    const float m_new = fmaxf(m, BlockMax(sc, red));
    const float p = sc == -INFINITY ? 0.f : __expf(sc - m_new);
    ps[threadIdx.x] = p;
    const float corr = m == -INFINITY ? 0.f : __expf(m - m_new);  // acc, l are 0 while m is −∞
    l = l * corr + BlockSum(p, red);  // its __syncthreads also publishes ps
    acc0 *= corr;
    acc1 *= corr;
    m = m_new;
    if (pv_thread && m != -INFINITY) {
      const int64_t n = (k1 - t0) < kSplitThreads ? (k1 - t0) : kSplitThreads;
      for (int64_t jj = group; jj < n; jj += groups) {
        const float pj = ps[jj];
        if (pj == 0.f) continue;
        const bf16* vj = v + (t0 + jj) * sv + 2 * pair;
        float2 f;
        if constexpr (kVec) {
          f = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(vj));
        } else {
          f = make_float2(__bfloat162float(vj[0]), __bfloat162float(vj[1]));
        }
        acc0 += pj * f.x;
        acc1 += pj * f.y;
      }
    }
    __syncthreads();  // ps is rewritten by the next tile
  }
  if (pv_thread) {
    accs[group * hd + 2 * pair] = acc0;
    accs[group * hd + 2 * pair + 1] = acc1;
  }
  __syncthreads();
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) {
    float s = 0.f;
    for (int g = 0; g < groups; ++g) s += accs[g * hd + d];
    acc_out[d] = s;
  }
  *m_out = m;
  *l_out = l;
}

// Row b, head h, split z (grid: rows x heads x splits).
__global__ void __launch_bounds__(kSplitThreads)
    DecodeSplitKernel(const bf16* q, int64_t sq, const DecodeSlot* __restrict__ slots,
                      int num_heads, int num_kv_heads, int hd, float scale, int splits, bf16* out,
                      int64_t so, float* partials) {
  const DecodeSlot s = slots[blockIdx.x];
  const int h = blockIdx.y, z = blockIdx.z;
  const int kvh = h / (num_heads / num_kv_heads);
  const int64_t nk = int64_t{s.position} + 1;
  const int64_t chunk = (nk + splits - 1) / splits;
  const int64_t k0 = z * chunk < nk ? z * chunk : nk;
  const int64_t k1 = k0 + chunk < nk ? k0 + chunk : nk;
  const bf16* k = static_cast<const bf16*>(s.k) + kvh * hd;
  const bf16* v = static_cast<const bf16*>(s.v) + kvh * hd;
  const bf16* qr = q + blockIdx.x * sq + h * hd;
  // 16-byte loads where every key / value row of this head is 16-byte aligned.
  const bool vec = hd % 8 == 0 && (reinterpret_cast<uintptr_t>(k) % 16) == 0 &&
                   (reinterpret_cast<uintptr_t>(v) % 16) == 0 && (s.sk * 2) % 16 == 0 &&
                   (s.sv * 2) % 16 == 0;
  __shared__ float m, l;
  __shared__ float acc[kMaxHeadDim];
  float mm = 0.f, ll = 0.f;
  if (vec) {
    DecodeSplitBody<true>(qr, k, s.sk, v, s.sv, k0, k1, s.key_visible, hd, scale, &mm, &ll, acc);
  } else {
    DecodeSplitBody<false>(qr, k, s.sk, v, s.sv, k0, k1, s.key_visible, hd, scale, &mm, &ll, acc);
  }
  if (threadIdx.x == 0) {
    m = mm;
    l = ll;
  }
  __syncthreads();
  if (splits == 1) {
    const float inv = l > 0.f ? 1.f / l : 0.f;  // no visible key: zeros, as on the CPU
    bf16* o = out + blockIdx.x * so + h * hd;
    for (int d = threadIdx.x; d < hd; d += kSplitThreads) o[d] = __float2bfloat16_rn(acc[d] * inv);
    return;
  }
  float* part = partials + ((int64_t{blockIdx.x} * num_heads + h) * splits + z) * (hd + 2);
  if (threadIdx.x == 0) {
    part[0] = m;
    part[1] = l;
  }
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) part[2 + d] = acc[d];
}

// Merges the splits' partials of row b, head h (grid: rows x heads).
__global__ void __launch_bounds__(kSplitThreads)
    DecodeCombineKernel(const float* __restrict__ partials, int num_heads, int hd, int splits,
                        bf16* out, int64_t so) {
  const float* part = partials + (int64_t{blockIdx.x} * num_heads + blockIdx.y) * splits * (hd + 2);
  float gm = -INFINITY;
  for (int z = 0; z < splits; ++z) {
    if (part[z * (hd + 2) + 1] > 0.f) gm = fmaxf(gm, part[z * (hd + 2)]);
  }
  float f[kMaxDecodeSplits];
  float gl = 0.f;
  for (int z = 0; z < splits; ++z) {
    const float lz = part[z * (hd + 2) + 1];
    f[z] = lz > 0.f ? __expf(part[z * (hd + 2)] - gm) : 0.f;
    gl += lz * f[z];
  }
  const float inv = gl > 0.f ? 1.f / gl : 0.f;
  bf16* o = out + blockIdx.x * so + blockIdx.y * hd;
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) {
    float s = 0.f;
    for (int z = 0; z < splits; ++z) s += f[z] == 0.f ? 0.f : part[z * (hd + 2) + 2 + d] * f[z];
    o[d] = __float2bfloat16_rn(s * inv);
  }
}

// ---- Tiled attention (prefill, towers) ----
//
// One block per (tile of kTileQ query rows, head): the block streams the keys in tiles of kTileK
// rows through shared memory (K, V as bf16; the queries' rows as f32, pre-scaled), so each key row
// is read once per query tile instead of once per query. Per key tile: scores S[kTileQ][kTileK]
// (each thread one key column for kTileQ / 2 rows; K rows padded by one bf16 pair so a warp's 32
// key columns hit 32 banks), an online softmax per row (one warp per row, rows' running max / sum /
// rescale factor in shared memory), then O += P·V with each thread owning up to kMaxItems (row, dim
// pair) accumulators. Causal blocks stop at the tile's largest position. f32 throughout; bf16 on
// load and store, as the per-row kernel.
constexpr int kTileQ = 16, kTileK = 64, kTileThreads = 128;
constexpr int kTileWarps = kTileThreads / 32;
constexpr int kMaxItems = kTileQ * (kMaxHeadDim / 2) / kTileThreads;  // 16

// Dynamic shared memory of the tiled kernel for head_dim `hd` (even), in bytes.
size_t TiledSmemBytes(int hd) {
  const size_t kpad = static_cast<size_t>(hd + 2);
  return sizeof(float) * kTileQ * hd         // q
         + 2 * sizeof(bf16) * kTileK * kpad  // k, v
         + sizeof(float) * kTileQ * kTileK   // s / p
         + sizeof(float) * 3 * kTileQ;       // m, l, corr
}

__global__ void __launch_bounds__(kTileThreads)
    AttentionTiledKernel(AttentionArgs a, bf16* out, int64_t so) {
  extern __shared__ __align__(16) unsigned char smem[];
  const int hd = a.head_dim, kpad = hd + 2, pairs = hd / 2;
  float* qs = reinterpret_cast<float*>(smem);                // [kTileQ][hd]
  bf16* ks = reinterpret_cast<bf16*>(qs + kTileQ * hd);      // [kTileK][kpad]
  bf16* vs = ks + kTileK * kpad;                             // [kTileK][kpad]
  float* ss = reinterpret_cast<float*>(vs + kTileK * kpad);  // [kTileQ][kTileK]
  float* row_m = ss + kTileQ * kTileK;
  float* row_l = row_m + kTileQ;
  float* row_c = row_l + kTileQ;
  const int64_t q0 = int64_t{blockIdx.x} * kTileQ;
  const int h = blockIdx.y;
  const int kvh = h / (a.num_heads / a.num_kv_heads);
  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  const int nq = static_cast<int>(a.num_q - q0 < kTileQ ? a.num_q - q0 : kTileQ);

  // The tile's queries (scaled), rows past num_q zero; the rows' softmax state.
  const bf16* qg = static_cast<const bf16*>(a.q) + h * hd;
  for (int i = tid; i < kTileQ * hd; i += kTileThreads) {
    const int r = i / hd, d = i % hd;
    qs[i] = r < nq ? __bfloat162float(qg[(q0 + r) * a.sq + d]) * a.scale : 0.f;
  }
  int64_t key_end = a.num_k;  // keys past every row's position are hidden from all rows
  if (a.causal) {
    int64_t last = -1;
    for (int r = 0; r < nq; ++r) last = a.q_pos[q0 + r] > last ? a.q_pos[q0 + r] : last;
    key_end = last + 1 < a.num_k ? last + 1 : a.num_k;
  }
  if (tid < kTileQ) {
    row_m[tid] = -INFINITY;
    row_l[tid] = 0.f;
  }
  int32_t my_pos[kTileQ / 2];  // positions of this thread's score rows (r0, r0 + 2, ...)
  const int col = tid % kTileK, r0 = tid / kTileK;
#pragma unroll
  for (int i = 0; i < kTileQ / 2; ++i) {
    const int r = r0 + 2 * i;
    my_pos[i] = r < nq ? (a.causal ? a.q_pos[q0 + r] : INT32_MAX) : -1;
  }
  float acc[2 * kMaxItems];
#pragma unroll
  for (int i = 0; i < 2 * kMaxItems; ++i) acc[i] = 0.f;
  const int items = kTileQ * pairs;

  const bf16* kg = static_cast<const bf16*>(a.k) + kvh * hd;
  const bf16* vg = static_cast<const bf16*>(a.v) + kvh * hd;
  for (int64_t k0 = 0; k0 < key_end; k0 += kTileK) {
    const int nk = static_cast<int>(key_end - k0 < kTileK ? key_end - k0 : kTileK);
    __syncthreads();  // the previous tile's k, v, p are no longer read
    // Masked keys' rows may hold NaN (never written): they load as zeros, as do rows past nk.
    for (int i = tid; i < kTileK * pairs; i += kTileThreads) {
      const int r = i / pairs, d = 2 * (i % pairs);
      __nv_bfloat162 kv = __float2bfloat162_rn(0.f), vv = kv;
      if (r < nk && (a.key_visible == nullptr || a.key_visible[k0 + r] != 0)) {
        kv = *reinterpret_cast<const __nv_bfloat162*>(kg + (k0 + r) * a.sk + d);
        vv = *reinterpret_cast<const __nv_bfloat162*>(vg + (k0 + r) * a.sv + d);
      }
      *reinterpret_cast<__nv_bfloat162*>(ks + r * kpad + d) = kv;
      *reinterpret_cast<__nv_bfloat162*>(vs + r * kpad + d) = vv;
    }
    __syncthreads();

    // Scores: key column `col` for rows r0, r0 + 2, ...
    {
      float sc[kTileQ / 2];
#pragma unroll
      for (int i = 0; i < kTileQ / 2; ++i) sc[i] = 0.f;
      const __nv_bfloat162* kr = reinterpret_cast<const __nv_bfloat162*>(ks + col * kpad);
      for (int e = 0; e < pairs; ++e) {
        const float2 kf = __bfloat1622float2(kr[e]);
#pragma unroll
        for (int i = 0; i < kTileQ / 2; ++i) {
          const float2 qf = *reinterpret_cast<const float2*>(qs + (r0 + 2 * i) * hd + 2 * e);
          sc[i] += qf.x * kf.x + qf.y * kf.y;
        }
      }
      const int64_t j = k0 + col;
      const bool key_ok = col < nk && (a.key_visible == nullptr || a.key_visible[j] != 0);
#pragma unroll
      for (int i = 0; i < kTileQ / 2; ++i) {
        const bool ok = key_ok && my_pos[i] >= 0 && j <= my_pos[i];
        ss[(r0 + 2 * i) * kTileK + col] = ok ? sc[i] : -INFINITY;
      }
    }
    __syncthreads();

    // Online softmax, one warp per row (rows warp, warp + kTileWarps, ...).
    for (int r = warp; r < kTileQ; r += kTileWarps) {
      float* sr = ss + r * kTileK;
      float mx = -INFINITY;
      for (int c = lane; c < kTileK; c += 32) mx = fmaxf(mx, sr[c]);
      mx = WarpMax(mx);
      const float m_old = row_m[r], m_new = fmaxf(m_old, mx);
      float sum = 0.f;
      for (int c = lane; c < kTileK; c += 32) {
        const float p = sr[c] == -INFINITY ? 0.f : __expf(sr[c] - m_new);
        sr[c] = p;
        sum += p;
      }
      sum = WarpSum(sum);
      if (lane == 0) {
        const float corr = m_old == -INFINITY ? 0.f : __expf(m_old - m_new);
        row_c[r] = corr;
        row_l[r] = row_l[r] * corr + sum;
        row_m[r] = m_new;
      }
    }
    __syncthreads();

    // O += P·V.
#pragma unroll
    for (int i = 0; i < kMaxItems; ++i) {
      const int item = tid + i * kTileThreads;
      if (item < items) {
        const int r = item / pairs, d = 2 * (item % pairs);
        const float corr = row_c[r];
        float o0 = acc[2 * i] * corr, o1 = acc[2 * i + 1] * corr;
        const float* pr = ss + r * kTileK;
        for (int c = 0; c < nk; ++c) {
          const float pc = pr[c];
          const float2 vf =
              __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(vs + c * kpad + d));
          o0 += pc * vf.x;
          o1 += pc * vf.y;
        }
        acc[2 * i] = o0;
        acc[2 * i + 1] = o1;
      }
    }
  }
  __syncthreads();
#pragma unroll
  for (int i = 0; i < kMaxItems; ++i) {
    const int item = tid + i * kTileThreads;
    if (item < items) {
      const int r = item / pairs, d = 2 * (item % pairs);
      if (r < nq) {
        const float l = row_l[r];
        const float inv = l > 0.f ? 1.f / l : 0.f;  // no visible key: zeros, as on the CPU
        *reinterpret_cast<__nv_bfloat162*>(out + (q0 + r) * so + h * hd + d) =
            __floats2bfloat162_rn(acc[2 * i] * inv, acc[2 * i + 1] * inv);
      }
    }
  }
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

bool AttentionTiledSupports(const AttentionArgs& a, const void* out, int64_t so) {
  const auto aligned4 = [](const void* p) { return reinterpret_cast<uintptr_t>(p) % 4 == 0; };
  return Valid(a) && a.head_dim % 2 == 0 && a.sq % 2 == 0 && a.sk % 2 == 0 && a.sv % 2 == 0 &&
         so % 2 == 0 && aligned4(a.q) && aligned4(a.k) && aligned4(a.v) && aligned4(out) &&
         TiledSmemBytes(a.head_dim) <= 200 * 1024;
}

cudaError_t AttentionTiled(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream) {
  if (!AttentionTiledSupports(a, out, so)) return cudaErrorInvalidValue;
  if (a.num_q > 0) {
    const size_t smem = TiledSmemBytes(a.head_dim);
    if (smem > 48 * 1024) {
      cudaError_t e =
          cudaFuncSetAttribute(AttentionTiledKernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                               static_cast<int>(smem));
      if (e != cudaSuccess) return e;
    }
    const dim3 grid(static_cast<unsigned>((a.num_q + kTileQ - 1) / kTileQ),
                    static_cast<unsigned>(a.num_heads));
    AttentionTiledKernel<<<grid, kTileThreads, smem, stream>>>(a, static_cast<bf16*>(out), so);
  }
  return cudaGetLastError();
}

cudaError_t DecodeAttention(void* q, int64_t sq, void* k_new, int64_t sk_new, const void* v_new,
                            int64_t sv_new, const DecodeSlot* slots, int num_sessions,
                            int num_heads, int num_kv_heads, int head_dim, float scale,
                            float rope_theta, void* out, int64_t so, cudaStream_t stream) {
  if (head_dim <= 0 || head_dim > kMaxHeadDim || num_kv_heads <= 0 ||
      num_heads % num_kv_heads != 0 || (num_sessions > 0 && slots == nullptr)) {
    return cudaErrorInvalidValue;
  }
  if (num_sessions > 0) {
    const unsigned b = static_cast<unsigned>(num_sessions);
    DecodeWriteKernel<<<b, 256, 0, stream>>>(static_cast<bf16*>(q), sq, static_cast<bf16*>(k_new),
                                             sk_new, static_cast<const bf16*>(v_new), sv_new, slots,
                                             num_heads, num_kv_heads, head_dim, rope_theta);
    DecodeAttentionKernel<<<dim3(b, static_cast<unsigned>(num_heads)), kWarps * 32, 0, stream>>>(
        static_cast<const bf16*>(q), sq, slots, num_heads, num_kv_heads, head_dim, scale,
        static_cast<bf16*>(out), so);
  }
  return cudaGetLastError();
}

int DecodeAttentionSplits(int rows, int num_heads, int sm_count) {
  const int64_t blocks = int64_t{rows} * num_heads;
  if (blocks <= 0) return 1;
  const int64_t want = (2 * int64_t{sm_count} + blocks - 1) / blocks;
  return static_cast<int>(want < 1 ? 1 : (want > kMaxDecodeSplits ? kMaxDecodeSplits : want));
}

int64_t DecodeAttentionPartialFloats(int rows, int num_heads, int head_dim, int splits) {
  return splits <= 1 ? 0 : int64_t{rows} * num_heads * splits * (head_dim + 2);
}

cudaError_t DecodeAttentionSplit(void* q, int64_t sq, void* k_new, int64_t sk_new,
                                 const void* v_new, int64_t sv_new, const DecodeSlot* slots,
                                 int num_sessions, int num_heads, int num_kv_heads, int head_dim,
                                 float scale, float rope_theta, int splits, float* partials,
                                 void* out, int64_t so, cudaStream_t stream) {
  if (head_dim <= 0 || head_dim > kMaxHeadDim || head_dim % 2 != 0 || num_kv_heads <= 0 ||
      num_heads % num_kv_heads != 0 || (num_sessions > 0 && slots == nullptr) || splits < 1 ||
      splits > kMaxDecodeSplits || (splits > 1 && partials == nullptr)) {
    return cudaErrorInvalidValue;
  }
  if (num_sessions > 0) {
    const unsigned b = static_cast<unsigned>(num_sessions);
    DecodeWriteKernel<<<b, 256, 0, stream>>>(static_cast<bf16*>(q), sq, static_cast<bf16*>(k_new),
                                             sk_new, static_cast<const bf16*>(v_new), sv_new, slots,
                                             num_heads, num_kv_heads, head_dim, rope_theta);
    const dim3 grid(b, static_cast<unsigned>(num_heads), static_cast<unsigned>(splits));
    DecodeSplitKernel<<<grid, kSplitThreads, 0, stream>>>(
        static_cast<const bf16*>(q), sq, slots, num_heads, num_kv_heads, head_dim, scale, splits,
        static_cast<bf16*>(out), so, partials);
    if (splits > 1) {
      DecodeCombineKernel<<<dim3(b, static_cast<unsigned>(num_heads)), kSplitThreads, 0, stream>>>(
          partials, num_heads, head_dim, splits, static_cast<bf16*>(out), so);
    }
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
