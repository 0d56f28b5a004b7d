// vla-kernel-bench: the kernel lab's report (design.md §8) — each hot op of an OpenVLA-7B step
// timed alone through the Backend, next to the ceiling it is bound by, measured in the same run:
//   - device copy bandwidth (a 1 GiB Copy: read + write bytes over time), the HBM ceiling;
//   - decode projections at M = 1, 8, 32 with the skinny GEMV on and off (cuBLASLt), as
//     weight bytes over time against that ceiling;
//   - prefill projections at M = 291 and 32 × 291 as TFLOP/s;
//   - decode attention (B sessions, 298 cached positions) on both decode kernels, and the
//     prefill and tower attention on each attention kernel (tensor cores, tiled, per row);
//   - the fused decode products (RMSNorm + QKV, RMSNorm + gate/up + SiLU·mul) against the same
//     ops composed;
//   - a one-row RMSNorm: the cost of a launch.
// Times are host wall time over `--iters` back-to-back launches after `--warmup`, with a
// Synchronize around each batch, so they include launch gaps as a decode pass sees them.
//
//   vla-kernel-bench --device=cuda --json=kernels.json
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <functional>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "engine/backend.h"
#include "engine/core/program_usage.h"
#include "nlohmann/json.hpp"

ABSL_FLAG(std::string, device, "cuda", "cuda | cuda:N | cpu");
ABSL_FLAG(int, iters, 20, "timed launches per measurement");
ABSL_FLAG(int, warmup, 3, "untimed launches first");
ABSL_FLAG(std::string, json, "", "write the results here");
ABSL_FLAG(bool, small, false, "small shapes (to try the tool on the CPU)");

namespace {

using vla::Backend;
using vla::Tensor;

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "vla-kernel-bench: %s\n", s.ToString().c_str());
  return 1;
}

// Mean seconds per call of `fn` (after warmup), or a negative value on a backend error.
double TimeIt(Backend& be, const std::function<void()>& fn) {
  const int warmup = absl::GetFlag(FLAGS_warmup), iters = absl::GetFlag(FLAGS_iters);
  for (int i = 0; i < warmup; ++i) fn();
  if (!be.Synchronize().ok()) return -1;
  const auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < iters; ++i) fn();
  if (!be.Synchronize().ok()) return -1;
  const auto t1 = std::chrono::steady_clock::now();
  return std::chrono::duration<double>(t1 - t0).count() / iters;
}

struct Projection {
  const char* name;
  int64_t n, k;
};

// The backends compared: the default one and, on CUDA, one per alternative kernel.
struct Backends {
  Backend* fast = nullptr;                   // --device's default options
  std::unique_ptr<Backend> cublas_only;      // no skinny GEMV
  std::unique_ptr<Backend> per_head_decode;  // decode attention one block per (row, head)
  std::unique_ptr<Backend> composed;         // no fused GEMV
  std::unique_ptr<Backend> heuristic_gemm;   // cuBLASLt's first heuristic choice, unmeasured
  std::vector<std::pair<std::string, std::unique_ptr<Backend>>> attention;  // per kernel
};

absl::Status MakeAlternatives(const std::string& device, Backends* bs) {
  if (device.rfind("cuda", 0) != 0) return absl::OkStatus();
  const int index = device.size() > 5 ? std::atoi(device.c_str() + 5) : 0;
  auto make = [&](const vla::CudaBackendOptions& o, std::unique_ptr<Backend>* out) {
    auto b = vla::MakeCudaBackend(index, o);
    if (!b.ok()) return b.status();
    *out = std::move(*b);
    return absl::OkStatus();
  };
  absl::Status s = make({.skinny_gemv_max_rows = 0}, &bs->cublas_only);
  if (s.ok()) s = make({.split_decode_attention = false}, &bs->per_head_decode);
  if (s.ok()) s = make({.fused_gemv = false}, &bs->composed);
  if (s.ok()) s = make({.measure_gemm_algorithms = false}, &bs->heuristic_gemm);
  const std::pair<const char*, vla::CudaAttentionKernel> kernels[] = {
      {"tensor_core", vla::CudaAttentionKernel::kTensorCore},
      {"tiled", vla::CudaAttentionKernel::kTiled},
      {"per_row", vla::CudaAttentionKernel::kPerRow}};
  for (const auto& [name, kernel] : kernels) {
    std::unique_ptr<Backend> b;
    if (s.ok()) s = make({.attention_kernel = kernel}, &b);
    bs->attention.emplace_back(name, std::move(b));
  }
  return s;
}

// A tensor of uniform values in ±0.5 (activations: never time on zeros).
absl::StatusOr<Tensor> RandomActivation(Backend& b, int64_t rows, int64_t cols, uint64_t seed) {
  return b.RandomWeight(rows, cols, 0.f, 0.5f, seed);
}

// Decode attention of B sessions at position 297 of 298-row caches, on both decode kernels.
absl::Status DecodeAttention(Backends& bs, bool small, nlohmann::json& out) {
  const int heads = small ? 4 : 32, hd = small ? 32 : 128, cap = 298, pos = 297;
  const vla::AttentionShape shape{heads, heads, hd, 1.0f / std::sqrt(float(hd)), true};
  for (Backend* db : {bs.fast, bs.per_head_decode.get()}) {
    if (db == nullptr) continue;
    const char* kernel = db == bs.fast ? "default (split over keys)" : "per_head";
    for (int sessions : {1, 8, 32}) {
      std::vector<vla::DecodeSession> ds;
      for (int s = 0; s < sessions; ++s) {
        auto k = RandomActivation(*db, cap, heads * hd, 11 + s);
        auto v = RandomActivation(*db, cap, heads * hd, 111 + s);
        if (!k.ok() || !v.ok()) return absl::InternalError("alloc failed");
        ds.push_back({*k, *v, pos, {}});
      }
      auto q = RandomActivation(*db, sessions, heads * hd, 1),
           kn = RandomActivation(*db, sessions, heads * hd, 2),
           vn = RandomActivation(*db, sessions, heads * hd, 3), o = db->Alloc(sessions, heads * hd);
      if (!q.ok() || !kn.ok() || !vn.ok() || !o.ok()) return absl::InternalError("alloc failed");
      const double t = TimeIt(*db, [&] { db->DecodeAttention(*q, *kn, *vn, ds, shape, *o); });
      const double gbs = sessions * 2.0 * (pos + 1) * heads * hd * 2 / t / 1e9;
      out["decode_attention"].push_back({{"kernel", kernel},
                                         {"sessions", sessions},
                                         {"keys", pos + 1},
                                         {"seconds", t},
                                         {"kv_GBps", gbs}});
      std::printf("decode attention %-26s B=%-3d %8.1f us  %6.0f GB/s of K/V\n", kernel, sessions,
                  t * 1e6, gbs);
    }
  }
  return absl::OkStatus();
}

// Self-attention over T rows of a fused QKV buffer (random), per attention kernel: the LLM
// prefill (causal) and the two towers' shapes.
absl::Status PrefillAttention(Backends& bs, bool small, nlohmann::json& out) {
  struct Shape {
    const char* name;
    int rows, heads, head_dim;
    bool causal;
  };
  const Shape shapes[] = {{"llm_prefill", 291, small ? 4 : 32, small ? 32 : 128, true},
                          {"dino", 261, small ? 4 : 16, small ? 16 : 64, false},
                          {"siglip", 256, small ? 4 : 16, small ? 24 : 72, false}};
  std::vector<std::pair<std::string, Backend*>> kernels;
  for (auto& [name, b] : bs.attention) kernels.emplace_back(name, b.get());
  if (kernels.empty()) kernels.emplace_back("default", bs.fast);
  for (const Shape& sh : shapes) {
    const int64_t w = int64_t{sh.heads} * sh.head_dim;
    const vla::AttentionShape shape{sh.heads, sh.heads, sh.head_dim,
                                    1.0f / std::sqrt(float(sh.head_dim)), sh.causal};
    std::vector<int32_t> qpos(sh.rows);
    for (int i = 0; i < sh.rows; ++i) qpos[i] = i;
    for (const auto& [kernel, pb] : kernels) {
      auto qkv = RandomActivation(*pb, sh.rows, 3 * w, 5);
      auto o = pb->Alloc(sh.rows, w);
      if (!qkv.ok() || !o.ok()) return absl::InternalError("alloc failed");
      const double t = TimeIt(*pb, [&] {
        pb->Attention(qkv->ColSlice(0, w), qpos, qkv->ColSlice(w, 2 * w),
                      qkv->ColSlice(2 * w, 3 * w), {}, shape, *o);
      });
      out["prefill_attention"].push_back({{"shape", sh.name},
                                          {"kernel", kernel},
                                          {"rows", sh.rows},
                                          {"heads", sh.heads},
                                          {"head_dim", sh.head_dim},
                                          {"seconds", t}});
      std::printf("attention %-11s T=%d H=%d hd=%-3d %-11s %8.1f us\n", sh.name, sh.rows, sh.heads,
                  sh.head_dim, kernel.c_str(), t * 1e6);
    }
  }
  return absl::OkStatus();
}

// RMSNorm + QKV and RMSNorm + gate/up + SiLU·mul at decode sizes: fused (default) vs composed.
absl::Status FusedDecodeProducts(Backends& bs, bool small, nlohmann::json& out) {
  const int64_t d = small ? 128 : 4096, m = small ? 344 : 11008;
  for (Backend* b : {bs.fast, bs.composed.get()}) {
    if (b == nullptr) continue;
    const char* path = b == bs.fast ? "default (fused)" : "composed";
    for (int64_t rows : {1, 2, 4, 8}) {
      auto x = RandomActivation(*b, rows, d, 9), g = b->RandomWeight(1, d, 1.f, 0.05f, 4);
      auto wqkv = b->RandomWeight(3 * d, d, 0.f, 0.02f, 7);
      auto wgu = b->RandomWeight(2 * m, d, 0.f, 0.02f, 8);
      auto qkv = b->Alloc(rows, 3 * d), mlp = b->Alloc(rows, m);
      if (!x.ok() || !g.ok() || !wqkv.ok() || !wgu.ok() || !qkv.ok() || !mlp.ok()) {
        return absl::InternalError("alloc failed");
      }
      const double t_qkv = TimeIt(*b, [&] { b->RmsNormMatMul(*x, *g, 1e-6f, *wqkv, *qkv); });
      const double t_gu = TimeIt(*b, [&] { b->RmsNormGateUp(*x, *g, 1e-6f, *wgu, *mlp); });
      out["fused_decode_products"].push_back({{"path", path},
                                              {"M", rows},
                                              {"rmsnorm_qkv_seconds", t_qkv},
                                              {"rmsnorm_gate_up_seconds", t_gu}});
      std::printf("decode M=%lld %-16s rmsnorm+qkv %8.1f us  rmsnorm+gate_up+silu %8.1f us\n",
                  static_cast<long long>(rows), path, t_qkv * 1e6, t_gu * 1e6);
    }
  }
  return absl::OkStatus();
}

}  // namespace

int main(int argc, char** argv) {
  vla::SetProgramUsage("vla-kernel-bench [--device=cuda] [--iters=N] [--json=FILE] [--small]");
  absl::ParseCommandLine(argc, argv);
  const bool small = absl::GetFlag(FLAGS_small);
  const std::string device = absl::GetFlag(FLAGS_device);
  auto fast = vla::MakeBackendFromSpec(device);
  if (!fast.ok()) return Fail(fast.status());
  Backends bs;
  bs.fast = fast->get();
  if (absl::Status s = MakeAlternatives(device, &bs); !s.ok()) return Fail(s);
  Backend& be = **fast;
  nlohmann::json out;
  out["device"] = be.name();
  out["iters"] = absl::GetFlag(FLAGS_iters);
  // The HBM ceiling: a 1 GiB device copy (2 GiB moved).
  {
    const int64_t cols = 4096, rows = small ? 256 : (1LL << 30) / 2 / cols;
    auto a = be.Alloc(rows, cols), b = be.Alloc(rows, cols);
    if (!a.ok() || !b.ok()) return Fail(a.ok() ? b.status() : a.status());
    const double t = TimeIt(be, [&] { be.Copy(*a, *b); });
    const double gbs = 2.0 * rows * cols * 2 / t / 1e9;
    out["copy"] = {{"bytes", rows * cols * 2}, {"seconds", t}, {"read_write_GBps", gbs}};
    std::printf("copy %.0f MiB: %.1f us, %.0f GB/s (read + write)\n", rows * cols * 2 / 1048576.0,
                t * 1e6, gbs);
  }
  const double ceiling_gbs = out["copy"]["read_write_GBps"].get<double>();

  const int64_t d = small ? 128 : 4096, m = small ? 344 : 11008, vocab = small ? 1088 : 32064;
  const std::vector<Projection> projections = {
      {"qkv", 3 * d, d}, {"o", d, d}, {"gate_up", 2 * m, d}, {"down", d, m}, {"lm_head", vocab, d}};

  // Decode projections: weight bytes over time.
  for (int64_t rows : {1, 2, 4, 8, 32}) {
    for (const Projection& p : projections) {
      for (Backend* b : {&be, bs.cublas_only.get()}) {
        if (b == nullptr) continue;
        auto w = b->RandomWeight(p.n, p.k, 0.f, 0.02f, 7);
        auto x = b->Alloc(rows, p.k), y = b->Alloc(rows, p.n);
        if (!w.ok() || !x.ok() || !y.ok()) return Fail(absl::InternalError("alloc failed"));
        const double t = TimeIt(*b, [&] { b->MatMul(*x, *w, Tensor(), *y); });
        const double gbs = p.n * p.k * 2.0 / t / 1e9;
        const std::string path = b == &be ? "default" : "cublaslt";
        out["decode_matmul"].push_back({{"name", p.name}, {"M", rows}, {"N", p.n}, {"K", p.k},
                                        {"path", path}, {"seconds", t}, {"weight_GBps", gbs},
                                        {"of_copy_ceiling", gbs / (ceiling_gbs / 2)}});
        std::printf("decode %-8s M=%-3lld %-8s %8.1f us  %6.0f GB/s  (%.0f%% of the copy rate)\n",
                    p.name, static_cast<long long>(rows), path.c_str(), t * 1e6, gbs,
                    100 * gbs / (ceiling_gbs / 2));
      }
    }
  }

  // Prefill projections: FLOP rate, with cuBLASLt's algorithm measured (default) and as its
  // heuristic's first choice.
  for (int64_t rows : {int64_t{261}, int64_t{291}, int64_t{32 * 291}}) {
    if (small && rows > 291) continue;
    for (const Projection& p : projections) {
      if (std::string(p.name) == "lm_head") continue;
      for (Backend* b : {&be, bs.heuristic_gemm.get()}) {
        if (b == nullptr) continue;
        const char* algo = b == &be ? "measured" : "heuristic";
        auto w = b->RandomWeight(p.n, p.k, 0.f, 0.02f, 7);
        auto x = RandomActivation(*b, rows, p.k, 6), y = b->Alloc(rows, p.n);
        if (!w.ok() || !x.ok() || !y.ok()) return Fail(absl::InternalError("alloc failed"));
        const double t = TimeIt(*b, [&] { b->MatMul(*x, *w, Tensor(), *y); });
        const double tf = 2.0 * rows * p.n * p.k / t / 1e12;
        out["prefill_matmul"].push_back({{"name", p.name},
                                         {"M", rows},
                                         {"N", p.n},
                                         {"K", p.k},
                                         {"algorithm", algo},
                                         {"seconds", t},
                                         {"TFLOPs", tf}});
        std::printf("prefill %-8s M=%-5lld %-9s %8.1f us  %6.1f TFLOP/s\n", p.name,
                    static_cast<long long>(rows), algo, t * 1e6, tf);
      }
    }
  }

  for (auto section : {DecodeAttention, PrefillAttention, FusedDecodeProducts}) {
    if (absl::Status s = section(bs, small, out); !s.ok()) return Fail(s);
  }

  // A launch: RMSNorm of one row.
  {
    auto x = be.Alloc(1, d), y = be.Alloc(1, d);
    auto w = be.RandomWeight(1, d, 1.f, 0.05f, 3);
    if (!x.ok() || !y.ok() || !w.ok()) return Fail(absl::InternalError("alloc failed"));
    const double t = TimeIt(be, [&] { be.RmsNorm(*x, *w, 1e-6f, *y); });
    out["launch_rmsnorm_1row_seconds"] = t;
    std::printf("rmsnorm 1 row (launch cost) %.2f us\n", t * 1e6);
  }

  if (const std::string path = absl::GetFlag(FLAGS_json); !path.empty()) {
    std::ofstream(path) << out.dump(2) << "\n";
  }
  return 0;
}
