// The CUDA backend: bf16 weights and activations, f32 accumulation, one stream per backend.
//
// - Memory comes from the device's stream-ordered pool (cudaMallocAsync) whose release threshold
//   is raised so freed blocks are cached: the graph's per-op Alloc costs no cudaMalloc.
//   A tensor keeps the backend's DeviceContext alive, so it may outlive the backend object.
// - Host spans (ids, positions, masks) and f32 uploads go through a pinned staging ring and an
//   async copy on the stream, so ops stay asynchronous; the ring waits for the stream only when
//   it wraps.
// - GEMMs with M <= 8 (decode) run on our skinny kernel (kernels_gemv.cu); the others on
//   cuBLASLt (bias fused as an epilogue), with one cached descriptor set and heuristic
//   algorithm per shape/stride/alignment.
// - Graph scopes (BeginGraph/EndGraph) record, capture and replay CUDA graphs through
//   cuda::GraphScopes (graph_scopes.h): inside a replayed scope the ops only stage their host
//   arrays and take their memory from the graph's arena; nothing is launched until EndGraph.
// - Op-level CUDA errors are kept (the first one) and returned by the next Synchronize,
//   Download, Alloc or ArgmaxRows, with the op's name, file and line.
#include <cublasLt.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstring>
#include <map>
#include <tuple>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "engine/backend.h"
#include "engine/core/check.h"
#include "engine/core/status_macros.h"
#include "engine/cuda/device_context.h"
#include "engine/cuda/graph_scopes.h"
#include "engine/cuda/kernels.h"

namespace vla {
namespace {

absl::Status CudaStatus(cudaError_t e, const char* what, const char* file, int line) {
  if (e == cudaSuccess) return absl::OkStatus();
  return absl::InternalError(absl::StrCat("CUDA error in ", what, " (", file, ":", line,
                                          "): ", cudaGetErrorName(e), ": ",
                                          cudaGetErrorString(e)));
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
    for (auto& [key, plan] : plans_) plan.Destroy();
    if (lt_ != nullptr) cublasLtDestroy(lt_);
    if (host_ring_ != nullptr) cudaFreeHost(host_ring_);
    if (dev_ring_ != nullptr) cudaFree(dev_ring_);
    if (workspace_ != nullptr) cudaFree(workspace_);
    if (decode_partials_ != nullptr) cudaFree(decode_partials_);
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
    RETURN_IF_ERROR(deferred_);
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
    cudaError_t e = cudaMallocAsync(&p, bytes, ctx_->stream);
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
    RETURN_IF_ERROR(deferred_);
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
    RETURN_IF_ERROR(deferred_);
    MakeDeviceCurrent();
    if (host.empty()) return absl::OkStatus();
    std::vector<uint16_t> h(host.size());
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpy2DAsync(h.data(), src.cols() * 2, src.data(),
                                                      src.stride() * 2, src.cols() * 2,
                                                      src.rows(), cudaMemcpyDeviceToHost,
                                                      ctx_->stream)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
    for (size_t i = 0; i < h.size(); ++i) host[i] = Bf16ToF32(h[i]);
    return deferred_;
  }

  absl::Status Synchronize() override {
    RETURN_IF_ERROR(RefuseInScope("Synchronize"));
    MakeDeviceCurrent();
    if (deferred_.ok()) deferred_ = VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream));
    return deferred_;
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
    if (options_.tiled_attention && cuda::AttentionTiledSupports(a, out.data(), out.stride())) {
      KeepFirstError(cuda::AttentionTiled(a, out.data(), out.stride(), ctx_->stream),
                     "Attention (tiled)");
      return;
    }
    KeepFirstError(cuda::Attention(a, out.data(), out.stride(), ctx_->stream), "Attention");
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
          cuda::DecodeAttentionSplit(q.data(), q.stride(), k_new.data(), k_new.stride(),
                                     v_new.data(), v_new.stride(), d, static_cast<int>(B),
                                     s.num_heads, s.num_kv_heads, s.head_dim, s.scale, splits,
                                     decode_partials_, out.data(), out.stride(), ctx_->stream),
          "DecodeAttention (split over keys)");
      return;
    }
    KeepFirstError(
        cuda::DecodeAttention(q.data(), q.stride(), k_new.data(), k_new.stride(), v_new.data(),
                              v_new.stride(), d, static_cast<int>(B), s.num_heads, s.num_kv_heads,
                              s.head_dim, s.scale, out.data(), out.stride(), ctx_->stream),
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
    RETURN_IF_ERROR(deferred_);
    MakeDeviceCurrent();
    std::vector<int32_t> out(x.rows());
    if (x.rows() == 0) return out;
    ASSIGN_OR_RETURN(Tensor idx, Alloc(x.rows(), 2));  // 4 bytes (two bf16 slots) per row
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cuda::ArgmaxRows(x.data(), x.stride(), x.rows(), x.cols(),
                                                     idx.ptr<int32_t>(), ctx_->stream)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaMemcpyAsync(out.data(), idx.data(), out.size() * 4,
                                                    cudaMemcpyDeviceToHost, ctx_->stream)));
    RETURN_IF_ERROR(VLA_CUDA_STATUS(cudaStreamSynchronize(ctx_->stream)));
    return out;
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
    }
    if (cublasLtCreate(&lt_) != CUBLAS_STATUS_SUCCESS) {
      return absl::InternalError("cublasLtCreate failed");
    }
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

  // Keeps the first error of an asynchronous op for the next Synchronize.
  void KeepFirstError(cudaError_t e, const char* op) {
    if (e != cudaSuccess && deferred_.ok()) {
      deferred_ = absl::InternalError(absl::StrCat("CUDA error in ", op, " on ", name_, ": ",
                                                   cudaGetErrorName(e), ": ",
                                                   cudaGetErrorString(e)));
    }
  }
  void KeepFirstError(const absl::Status& s) {
    if (!s.ok() && deferred_.ok()) deferred_ = s;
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
    if (options_.skinny_gemv && x.rows() <= cuda::kMaxGemvRows &&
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

  // One cuBLASLt problem: descriptors and the heuristic's algorithm, made once per key.
  struct GemmPlan {
    cublasLtMatmulDesc_t desc = nullptr;
    cublasLtMatrixLayout_t a = nullptr, b = nullptr, c = nullptr;
    cublasLtMatmulAlgo_t algo{};
    bool ok = false;
    void Destroy() {
      if (a) cublasLtMatrixLayoutDestroy(a);
      if (b) cublasLtMatrixLayoutDestroy(b);
      if (c) cublasLtMatrixLayoutDestroy(c);
      if (desc) cublasLtMatmulDescDestroy(desc);
    }
  };
  using GemmKey = std::tuple<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, bool, int, int,
                             int, int, bool>;

  // Row-major y[M,N] = x[M,K] w[N,K]ᵀ is column-major yᵀ[N,M] = op(A) B with A = w viewed as
  // K x N (ld = w.stride) transposed, B = x viewed as K x M (ld = x.stride).
  void Gemm(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y,
            bool accumulate) {
    const int64_t M = x.rows(), N = w.rows(), K = x.cols();
    const bool has_bias = !bias.empty();
    const GemmKey key{M, N, K, x.stride(), w.stride(), y.stride(), has_bias,
                      AlignmentOf(w.data()), AlignmentOf(x.data()), AlignmentOf(y.data()),
                      has_bias ? AlignmentOf(bias.data()) : 0, accumulate};
    auto it = plans_.find(key);
    if (it == plans_.end()) it = plans_.emplace(key, MakeGemmPlan(key)).first;
    GemmPlan& p = it->second;
    if (!p.ok) {
      KeepFirstError(cudaErrorNotSupported, "MatMul (no cuBLASLt algorithm for this shape)");
      return;
    }
    if (!Launching()) return;
    if (has_bias) {
      const void* bp = bias.data();
      cublasLtMatmulDescSetAttribute(p.desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, &bp, sizeof(bp));
    }
    const float alpha = 1.f, beta = accumulate ? 1.f : 0.f;
    const cublasStatus_t st =
        cublasLtMatmul(lt_, p.desc, &alpha, w.data(), p.a, x.data(), p.b, &beta, y.data(), p.c,
                       y.data(), p.c, &p.algo, workspace_, kWorkspaceBytes, ctx_->stream);
    if (st != CUBLAS_STATUS_SUCCESS) {
      KeepFirstError(
          absl::InternalError(absl::StrCat("cublasLtMatmul failed (status ", static_cast<int>(st),
                                           ") for M=", M, " N=", N, " K=", K)));
    }
  }

  GemmPlan MakeGemmPlan(const GemmKey& key) {
    const auto [M, N, K, sx, sw, sy, has_bias, al_w, al_x, al_y, al_b, accumulate] = key;
    GemmPlan p;
    bool good = cublasLtMatmulDescCreate(&p.desc, CUBLAS_COMPUTE_32F, CUDA_R_32F) ==
                CUBLAS_STATUS_SUCCESS;
    const cublasOperation_t ta = CUBLAS_OP_T, tb = CUBLAS_OP_N;
    good = good && cublasLtMatmulDescSetAttribute(p.desc, CUBLASLT_MATMUL_DESC_TRANSA, &ta,
                                                  sizeof(ta)) == CUBLAS_STATUS_SUCCESS;
    good = good && cublasLtMatmulDescSetAttribute(p.desc, CUBLASLT_MATMUL_DESC_TRANSB, &tb,
                                                  sizeof(tb)) == CUBLAS_STATUS_SUCCESS;
    if (has_bias) {
      const cublasLtEpilogue_t epi = CUBLASLT_EPILOGUE_BIAS;
      const cudaDataType_t bt = CUDA_R_16BF;
      good = good && cublasLtMatmulDescSetAttribute(p.desc, CUBLASLT_MATMUL_DESC_EPILOGUE, &epi,
                                                    sizeof(epi)) == CUBLAS_STATUS_SUCCESS;
      good = good && cublasLtMatmulDescSetAttribute(p.desc, CUBLASLT_MATMUL_DESC_BIAS_DATA_TYPE,
                                                    &bt, sizeof(bt)) == CUBLAS_STATUS_SUCCESS;
    }
    good = good && cublasLtMatrixLayoutCreate(&p.a, CUDA_R_16BF, K, N, sw) == CUBLAS_STATUS_SUCCESS;
    good = good && cublasLtMatrixLayoutCreate(&p.b, CUDA_R_16BF, K, M, sx) == CUBLAS_STATUS_SUCCESS;
    good = good && cublasLtMatrixLayoutCreate(&p.c, CUDA_R_16BF, N, M, sy) == CUBLAS_STATUS_SUCCESS;
    cublasLtMatmulPreference_t pref = nullptr;
    good = good && cublasLtMatmulPreferenceCreate(&pref) == CUBLAS_STATUS_SUCCESS;
    if (good) {
      const uint64_t ws = kWorkspaceBytes;
      const uint32_t aw = al_w, ax = al_x, ay = al_y, ab = has_bias ? al_b : 256;
      cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES, &ws,
                                           sizeof(ws));
      cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, &aw,
                                           sizeof(aw));
      cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES, &ax,
                                           sizeof(ax));
      cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES, &ay,
                                           sizeof(ay));
      cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES, &ay,
                                           sizeof(ay));
      (void)ab;
      cublasLtMatmulHeuristicResult_t result{};
      int found = 0;
      good = cublasLtMatmulAlgoGetHeuristic(lt_, p.desc, p.a, p.b, p.c, p.c, pref, 1, &result,
                                            &found) == CUBLAS_STATUS_SUCCESS &&
             found > 0;
      if (good) p.algo = result.algo;
    }
    if (pref) cublasLtMatmulPreferenceDestroy(pref);
    p.ok = good;
    return p;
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
  std::map<GemmKey, GemmPlan> plans_;
  std::unique_ptr<cuda::GraphScopes> graphs_;
  absl::Status deferred_;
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
