// The reference backend: f32 everywhere, GEMMs through OpenBLAS, everything else plain loops
// that are obviously right. Every CUDA op is tested against these.
#include <cblas.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/backend.h"
#include "engine/core/check.h"
#include "engine/core/counter_rng.h"
#include "engine/core/status_macros.h"

namespace vla {
namespace {

class CpuBackend final : public Backend {
 public:
  Device device() const override { return Device::kCpu; }
  std::string name() const override { return "cpu"; }
  DType activation_dtype() const override { return DType::kF32; }

  // /proc/meminfo's MemAvailable (Linux's estimate of what can be allocated without swapping),
  // or less when this process's memory cgroup (v2, else v1) has a limit closer to its usage:
  // in a container the node's free memory is not the container's.
  absl::StatusOr<int64_t> AvailableMemoryBytes() override {
    int64_t available = -1;
    std::ifstream in("/proc/meminfo");
    std::string line;
    while (std::getline(in, line)) {
      std::istringstream fields(line);
      std::string key, unit;
      int64_t kib = -1;
      if (fields >> key >> kib >> unit && key == "MemAvailable:" && unit == "kB" && kib >= 0) {
        available = kib * 1024;
        break;
      }
    }
    if (available < 0) return absl::UnimplementedError("cpu: no MemAvailable in /proc/meminfo");
    const auto read_number = [](const char* path) -> int64_t {  // -1: absent or "max"
      std::ifstream f(path);
      int64_t v = -1;
      return f >> v ? v : -1;
    };
    for (const auto& [limit_path, usage_path] :
         {std::pair{"/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"},
          std::pair{"/sys/fs/cgroup/memory/memory.limit_in_bytes",
                    "/sys/fs/cgroup/memory/memory.usage_in_bytes"}}) {
      const int64_t limit = read_number(limit_path), usage = read_number(usage_path);
      if (limit > 0 && usage >= 0) {
        available = std::min(available, std::max<int64_t>(limit - usage, 0));
        break;
      }
    }
    return available;
  }

  absl::StatusOr<Tensor> Alloc(int64_t rows, int64_t cols) override {
    if (rows < 0 || cols < 0) return absl::InvalidArgumentError("negative tensor size");
    RETURN_IF_ERROR(InjectedState());
    if (inject_oom_) {
      inject_oom_ = false;
      return absl::ResourceExhaustedError("cannot allocate (injected out-of-memory fault)");
    }
    const size_t n = static_cast<size_t>(std::max<int64_t>(rows * cols, 1));
    std::shared_ptr<float[]> buf(new (std::nothrow) float[n]());
    if (!buf) return absl::ResourceExhaustedError(absl::StrCat("cannot allocate ", n * 4, " bytes"));
    float* p = buf.get();
    return Tensor(std::shared_ptr<void>(buf, p), p, DType::kF32, Device::kCpu, rows, cols, cols);
  }

  absl::StatusOr<Tensor> UploadWeight(const checkpoint::TensorView& src, int64_t rows,
                                      int64_t cols) override {
    if (src.numel() != rows * cols) {
      return absl::InvalidArgumentError(absl::StrCat("tensor \"", src.name, "\" has ", src.numel(),
                                                     " elements, expected ", rows, "x", cols));
    }
    ASSIGN_OR_RETURN(std::vector<float> values, checkpoint::ToFloat32(src));
    ASSIGN_OR_RETURN(Tensor t, Alloc(rows, cols));
    std::memcpy(t.data(), values.data(), values.size() * 4);
    return t;
  }

  absl::StatusOr<Tensor> RandomWeight(int64_t rows, int64_t cols, float center, float half_width,
                                      uint64_t seed) override {
    ASSIGN_OR_RETURN(Tensor t, Alloc(rows, cols));
    float* p = t.ptr<float>();
    for (int64_t i = 0; i < rows * cols; ++i) {
      p[i] = CounterUniform(seed, static_cast<uint64_t>(i), center, half_width);
    }
    return t;
  }

  absl::Status Upload(std::span<const float> host, const Tensor& dst) override {
    if (static_cast<int64_t>(host.size()) != dst.numel()) {
      return absl::InvalidArgumentError("Upload: size mismatch");
    }
    RETURN_IF_ERROR(InjectedState());
    for (int64_t r = 0; r < dst.rows(); ++r) {
      std::memcpy(dst.row<float>(r), host.data() + r * dst.cols(), dst.cols() * 4);
    }
    return absl::OkStatus();
  }

  absl::Status Download(const Tensor& src, std::span<float> host) override {
    if (static_cast<int64_t>(host.size()) != src.numel()) {
      return absl::InvalidArgumentError("Download: size mismatch");
    }
    RETURN_IF_ERROR(InjectedState());
    for (int64_t r = 0; r < src.rows(); ++r) {
      std::memcpy(host.data() + r * src.cols(), src.row<float>(r), src.cols() * 4);
    }
    return absl::OkStatus();
  }

  absl::Status Synchronize() override { return InjectedState(); }

  absl::Status InjectFault(InjectedFault fault) override {
    switch (fault) {
      case InjectedFault::kDeviceLost:
        device_lost_ = true;
        return absl::OkStatus();
      case InjectedFault::kOutOfMemory:
        inject_oom_ = true;
        return absl::OkStatus();
    }
    return absl::InvalidArgumentError("unknown fault");
  }

  void MatMul(const Tensor& x, const Tensor& w, const Tensor& bias, const Tensor& y) override {
    VLA_CHECK(x.cols() == w.cols() && y.rows() == x.rows() && y.cols() == w.rows());
    if (x.rows() == 0) return;
    cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(x.rows()),
                static_cast<int>(w.rows()), static_cast<int>(x.cols()), 1.0f, x.ptr<float>(),
                static_cast<int>(x.stride()), w.ptr<float>(), static_cast<int>(w.stride()), 0.0f,
                y.ptr<float>(), static_cast<int>(y.stride()));
    if (!bias.empty()) {
      VLA_CHECK(bias.numel() == y.cols());
      const float* b = bias.ptr<float>();
      for (int64_t r = 0; r < y.rows(); ++r) {
        float* yr = y.row<float>(r);
        for (int64_t c = 0; c < y.cols(); ++c) yr[c] += b[c];
      }
    }
  }

  void MatMulAdd(const Tensor& x, const Tensor& w, const Tensor& y) override {
    VLA_CHECK(x.cols() == w.cols() && y.rows() == x.rows() && y.cols() == w.rows());
    if (x.rows() == 0) return;
    cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(x.rows()),
                static_cast<int>(w.rows()), static_cast<int>(x.cols()), 1.0f, x.ptr<float>(),
                static_cast<int>(x.stride()), w.ptr<float>(), static_cast<int>(w.stride()), 1.0f,
                y.ptr<float>(), static_cast<int>(y.stride()));
  }

  void LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps,
                 const Tensor& y) override {
    VLA_CHECK(x.rows() == y.rows() && x.cols() == y.cols() && w.numel() == x.cols());
    const int64_t d = x.cols();
    for (int64_t r = 0; r < x.rows(); ++r) {
      const float* xr = x.row<float>(r);
      double mean = 0, var = 0;
      for (int64_t c = 0; c < d; ++c) mean += xr[c];
      mean /= d;
      for (int64_t c = 0; c < d; ++c) var += (xr[c] - mean) * (xr[c] - mean);
      var /= d;
      const float inv = static_cast<float>(1.0 / std::sqrt(var + eps));
      float* yr = y.row<float>(r);
      for (int64_t c = 0; c < d; ++c) {
        yr[c] = (xr[c] - static_cast<float>(mean)) * inv * w.ptr<float>()[c] +
                (b.empty() ? 0.0f : b.ptr<float>()[c]);
      }
    }
  }

  void RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& y) override {
    VLA_CHECK(x.rows() == y.rows() && x.cols() == y.cols() && w.numel() == x.cols());
    const int64_t d = x.cols();
    for (int64_t r = 0; r < x.rows(); ++r) {
      const float* xr = x.row<float>(r);
      double ss = 0;
      for (int64_t c = 0; c < d; ++c) ss += static_cast<double>(xr[c]) * xr[c];
      const float inv = static_cast<float>(1.0 / std::sqrt(ss / d + eps));
      float* yr = y.row<float>(r);
      for (int64_t c = 0; c < d; ++c) yr[c] = xr[c] * inv * w.ptr<float>()[c];
    }
  }

  void RmsNormMatMul(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                     const Tensor& y) override {
    const Tensor h = Scratch(x.rows(), x.cols());
    RmsNorm(x, norm_w, eps, h);
    MatMul(h, w, Tensor(), y);
  }

  void RmsNormGateUp(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                     const Tensor& y) override {
    VLA_CHECK(w.rows() == 2 * y.cols() && y.rows() == x.rows());
    const Tensor h = Scratch(x.rows(), x.cols());
    const Tensor gate_up = Scratch(x.rows(), w.rows());
    RmsNorm(x, norm_w, eps, h);
    MatMul(h, w, Tensor(), gate_up);
    SiluMul(gate_up.ColSlice(0, y.cols()), gate_up.ColSlice(y.cols(), w.rows()), y);
  }

  void Gelu(const Tensor& x) override {
    for (int64_t r = 0; r < x.rows(); ++r) {
      float* xr = x.row<float>(r);
      for (int64_t c = 0; c < x.cols(); ++c) {
        xr[c] = 0.5f * xr[c] * (1.0f + std::erf(xr[c] * static_cast<float>(M_SQRT1_2)));
      }
    }
  }

  void SiluMul(const Tensor& gate, const Tensor& up, const Tensor& out) override {
    VLA_CHECK(gate.rows() == up.rows() && gate.cols() == up.cols() && out.rows() == gate.rows() &&
              out.cols() == gate.cols());
    for (int64_t r = 0; r < gate.rows(); ++r) {
      const float* g = gate.row<float>(r);
      const float* u = up.row<float>(r);
      float* o = out.row<float>(r);
      for (int64_t c = 0; c < gate.cols(); ++c) o[c] = g[c] / (1.0f + std::exp(-g[c])) * u[c];
    }
  }

  void Add(const Tensor& x, const Tensor& y) override {
    VLA_CHECK(x.cols() == y.cols() && (y.rows() == x.rows() || y.rows() == 1));
    for (int64_t r = 0; r < x.rows(); ++r) {
      float* xr = x.row<float>(r);
      const float* yr = y.row<float>(y.rows() == 1 ? 0 : r);
      for (int64_t c = 0; c < x.cols(); ++c) xr[c] += yr[c];
    }
  }

  void MulColumns(const Tensor& x, const Tensor& scale) override {
    VLA_CHECK(scale.numel() == x.cols());
    for (int64_t r = 0; r < x.rows(); ++r) {
      float* xr = x.row<float>(r);
      for (int64_t c = 0; c < x.cols(); ++c) xr[c] *= scale.ptr<float>()[c];
    }
  }

  void EmbedRows(const Tensor& table, std::span<const int32_t> ids, const Tensor& out) override {
    GatherRows(table, ids, out);
  }

  void GatherRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& out) override {
    VLA_CHECK(static_cast<int64_t>(idx.size()) == out.rows() && out.cols() == src.cols());
    for (size_t i = 0; i < idx.size(); ++i) {
      VLA_CHECK(idx[i] >= 0 && idx[i] < src.rows());
      std::memcpy(out.row<float>(i), src.row<float>(idx[i]), src.cols() * 4);
    }
  }

  void ScatterRows(const Tensor& src, std::span<const int32_t> idx, const Tensor& dst) override {
    VLA_CHECK(static_cast<int64_t>(idx.size()) == src.rows() && dst.cols() == src.cols());
    for (size_t i = 0; i < idx.size(); ++i) {
      VLA_CHECK(idx[i] >= 0 && idx[i] < dst.rows());
      std::memcpy(dst.row<float>(idx[i]), src.row<float>(i), src.cols() * 4);
    }
  }

  void Copy(const Tensor& src, const Tensor& dst) override {
    VLA_CHECK(src.rows() == dst.rows() && src.cols() == dst.cols());
    for (int64_t r = 0; r < src.rows(); ++r) {
      std::memmove(dst.row<float>(r), src.row<float>(r), src.cols() * 4);
    }
  }

  void Rope(const Tensor& x, std::span<const int32_t> positions, int head_dim,
            float theta) override {
    VLA_CHECK(static_cast<int64_t>(positions.size()) == x.rows() && x.cols() % head_dim == 0);
    const int half = head_dim / 2;
    std::vector<float> inv_freq(half);
    for (int j = 0; j < half; ++j) {
      inv_freq[j] = 1.0f / std::pow(theta, static_cast<float>(2 * j) / head_dim);
    }
    for (int64_t r = 0; r < x.rows(); ++r) {
      float* xr = x.row<float>(r);
      for (int j = 0; j < half; ++j) {
        const float f = static_cast<float>(positions[r]) * inv_freq[j];
        const float c = std::cos(f), s = std::sin(f);
        for (int64_t h = 0; h < x.cols() / head_dim; ++h) {
          float* v = xr + h * head_dim;
          const float a = v[j], b = v[j + half];
          v[j] = a * c - b * s;
          v[j + half] = b * c + a * s;
        }
      }
    }
  }

  void Attention(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                 const Tensor& v, std::span<const uint8_t> key_visible,
                 const AttentionShape& s, const Tensor& out) override {
    const int hd = s.head_dim, group = s.num_heads / s.num_kv_heads;
    VLA_CHECK(q.cols() == s.num_heads * hd && k.cols() == s.num_kv_heads * hd &&
              v.cols() == k.cols() && k.rows() == v.rows() && out.rows() == q.rows() &&
              out.cols() == q.cols() && static_cast<int64_t>(q_pos.size()) == q.rows());
    VLA_CHECK(key_visible.empty() || static_cast<int64_t>(key_visible.size()) == k.rows());
    std::vector<float> p(k.rows());
    for (int64_t i = 0; i < q.rows(); ++i) {
      for (int h = 0; h < s.num_heads; ++h) {
        const int kvh = h / group;
        const int64_t nk = KeyScores(q, i, h, q_pos, k, kvh, key_visible, s, p.data());
        float* o = out.row<float>(i) + h * hd;
        std::fill(o, o + hd, 0.0f);
        for (int64_t j = 0; j < nk; ++j) {
          if (p[j] == 0.0f) continue;
          const float* vr = v.row<float>(j) + kvh * hd;
          for (int d = 0; d < hd; ++d) o[d] += p[j] * vr[d];
        }
      }
    }
  }

  void DecodeAttention(const Tensor& q, const Tensor& k_new, const Tensor& v_new,
                       std::span<const DecodeSession> sessions, const AttentionShape& s,
                       const Tensor& out) override {
    VLA_CHECK(static_cast<int64_t>(sessions.size()) == q.rows() && k_new.rows() == q.rows() &&
              v_new.rows() == q.rows() && out.rows() == q.rows());
    AttentionShape causal = s;
    causal.causal = true;
    if (s.rope_theta > 0) {
      std::vector<int32_t> positions;
      for (const DecodeSession& ds : sessions) positions.push_back(ds.position);
      Rope(q, positions, s.head_dim, s.rope_theta);
      Rope(k_new, positions, s.head_dim, s.rope_theta);
    }
    for (size_t b = 0; b < sessions.size(); ++b) {
      const DecodeSession& ds = sessions[b];
      const int64_t p = ds.position, r = static_cast<int64_t>(b);
      VLA_CHECK(p >= 0 && p < ds.k_cache.rows() && p < ds.v_cache.rows());
      Copy(k_new.RowSlice(r, r + 1), ds.k_cache.RowSlice(p, p + 1));
      Copy(v_new.RowSlice(r, r + 1), ds.v_cache.RowSlice(p, p + 1));
      const int32_t pos = ds.position;
      Attention(q.RowSlice(r, r + 1), std::span<const int32_t>(&pos, 1),
                ds.k_cache.RowSlice(0, p + 1), ds.v_cache.RowSlice(0, p + 1), ds.key_visible,
                causal, out.RowSlice(r, r + 1));
    }
  }

  void AttentionProbs(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                      std::span<const uint8_t> key_visible, const AttentionShape& s,
                      const Tensor& probs) override {
    const int group = s.num_heads / s.num_kv_heads;
    VLA_CHECK(probs.rows() == q.rows() * s.num_heads && probs.cols() == k.rows());
    for (int64_t i = 0; i < q.rows(); ++i) {
      for (int h = 0; h < s.num_heads; ++h) {
        float* p = probs.row<float>(i * s.num_heads + h);
        std::fill(p, p + k.rows(), 0.0f);
        KeyScores(q, i, h, q_pos, k, h / group, key_visible, s, p);
      }
    }
  }

  void HeadMean(const Tensor& probs, int num_heads, const Tensor& head_mean) override {
    VLA_CHECK(probs.rows() == head_mean.rows() * num_heads && probs.cols() == head_mean.cols());
    for (int64_t w = 0; w < head_mean.rows(); ++w) {
      float* out = head_mean.row<float>(w);
      for (int64_t j = 0; j < head_mean.cols(); ++j) {
        double s = 0;
        for (int h = 0; h < num_heads; ++h) s += probs.row<float>(w * num_heads + h)[j];
        out[j] = static_cast<float>(s / num_heads);
      }
    }
  }

  void RowEntropy(const Tensor& x, const Tensor& out) override {
    VLA_CHECK(out.rows() == 1 && out.cols() == x.rows());
    for (int64_t r = 0; r < x.rows(); ++r) {
      const float* xr = x.row<float>(r);
      double e = 0;
      for (int64_t j = 0; j < x.cols(); ++j) e -= xr[j] * std::log(xr[j] + 1e-10);
      out.ptr<float>()[r] = static_cast<float>(e);
    }
  }

  void Patchify(const Tensor& image, int height, int width, int patch,
                const Tensor& patches) override {
    const int gh = height / patch, gw = width / patch;
    VLA_CHECK(image.rows() == 3 * height && image.cols() == width);
    VLA_CHECK(patches.rows() == gh * gw && patches.cols() == 3 * patch * patch);
    for (int py = 0; py < gh; ++py) {
      for (int px = 0; px < gw; ++px) {
        float* out = patches.row<float>(py * gw + px);
        for (int c = 0; c < 3; ++c) {
          for (int ky = 0; ky < patch; ++ky) {
            const float* src = image.row<float>(c * height + py * patch + ky) + px * patch;
            std::memcpy(out + (c * patch + ky) * patch, src, patch * 4);
          }
        }
      }
    }
  }

  absl::StatusOr<std::vector<int32_t>> ArgmaxRows(const Tensor& x, bool round_bf16) override {
    RETURN_IF_ERROR(InjectedState());
    std::vector<int32_t> out(x.rows());
    for (int64_t r = 0; r < x.rows(); ++r) {
      const float* xr = x.row<float>(r);
      int32_t best = 0;
      float best_v = -std::numeric_limits<float>::infinity();
      for (int64_t c = 0; c < x.cols(); ++c) {
        const float v = round_bf16 ? RoundToBf16(xr[c]) : xr[c];
        if (v > best_v) {  // strict: the first (lowest) index wins ties
          best_v = v;
          best = static_cast<int32_t>(c);
        }
      }
      out[r] = best;
    }
    return out;
  }

 private:
  // What InjectFault(kDeviceLost) left: every reporting call fails from then on.
  absl::Status InjectedState() const {
    return device_lost_ ? DeviceLostError("injected fault on cpu") : absl::OkStatus();
  }

  // A temporary of the fused ops (host memory: a failure is the process running out of memory).
  Tensor Scratch(int64_t rows, int64_t cols) {
    absl::StatusOr<Tensor> t = Alloc(rows, cols);
    VLA_CHECK(t.ok());
    return *std::move(t);
  }

  // Softmax probabilities of query row i, head h over the first visible keys; returns the
  // number of key rows covered (entries past it and masked ones are 0).
  static int64_t KeyScores(const Tensor& q, int64_t i, int h, std::span<const int32_t> q_pos,
                           const Tensor& k, int kvh, std::span<const uint8_t> key_visible,
                           const AttentionShape& s, float* p) {
    const int hd = s.head_dim;
    const float* qr = q.row<float>(i) + h * hd;
    const int64_t nk = s.causal ? std::min<int64_t>(k.rows(), q_pos[i] + 1) : k.rows();
    float mx = -std::numeric_limits<float>::infinity();
    for (int64_t j = 0; j < nk; ++j) {
      if (!key_visible.empty() && !key_visible[j]) {
        p[j] = -std::numeric_limits<float>::infinity();
        continue;
      }
      const float* kr = k.row<float>(j) + kvh * hd;
      float dot = 0.0f;
      for (int d = 0; d < hd; ++d) dot += qr[d] * kr[d];
      p[j] = dot * s.scale;
      mx = std::max(mx, p[j]);
    }
    double sum = 0.0;
    for (int64_t j = 0; j < nk; ++j) {
      p[j] = std::isinf(p[j]) && p[j] < 0 ? 0.0f : std::exp(p[j] - mx);
      sum += p[j];
    }
    const float inv = sum > 0 ? static_cast<float>(1.0 / sum) : 0.0f;
    for (int64_t j = 0; j < nk; ++j) p[j] *= inv;
    for (int64_t j = nk; j < k.rows(); ++j) p[j] = 0.0f;
    return nk;
  }

  bool device_lost_ = false;  // InjectFault(kDeviceLost)
  bool inject_oom_ = false;   // InjectFault(kOutOfMemory): the next Alloc fails
};

}  // namespace

std::unique_ptr<Backend> MakeCpuBackend() { return std::make_unique<CpuBackend>(); }

#if !defined(VLA_HAVE_CUDA)
absl::StatusOr<std::unique_ptr<Backend>> MakeCudaBackend(int device_index,
                                                        const CudaBackendOptions& options) {
  return absl::UnavailableError("this build has no CUDA backend (configured with VLA_CUDA=OFF or "
                                "without a CUDA compiler); use --device=cpu");
}
int CudaDeviceCount() { return 0; }
#endif

}  // namespace vla
