// The CUDA backend: bf16 weights and activations, f32 accumulation, one stream per backend.
//
// - Memory comes from the device's stream-ordered pool (cudaMallocAsync) whose release threshold
//   is raised so freed blocks are cached: the graph's per-op Alloc costs no cudaMalloc.
//   A tensor keeps the backend's DeviceContext alive, so it may outlive the backend object.
// - Host spans (ids, positions, masks) and f32 uploads go through a pinned staging ring and an
//   async copy on the stream, so ops stay asynchronous; the ring waits for the stream only when
//   it wraps.
// - GEMMs with M <= 8 (decode) run on our skinny kernel (kernels_gemv.cu), RMSNorm and SiLU·mul
//   fused into it where the op asks; the others on cuBLASLt (bias fused as an epilogue) through
//   cuda::GemmPlanner (gemm_planner.h: one plan per problem, algorithms measured per class).
// - Attention on tensor cores (kernels_attention_mma.cu) where the shape allows, else the tiled
//   or per-row kernels; decode attention split over keys (flash-decoding), RoPE and the KV write
//   in one kernel before it.
// - Graph scopes (BeginGraph/EndGraph) record, capture and replay CUDA graphs through
//   cuda::GraphScopes (graph_scopes.h): inside a replayed scope the ops only stage their host
//   arrays and take their memory from the graph's arena; nothing is launched until EndGraph.
// - Op-level CUDA errors are kept (the first one) and returned by the next Synchronize,
//   Download, Alloc or ArgmaxRows, with the op's name, file and line, then forgotten, unless the
//   error is sticky (the device is lost: DeviceLostError), which every later call returns.
#include <cublasLt.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "engine/backend.h"
#include "engine/core/check.h"
#include "engine/core/status_macros.h"
#include "engine/cuda/device_context.h"
#include "engine/cuda/gemm_planner.h"
#include "engine/cuda/graph_scopes.h"
#include "engine/cuda/kernels.h"

namespace vla {
namespace {

// Errors after which the CUDA context can run nothing more: every later call returns them too
// (the runtime's "sticky" errors). The process must be restarted.
bool IsSticky(cudaError_t e) {
  switch (e) {
    case cudaErrorIllegalAddress:
    case cudaErrorLaunchFailure:
    case cudaErrorHardwareStackError:
    case cudaErrorIllegalInstruction:
    case cudaErrorMisalignedAddress:
    case cudaErrorInvalidAddressSpace:
    case cudaErrorInvalidPc:
    case cudaErrorAssert:
    case cudaErrorLaunchTimeout:
    case cudaErrorECCUncorrectable:
    case cudaErrorNvlinkUncorrectable:
    case cudaErrorContextIsDestroyed:
      return true;
    default:
      return false;
  }
}

// The status of CUDA error `e` from `what`: DeviceLostError when it is sticky, INTERNAL else.
absl::Status CudaError(cudaError_t e, absl::string_view what) {
  const std::string message =
      absl::StrCat("CUDA error in ", what, ": ", cudaGetErrorName(e), ": ", cudaGetErrorString(e));
  return IsSticky(e) ? DeviceLostError(message) : absl::InternalError(message);
}

absl::Status CudaStatus(cudaError_t e, const char* what, const char* file, int line) {
  if (e == cudaSuccess) return absl::OkStatus();
  return CudaError(e, absl::StrCat(what, " (", file, ":", line, ")"));
}
#define VLA_CUDA_STATUS(expr) CudaStatus((expr), #expr, __FILE__, __LINE__)

using cuda::DeviceContext;

int AlignmentOf(const void* p) {
  const auto a = reinterpret_cast<uintptr_t>(p);
  int al = 256;
  while (al > 2 && (a % al) != 0) al /= 2;
  return al;
}

class CudaBackend final : public Backend {
 public:
  static absl::StatusOr<std::unique_ptr<Backend>> Create(int device,
                                                          const CudaBackendOptions& options) {
    int count = 0;
    if (cudaGetDeviceCount(&count) != cudaSuccess || count == 0) {
      cudaGetLastError();
      return absl::UnavailableError("no CUDA device is visible (driver or GPU missing)");
    }
    if (device < 0 || device >= count) {
      return absl::UnavailableError(
          absl::StrCat("CUDA device ", device, " requested, ", count, " visible"));
    }
    std::unique_ptr<CudaBackend> be(new CudaBackend());
    be->options_ = options;
    RETURN_IF_ERROR(be->Init(device));
    return std::unique_ptr<Backend>(std::move(be));
  }

  ~CudaBackend() override {
    cudaSetDevice(ctx_->device);
    cudaStreamSynchronize(ctx_->stream);
    graphs_.reset();
    gemms_.reset();
    if (lt_ != nullptr) cublasLtDestroy(lt_);
    if (host_ring_ != nullptr) cudaFreeHost(host_ring_);
    if (dev_ring_ != nullptr) cudaFree(dev_ring_);
    if (workspace_ != nullptr) cudaFree(workspace_);
    if (decode_partials_ != nullptr) cudaFree(decode_partials_);
    if (decode_counts_ != nullptr) cudaFree(decode_counts_);
  }

  Device device() const override { return Device::kCuda; }
  std::string name() const override { return name_; }

  absl::StatusOr<int64_t> AvailableMemoryBytes() override {
    MakeDeviceCurrent();
    size_t free = 0, total = 0;
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemGetInfo(&free, &total)));
    return static_cast<int64_t>(free);
  }
  DType activation_dtype() const override { return DType::kBF16; }

  absl::StatusOr<Tensor> Alloc(int64_t rows, int64_t cols) override {
    if (rows < 0 || cols < 0) return absl::InvalidArgumentError("negative tensor size");
    RETURN_IF_ERROR(TakeDeferred());
    MakeDeviceCurrent();
    const size_t bytes = static_cast<size_t>(std::max<int64_t>(rows * cols, 1)) * 2;
    void* p = nullptr;
    if (InScope()) {
      std::shared_ptr<void> owner;
      p = graphs_->Alloc(bytes, &owner);
      if (graphs_->mode() != cuda::GraphScopes::Mode::kRecord) {
        if (p == nullptr) {
          return absl::FailedPreconditionError("graph scope diverged from its recorded layout");
        }
        if (graphs_->launching()) {
          RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemsetAsync(p, 0, bytes, ctx_->stream)));
        }
        return Tensor(std::move(owner), p, DType::kBF16, Device::kCuda, rows, cols, cols);
      }
    }
    cudaError_t e =
        inject_oom_ ? cudaErrorMemoryAllocation : cudaMallocAsync(&p, bytes, ctx_->stream);
    inject_oom_ = false;
    if (e != cudaSuccess) {
      cudaGetLastError();
      return absl::ResourceExhaustedError(absl::StrCat("cannot allocate ", bytes,
                                                       " bytes on ", name_, ": ",
                                                       cudaGetErrorString(e)));
    }
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemsetAsync(p, 0, bytes, ctx_->stream)));
    std::shared_ptr<DeviceContext> ctx = ctx_;
    std::shared_ptr<void> owner(p, [ctx](void* q) { ctx->FreeAsync(q); });
    return Tensor(std::move(owner), p, DType::kBF16, Device::kCuda, rows, cols, cols);
  }

  absl::StatusOr<Tensor> UploadWeight(const checkpoint::TensorView& src, int64_t rows,
                                      int64_t cols) override {
    if (src.numel() != rows * cols) {
      return absl::InvalidArgumentError(absl::StrCat("tensor \"", src.name, "\" has ", src.numel(),
                                                     " elements, expected ", rows, "x", cols));
    }
    RETURN_IF_ERROR(RefuseInScope("UploadWeight"));
    ASSIGN_OR_RETURN(Tensor t, Alloc(rows, cols));
    if (src.dtype == DType::kBF16) {
      RETURN_IF_ERROR(VLA_CUDA_STATUS(
          cudaMemcpyAsync(t.data(), src.data, src.nbytes, cudaMemcpyHostToDevice, ctx_->stream)));
    } else {
      ASSIGN_OR_RETURN(std::vector<float> values, checkpoint::ToFloat32(src));
      std::vector<uint16_t> h(values.size());
      for (size_t i = 0; i < values.size(); ++i) h[i] = F32ToBf16(values[i]);
      RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpyAsync(t.data(), h.data(), h.size() * 2,
                                                      cudaMemcpyHostToDevice, ctx_->stream)));
      RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
    }
    return t;
  }

  absl::StatusOr<Tensor> RandomWeight(int64_t rows, int64_t cols, float center, float half_width,
                                      uint64_t seed) override {
    RETURN_IF_ERROR(RefuseInScope("RandomWeight"));
    ASSIGN_OR_RETURN(Tensor t, Alloc(rows, cols));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(
        cuda::RandomFill(t.data(), rows * cols, center, half_width, seed, ctx_->stream)));
    return t;
  }

  absl::Status Upload(std::span<const float> host, const Tensor& dst) override {
    if (static_cast<int64_t>(host.size()) != dst.numel()) {
      return absl::InvalidArgumentError("Upload: size mismatch");
    }
    RETURN_IF_ERROR(RefuseInScope("Upload"));
    RETURN_IF_ERROR(TakeDeferred());
    MakeDeviceCurrent();
    const size_t bytes = host.size() * 2;
    if (bytes == 0) return absl::OkStatus();
    uint16_t* staged = nullptr;
    std::vector<uint16_t> big;
    size_t offset = 0;
    if (bytes <= kRingBytes / 2) {
      RETURN_IF_ERROR(ReserveRing(bytes, &offset));
      staged = reinterpret_cast<uint16_t*>(host_ring_ + offset);
    } else {
      big.resize(host.size());
      staged = big.data();
    }
    for (size_t i = 0; i < host.size(); ++i) staged[i] = F32ToBf16(host[i]);
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpy2DAsync(
        dst.data(), dst.stride() * 2, staged, dst.cols() * 2, dst.cols() * 2, dst.rows(),
        cudaMemcpyHostToDevice, ctx_->stream)));
    if (!big.empty()) RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
    return absl::OkStatus();
  }

  absl::Status Download(const Tensor& src, std::span<float> host) override {
    if (static_cast<int64_t>(host.size()) != src.numel()) {
      return absl::InvalidArgumentError("Download: size mismatch");
    }
    RETURN_IF_ERROR(RefuseInScope("Download"));
    RETURN_IF_ERROR(TakeDeferred());
    MakeDeviceCurrent();
    if (host.empty()) return absl::OkStatus();
    std::vector<uint16_t> h(host.size());
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpy2DAsync(h.data(), src.cols() * 2, src.data(),
                                                      src.stride() * 2, src.cols() * 2,
                                                      src.rows(), cudaMemcpyDeviceToHost,
                                                      ctx_->stream)));
    RETURN_IF_ERROR(Kept(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream))));
    RETURN_IF_ERROR(TakeDeferred());
    for (size_t i = 0; i < h.size(); ++i) host[i] = Bf16ToF32(h[i]);
    return absl::OkStatus();
  }

  absl::Status Synchronize() override {
    RETURN_IF_ERROR(RefuseInScope("Synchronize"));
    MakeDeviceCurrent();
    if (deferred_.ok()) KeepFirstError(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
    return TakeDeferred();
  }

  void MatMul(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y) override {
    VLA_CHECK(bias.empty() || (bias.numel() == y.cols() && bias.contiguous()));
    Product(x, w, bias, y, /*accumulate=*/false);
  }

  void MatMulAdd(const Tensor& x, const Tensor& w, const Tensor& y) override {
    Product(x, w, Tensor(), y, /*accumulate=*/true);
  }

  void LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps,
                 const Tensor& y) override {
    VLA_CHECK(x.rows() == y.rows() && x.cols() == y.cols() && w.numel() == x.cols());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(cuda::LayerNorm(x.data(), x.stride(), w.data(), b.empty() ? nullptr : b.data(),
                                   eps, y.data(), y.stride(), x.rows(), x.cols(), ctx_->stream),
                   "LayerNorm");
  }

  void RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& y) override {
    VLA_CHECK(x.rows() == y.rows() && x.cols() == y.cols() && w.numel() == x.cols());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(cuda::RmsNorm(x.data(), x.stride(), w.data(), eps, y.data(), y.stride(),
                                 x.rows(), x.cols(), ctx_->stream),
                   "RmsNorm");
  }

  void RmsNormMatMul(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                     const Tensor& y) override {
    VLA_CHECK(x.cols() == w.cols() && y.rows() == x.rows() && y.cols() == w.rows() &&
              norm_w.numel() == x.cols());
    if (x.rows() == 0 || y.cols() == 0) return;
    if (FusedGemv(x, norm_w, eps, w, y, /*silu_pair=*/false)) return;
    Tensor h;
    if (!AllocTemp(x.rows(), x.cols(), &h)) return;
    RmsNorm(x, norm_w, eps, h);
    Product(h, w, Tensor(), y, /*accumulate=*/false);
  }

  void RmsNormGateUp(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                     const Tensor& y) override {
    const int64_t n = y.cols();
    VLA_CHECK(x.cols() == w.cols() && y.rows() == x.rows() && w.rows() == 2 * n &&
              norm_w.numel() == x.cols());
    if (x.rows() == 0 || n == 0) return;
    if (FusedGemv(x, norm_w, eps, w, y, /*silu_pair=*/true)) return;
    Tensor h, gate_up;
    if (!AllocTemp(x.rows(), x.cols(), &h) || !AllocTemp(x.rows(), 2 * n, &gate_up)) return;
    RmsNorm(x, norm_w, eps, h);
    Product(h, w, Tensor(), gate_up, /*accumulate=*/false);
    SiluMul(gate_up.ColSlice(0, n), gate_up.ColSlice(n, 2 * n), y);
  }

  void Gelu(const Tensor& x) override {
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(cuda::Gelu(x.data(), x.stride(), x.rows(), x.cols(), ctx_->stream), "Gelu");
  }

  void SiluMul(const Tensor& gate, const Tensor& up, const Tensor& out) override {
    VLA_CHECK(gate.rows() == up.rows() && gate.cols() == up.cols() && out.rows() == gate.rows() &&
              out.cols() == gate.cols());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(cuda::SiluMul(gate.data(), gate.stride(), up.data(), up.stride(), out.data(),
                                 out.stride(), gate.rows(), gate.cols(), ctx_->stream),
                   "SiluMul");
  }

  void Add(const Tensor& x, const Tensor& y) override {
    VLA_CHECK(x.cols() == y.cols() && (y.rows() == x.rows() || y.rows() == 1));
    MakeDeviceCurrent();
    const int64_t sy = (y.rows() == 1 && x.rows() != 1) ? 0 : y.stride();
    if (!Launching()) return;
    KeepFirstError(cuda::Add(x.data(), x.stride(), y.data(), sy, x.rows(), x.cols(), ctx_->stream),
                   "Add");
  }

  void MulColumns(const Tensor& x, const Tensor& scale) override {
    VLA_CHECK(scale.numel() == x.cols());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(
        cuda::MulColumns(x.data(), x.stride(), scale.data(), x.rows(), x.cols(), ctx_->stream),
        "MulColumns");
  }

  void EmbedRows(const Tensor& table, std::span<const int32_t> ids, const Tensor& out) override {
    GatherRows(table, ids, out);
  }

  void GatherRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& out) override {
    VLA_CHECK(static_cast<int64_t>(idx.size()) == out.rows() && out.cols() == src.cols());
    for (int32_t i : idx) VLA_CHECK(i >= 0 && i < src.rows());
    MakeDeviceCurrent();
    const int32_t* d = StageIndices(idx);
    if (d == nullptr && !idx.empty()) return;
    if (!Launching()) return;
    KeepFirstError(cuda::GatherRows(src.data(), src.stride(), d, out.data(), out.stride(),
                                    static_cast<int64_t>(idx.size()), src.cols(), ctx_->stream),
                   "GatherRows");
  }

  void ScatterRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& dst) override {
    VLA_CHECK(static_cast<int64_t>(idx.size()) == src.rows() && dst.cols() == src.cols());
    for (int32_t i : idx) VLA_CHECK(i >= 0 && i < dst.rows());
    MakeDeviceCurrent();
    const int32_t* d = StageIndices(idx);
    if (d == nullptr && !idx.empty()) return;
    if (!Launching()) return;
    KeepFirstError(cuda::ScatterRows(src.data(), src.stride(), d, dst.data(), dst.stride(),
                                     static_cast<int64_t>(idx.size()), src.cols(), ctx_->stream),
                   "ScatterRows");
  }

  void Copy(const Tensor& src, const Tensor& dst) override {
    VLA_CHECK(src.rows() == dst.rows() && src.cols() == dst.cols());
    if (src.numel() == 0) return;
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(
        cudaMemcpy2DAsync(dst.data(), dst.stride() * 2, src.data(), src.stride() * 2,
                          src.cols() * 2, src.rows(), cudaMemcpyDeviceToDevice, ctx_->stream),
        "Copy");
  }

  void Rope(const Tensor& x, std::span<const int32_t> positions, int head_dim,
            float theta) override {
    VLA_CHECK(static_cast<int64_t>(positions.size()) == x.rows() && x.cols() % head_dim == 0);
    MakeDeviceCurrent();
    const int32_t* d = StageIndices(positions);
    if (d == nullptr && !positions.empty()) return;
    if (!Launching()) return;
    KeepFirstError(
        cuda::Rope(x.data(), x.stride(), d, x.rows(), x.cols(), head_dim, theta, ctx_->stream),
        "Rope");
  }

  void Attention(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                 const Tensor& v, std::span<const uint8_t> key_visible, const AttentionShape& s,
                 const Tensor& out) override {
    VLA_CHECK(q.cols() == s.num_heads * s.head_dim && k.cols() == s.num_kv_heads * s.head_dim &&
              v.cols() == k.cols() && k.rows() == v.rows() && out.rows() == q.rows() &&
              out.cols() == q.cols() && static_cast<int64_t>(q_pos.size()) == q.rows());
    VLA_CHECK(key_visible.empty() || static_cast<int64_t>(key_visible.size()) == k.rows());
    VLA_CHECK(s.head_dim <= cuda::kMaxHeadDim);
    MakeDeviceCurrent();
    cuda::AttentionArgs a;
    if (!FillAttentionArgs(q, q_pos, k, key_visible, s, &a)) return;
    a.v = v.data();
    a.sv = v.stride();
    if (!Launching()) return;
    using Kernel = CudaAttentionKernel;
    const Kernel chosen = options_.attention_kernel;
    if (chosen == Kernel::kTensorCore && cuda::AttentionMmaSupports(a, out.data(), out.stride())) {
      KeepFirstError(cuda::AttentionMma(a, out.data(), out.stride(), ctx_->stream),
                     "Attention (tensor cores)");
      return;
    }
    if (chosen != Kernel::kPerRow && cuda::AttentionTiledSupports(a, out.data(), out.stride())) {
      KeepFirstError(cuda::AttentionTiled(a, out.data(), out.stride(), ctx_->stream),
                     "Attention (tiled)");
      return;
    }
    KeepFirstError(cuda::Attention(a, out.data(), out.stride(), ctx_->stream), "Attention");
  }

  // One tensor-core launch for every item (grid z), when that kernel is chosen and supports
  // them; otherwise Attention per item (the default).
  void AttentionBatch(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                      const Tensor& v, std::span<const uint8_t> key_visible,
                      const AttentionShape& s, int64_t batch, const Tensor& out) override {
    VLA_CHECK(batch > 0 && q.rows() % batch == 0 && k.rows() % batch == 0 && v.rows() == k.rows() &&
              out.rows() == q.rows());
    const int64_t tq = q.rows() / batch, tk = k.rows() / batch;
    if (batch == 1 || options_.attention_kernel != CudaAttentionKernel::kTensorCore) {
      Backend::AttentionBatch(q, q_pos, k, v, key_visible, s, batch, out);
      return;
    }
    const Tensor q0 = q.RowSlice(0, tq), k0 = k.RowSlice(0, tk), v0 = v.RowSlice(0, tk);
    VLA_CHECK(q0.cols() == s.num_heads * s.head_dim && k0.cols() == s.num_kv_heads * s.head_dim &&
              v0.cols() == k0.cols() && out.cols() == q0.cols() &&
              static_cast<int64_t>(q_pos.size()) == tq);
    VLA_CHECK(key_visible.empty() || static_cast<int64_t>(key_visible.size()) == tk);
    MakeDeviceCurrent();
    cuda::AttentionArgs a;
    if (!FillAttentionArgs(q0, q_pos, k0, key_visible, s, &a)) return;
    a.v = v0.data();
    a.sv = v0.stride();
    a.num_batches = static_cast<int>(batch);
    a.batch_stride_q = tq * q.stride();
    a.batch_stride_k = tk * k.stride();
    a.batch_stride_v = tk * v.stride();
    a.batch_stride_out = tq * out.stride();
    if (!cuda::AttentionMmaSupports(a, out.data(), out.stride())) {
      Backend::AttentionBatch(q, q_pos, k, v, key_visible, s, batch, out);
      return;
    }
    if (!Launching()) return;
    KeepFirstError(cuda::AttentionMma(a, out.data(), out.stride(), ctx_->stream),
                   "AttentionBatch (tensor cores)");
  }

  void DecodeAttention(const Tensor& q, const Tensor& k_new, const Tensor& v_new,
                       std::span<const DecodeSession> sessions, const AttentionShape& s,
                       const Tensor& out) override {
    const int64_t B = static_cast<int64_t>(sessions.size());
    VLA_CHECK(B == q.rows() && k_new.rows() == B && v_new.rows() == B && out.rows() == B);
    VLA_CHECK(q.cols() == s.num_heads * s.head_dim && k_new.cols() == s.num_kv_heads * s.head_dim &&
              v_new.cols() == k_new.cols() && out.cols() == q.cols());
    VLA_CHECK(s.head_dim <= cuda::kMaxHeadDim);
    if (B == 0) return;
    MakeDeviceCurrent();
    std::vector<cuda::DecodeSlot> slots(B);
    for (int64_t j = 0; j < B; ++j) {
      const DecodeSession& ds = sessions[j];
      VLA_CHECK(ds.position >= 0 && ds.position < ds.k_cache.rows() &&
                ds.position < ds.v_cache.rows() && ds.k_cache.cols() == k_new.cols());
      VLA_CHECK(ds.key_visible.empty() ||
                static_cast<int64_t>(ds.key_visible.size()) == ds.position + 1);
      cuda::DecodeSlot& slot = slots[j];
      slot.k = ds.k_cache.data();
      slot.v = ds.v_cache.data();
      slot.sk = ds.k_cache.stride();
      slot.sv = ds.v_cache.stride();
      slot.position = ds.position;
      if (!ds.key_visible.empty()) {
        slot.key_visible =
            static_cast<const uint8_t*>(Stage(ds.key_visible.data(), ds.key_visible.size()));
        if (slot.key_visible == nullptr) return;
      }
    }
    const auto* d = static_cast<const cuda::DecodeSlot*>(
        Stage(slots.data(), slots.size() * sizeof(cuda::DecodeSlot)));
    if (d == nullptr) return;
    if (!Launching()) return;
    if (options_.split_decode_attention && s.head_dim % 2 == 0) {
      // The split count depends on B and the heads alone, so a graph keyed by the pass's
      // structure replays the same grid at every position.
      int splits = cuda::DecodeAttentionSplits(static_cast<int>(B), s.num_heads, sm_count_);
      if (cuda::DecodeAttentionPartialFloats(static_cast<int>(B), s.num_heads, s.head_dim, splits) >
          decode_partials_floats_) {
        splits = 1;
      }
      KeepFirstError(
          cuda::DecodeAttentionSplit(
              q.data(), q.stride(), k_new.data(), k_new.stride(), v_new.data(), v_new.stride(), d,
              static_cast<int>(B), s.num_heads, s.num_kv_heads, s.head_dim, s.scale, s.rope_theta,
              splits, decode_partials_, decode_counts_, out.data(), out.stride(), ctx_->stream),
          "DecodeAttention (split over keys)");
      return;
    }
    KeepFirstError(cuda::DecodeAttention(q.data(), q.stride(), k_new.data(), k_new.stride(),
                                         v_new.data(), v_new.stride(), d, static_cast<int>(B),
                                         s.num_heads, s.num_kv_heads, s.head_dim, s.scale,
                                         s.rope_theta, out.data(), out.stride(), ctx_->stream),
                   "DecodeAttention");
  }

  void AttentionProbs(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                      std::span<const uint8_t> key_visible, const AttentionShape& s,
                      const Tensor& probs) override {
    VLA_CHECK(probs.rows() == q.rows() * s.num_heads && probs.cols() == k.rows());
    VLA_CHECK(key_visible.empty() || static_cast<int64_t>(key_visible.size()) == k.rows());
    VLA_CHECK(s.head_dim <= cuda::kMaxHeadDim);
    MakeDeviceCurrent();
    cuda::AttentionArgs a;
    if (!FillAttentionArgs(q, q_pos, k, key_visible, s, &a)) return;
    if (!Launching()) return;
    KeepFirstError(cuda::AttentionProbs(a, probs.data(), probs.stride(), ctx_->stream),
                   "AttentionProbs");
  }

  void HeadMean(const Tensor& probs, int num_heads, const Tensor& head_mean) override {
    VLA_CHECK(probs.rows() == head_mean.rows() * num_heads && probs.cols() == head_mean.cols());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(
        cuda::HeadMean(probs.data(), probs.stride(), num_heads, head_mean.data(),
                       head_mean.stride(), head_mean.rows(), head_mean.cols(), ctx_->stream),
        "HeadMean");
  }

  void RowEntropy(const Tensor& x, const Tensor& out) override {
    VLA_CHECK(out.rows() == 1 && out.cols() == x.rows());
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(
        cuda::RowEntropy(x.data(), x.stride(), x.rows(), x.cols(), out.data(), ctx_->stream),
        "RowEntropy");
  }

  void Patchify(const Tensor& image, int height, int width, int patch,
                const Tensor& patches) override {
    const int gh = height / patch, gw = width / patch;
    VLA_CHECK(image.rows() == 3 * height && image.cols() == width);
    VLA_CHECK(patches.rows() == gh * gw && patches.cols() == 3 * patch * patch);
    MakeDeviceCurrent();
    if (!Launching()) return;
    KeepFirstError(cuda::Patchify(image.data(), image.stride(), height, width, patch,
                                  patches.data(), patches.stride(), ctx_->stream),
                   "Patchify");
  }

  absl::StatusOr<std::vector<int32_t>> ArgmaxRows(const Tensor& x, bool round_bf16) override {
    // Activations are bf16 already, so `round_bf16` changes nothing here.
    RETURN_IF_ERROR(RefuseInScope("ArgmaxRows"));
    RETURN_IF_ERROR(TakeDeferred());
    MakeDeviceCurrent();
    std::vector<int32_t> out(x.rows());
    if (x.rows() == 0) return out;
    ASSIGN_OR_RETURN(Tensor idx, Alloc(x.rows(), 2));  // 4 bytes (two bf16 slots) per row
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cuda::ArgmaxRows(x.data(), x.stride(), x.rows(), x.cols(),
                                                     idx.ptr<int32_t>(), ctx_->stream)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpyAsync(out.data(), idx.data(), out.size() * 4,
                                                    cudaMemcpyDeviceToHost, ctx_->stream)));
    RETURN_IF_ERROR(Kept(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream))));
    RETURN_IF_ERROR(TakeDeferred());
    return out;
  }

  absl::Status InjectFault(InjectedFault fault) override {
    MakeDeviceCurrent();
    switch (fault) {
      case InjectedFault::kOutOfMemory:
        inject_oom_ = true;
        return absl::OkStatus();
      case InjectedFault::kDeviceLost:
        RETURN_IF_ERROR(VLA_CUDA_STATUS(cuda::Trap(ctx_->stream)));
        KeepFirstError(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
        if (!IsDeviceLost(deferred_)) {
          return absl::InternalError(
              absl::StrCat("a trapping kernel left ", name_, " usable: ", deferred_.ToString()));
        }
        return absl::OkStatus();
    }
    return absl::InvalidArgumentError("unknown fault");
  }

  bool BeginGraph(uint64_t key) override {
    if (!deferred_.ok()) return false;
    MakeDeviceCurrent();
    return graphs_->Begin(key);
  }
  absl::Status EndGraph() override {
    MakeDeviceCurrent();
    absl::Status s = graphs_->End();
    if (!s.ok() && !absl::IsAborted(s)) KeepFirstError(s);
    return s;
  }
  GraphStats graph_stats() const override {
    return GraphStats{graphs_->captures(), graphs_->replays(), graphs_->aborts()};
  }

 private:
  static constexpr size_t kRingBytes = 64u << 20;
  static constexpr size_t kWorkspaceBytes = 32u << 20;

  CudaBackend() = default;

  absl::Status Init(int device) {
    ctx_ = std::make_shared<DeviceContext>();
    ctx_->device = device;
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaSetDevice(device)));
    cudaDeviceProp prop{};
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaGetDeviceProperties(&prop, device)));
    name_ = absl::StrCat("cuda:", device, " (", prop.name, ", sm_", prop.major, prop.minor, ")");
    RETURN_IF_ERROR(
        VLA_CUDA_STATUS(cudaStreamCreateWithFlags(&ctx_->stream, cudaStreamNonBlocking)));
    cudaMemPool_t pool;
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaDeviceGetDefaultMemPool(&pool, device)));
    uint64_t threshold = UINT64_MAX;
    RETURN_IF_ERROR(VLA_CUDA_STATUS(
        cudaMemPoolSetAttribute(pool, cudaMemPoolAttrReleaseThreshold, &threshold)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaHostAlloc(reinterpret_cast<void**>(&host_ring_),
                                                  kRingBytes, cudaHostAllocDefault)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMalloc(reinterpret_cast<void**>(&dev_ring_), kRingBytes)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMalloc(&workspace_, kWorkspaceBytes)));
    sm_count_ = prop.multiProcessorCount;
    if (options_.split_decode_attention) {
      // Splits > 1 only while rows·heads < 2·SMs, so rows·heads·splits < 4·SMs (kernels.h).
      decode_partials_floats_ = int64_t{4} * sm_count_ * (cuda::kMaxHeadDim + 2);
      RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMalloc(reinterpret_cast<void**>(&decode_partials_),
                                                 decode_partials_floats_ * sizeof(float))));
      // One count per (row, head) of < 2·SMs, zero before the first launch (kernels.h).
      RETURN_IF_ERROR(VLA_CUDA_STATUS(
          cudaMalloc(reinterpret_cast<void**>(&decode_counts_), 2 * sm_count_ * sizeof(unsigned))));
      RETURN_IF_ERROR(
          VLA_CUDA_STATUS(cudaMemset(decode_counts_, 0, 2 * sm_count_ * sizeof(unsigned))));
    }
    if (cublasLtCreate(&lt_) != CUBLAS_STATUS_SUCCESS) {
      return absl::InternalError("cublasLtCreate failed");
    }
    gemms_ = std::make_unique<cuda::GemmPlanner>(lt_, workspace_, kWorkspaceBytes);
    graphs_ = std::make_unique<cuda::GraphScopes>(ctx_, options_.max_graphs);
    return absl::OkStatus();
  }

  // Makes this backend's device the calling thread's current one (every op does first).
  void MakeDeviceCurrent() const { cudaSetDevice(ctx_->device); }

  bool InScope() const { return graphs_->mode() != cuda::GraphScopes::Mode::kOff; }
  // False while a captured scope replays: its ops only stage their host arrays.
  bool Launching() const { return graphs_->launching(); }
  // Read-backs and uploads cannot be part of a graph: inside a scope they fail and abort it.
  absl::Status RefuseInScope(const char* op) {
    if (!InScope()) return absl::OkStatus();
    graphs_->Diverge();
    return absl::FailedPreconditionError(absl::StrCat(op, " inside a graph scope"));
  }

  // Keeps the first error of an asynchronous op for the next Synchronize, Download, ArgmaxRows
  // or Alloc, which returns it (and forgets it, unless the device is lost: that one stays).
  void KeepFirstError(cudaError_t e, const char* op) {
    if (e != cudaSuccess) KeepFirstError(CudaError(e, absl::StrCat(op, " on ", name_)));
  }
  void KeepFirstError(const absl::Status& s) {
    if (!s.ok() && (deferred_.ok() || (IsDeviceLost(s) && !IsDeviceLost(deferred_)))) {
      deferred_ = s;
    }
  }
  // `s`, also kept when it says the device is lost (so every later call fails too).
  absl::Status Kept(absl::Status s) {
    if (IsDeviceLost(s)) KeepFirstError(s);
    return s;
  }
  absl::Status TakeDeferred() {
    absl::Status s = deferred_;
    if (!IsDeviceLost(s)) deferred_ = absl::OkStatus();
    return s;
  }

  // Space for `bytes` in the staging ring (256-byte aligned). Waits for the stream when the ring
  // wraps, so no pending copy still reads the part that is handed out again.
  absl::Status ReserveRing(size_t bytes, size_t* offset) {
    const size_t need = (bytes + 255) & ~size_t{255};
    VLA_CHECK(need <= kRingBytes);
    if (ring_pos_ + need > kRingBytes) {
      RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
      ring_pos_ = 0;
      ++ring_lap_;
    }
    *offset = ring_pos_;
    ring_pos_ += need;
    return absl::OkStatus();
  }

  // Copies a small host array to device memory (valid for ops enqueued until the ring wraps,
  // which first waits for them). Null on failure (recorded for Synchronize).
  const void* Stage(const void* host, size_t bytes) {
    if (bytes == 0) return nullptr;
    if (InScope()) {
      const void* g = graphs_->Stage(host, bytes);
      if (graphs_->mode() != cuda::GraphScopes::Mode::kRecord) return g;  // null: diverged
    }
    // The same array staged again since the ring last wrapped (the positions of every layer's
    // RoPE, the key masks of a decode pass) is already on the device: reuse it, no copy.
    for (const StagedArray& r : recent_) {
      if (r.lap == ring_lap_ && r.bytes == bytes &&
          std::memcmp(host_ring_ + r.offset, host, bytes) == 0) {
        return dev_ring_ + r.offset;
      }
    }
    size_t off = 0;
    absl::Status s = ReserveRing(bytes, &off);
    if (!s.ok()) {
      KeepFirstError(s);
      return nullptr;
    }
    std::memcpy(host_ring_ + off, host, bytes);
    cudaError_t e = cudaMemcpyAsync(dev_ring_ + off, host_ring_ + off, bytes,
                                    cudaMemcpyHostToDevice, ctx_->stream);
    if (e != cudaSuccess) {
      KeepFirstError(e, "staging copy");
      return nullptr;
    }
    recent_[recent_next_] = StagedArray{ring_lap_, off, bytes};
    recent_next_ = (recent_next_ + 1) % kRecent;
    return dev_ring_ + off;
  }
  const int32_t* StageIndices(std::span<const int32_t> v) {
    return static_cast<const int32_t*>(Stage(v.data(), v.size() * 4));
  }

  bool FillAttentionArgs(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                         std::span<const uint8_t> key_visible, const AttentionShape& s,
                         cuda::AttentionArgs* a) {
    a->q = q.data();
    a->sq = q.stride();
    a->num_q = q.rows();
    a->k = k.data();
    a->sk = k.stride();
    a->num_k = k.rows();
    a->num_heads = s.num_heads;
    a->num_kv_heads = s.num_kv_heads;
    a->head_dim = s.head_dim;
    a->scale = s.scale;
    a->causal = s.causal;
    if (q.rows() == 0) return false;
    a->q_pos = StageIndices(q_pos);
    if (a->q_pos == nullptr) return false;
    if (!key_visible.empty()) {
      a->key_visible = static_cast<const uint8_t*>(Stage(key_visible.data(), key_visible.size()));
      if (a->key_visible == nullptr) return false;
    }
    return true;
  }

  // y = x wᵀ + bias (+ y when accumulating). Decode-sized M streams the weights through the
  // skinny kernel; the rest goes to cuBLASLt.
  void Product(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y,
               bool accumulate) {
    VLA_CHECK(x.cols() == w.cols() && y.rows() == x.rows() && y.cols() == w.rows());
    if (x.rows() == 0 || y.cols() == 0) return;
    MakeDeviceCurrent();
    if (x.rows() <= SkinnyRows() &&
        cuda::GemvSupports(x.data(), x.stride(), w.data(), w.stride(), x.rows(), x.cols())) {
      if (!Launching()) return;
      KeepFirstError(cuda::Gemv(x.data(), x.stride(), w.data(), w.stride(),
                                bias.empty() ? nullptr : bias.data(), y.data(), y.stride(),
                                x.rows(), w.rows(), x.cols(), accumulate, ctx_->stream),
                     "MatMul (gemv)");
      return;
    }
    Gemm(x, w, bias, y, accumulate);
  }

  // The most rows a product may have to run on the skinny kernel (CudaBackendOptions).
  int64_t SkinnyRows() const {
    return std::clamp<int64_t>(options_.skinny_gemv_max_rows, 0, cuda::kMaxGemvRows);
  }

  // A temporary of a composed op; false (the failure kept for Synchronize) when none is left.
  bool AllocTemp(int64_t rows, int64_t cols, Tensor* t) {
    absl::StatusOr<Tensor> r = Alloc(rows, cols);
    if (!r.ok()) {
      KeepFirstError(r.status());
      return false;
    }
    *t = *std::move(r);
    return true;
  }

  // RmsNormMatMul / RmsNormGateUp as one skinny kernel, where the options and the operands
  // allow it (CudaBackendOptions::fused_gemv); false: the caller composes the op.
  bool FusedGemv(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& y,
                 bool silu_pair) {
    if (!options_.fused_gemv || x.rows() > SkinnyRows() ||
        !norm_w.contiguous() || AlignmentOf(norm_w.data()) < 16 ||
        !cuda::GemvSupports(x.data(), x.stride(), w.data(), w.stride(), x.rows(), x.cols())) {
      return false;
    }
    MakeDeviceCurrent();
    if (!Launching()) return true;
    KeepFirstError(
        cuda::GemvRmsNorm(x.data(), x.stride(), norm_w.data(), eps, w.data(), w.stride(), y.data(),
                          y.stride(), x.rows(), y.cols(), x.cols(), silu_pair, ctx_->stream),
        silu_pair ? "RmsNormGateUp (fused gemv)" : "RmsNormMatMul (fused gemv)");
    return true;
  }

  // y = x wᵀ (+ bias) (+ y) on cuBLASLt (engine/cuda/gemm_planner.h); algorithms are measured
  // only while the stream is not being captured into a graph.
  void Gemm(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y,
            bool accumulate) {
    const cuda::GemmOperands o{.x = x.data(),
                               .sx = x.stride(),
                               .w = w.data(),
                               .sw = w.stride(),
                               .bias = bias.empty() ? nullptr : bias.data(),
                               .y = y.data(),
                               .sy = y.stride(),
                               .M = x.rows(),
                               .N = w.rows(),
                               .K = x.cols(),
                               .accumulate = accumulate};
    cudaStreamCaptureStatus capture = cudaStreamCaptureStatusNone;
    cudaStreamIsCapturing(ctx_->stream, &capture);
    const bool may_measure =
        options_.measure_gemm_algorithms && capture == cudaStreamCaptureStatusNone;
    if (absl::Status s = gemms_->Prepare(o, ctx_->stream, may_measure); !s.ok()) {
      KeepFirstError(s);
      return;
    }
    if (!Launching()) return;
    KeepFirstError(gemms_->Launch(o, ctx_->stream));
  }

  std::shared_ptr<DeviceContext> ctx_;
  CudaBackendOptions options_;
  std::string name_;
  cublasLtHandle_t lt_ = nullptr;
  void* workspace_ = nullptr;
  int sm_count_ = 0;
  // CudaBackendOptions::split_decode_attention: the splits' partials (one pass at a time: the
  // stream orders every DecodeAttention's write before the next one's read).
  float* decode_partials_ = nullptr;
  int64_t decode_partials_floats_ = 0;
  unsigned* decode_counts_ = nullptr;  // [2·SMs]: the splits' merge counts (kernels.h)
  uint8_t* host_ring_ = nullptr;
  uint8_t* dev_ring_ = nullptr;
  size_t ring_pos_ = 0;
  uint64_t ring_lap_ = 0;  // bumped at every wrap: older offsets may be overwritten
  struct StagedArray {
    uint64_t lap = ~uint64_t{0};
    size_t offset = 0, bytes = 0;
  };
  static constexpr int kRecent = 4;
  StagedArray recent_[kRecent];
  int recent_next_ = 0;
  std::unique_ptr<cuda::GemmPlanner> gemms_;
  std::unique_ptr<cuda::GraphScopes> graphs_;
  absl::Status deferred_;
  bool inject_oom_ = false;  // InjectFault(kOutOfMemory): the next Alloc fails
};

}  // namespace

absl::StatusOr<std::unique_ptr<Backend>> MakeCudaBackend(int device_index,
                                                        const CudaBackendOptions& options) {
  return CudaBackend::Create(device_index, options);
}

int CudaDeviceCount() {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();
    return 0;
  }
  return n;
}

}  // namespace vla
