// Attention of the CUDA backend (contracts: kernels.h).
//
// One block of kWarps warps per (query row, head). The keys of the row are split over the warps
// (key j goes to warp j % kWarps), so a single decode query still keeps kWarps warps busy per
// head; each warp runs an online softmax over its keys with the head dimension spread over the
// lanes (element d on lane d % 32), and the warps' partial (max, sum, accumulator) are merged
// through shared memory at the end. f32 throughout; bf16 only on load and store.
#include <cuda_bf16.h>

#include <algorithm>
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

// The unnormalised softmax attention of one (query row, head) over keys [k0, k1) of k/v (rows
// sk/sv apart, already offset to the head's columns), keys with vis[j] == 0 skipped (vis may be
// null). Called by the whole block of kBlockWarps warps: key j goes to warp (j - k0) %
// kBlockWarps, which runs an online softmax over its keys with the head dimension on the lanes
// (element d on lane d % 32: a key row is read in coalesced 64-byte pieces), kKeysAtOnce keys at a
// time (their K and V rows loaded together, so a warp waits for memory once per group rather than
// twice per key); the warps' (max, sum, accumulator) are merged through shared memory. Every thread
// returns the block's max m and sum l (l == 0: no visible key); acc[d] = Σ_j exp(s_j - m) v_j[d] is
// written for d < hd (acc may be shared memory: visible after the caller's __syncthreads).
template <int kBlockWarps>
__device__ void WarpsAttend(const bf16* q, const bf16* k, int64_t sk, const bf16* v, int64_t sv,
                            int64_t k0, int64_t k1, const uint8_t* vis, int hd, float scale,
                            float* m_out, float* l_out, float* acc_out) {
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  float qr[kPerLane], acc[kPerLane];
#pragma unroll
  for (int e = 0; e < kPerLane; ++e) {
    const int d = lane + 32 * e;
    qr[e] = d < hd ? __bfloat162float(q[d]) * scale : 0.f;
    acc[e] = 0.f;
  }
  float m = -FLT_MAX, l = 0.f;
  constexpr int kKeysAtOnce = 4;
  for (int64_t j0 = k0 + warp; j0 < k1; j0 += kBlockWarps * kKeysAtOnce) {
    bf16 kv[kKeysAtOnce][kPerLane], vv[kKeysAtOnce][kPerLane];
    bool ok[kKeysAtOnce];
#pragma unroll
    for (int u = 0; u < kKeysAtOnce; ++u) {
      const int64_t j = j0 + int64_t{u} * kBlockWarps;
      ok[u] = j < k1 && (vis == nullptr || vis[j] != 0);
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) {
        const int d = lane + 32 * e;
        const bool load = ok[u] && d < hd;
        kv[u][e] = load ? k[j * sk + d] : __float2bfloat16(0.f);
        vv[u][e] = load ? v[j * sv + d] : __float2bfloat16(0.f);
      }
    }
    float s[kKeysAtOnce];
    float m_new = m;
#pragma unroll
    for (int u = 0; u < kKeysAtOnce; ++u) {
      float dot = 0.f;
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) dot += qr[e] * __bfloat162float(kv[u][e]);
      s[u] = WarpSum(dot);
      if (ok[u]) m_new = fmaxf(m_new, s[u]);
    }
    if (m_new == -FLT_MAX) continue;  // no visible key in this group
    const float corr = __expf(m - m_new);
    l *= corr;
#pragma unroll
    for (int e = 0; e < kPerLane; ++e) acc[e] *= corr;
#pragma unroll
    for (int u = 0; u < kKeysAtOnce; ++u) {
      const float p = ok[u] ? __expf(s[u] - m_new) : 0.f;
      l += p;
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) acc[e] += p * __bfloat162float(vv[u][e]);
    }
    m = m_new;
  }

  __shared__ float sm[kBlockWarps], sl[kBlockWarps];
  __shared__ float sacc[kBlockWarps][kMaxHeadDim];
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
  for (int w = 0; w < kBlockWarps; ++w) {
    if (sl[w] > 0.f) gm = fmaxf(gm, sm[w]);
  }
  float gl = 0.f, f[kBlockWarps];
  for (int w = 0; w < kBlockWarps; ++w) {
    f[w] = sl[w] > 0.f ? __expf(sm[w] - gm) : 0.f;
    gl += sl[w] * f[w];
  }
  for (int d = threadIdx.x; d < hd; d += kBlockWarps * 32) {
    float sum = 0.f;
    for (int w = 0; w < kBlockWarps; ++w) sum += sacc[w][d] * f[w];
    acc_out[d] = sum;
  }
  *m_out = gm;
  *l_out = gl;
}

// One (query row, head) of softmax attention over keys [0, nk): WarpsAttend, normalised, to o.
__device__ void AttendRow(const bf16* q, const bf16* k, int64_t sk, const bf16* v, int64_t sv,
                          int64_t nk, const uint8_t* vis, int hd, float scale, bf16* o) {
  __shared__ float acc[kMaxHeadDim];
  float m, l;
  WarpsAttend<kWarps>(q, k, sk, v, sv, 0, nk, vis, hd, scale, &m, &l, acc);
  __syncthreads();
  const float inv = l > 0.f ? 1.f / l : 0.f;  // no visible key: zeros, as on the CPU
  for (int d = threadIdx.x; d < hd; d += kWarps * 32) o[d] = __float2bfloat16_rn(acc[d] * inv);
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

// Session b's new row, one block per (row b, head) of the q heads and then the kv heads, one
// thread per rotated pair (j, j + hd/2): with rope_theta > 0 the head is rotated in place
// (rotate-half RoPE at the row's position, the same f32 formula as the Rope kernel); a kv head's
// block then writes its k (rotated) and v columns into the row at the position of the session's
// caches. Every value a block writes it computed itself, so the blocks need no ordering.
__global__ void DecodeWriteKernel(bf16* q, int64_t sq, bf16* k_new, int64_t sk_new,
                                  const bf16* v_new, int64_t sv_new,
                                  const DecodeSlot* __restrict__ slots, int num_heads, int hd,
                                  float rope_theta) {
  const DecodeSlot s = slots[blockIdx.x];
  const int head = blockIdx.y;
  const bool is_q = head < num_heads;
  const int kvh = head - num_heads;
  bf16* x = is_q ? q + blockIdx.x * sq + head * hd : k_new + blockIdx.x * sk_new + kvh * hd;
  const int half = hd / 2;
  bf16* kd = nullptr;
  bf16* vd = nullptr;
  const bf16* vn = nullptr;
  if (!is_q) {
    kd = static_cast<bf16*>(s.k) + s.position * s.sk + kvh * hd;
    vd = static_cast<bf16*>(s.v) + s.position * s.sv + kvh * hd;
    vn = v_new + blockIdx.x * sv_new + kvh * hd;
  }
  for (int j = threadIdx.x; j < half; j += blockDim.x) {
    bf16 lo = x[j], hi = x[j + half];
    if (rope_theta > 0.f) {
      const float inv_freq = 1.0f / powf(rope_theta, static_cast<float>(2 * j) / hd);
      float sn, c;
      sincosf(static_cast<float>(s.position) * inv_freq, &sn, &c);
      const float a = __bfloat162float(lo), b = __bfloat162float(hi);
      lo = __float2bfloat16_rn(a * c - b * sn);
      hi = __float2bfloat16_rn(b * c + a * sn);
      x[j] = lo;
      x[j + half] = hi;
    }
    if (!is_q) {
      kd[j] = lo;
      kd[j + half] = hi;
      vd[j] = vn[j];
      vd[j + half] = vn[j + half];
    }
  }
  if (!is_q && hd % 2 == 1 && threadIdx.x == 0) {  // an odd head's last element: never rotated
    kd[hd - 1] = x[hd - 1];
    vd[hd - 1] = vn[hd - 1];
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
// block's warps share its keys (WarpsAttend: one key per warp at a time, the head dimension on the
// lanes). One split writes the output directly; several write (m, l, acc[hd]) partials, and the
// split that finishes last for its (row, head) — an atomic count per (row, head), reset by that
// split — merges them and writes the output: no second kernel.
constexpr int kSplitThreads = 128;
constexpr int kSplitWarps = kSplitThreads / 32;

__device__ inline float WarpMax(float v) {
  for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

// Merges the `splits` partials (m, l, acc[hd]) of one (row, head) into its output row o; read
// through L2 (__ldcg): other blocks wrote them during this kernel.
__device__ void MergeSplits(const float* part, int hd, int splits, bf16* o) {
  float gm = -INFINITY;
  for (int z = 0; z < splits; ++z) {
    if (__ldcg(part + z * (hd + 2) + 1) > 0.f) gm = fmaxf(gm, __ldcg(part + z * (hd + 2)));
  }
  float f[kMaxDecodeSplits];
  float gl = 0.f;
  for (int z = 0; z < splits; ++z) {
    const float lz = __ldcg(part + z * (hd + 2) + 1);
    f[z] = lz > 0.f ? __expf(__ldcg(part + z * (hd + 2)) - gm) : 0.f;
    gl += lz * f[z];
  }
  const float inv = gl > 0.f ? 1.f / gl : 0.f;  // no visible key: zeros, as on the CPU
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) {
    float sum = 0.f;
    for (int z = 0; z < splits; ++z) {
      if (f[z] != 0.f) sum += __ldcg(part + z * (hd + 2) + 2 + d) * f[z];
    }
    o[d] = __float2bfloat16_rn(sum * inv);
  }
}

// Row b, head h, split z (grid: rows x heads x splits).
__global__ void __launch_bounds__(kSplitThreads)
    DecodeSplitKernel(const bf16* q, int64_t sq, const DecodeSlot* __restrict__ slots,
                      int num_heads, int num_kv_heads, int hd, float scale, int splits, bf16* out,
                      int64_t so, float* partials, unsigned* counts) {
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
  __shared__ float acc[kMaxHeadDim];
  float m, l;
  WarpsAttend<kSplitWarps>(qr, k, s.sk, v, s.sv, k0, k1, s.key_visible, hd, scale, &m, &l, acc);
  __syncthreads();
  if (splits == 1) {
    const float inv = l > 0.f ? 1.f / l : 0.f;  // no visible key: zeros, as on the CPU
    bf16* o = out + blockIdx.x * so + h * hd;
    for (int d = threadIdx.x; d < hd; d += kSplitThreads) o[d] = __float2bfloat16_rn(acc[d] * inv);
    return;
  }
  const int64_t slot = int64_t{blockIdx.x} * num_heads + h;
  float* part = partials + (slot * splits + z) * (hd + 2);
  if (threadIdx.x == 0) {
    part[0] = m;
    part[1] = l;
  }
  for (int d = threadIdx.x; d < hd; d += kSplitThreads) part[2 + d] = acc[d];
  // Publish this split's partial, then count it; the split that makes the count `splits` merges.
  __threadfence();
  __syncthreads();
  __shared__ bool merges;
  unsigned* done = counts + slot;
  if (threadIdx.x == 0) merges = atomicAdd(done, 1u) == static_cast<unsigned>(splits - 1);
  __syncthreads();
  if (!merges) return;
  __threadfence();
  MergeSplits(partials + slot * splits * (hd + 2), hd, splits, out + blockIdx.x * so + h * hd);
  if (threadIdx.x == 0) *done = 0;  // ready for the next launch (a graph replays this one)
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
  // kKeysAtOnce keys per warp at a time, their K rows loaded together (one wait for memory per
  // group, not per key).
  constexpr int kKeysAtOnce = 8;
  for (int64_t j0 = warp; j0 < a.num_k; j0 += kWarps * kKeysAtOnce) {
    bf16 kv[kKeysAtOnce][kPerLane];
    bool ok[kKeysAtOnce];
#pragma unroll
    for (int u = 0; u < kKeysAtOnce; ++u) {
      const int64_t j = j0 + int64_t{u} * kWarps;
      ok[u] = j < nk && (a.key_visible == nullptr || a.key_visible[j] != 0);
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) {
        const int d = lane + 32 * e;
        kv[u][e] = ok[u] && d < hd ? k[j * a.sk + d] : __float2bfloat16(0.f);
      }
    }
#pragma unroll
    for (int u = 0; u < kKeysAtOnce; ++u) {
      const int64_t j = j0 + int64_t{u} * kWarps;
      float dot = 0.f;
#pragma unroll
      for (int e = 0; e < kPerLane; ++e) dot += qr[e] * __bfloat162float(kv[u][e]);
      const float s = ok[u] ? WarpSum(dot) : -INFINITY;
      m = fmaxf(m, s);
      if (lane == 0 && j < a.num_k) score[j] = s;
    }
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
         a.num_heads % a.num_kv_heads == 0 && a.num_batches == 1;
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

namespace {

void LaunchDecodeWrite(void* q, int64_t sq, void* k_new, int64_t sk_new, const void* v_new,
                       int64_t sv_new, const DecodeSlot* slots, int num_sessions, int num_heads,
                       int num_kv_heads, int head_dim, float rope_theta, cudaStream_t stream) {
  const dim3 grid(static_cast<unsigned>(num_sessions),
                  static_cast<unsigned>(num_heads + num_kv_heads));
  const int threads = std::min(128, std::max(32, head_dim / 2));
  DecodeWriteKernel<<<grid, threads, 0, stream>>>(
      static_cast<bf16*>(q), sq, static_cast<bf16*>(k_new), sk_new, static_cast<const bf16*>(v_new),
      sv_new, slots, num_heads, head_dim, rope_theta);
}

}  // namespace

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
    LaunchDecodeWrite(q, sq, k_new, sk_new, v_new, sv_new, slots, num_sessions, num_heads,
                      num_kv_heads, head_dim, rope_theta, stream);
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
                                 unsigned* counts, void* out, int64_t so, cudaStream_t stream) {
  if (head_dim <= 0 || head_dim > kMaxHeadDim || head_dim % 2 != 0 || num_kv_heads <= 0 ||
      num_heads % num_kv_heads != 0 || (num_sessions > 0 && slots == nullptr) || splits < 1 ||
      splits > kMaxDecodeSplits || (splits > 1 && (partials == nullptr || counts == nullptr))) {
    return cudaErrorInvalidValue;
  }
  if (num_sessions > 0) {
    const unsigned b = static_cast<unsigned>(num_sessions);
    LaunchDecodeWrite(q, sq, k_new, sk_new, v_new, sv_new, slots, num_sessions, num_heads,
                      num_kv_heads, head_dim, rope_theta, stream);
    const dim3 grid(b, static_cast<unsigned>(num_heads), static_cast<unsigned>(splits));
    DecodeSplitKernel<<<grid, kSplitThreads, 0, stream>>>(
        static_cast<const bf16*>(q), sq, slots, num_heads, num_kv_heads, head_dim, scale, splits,
        static_cast<bf16*>(out), so, partials, counts);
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
