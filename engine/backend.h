// The Backend: the ~20 operations the OpenVLA graph is written against (design.md §3).
//
// Contracts shared by every op:
// - Activations are 2-D row-major Tensors of the backend's activation dtype (f32 on CPU);
//   weights are whatever UploadWeight produced. Inputs may be strided views; outputs must be
//   allocated by the caller with Alloc (contiguous) unless the op says "in place".
// - Ops are asynchronous with respect to the host on device backends; `Synchronize` waits.
//   Host-side spans (positions, ids, masks) are read before the call returns.
// - Errors (shape mismatches) are programming errors inside the engine and are checked with
//   VLA_CHECK; backend failures (allocation, device errors) surface as absl::Status from
//   Alloc/UploadWeight/Synchronize.
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/core/tensor.h"

namespace vla {

// The error of a backend whose device can run nothing more (a sticky CUDA error: an illegal
// address, a launch failure, an uncorrectable ECC error, ...): code UNAVAILABLE with a payload
// that IsDeviceLost recognises. Every later call of that backend fails the same way; the process
// should stop serving and exit so that its supervisor starts a fresh one.
absl::Status DeviceLostError(absl::string_view message);
bool IsDeviceLost(const absl::Status& status);

// Faults a backend can be made to have, for testing what serves on it (Backend::InjectFault).
enum class InjectedFault {
  kDeviceLost,   // every later call fails as after a sticky device error (DeviceLostError)
  kOutOfMemory,  // the next Alloc fails with RESOURCE_EXHAUSTED, as a full device would
};

struct AttentionShape {
  int num_heads = 0;
  int num_kv_heads = 0;  // grouped-query when < num_heads
  int head_dim = 0;
  float scale = 0.0f;    // usually 1/sqrt(head_dim)
  bool causal = false;   // key visible iff key_pos <= query_pos (absolute positions)
  // DecodeAttention only: > 0 rotates q and k_new in place first (rotate-half RoPE with this base
  // at each row's position, as Rope does), so the caller needs no Rope of its own.
  float rope_theta = 0.0f;
};

// One session's part of a batched decode attention (Backend::DecodeAttention).
struct DecodeSession {
  Tensor k_cache, v_cache;  // [capacity, Hkv*hd]: rows are absolute positions
  int32_t position = 0;     // the new token's position
  std::span<const uint8_t> key_visible;  // empty (all) or position + 1 entries
};

class Backend {
 public:
  virtual ~Backend() = default;
  virtual Device device() const = 0;
  virtual std::string name() const = 0;
  virtual DType activation_dtype() const = 0;

  // Memory.
  virtual absl::StatusOr<Tensor> Alloc(int64_t rows, int64_t cols) = 0;
  // Weight in the backend's weight format (f32 on CPU, bf16 on CUDA), any float source dtype.
  // `rows` x `cols` is the 2-D view of the tensor (e.g. [out, in] for Linear weights).
  virtual absl::StatusOr<Tensor> UploadWeight(const checkpoint::TensorView& src, int64_t rows,
                                              int64_t cols) = 0;
  // A weight of `rows` x `cols` in the weight format, filled with values uniform in
  // [center - half_width, center + half_width] from CounterUniform (engine/core/counter_rng.h):
  // element i gets the same value on every backend (up to the weight format's rounding).
  // For benchmarks at full size without a 15 GB checkpoint (vla-bench) and for tests.
  virtual absl::StatusOr<Tensor> RandomWeight(int64_t rows, int64_t cols, float center,
                                              float half_width, uint64_t seed) = 0;
  // Host f32 <-> activation tensor.
  virtual absl::Status Upload(std::span<const float> host, const Tensor& dst) = 0;
  virtual absl::Status Download(const Tensor& src, std::span<float> host) = 0;
  virtual absl::Status Synchronize() = 0;

  // y = x · wᵀ (+ bias). x [M, K], w [N, K], bias [1, N] or empty, y [M, N].
  virtual void MatMul(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y) = 0;
  // y += x · wᵀ (the residual connection fused into the projection). Shapes as MatMul.
  virtual void MatMulAdd(const Tensor& x, const Tensor& w, const Tensor& y) = 0;
  // Row-wise LayerNorm with affine weight and bias [1, D].
  virtual void LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps,
                         const Tensor& y) = 0;
  // Row-wise RMSNorm (Llama): x * rsqrt(mean(x²) + eps) * w.
  virtual void RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& y) = 0;
  // y = RmsNorm(x, norm_w, eps) · wᵀ: a Llama layer's input norm and its QKV product in one op
  // (fused into the product where the backend can: the normalized rows need not exist).
  virtual void RmsNormMatMul(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                             const Tensor& y) = 0;
  // y [M, N] = silu(h · w[0:N]ᵀ) * (h · w[N:2N]ᵀ) with h = RmsNorm(x, norm_w, eps) and w the
  // stacked [gate; up] weight [2N, K]: the first half of a Llama MLP in one op.
  virtual void RmsNormGateUp(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                             const Tensor& y) = 0;
  // In place: exact (erf) GELU.
  virtual void Gelu(const Tensor& x) = 0;
  // out = silu(gate) * up.
  virtual void SiluMul(const Tensor& gate, const Tensor& up, const Tensor& out) = 0;
  // In place: x += y (same shape) or x += y broadcast over rows when y has one row.
  virtual void Add(const Tensor& x, const Tensor& y) = 0;
  // In place: x[r, c] *= scale[0, c] (LayerScale).
  virtual void MulColumns(const Tensor& x, const Tensor& scale) = 0;
  // out[i] = table[ids[i]].
  virtual void EmbedRows(const Tensor& table, std::span<const int32_t> ids, const Tensor& out) = 0;
  // out[i] = src[idx[i]]  /  dst[idx[i]] = src[i].
  virtual void GatherRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& out) = 0;
  virtual void ScatterRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& dst) = 0;
  // Copies src into dst (same shape; either may be strided).
  virtual void Copy(const Tensor& src, const Tensor& dst) = 0;
  // In place rotate-half RoPE on every head of x [T, heads*head_dim] at positions[T].
  virtual void Rope(const Tensor& x, std::span<const int32_t> positions, int head_dim,
                    float theta) = 0;
  // Softmax attention of queries q [Tq, H*hd] at q_pos over keys/values k, v [Tk, Hkv*hd]
  // whose row j sits at absolute position j. `key_visible` (empty = all) masks keys out.
  // out [Tq, H*hd]. With shape.causal, key j is visible to query i iff j <= q_pos[i].
  virtual void Attention(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                         const Tensor& v, std::span<const uint8_t> key_visible,
                         const AttentionShape& shape, const Tensor& out) = 0;
  // `batch` independent Attentions stacked by rows (a ViT tower's images): item b is rows
  // [b·Tq, (b+1)·Tq) of q and out and rows [b·Tk, (b+1)·Tk) of k and v (Tq = q.rows() / batch,
  // Tk = k.rows() / batch), every item with the same q_pos [Tq] and key_visible (empty or [Tk]).
  // Default (backend.cc): Attention once per item.
  virtual void AttentionBatch(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                              const Tensor& v, std::span<const uint8_t> key_visible,
                              const AttentionShape& shape, int64_t batch, const Tensor& out);
  // One decode step of several sessions at once. For each b: row b of k_new / v_new [B, Hkv*hd]
  // is written to row sessions[b].position of that session's caches, then out row b = causal
  // attention of q row b (at that position) over cache rows [0, position], masked by
  // key_visible. shape.causal is implied; shape.rope_theta > 0 rotates q and k_new first.
  virtual void DecodeAttention(const Tensor& q, const Tensor& k_new, const Tensor& v_new,
                               std::span<const DecodeSession> sessions,
                               const AttentionShape& shape, const Tensor& out) = 0;
  // Attention probabilities for a few query rows: probs [Tq * H, Tk] (row = query i, head h at
  // i*H + h), same masking as Attention. For attention statistics, never the whole prompt.
  virtual void AttentionProbs(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                              std::span<const uint8_t> key_visible, const AttentionShape& shape,
                              const Tensor& probs) = 0;
  // head_mean [R, n]: row w = the mean over h < num_heads of probs row w * num_heads + h
  // (probs [R * num_heads, n], as AttentionProbs lays them out).
  virtual void HeadMean(const Tensor& probs, int num_heads, const Tensor& head_mean) = 0;
  // out [1, R]: out[0, r] = −Σ_j x[r, j] · ln(x[r, j] + 1e-10) for x [R, n] (a distribution per
  // row); f32 accumulation.
  virtual void RowEntropy(const Tensor& x, const Tensor& out) = 0;
  // Image [3*H, W] (channel planes stacked) → patches [(H/p)*(W/p), 3*p*p], row-major patch
  // order, each row (c, ky, kx) like a Conv2d weight [D, 3, p, p].
  virtual void Patchify(const Tensor& image, int height, int width, int patch,
                        const Tensor& patches) = 0;
  // Per row: index of the maximum; ties go to the lowest index. Values are first rounded to
  // bf16 when `round_bf16` (the reference's logits are bf16).
  virtual absl::StatusOr<std::vector<int32_t>> ArgmaxRows(const Tensor& x, bool round_bf16) = 0;

  // Graph scopes: the ops issued between BeginGraph(key) and EndGraph() form one unit that a
  // backend may capture once and replay (CUDA graphs; the CPU backend runs them as usual).
  // The caller's contract, per key: every scope issues the same ops, in the same order, on
  // tensors of the same shapes and addresses (weights, caches, tensors allocated inside the
  // scope); only the contents of host spans (ids, positions, DecodeSession fields) may change,
  // and a key mask's length only within a small bucket. Tensors allocated inside a scope are
  // valid until the next scope of the same key begins. No Upload, Download, ArgmaxRows or
  // Synchronize inside a scope (they fail and abort it).
  // BeginGraph returns false when no scope was opened (unsupported, disabled, nested): the ops
  // run as usual and EndGraph must not be called. EndGraph returns OK when the ops ran (or were
  // launched), ABORTED when nothing of the scope ran (it diverged from the key's recorded
  // layout, or the capture failed): the caller reruns the ops without a scope.
  virtual bool BeginGraph(uint64_t key) { return false; }
  virtual absl::Status EndGraph() { return absl::FailedPreconditionError("no graph scope"); }
  struct GraphStats {
    int64_t captures = 0, replays = 0, aborts = 0;
  };
  virtual GraphStats graph_stats() const { return {}; }

  // Testing: from now on the backend behaves as if `fault` had happened (on CUDA kDeviceLost is
  // a real one: a kernel that traps). Default: UNIMPLEMENTED.
  virtual absl::Status InjectFault(InjectedFault fault) {
    return absl::UnimplementedError(name() + " cannot inject faults");
  }

  // Bytes this backend could still allocate now: the device's free memory (CUDA), the host's
  // MemAvailable (CPU). UNIMPLEMENTED where unknown. Sizes "auto" budgets (PipelineOptions).
  virtual absl::StatusOr<int64_t> AvailableMemoryBytes() {
    return absl::UnimplementedError(name() + " cannot tell its free memory");
  }
};

std::unique_ptr<Backend> MakeCpuBackend();

// The CUDA backend on device `device_index` (bf16 weights and activations, f32 accumulation).
// UNAVAILABLE when this build has no CUDA backend or the device cannot be used; the message
// says which.
// The kernels that can run Backend::Attention (the prefill and the vision towers) on CUDA. A
// shape the chosen kernel does not support runs on the next one down the list.
enum class CudaAttentionKernel {
  kTensorCore,  // 64 query rows per block on mma.sync bf16 (FlashAttention-2 tiling); hd <= 128
  kTiled,       // 16 query rows per block, keys through shared memory, f32 SIMT; even hd
  kPerRow,      // one block per (query row, head); any shape
};

struct CudaBackendOptions {
  // GEMMs with M <= skinny_gemv_max_rows (at most 8) on the skinny GEMV kernel, the rest on
  // cuBLASLt; 0: every GEMM on cuBLASLt. Measured on an H100 (2026-12-21, vla-kernel-bench: one
  // layer's four decode products, the norms fused where the skinny kernel runs, skinny vs
  // cuBLASLt): M = 1 151 vs 171 us, M = 2 151 vs 179, M = 4 182 vs 185, M = 8 292 vs 234; batch-8
  // greedy step 131.8 ms with 4, 152.9 ms with 8. So 4, the last size where the skinny kernel wins.
  int skinny_gemv_max_rows = 4;
  // RmsNormMatMul / RmsNormGateUp with M <= skinny_gemv_max_rows as one skinny kernel each (the
  // norm in the product's prologue, SiLU·mul in its epilogue) rather than norm, product and
  // SiLU·mul apart.
  bool fused_gemv = true;
  // Graph scopes (Backend::BeginGraph) captured as CUDA graphs, at most this many kept (LRU);
  // 0 turns them off (every scope returns false).
  int max_graphs = 32;
  // DecodeAttention split over keys across blocks (flash-decoding: ≈ 2 blocks per SM at any
  // batch, merged by the split that finishes last) instead of one block per (row, head); its op
  // tests (tests/engine/ops/decode_attention_test.cc runs both) passed on an H200 (2026-12-21).
  bool split_decode_attention = true;
  // cuBLASLt's algorithm for each product measured among its heuristic's top candidates, once per
  // problem class (engine/cuda/gemm_planner.h); false: the heuristic's first choice. Off: it gained
  // nothing on an H200 (2026-12-21: batch 1 44.6 vs 44.7 ms, batch 8 153.1 vs 152.2 ms), and a
  // choice made by timing can differ between two backends or two processes, so their results
  // would differ in the last bits (it did under compute-sanitizer's slower timing).
  bool measure_gemm_algorithms = false;
  // Which kernel runs Attention (tests/engine/ops/attention_test.cc runs every case on each).
  CudaAttentionKernel attention_kernel = CudaAttentionKernel::kTensorCore;
};
absl::StatusOr<std::unique_ptr<Backend>> MakeCudaBackend(int device_index,
                                                        const CudaBackendOptions& options = {});
// "cpu", "cuda", "cuda:N", or "auto" (CUDA device 0 when one is usable, else the CPU).
// INVALID_ARGUMENT for another spelling; UNAVAILABLE as MakeCudaBackend.
absl::StatusOr<std::unique_ptr<Backend>> MakeBackendFromSpec(const std::string& spec);
// Usable CUDA devices (0 when the build has no CUDA backend or no driver/GPU is present).
int CudaDeviceCount();

}  // namespace vla
