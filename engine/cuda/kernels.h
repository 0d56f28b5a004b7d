// Launchers of the CUDA backend's kernels (kernels_*.cu). Plain C++ so that the backend (.cc,
// compiled by the host compiler with Abseil) includes no device code.
//
// Contracts shared by every launcher:
// - Activations and weights are bf16 (`void*` here), row-major, `s*` = row stride in elements.
// - Index arrays (ids, positions, key masks) are device pointers (the backend stages them).
// - Every launch is asynchronous on `stream`; the launcher returns cudaGetLastError().
// - Arithmetic is f32; results are rounded to bf16 once, on store.
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

namespace vla::cuda {

// A kernel that traps: the device is left with a sticky error, as after a real fault
// (Backend::InjectFault).
cudaError_t Trap(cudaStream_t stream);

cudaError_t RandomFill(void* dst, int64_t n, float center, float half_width, uint64_t seed,
                       cudaStream_t stream);

// y = LayerNorm(x) * w + b (b may be null).
cudaError_t LayerNorm(const void* x, int64_t sx, const void* w, const void* b, float eps,
                      void* y, int64_t sy, int64_t rows, int64_t cols, cudaStream_t stream);
// y = x * rsqrt(mean(x²) + eps) * w.
cudaError_t RmsNorm(const void* x, int64_t sx, const void* w, float eps, void* y, int64_t sy,
                    int64_t rows, int64_t cols, cudaStream_t stream);
// In place exact GELU.
cudaError_t Gelu(void* x, int64_t sx, int64_t rows, int64_t cols, cudaStream_t stream);
// out = silu(gate) * up (out may alias gate).
cudaError_t SiluMul(const void* gate, int64_t sg, const void* up, int64_t su, void* out,
                    int64_t so, int64_t rows, int64_t cols, cudaStream_t stream);
// x += y; sy == 0 broadcasts y's single row.
cudaError_t Add(void* x, int64_t sx, const void* y, int64_t sy, int64_t rows, int64_t cols,
                cudaStream_t stream);
// x[r, c] *= scale[c].
cudaError_t MulColumns(void* x, int64_t sx, const void* scale, int64_t rows, int64_t cols,
                       cudaStream_t stream);
// out[i] = src[idx[i]], i < n.
cudaError_t GatherRows(const void* src, int64_t ss, const int32_t* idx, void* out, int64_t so,
                       int64_t n, int64_t cols, cudaStream_t stream);
// dst[idx[i]] = src[i], i < n.
cudaError_t ScatterRows(const void* src, int64_t ss, const int32_t* idx, void* dst, int64_t sd,
                        int64_t n, int64_t cols, cudaStream_t stream);
// Rotate-half RoPE on every head of x [rows, cols] at positions pos[rows].
cudaError_t Rope(void* x, int64_t sx, const int32_t* pos, int64_t rows, int64_t cols,
                 int head_dim, float theta, cudaStream_t stream);

// Skinny GEMM (decode): y[M, N] = x[M, K] · w[N, K]ᵀ (+ bias[N], may be null) (+ y when
// `accumulate`), M <= 8.
inline constexpr int64_t kMaxGemvRows = 8;
// Whether Gemv handles this operand layout (K and both row strides multiples of 8 elements,
// x and w 16-byte aligned); otherwise the caller uses a GEMM.
bool GemvSupports(const void* x, int64_t sx, const void* w, int64_t sw, int64_t M, int64_t K);
cudaError_t Gemv(const void* x, int64_t sx, const void* w, int64_t sw, const void* bias, void* y,
                 int64_t sy, int64_t M, int64_t N, int64_t K, bool accumulate,
                 cudaStream_t stream);
// The skinny GEMM with a Llama layer's RMSNorm in its prologue: y[M, N] = RmsNorm(x, norm_w,
// eps) · w[0:N]ᵀ (x [M, K], norm_w [K], 16-byte aligned). With `silu_pair`, w holds 2N rows
// ([gate; up] stacked) and y = silu(RmsNorm(x)·w[0:N]ᵀ) * (RmsNorm(x)·w[N:2N]ᵀ). f32 throughout,
// one rounding to bf16 on store. Same GemvSupports condition.
cudaError_t GemvRmsNorm(const void* x, int64_t sx, const void* norm_w, float eps, const void* w,
                        int64_t sw, void* y, int64_t sy, int64_t M, int64_t N, int64_t K,
                        bool silu_pair, cudaStream_t stream);

struct AttentionArgs {
  const void* q = nullptr;
  int64_t sq = 0;
  const int32_t* q_pos = nullptr;  // [num_q]
  int64_t num_q = 0;
  const void* k = nullptr;
  int64_t sk = 0;
  const void* v = nullptr;  // unused by AttentionProbs
  int64_t sv = 0;
  int64_t num_k = 0;
  const uint8_t* key_visible = nullptr;  // [num_k] or null (all visible)
  int num_heads = 0, num_kv_heads = 0, head_dim = 0;
  float scale = 0.f;
  bool causal = false;
  // AttentionMma only: `num_batches` items, item b's q, k, v and out `b` times these strides
  // (elements) after the first's, all with the same q_pos and key_visible. The other attention
  // kernels need num_batches == 1.
  int num_batches = 1;
  int64_t batch_stride_q = 0, batch_stride_k = 0, batch_stride_v = 0, batch_stride_out = 0;
};
// out [num_q, H*hd] (stride so) = softmax(q kᵀ · scale, masked) v.
cudaError_t Attention(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream);
// The same attention with the keys streamed through shared memory in tiles, once per tile of 16
// query rows (the per-row kernel reads every key row once per query). AttentionTiledSupports:
// head_dim even, every stride even, q/k/v/out 4-byte aligned; otherwise the caller uses
// Attention.
bool AttentionTiledSupports(const AttentionArgs& a, const void* out, int64_t so);
cudaError_t AttentionTiled(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream);
// The same attention on tensor cores (kernels_attention_mma.cu: mma.sync bf16, FlashAttention-2
// tiling, probabilities rounded to bf16 before P·V). AttentionMmaSupports: head_dim a multiple of
// 8 up to kMaxMmaHeadDim, q/k/v 16-byte aligned with row strides multiples of 8 elements, out
// 4-byte aligned with an even stride; otherwise the caller uses another kernel.
inline constexpr int kMaxMmaHeadDim = 128;
bool AttentionMmaSupports(const AttentionArgs& a, const void* out, int64_t so);
cudaError_t AttentionMma(const AttentionArgs& a, void* out, int64_t so, cudaStream_t stream);
// One decode step of several sessions, each with its own cache (device pointers).
struct DecodeSlot {
  void* k = nullptr;  // cache rows [capacity, Hkv*hd], stride sk
  void* v = nullptr;
  int64_t sk = 0, sv = 0;
  int32_t position = 0;                  // the new row's position (= its row in the cache)
  const uint8_t* key_visible = nullptr;  // [position + 1] (device) or null
};
// For each session b < num_sessions: writes k_new/v_new row b at row slots[b].position of its
// caches, then out row b = causal attention of q row b over cache rows [0, position] (masked).
// rope_theta > 0 first rotates q and k_new row b in place (as Rope, at slots[b].position).
// `slots` is a device array [num_sessions] (staged by the backend, so a captured graph reads
// the current pass's slots). Rows of one session (a multi-token pass) are all written before any
// is attended.
cudaError_t DecodeAttention(void* q, int64_t sq, void* k_new, int64_t sk_new, const void* v_new,
                            int64_t sv_new, const DecodeSlot* slots, int num_sessions,
                            int num_heads, int num_kv_heads, int head_dim, float scale,
                            float rope_theta, void* out, int64_t so, cudaStream_t stream);
// DecodeAttention split over keys (flash-decoding): each (row, head) is `splits` blocks over
// consecutive key ranges, merged by the block that finishes last through `partials` (device f32,
// at least DecodeAttentionPartialFloats(...) of them) and `counts` (device, at least rows·heads,
// all zero before the first launch: each (row, head) counts its finished splits there and its
// merge resets the count to zero); one launch at a time may use the two buffers (stream order);
// both unused and may be null when splits == 1. Same contract as DecodeAttention; head_dim even.
// The grid depends only on the row count and `splits`, never on the positions, so a captured graph
// replays it at any position.
inline constexpr int kMaxDecodeSplits = 16;
// Splits that give ≈ 2 blocks per SM: ⌈2·sm_count / (rows·heads)⌉ in [1, kMaxDecodeSplits].
int DecodeAttentionSplits(int rows, int num_heads, int sm_count);
int64_t DecodeAttentionPartialFloats(int rows, int num_heads, int head_dim, int splits);
cudaError_t DecodeAttentionSplit(void* q, int64_t sq, void* k_new, int64_t sk_new,
                                 const void* v_new, int64_t sv_new, const DecodeSlot* slots,
                                 int num_sessions, int num_heads, int num_kv_heads, int head_dim,
                                 float scale, float rope_theta, int splits, float* partials,
                                 unsigned* counts, void* out, int64_t so, cudaStream_t stream);
// probs [num_q * H, num_k] (stride sp): row i*H + h = the softmax of query i, head h; masked and
// causally hidden keys get 0.
cudaError_t AttentionProbs(const AttentionArgs& a, void* probs, int64_t sp, cudaStream_t stream);
// The largest head_dim the attention kernels support.
inline constexpr int kMaxHeadDim = 256;

// mean[w, j] = mean over h of probs[w * num_heads + h, j]; mean [rows, cols].
cudaError_t HeadMean(const void* probs, int64_t sp, int num_heads, void* mean, int64_t sm,
                     int64_t rows, int64_t cols, cudaStream_t stream);
// out[r] = −Σ_j x[r, j] ln(x[r, j] + 1e-10), out contiguous [rows].
cudaError_t RowEntropy(const void* x, int64_t sx, int64_t rows, int64_t cols, void* out,
                       cudaStream_t stream);

// image [3*height, width] → patches [(height/p)*(width/p), 3*p*p], rows (c, ky, kx).
cudaError_t Patchify(const void* image, int64_t si, int height, int width, int patch,
                     void* patches, int64_t sp, cudaStream_t stream);
// out[r] = argmax of row r (lowest index on ties; NaN never wins).
cudaError_t ArgmaxRows(const void* x, int64_t sx, int64_t rows, int64_t cols, int32_t* out,
                       cudaStream_t stream);

}  // namespace vla::cuda
