// vla-kernel-bench: the kernel lab's report (design.md §8) — each hot op of an OpenVLA-7B step
// timed alone through the Backend, next to the ceiling it is bound by, measured in the same run:
//   - device copy bandwidth (a 1 GiB Copy: read + write bytes over time), the HBM ceiling;
//   - decode projections at M = 1, 8, 32 with the skinny GEMV on and off (cuBLASLt), as
//     weight bytes over time against that ceiling;
//   - prefill projections at M = 291 and 32 × 291 as TFLOP/s;
//   - decode attention (B sessions, 298 cached positions) and prefill attention;
//   - a one-row RMSNorm: the cost of a launch.
// Times are host wall time over `--iters` back-to-back launches after `--warmup`, with a
// Synchronize around each batch, so they include launch gaps as a decode pass sees them.
//
//   vla-kernel-bench --device=cuda --json=kernels.json
#include <chrono>
#include <cstdio>
#include <fstream>
#include <functional>
#include <string>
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

}  // namespace

int main(int argc, char** argv) {
  vla::SetProgramUsage("vla-kernel-bench [--device=cuda] [--iters=N] [--json=FILE] [--small]");
  absl::ParseCommandLine(argc, argv);
  const bool small = absl::GetFlag(FLAGS_small);
  const std::string device = absl::GetFlag(FLAGS_device);
  auto fast = vla::MakeBackendFromSpec(device);
  if (!fast.ok()) return Fail(fast.status());
  std::unique_ptr<Backend> cublas_only, second_attention;  // the split decode + tiled kernels
  if (device.rfind("cuda", 0) == 0) {
    const int index = device.size() > 5 ? std::atoi(device.c_str() + 5) : 0;
    auto b = vla::MakeCudaBackend(index, vla::CudaBackendOptions{.skinny_gemv = false});
    if (!b.ok()) return Fail(b.status());
    cublas_only = std::move(*b);
    auto s = vla::MakeCudaBackend(
        index, vla::CudaBackendOptions{.split_decode_attention = true, .tiled_attention = true});
    if (!s.ok()) return Fail(s.status());
    second_attention = std::move(*s);
  }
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
  for (int64_t rows : {1, 8, 32}) {
    for (const Projection& p : projections) {
      for (Backend* b : {&be, cublas_only.get()}) {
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

  // Prefill projections: FLOP rate.
  for (int64_t rows : {int64_t{291}, int64_t{32 * 291}}) {
    if (small && rows > 291) continue;
    for (const Projection& p : projections) {
      if (std::string(p.name) == "lm_head") continue;
      auto w = be.RandomWeight(p.n, p.k, 0.f, 0.02f, 7);
      auto x = be.Alloc(rows, p.k), y = be.Alloc(rows, p.n);
      if (!w.ok() || !x.ok() || !y.ok()) return Fail(absl::InternalError("alloc failed"));
      const double t = TimeIt(be, [&] { be.MatMul(*x, *w, Tensor(), *y); });
      const double tf = 2.0 * rows * p.n * p.k / t / 1e12;
      out["prefill_matmul"].push_back({{"name", p.name}, {"M", rows}, {"N", p.n}, {"K", p.k},
                                       {"seconds", t}, {"TFLOPs", tf}});
      std::printf("prefill %-8s M=%-5lld %8.1f us  %6.1f TFLOP/s\n", p.name,
                  static_cast<long long>(rows), t * 1e6, tf);
    }
  }

  // Attention: decode over B caches of 298 positions (both decode kernels: one block per
  // (row, head), and split over keys), and one prefill (per-row and tiled kernels).
  {
    const int heads = small ? 4 : 32, hd = small ? 32 : 128, cap = 298, pos = 297;
    const vla::AttentionShape shape{heads, heads, hd, 1.0f / std::sqrt(float(hd)), true};
    for (Backend* db : {&be, second_attention.get()}) {
      if (db == nullptr) continue;
      const char* kernel = db == &be ? "per_head" : "split_keys";
      for (int sessions : {1, 8, 32}) {
        std::vector<vla::DecodeSession> ds;
        for (int s = 0; s < sessions; ++s) {
          auto k = db->Alloc(cap, heads * hd), v = db->Alloc(cap, heads * hd);
          if (!k.ok() || !v.ok()) return Fail(absl::InternalError("alloc failed"));
          ds.push_back({*k, *v, pos, {}});
        }
        auto q = db->Alloc(sessions, heads * hd), kn = db->Alloc(sessions, heads * hd),
             vn = db->Alloc(sessions, heads * hd), o = db->Alloc(sessions, heads * hd);
        if (!q.ok() || !kn.ok() || !vn.ok() || !o.ok()) return Fail(absl::InternalError("alloc"));
        const double t = TimeIt(*db, [&] { db->DecodeAttention(*q, *kn, *vn, ds, shape, *o); });
        const double gbs = sessions * 2.0 * (pos + 1) * heads * hd * 2 / t / 1e9;
        out["decode_attention"].push_back({{"kernel", kernel},
                                           {"sessions", sessions},
                                           {"keys", pos + 1},
                                           {"seconds", t},
                                           {"kv_GBps", gbs}});
        std::printf("decode attention %-10s B=%-3d %8.1f us  %6.0f GB/s of K/V\n", kernel, sessions,
                    t * 1e6, gbs);
      }
    }
    const int T = 291;
    std::vector<int32_t> qpos(T);
    for (int i = 0; i < T; ++i) qpos[i] = i;
    const int64_t w = heads * hd;
    for (Backend* pb : {&be, second_attention.get()}) {
      if (pb == nullptr) continue;
      const char* kernel = pb == &be ? "per_row" : "tiled";
      auto qkv = pb->Alloc(T, 3 * heads * hd), o = pb->Alloc(T, heads * hd);
      if (!qkv.ok() || !o.ok()) return Fail(absl::InternalError("alloc failed"));
      const double t = TimeIt(*pb, [&] {
        pb->Attention(qkv->ColSlice(0, w), qpos, qkv->ColSlice(w, 2 * w),
                      qkv->ColSlice(2 * w, 3 * w), {}, shape, *o);
      });
      out["prefill_attention"].push_back({{"kernel", kernel}, {"rows", T}, {"seconds", t}});
      std::printf("prefill attention %-7s T=%d  %8.1f us\n", kernel, T, t * 1e6);
    }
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
