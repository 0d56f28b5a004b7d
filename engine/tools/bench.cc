// vla-bench: the OpenVLA policy step at full OpenVLA-7B shapes (random weights generated on the
// backend, no checkpoint), timed by stage, at several batch sizes and reuse settings.
//
//   vla-bench --device=cuda --batch=1,8,16,32 --steps=10 --warmup=3
//             --reuse=none,infoentropy --json=bench.json
//   vla-bench --device=cpu --tiny --batch=1,2 --steps=2 --warmup=1 --reuse=none,fixed:0.5
//
// One "step" is what Pipeline::Step does for a batch of B sessions (one per episode): host
// preprocessing of the 224x224 frames, the reuse policy (selection), both vision towers and the
// projector (OpenVlaModel::EncodeImages), the prefill over [BOS | 256 visual | 34 text]
// (291 positions, the length of the PyTorch anchor's prompt), then 6 decode passes: 7 greedy
// action tokens per session. Every device stage ends with Backend::Synchronize() before the host
// clock is read. `step_ms` is vision + prefill + decode (device work, what the PyTorch anchor
// times); `total_ms` adds the host preprocessing and selection.
//
// Reuse settings (--reuse, comma-separated; each is run at every batch size):
//   none             full recompute every step (the server's policy "none")
//   <policy>         a reuse policy of selection/ (infoentropy, vla_cache, visual_entropy,
//                    attention_entropy, static_combined) run exactly as the server runs it
//                    (server/engine_worker.cc): frames of a deterministic synthetic episode
//                    (a static textured table, fixed objects and a moving gripper, one episode
//                    per session), the previous step's attention statistics captured in the
//                    prefill, the plan made by selection::MakeTokenPlan with default params.
//                    Needs vla-bench linked with vla_selection (VLA_TOOLS_HAVE_SELECTION).
//   fixed:<f>        round(f * 256) visual tokens (a fixed spread pattern) reuse their cached K/V
//                    from layer 2 on (layers 0-1 full, as the policies' reuse_start_layer), every
//                    step after the first; no statistics are captured.
// The first step of every episode is a full prefill (t = 0); --warmup must be >= 1 for reuse.
//
// Floors (per step of a batch, from two ceilings measured on the GPU machine,
// shared/docs/gpu-machine.md: 3.0 TB/s device copy, 795 TFLOP/s bf16 GEMM; flags can change them):
//   vision   = max(B * tower+projector FLOPs / rate, vision weight bytes / bandwidth)
//   prefill  = max(B * prefill FLOPs / rate, LLM weight bytes / bandwidth)
//   decode   = per pass max(LLM weight bytes + B * KV bytes read, B * 2 * params) / ...
//   step     = vision + prefill + 6 decode passes
// The LLM weight bytes exclude embed_tokens (a decode pass reads B of its rows).
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <ctime>
#include <fstream>
#include <iostream>
#include <memory>
#include <numeric>
#include <optional>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "engine/backend.h"
#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/core/program_usage.h"
#include "engine/core/status_macros.h"
#include "engine/kv_cache/kv_cache.h"
#include "engine/openvla/action_decoder.h"
#include "engine/openvla/model.h"
#include "engine/openvla/pipeline.h"
#include "engine/openvla/preprocess.h"
#include "engine/openvla/reuse_plan.h"
#include "engine/tools/lib/tiny_model.h"
#include "nlohmann/json.hpp"

#if defined(VLA_TOOLS_HAVE_SELECTION)
#include "selection/policy.h"
#include "selection/token_plan.h"
#endif

#if defined(VLA_HAVE_CUDA) && __has_include(<cuda_runtime_api.h>)
#include <cuda_runtime_api.h>
#define VLA_BENCH_CUDART 1
#endif

ABSL_FLAG(std::string, device, "cpu", "cpu | cuda | cuda:N");
ABSL_FLAG(std::vector<std::string>, batch, std::vector<std::string>({"1", "8", "16", "32"}),
          "comma-separated batch sizes (concurrent sessions per step)");
ABSL_FLAG(int, steps, 10, "timed steps per (reuse, batch) run");
ABSL_FLAG(int, warmup, 3, "untimed steps before them (the episode's t = 0 is one of them)");
ABSL_FLAG(std::vector<std::string>, reuse, std::vector<std::string>({"none"}),
          "comma-separated: none | infoentropy (or another reuse policy) | fixed:<fraction>");
ABSL_FLAG(std::vector<std::string>, decode, std::vector<std::string>({"greedy"}),
          "decode modes to run: greedy, verify, verify_prefill, relaxed (comma list)");
ABSL_FLAG(int, hold_sessions, 0,
          "after the runs, allocate this many sessions' KV caches at once and report how many fit");
ABSL_FLAG(bool, cuda_graphs, true,
          "capture the decode passes as CUDA graphs (false: every op launched; for comparison)");
ABSL_FLAG(bool, cuda_split_decode_attention, true,
          "decode attention split over keys across blocks (CudaBackendOptions::"
          "split_decode_attention; false: one block per (row, head), for comparison)");
ABSL_FLAG(std::string, cuda_attention, "tensor_core",
          "kernel of the prefill and tower attention (CudaBackendOptions::attention_kernel): "
          "tensor_core | tiled | per_row");
ABSL_FLAG(bool, cuda_measure_gemms, true,
          "cuBLASLt algorithms measured per problem class (CudaBackendOptions::"
          "measure_gemm_algorithms; false: the heuristic's first choice, for comparison)");
ABSL_FLAG(bool, cuda_fused_gemv, true,
          "decode RMSNorm + QKV and RMSNorm + gate/up + SiLU·mul as one skinny kernel each "
          "(CudaBackendOptions::fused_gemv; false: the ops apart, for comparison)");
ABSL_FLAG(bool, tiny, false, "the tiny model's shapes instead of OpenVLA-7B (CPU smoke runs)");
ABSL_FLAG(std::string, json, "", "write the results as JSON to this path");
ABSL_FLAG(uint64_t, seed, 1, "seed of the random weights");
ABSL_FLAG(double, copy_bandwidth, 3.0e12,
          "device copy bandwidth for the floor, bytes/s (read + write; gpu-machine.md: 3.00 TB/s)");
ABSL_FLAG(double, gemm_rate, 795e12,
          "bf16 GEMM rate for the floor, FLOP/s (gpu-machine.md: 8192^3 GEMM at 795 TFLOP/s)");
ABSL_FLAG(double, card_memory_bytes, 80e9, "card memory for the sessions-that-fit estimate");
ABSL_FLAG(std::string, card, "",
          "card name for the JSON when the device properties cannot be read (e.g. nvidia-smi's)");

namespace vla::bench {
namespace {

using Clock = std::chrono::steady_clock;
using openvla::kNumVisualTokens;

double MsSince(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

// The Llama-2 ids of spec §5 test vector 1 (BOS first, trailing 29871): 35 ids, so the prompt is
// 1 + 256 + 34 = 291 positions like the PyTorch anchor's.
const std::vector<int> kPromptIds = {
    1,    512,  29901, 1724,  3158, 881,  278,   19964, 2125, 304,  5839, 701,
    278,  4628, 12580, 29880, 1546, 278,  15284, 322,   278,  364,  420,  9089,
    322,  2058, 372,   373,   278,  15284, 29973, 13,   3744, 29901, 29871};

checkpoint::OpenVlaConfig FullConfig() {
  checkpoint::OpenVlaConfig c;
  c.dino = checkpoint::Dinov2Large224Reg4();
  c.siglip = checkpoint::SiglipSo400m224();
  c.text = checkpoint::LlamaConfig();  // Llama-2-7B defaults
  c.text.vocab_size = 32064;
  c.pad_to_multiple_of = 64;
  checkpoint::ActionStats s;
  s.q01.assign(7, -1.0);
  s.q99.assign(7, 1.0);
  s.mask.assign(7, true);
  c.norm_stats["bench"] = s;
  return c;
}

// Prompt ids valid for `cfg`'s vocabulary (the real ids for 7B; folded into the tiny vocabulary).
std::vector<int> PromptIds(const checkpoint::OpenVlaConfig& cfg) {
  std::vector<int> ids = kPromptIds;
  const int v = cfg.action_vocab_size();
  for (size_t i = 1; i < ids.size(); ++i) {
    if (ids[i] >= v) ids[i] = 3 + ids[i] % (v - 3);
  }
  ids[0] = cfg.text.bos_token_id;
  return ids;
}

// ---------------------------------------------------------------- synthetic episode frames ----

uint32_t Hash(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}

// Frame t of episode `episode`: a textured table (static), three fixed objects, and a dark
// gripper that moves ~3 px per step along a closed curve. Most patches are identical to the
// previous frame's, as in a real manipulation episode.
openvla::RgbImage EpisodeFrame(int t, int episode) {
  constexpr int S = openvla::kImageSize;
  openvla::RgbImage img;
  img.width = img.height = S;
  img.pixels.resize(static_cast<size_t>(S) * S * 3);
  const double kPi = 3.14159265358979323846;
  const double phase = 2 * kPi * (t + 7 * episode) / 48.0;
  const int gx = 112 + static_cast<int>(std::lround(60 * std::cos(phase)));
  const int gy = 100 + static_cast<int>(std::lround(45 * std::sin(2 * phase)));
  struct Box {
    int x0, y0, x1, y1;
    uint8_t r, g, b;
  };
  const Box objects[3] = {{30, 150, 70, 190, 200, 40, 40},
                          {150, 160, 200, 200, 40, 60, 200},
                          {90 + 3 * (episode % 5), 30, 130, 60, 230, 200, 30}};
  for (int y = 0; y < S; ++y) {
    for (int x = 0; x < S; ++x) {
      uint8_t* p = &img.pixels[(static_cast<size_t>(y) * S + x) * 3];
      const uint32_t h = Hash(static_cast<uint32_t>((y / 3) * 977 + (x / 3) + 131 * episode));
      int r = 150 + (x * 40) / S + static_cast<int>(h & 15);
      int g = 110 + (y * 30) / S + static_cast<int>((h >> 4) & 15);
      int b = 80 + static_cast<int>((h >> 8) & 15);
      for (const Box& o : objects) {
        if (x >= o.x0 && x < o.x1 && y >= o.y0 && y < o.y1) {
          r = o.r;
          g = o.g;
          b = o.b;
        }
      }
      const int dx = x - gx, dy = y - gy;
      if (std::abs(dx) < 18 && dy > -30 && dy < 20) {  // gripper body and fingers
        const bool finger = dy > 0 && std::abs(dx) > 8;
        const bool body = dy <= 0;
        if (finger || body) {
          r = 40 + (h & 7);
          g = 40 + (h & 7);
          b = 48 + (h & 7);
        }
      }
      p[0] = static_cast<uint8_t>(std::clamp(r, 0, 255));
      p[1] = static_cast<uint8_t>(std::clamp(g, 0, 255));
      p[2] = static_cast<uint8_t>(std::clamp(b, 0, 255));
    }
  }
  return img;
}

// ------------------------------------------------------------------------------ statistics ----

struct Summary {
  double mean = 0, p50 = 0, p90 = 0, min = 0, max = 0;
};

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const double pos = q * (v.size() - 1);
  const size_t lo = static_cast<size_t>(std::floor(pos));
  const size_t hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (pos - lo) * (v[hi] - v[lo]);
}

Summary Summarize(const std::vector<double>& v) {
  Summary s;
  if (v.empty()) return s;
  s.mean = std::accumulate(v.begin(), v.end(), 0.0) / v.size();
  s.p50 = Percentile(v, 0.5);
  s.p90 = Percentile(v, 0.9);
  s.min = *std::min_element(v.begin(), v.end());
  s.max = *std::max_element(v.begin(), v.end());
  return s;
}

nlohmann::json ToJson(const Summary& s) {
  return {{"mean", s.mean}, {"p50", s.p50}, {"p90", s.p90}, {"min", s.min}, {"max", s.max}};
}

// ------------------------------------------------------------------------- analytic model ----

struct Costs {
  int64_t weight_elem_bytes = 0;  // bytes per weight element on this backend
  int64_t act_bytes = 0;          // bytes per activation / KV element
  double vision_weight_bytes = 0, projector_weight_bytes = 0, llm_weight_bytes = 0;
  double embed_bytes = 0, total_weight_bytes = 0;
  double llm_params_per_token = 0;   // weights a decoded token multiplies (no embedding)
  double vision_flops_per_image = 0;  // both towers up to their taken block + projector
};

double TowerFlops(const checkpoint::VisionTowerConfig& c) {
  const double P = c.num_patches(), T = P + c.num_prefix_tokens(), D = c.embed_dim;
  const double M = c.mlp_hidden, K = 3.0 * c.patch_size * c.patch_size;
  double f = 2 * P * K * D;
  const double per_block = 2 * T * D * 3 * D + 2 * T * D * D + 2 * 2 * T * D * M + 2 * 2 * T * T * D;
  return f + per_block * (c.taken_block + 1);
}

Costs ComputeCosts(const checkpoint::OpenVlaConfig& cfg, DType weight_dtype, DType act_dtype) {
  Costs c;
  c.weight_elem_bytes = static_cast<int64_t>(DTypeSize(weight_dtype));
  c.act_bytes = static_cast<int64_t>(DTypeSize(act_dtype));
  for (const auto& t : checkpoint::RequiredTensors(cfg)) {
    double n = 1;
    for (int64_t d : t.shape) n *= static_cast<double>(d);
    const double bytes = n * c.weight_elem_bytes;
    c.total_weight_bytes += bytes;
    if (t.name.rfind("vision_backbone.", 0) == 0) {
      c.vision_weight_bytes += bytes;
    } else if (t.name.rfind("projector.", 0) == 0) {
      c.projector_weight_bytes += bytes;
    } else if (t.name.find("embed_tokens") != std::string::npos) {
      c.embed_bytes += bytes;
    } else {
      c.llm_weight_bytes += bytes;
      if (t.shape.size() == 2 && t.shape[0] > 1) c.llm_params_per_token += n;  // matrices only
    }
  }
  const double F = cfg.fused_dim(), H4 = cfg.projector_hidden(), d = cfg.text.hidden_size;
  c.vision_flops_per_image = TowerFlops(cfg.dino) + TowerFlops(cfg.siglip) +
                             2.0 * kNumVisualTokens * (F * H4 + H4 * d + d * d);
  return c;
}

double FullPrefillFlops(const checkpoint::LlamaConfig& t, int n) {
  std::vector<int> rows(t.num_hidden_layers, n);
  std::vector<double> pairs(t.num_hidden_layers, static_cast<double>(n) * (n + 1) / 2);
  return openvla::PrefillFlops(t, rows, pairs);
}

// ------------------------------------------------------------------------- device memory ----

struct DeviceMemory {
  bool available = false;
  int device = 0;
  double total = 0;
  double min_free = 0;

  void Sample() {
#if defined(VLA_BENCH_CUDART)
    size_t free_b = 0, total_b = 0;
    if (cudaMemGetInfo(&free_b, &total_b) == cudaSuccess) {
      available = true;
      total = static_cast<double>(total_b);
      if (min_free == 0 || free_b < min_free) min_free = static_cast<double>(free_b);
    }
#endif
  }
  double used_now() {
#if defined(VLA_BENCH_CUDART)
    size_t free_b = 0, total_b = 0;
    if (cudaMemGetInfo(&free_b, &total_b) == cudaSuccess) {
      return static_cast<double>(total_b) - static_cast<double>(free_b);
    }
#endif
    return 0;
  }
  double peak_used() const { return available ? total - min_free : 0; }
};

std::string CardName(const std::string& device_flag, int device_index) {
#if defined(VLA_BENCH_CUDART)
  if (device_flag.rfind("cuda", 0) == 0) {
    cudaDeviceProp prop;
    if (cudaGetDeviceProperties(&prop, device_index) == cudaSuccess) return prop.name;
  }
#endif
  return "";
}

// --------------------------------------------------------------------------------- reuse ----

struct ReuseSetting {
  std::string name;  // as given
  enum Kind { kNone, kFixed, kPolicy } kind = kNone;
  double fraction = 0;
#if defined(VLA_TOOLS_HAVE_SELECTION)
  selection::PolicyKind policy = selection::PolicyKind::kNone;
  selection::PolicyParams params;
#endif
};

absl::StatusOr<ReuseSetting> ParseReuse(const std::string& s) {
  ReuseSetting r;
  r.name = s;
  if (s == "none") return r;
  if (s.rfind("fixed:", 0) == 0) {
    r.kind = ReuseSetting::kFixed;
    if (!absl::SimpleAtod(s.substr(6), &r.fraction) || r.fraction < 0 || r.fraction > 1) {
      return absl::InvalidArgumentError(
          absl::StrCat("--reuse=", s, ": fixed:<fraction> needs a fraction in [0, 1]"));
    }
    return r;
  }
#if defined(VLA_TOOLS_HAVE_SELECTION)
  ASSIGN_OR_RETURN(r.policy, selection::ParsePolicyKind(s));
  if (!selection::IsReusePolicy(r.policy)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--reuse=", s, ": only reuse policies (KV reuse across steps) are benchmarked here"));
  }
  r.kind = ReuseSetting::kPolicy;
  return r;
#else
  return absl::InvalidArgumentError(absl::StrCat(
      "--reuse=", s, ": this vla-bench was built without vla_selection "
      "(VLA_TOOLS_HAVE_SELECTION); use none or fixed:<fraction>"));
#endif
}

// One benchmark session: an episode with its KV cache and the policy's state between steps.
struct BenchSession {
  std::unique_ptr<kv_cache::KvCache> kv;
  int episode = 0;
  int t = 0;
  openvla::RgbImage prev_frame;
  bool have_prev = false;
  openvla::AttentionStats prev_stats;
  std::vector<double> prev_entropies;
  openvla::ReusePlan plan;
  openvla::AttentionCapture capture;
  std::vector<int> tokens;
  std::vector<int> prev_tokens;  // the previous step's tokens: the verify modes' draft
};

absl::StatusOr<openvla::DecodeMode> ParseDecodeMode(const std::string& s) {
  if (s == "greedy") return openvla::DecodeMode::kGreedy;
  if (s == "verify") return openvla::DecodeMode::kVerify;
  if (s == "verify_prefill") return openvla::DecodeMode::kVerifyInPrefill;
  if (s == "relaxed") return openvla::DecodeMode::kRelaxed;
  return absl::InvalidArgumentError(
      absl::StrCat("--decode=", s, ": expected greedy, verify, verify_prefill or relaxed"));
}

// The plan of this step for one session (the server's RunSteps, minus the staleness cap).
absl::Status MakePlan(const ReuseSetting& r, int num_layers, int num_text, BenchSession& s,
                      const openvla::RgbImage& frame) {
  s.plan = openvla::ReusePlan();
  s.capture = openvla::AttentionCapture();
  switch (r.kind) {
    case ReuseSetting::kNone:
      return absl::OkStatus();
    case ReuseSetting::kFixed: {
      if (s.t == 0) return absl::OkStatus();
      const int n = static_cast<int>(std::lround(r.fraction * kNumVisualTokens));
      if (n == 0) return absl::OkStatus();
      const int stop = std::min(2, num_layers - 1);
      s.plan.stop_layer.assign(kNumVisualTokens, openvla::kNeverStops);
      s.plan.drop.assign(kNumVisualTokens, 0);
      for (int i = 0; i < n; ++i) s.plan.stop_layer[(i * 97) % kNumVisualTokens] = stop;
      return absl::OkStatus();
    }
    case ReuseSetting::kPolicy: {
#if defined(VLA_TOOLS_HAVE_SELECTION)
      selection::StepInputs in;
      in.t = s.t;
      if (s.have_prev) in.prev_rgb = s.prev_frame.pixels;
      in.cur_rgb = frame.pixels;
      in.num_layers = num_layers;
      in.num_text = num_text;
      in.mean_text_to_vision = s.prev_stats.text_to_vision_mean;
      for (size_t i = 0; i < s.prev_stats.layers.size(); ++i) {
        in.layer_text_to_vision.push_back(
            {s.prev_stats.layers[i], s.prev_stats.layer_text_to_vision[i]});
      }
      in.layer_entropies = s.prev_entropies;
      ASSIGN_OR_RETURN(selection::TokenPlan tp, selection::MakeTokenPlan(r.policy, r.params, in));
      if (!tp.IsFull() || tp.NumSkipped() > 0) {
        s.plan.stop_layer.assign(tp.skip_from.begin(), tp.skip_from.end());
        s.plan.drop.resize(kNumVisualTokens);
        for (int i = 0; i < kNumVisualTokens; ++i) {
          s.plan.drop[i] = tp.mode[i] == selection::SkipMode::kDrop;
        }
      }
      const auto req = selection::RequiredStatistics(r.policy, r.params, num_layers);
      s.capture.text_to_vision_mean = req.mean_text_to_vision;
      s.capture.layers = req.layers;
      s.capture.layer_entropy = req.layer_entropies;
      return absl::OkStatus();
#else
      return absl::InternalError("no selection library");
#endif
    }
  }
  return absl::OkStatus();
}

// ------------------------------------------------------------------------------- one run ----

struct RunResult {
  nlohmann::json json;
  double step_p50 = 0, total_p50 = 0, floor_step = 0, actions_per_s = 0, reused_mean = 0;
};

absl::StatusOr<RunResult> RunOne(openvla::OpenVlaModel& model, Backend& be, const Costs& costs,
                                 const ReuseSetting& reuse, const std::string& decode_name,
                                 openvla::DecodeMode decode_mode, int B, int steps, int warmup,
                                 DeviceMemory& mem) {
  const auto& cfg = model.config();
  const auto& t = cfg.text;
  const std::vector<int> ids = PromptIds(cfg);
  const int n = openvla::OpenVlaModel::PromptLength(static_cast<int>(ids.size()));
  const int num_text = n - 1 - kNumVisualTokens;
  const int kvd = t.num_key_value_heads * t.head_dim();
  const int capacity = n + openvla::kActionTokens;
  const int64_t kv_bytes = kv_cache::KvPool::BytesFor(t.num_hidden_layers, capacity, kvd,
                                                      be.activation_dtype());
  auto pool = kv_cache::KvPool::Create(&be, kv_bytes * B);
  std::vector<BenchSession> sessions(B);
  for (int b = 0; b < B; ++b) {
    ASSIGN_OR_RETURN(sessions[b].kv, pool->Acquire(t.num_hidden_layers, capacity, kvd));
    sessions[b].episode = b;
  }

  const int decode_passes = openvla::kActionTokens - 1;
  std::vector<double> step_ms, total_ms, pre_ms, sel_ms, vis_ms, prefill_ms, decode_ms;
  std::vector<std::vector<double>> pass_ms(decode_passes);
  std::vector<double> flops_mean, reused, affected_per_step, passes_run, accepted_run;
  std::vector<int> tokens0;
  std::vector<double> action0;
  for (int step = 0; step < warmup + steps; ++step) {
    const bool timed = step >= warmup;
    // Frames of this step (generation is the simulator's, not timed).
    std::vector<openvla::RgbImage> frames(B);
    for (int b = 0; b < B; ++b) frames[b] = EpisodeFrame(sessions[b].t, sessions[b].episode);

    const auto t_total = Clock::now();
    auto t0 = Clock::now();
    std::vector<std::vector<float>> pixels(B);
    std::vector<const std::vector<float>*> px(B);
    for (int b = 0; b < B; ++b) {
      ASSIGN_OR_RETURN(pixels[b], openvla::NormalizeForTowers(frames[b]));
      px[b] = &pixels[b];
    }
    const double t_pre = MsSince(t0);

    t0 = Clock::now();
    double affected = 0;
    for (int b = 0; b < B; ++b) {
      RETURN_IF_ERROR(MakePlan(reuse, t.num_hidden_layers, num_text, sessions[b], frames[b]));
      affected += sessions[b].plan.NumAffected();
    }
    const double t_sel = MsSince(t0);

    const auto t_step = Clock::now();
    t0 = Clock::now();
    ASSIGN_OR_RETURN(Tensor visual, model.EncodeImages(px));
    RETURN_IF_ERROR(be.Synchronize());
    const double t_vis = MsSince(t0);
    if (timed) mem.Sample();

    t0 = Clock::now();
    std::vector<openvla::PrefillItem> pre(B);
    for (int b = 0; b < B; ++b) {
      pre[b].kv = sessions[b].kv.get();
      pre[b].visual = visual.RowSlice(static_cast<int64_t>(b) * kNumVisualTokens,
                                      static_cast<int64_t>(b + 1) * kNumVisualTokens);
      pre[b].text_ids = ids;
      pre[b].plan = sessions[b].plan.empty() ? nullptr : &sessions[b].plan;
      const auto& cap = sessions[b].capture;
      const bool want = cap.text_to_vision_mean || cap.layer_entropy || !cap.layers.empty();
      pre[b].capture = want ? &cap : nullptr;
      if (decode_mode == openvla::DecodeMode::kVerifyInPrefill &&
          static_cast<int>(sessions[b].prev_tokens.size()) == openvla::kActionTokens) {
        pre[b].draft = std::span<const int>(sessions[b].prev_tokens.data(), decode_passes);
      }
    }
    RETURN_IF_ERROR(model.Prefill(pre));
    RETURN_IF_ERROR(be.Synchronize());
    const double t_prefill = MsSince(t0);
    if (timed) mem.Sample();

    std::vector<openvla::DecodeItem> dec(B);
    for (int b = 0; b < B; ++b) {
      dec[b].kv = pre[b].kv;
      dec[b].plan = pre[b].plan;
      dec[b].token = pre[b].next_token;
      dec[b].position = n;
      sessions[b].tokens.assign(1, pre[b].next_token);
    }
    std::vector<double> passes(decode_passes);
    const auto t_dec = Clock::now();
    double step_passes = decode_passes, step_accepted = 0;
    if (decode_mode == openvla::DecodeMode::kGreedy) {
      for (int k = 0; k < decode_passes; ++k) {
        t0 = Clock::now();
        RETURN_IF_ERROR(model.Decode(dec));
        RETURN_IF_ERROR(be.Synchronize());
        passes[k] = MsSince(t0);
        for (int b = 0; b < B; ++b) {
          sessions[b].tokens.push_back(dec[b].next_token);
          dec[b].token = dec[b].next_token;
          dec[b].position++;
        }
      }
    } else {
      // The engine's multi-token verification (Pipeline::Step's decode, verbatim in effect).
      std::vector<openvla::DraftOptions> options(B);
      std::vector<std::vector<int>> drafts(B), tokens(B);
      int prefill_accepted = 0;
      for (int b = 0; b < B; ++b) {
        options[b].speculate = true;
        options[b].relaxed_bins = decode_mode == openvla::DecodeMode::kRelaxed ? 9 : -1;
        if (static_cast<int>(sessions[b].prev_tokens.size()) == openvla::kActionTokens) {
          drafts[b] = sessions[b].prev_tokens;
        }
        if (!pre[b].draft.empty()) {
          std::vector<int> fed = {ids.back()}, pred = {pre[b].next_token};
          fed.insert(fed.end(), pre[b].draft.begin(), pre[b].draft.end());
          pred.insert(pred.end(), pre[b].draft_next_tokens.begin(),
                      pre[b].draft_next_tokens.end());
          prefill_accepted +=
              openvla::AcceptDraft(fed, pred, openvla::kActionTokens, -1, &tokens[b]);
        } else {
          tokens[b] = {pre[b].next_token};
        }
      }
      std::vector<int> run_passes, accepted;
      RETURN_IF_ERROR(model.VerifyDecode(dec, openvla::kActionTokens, options, &drafts, &tokens,
                                         &run_passes, &accepted));
      RETURN_IF_ERROR(be.Synchronize());
      step_passes = 0;
      step_accepted = prefill_accepted;
      for (int b = 0; b < B; ++b) {
        sessions[b].tokens = tokens[b];
        step_passes = std::max(step_passes, static_cast<double>(run_passes[b]));
        step_accepted += accepted[b];
      }
      step_accepted /= B;
    }
    const double t_decode = MsSince(t_dec);
    const double t_s = MsSince(t_step);
    if (timed) mem.Sample();

    // Action decoding and the policy's state for the next step (host, part of the total).
    for (int b = 0; b < B; ++b) {
      BenchSession& s = sessions[b];
      ASSIGN_OR_RETURN(openvla::DecodedAction act,
                       openvla::DecodeActionTokens(s.tokens, cfg, cfg.norm_stats.begin()->first));
      if (b == 0) {
        tokens0 = s.tokens;
        action0 = act.action;
      }
      s.prev_stats = std::move(pre[b].stats);
      s.prev_entropies.assign(s.prev_stats.layer_entropy.begin(), s.prev_stats.layer_entropy.end());
      s.prev_frame = std::move(frames[b]);
      s.prev_tokens = s.tokens;
      s.have_prev = true;
      s.t++;
    }
    const double t_tot = MsSince(t_total);

    if (timed) {
      step_ms.push_back(t_s);
      total_ms.push_back(t_tot);
      pre_ms.push_back(t_pre);
      sel_ms.push_back(t_sel);
      vis_ms.push_back(t_vis);
      prefill_ms.push_back(t_prefill);
      decode_ms.push_back(t_decode);
      if (decode_mode == openvla::DecodeMode::kGreedy) {
        for (int k = 0; k < decode_passes; ++k) pass_ms[k].push_back(passes[k]);
      }
      double f = 0;
      for (const auto& p : pre) f += p.flops;
      flops_mean.push_back(f / B);
      reused.push_back(affected / B);
      passes_run.push_back(step_passes);
      accepted_run.push_back(step_accepted);
    }
    std::fprintf(stderr, "  [%s B=%d] step %d%s: %.2f ms (vision %.2f, prefill %.2f, decode %.2f), "
                 "%.1f tokens reused\n", reuse.name.c_str(), B, step, timed ? "" : " (warmup)", t_s,
                 t_vis, t_prefill, t_decode, affected / B);
  }

  // Floors.
  const double bw = absl::GetFlag(FLAGS_copy_bandwidth), rate = absl::GetFlag(FLAGS_gemm_rate);
  const double full_flops = FullPrefillFlops(t, n);
  const double mean_flops = Summarize(flops_mean).mean;
  const double floor_vision =
      std::max(B * costs.vision_flops_per_image / rate,
               (costs.vision_weight_bytes + costs.projector_weight_bytes) / bw) * 1e3;
  const double floor_prefill_full = std::max(B * full_flops / rate, costs.llm_weight_bytes / bw) * 1e3;
  const double floor_prefill = std::max(B * mean_flops / rate, costs.llm_weight_bytes / bw) * 1e3;
  std::vector<double> floor_pass(decode_passes);
  double floor_decode = 0;
  for (int k = 0; k < decode_passes; ++k) {
    const double keys = n + k + 1;
    const double kv_read = 2.0 * t.num_hidden_layers * keys * kvd * costs.act_bytes;
    const double bytes = costs.llm_weight_bytes + B * kv_read;
    const double flops = B * (2 * costs.llm_params_per_token +
                              2.0 * 2.0 * keys * t.hidden_size * t.num_hidden_layers);
    floor_pass[k] = std::max(bytes / bw, flops / rate) * 1e3;
    floor_decode += floor_pass[k];
  }
  const double floor_step = floor_vision + floor_prefill + floor_decode;
  const double floor_step_full = floor_vision + floor_prefill_full + floor_decode;

  RunResult rr;
  const Summary ss = Summarize(step_ms);
  rr.step_p50 = ss.p50;
  rr.total_p50 = Summarize(total_ms).p50;
  rr.floor_step = floor_step;
  rr.actions_per_s = ss.p50 > 0 ? B * 1e3 / ss.p50 : 0;
  rr.reused_mean = Summarize(reused).mean;
  nlohmann::json stages = {
      {"preprocess_host", ToJson(Summarize(pre_ms))},
      {"selection_host", ToJson(Summarize(sel_ms))},
      {"vision_and_projector", ToJson(Summarize(vis_ms))},
      {"prefill", ToJson(Summarize(prefill_ms))},
      {"decode_total", ToJson(Summarize(decode_ms))},
  };
  nlohmann::json passes = nlohmann::json::array();
  for (int k = 0; k < decode_passes && decode_mode == openvla::DecodeMode::kGreedy; ++k) {
    nlohmann::json p = ToJson(Summarize(pass_ms[k]));
    p["pass"] = k + 1;
    p["floor_ms"] = floor_pass[k];
    passes.push_back(p);
  }
  stages["decode_passes"] = passes;
  rr.json = {
      {"reuse", reuse.name},
      {"decode", decode_name},
      {"decode_passes_per_step_mean", Summarize(passes_run).mean},
      {"decode_passes_note", "passes the batch ran per step (the most any session needed)"},
      {"draft_tokens_accepted_mean", Summarize(accepted_run).mean},
      {"batch", B},
      {"steps", steps},
      {"warmup", warmup},
      {"prompt_length", n},
      {"step_ms", ToJson(ss)},
      {"total_ms", ToJson(Summarize(total_ms))},
      {"stages_ms", stages},
      {"actions_per_s", rr.actions_per_s},
      {"actions_per_s_mean", ss.mean > 0 ? B * 1e3 / ss.mean : 0},
      {"action_note", "one action (7 tokens) per session per step; step_ms p50 of the batch"},
      {"prefill_flops_per_session_full", full_flops},
      {"prefill_flops_per_session_mean", mean_flops},
      {"reused_visual_tokens_mean", rr.reused_mean},
      {"floor_ms",
       {{"vision_and_projector", floor_vision},
        {"prefill", floor_prefill},
        {"prefill_full_recompute", floor_prefill_full},
        {"decode_total", floor_decode},
        {"step", floor_step},
        {"step_full_recompute", floor_step_full}}},
      {"ratio_to_floor", floor_step > 0 ? ss.p50 / floor_step : 0},
      {"ratio_to_full_recompute_floor", floor_step_full > 0 ? ss.p50 / floor_step_full : 0},
      {"session0_tokens", tokens0},
      {"session0_action", action0},
  };
  if (mem.available) rr.json["peak_device_bytes_sampled"] = mem.peak_used();
  return rr;
}

std::string UtcNow() {
  std::time_t now = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&now, &tm);
  char buf[32];
  std::strftime(buf, sizeof(buf), "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

int Main(int argc, char** argv) {
  std::string command;
  for (int i = 0; i < argc; ++i) absl::StrAppend(&command, i ? " " : "", argv[i]);
  vla::SetProgramUsage(
      "vla-bench [--device=cpu|cuda[:N]] [--batch=1,8,16,32] [--steps=N] [--warmup=N] "
      "[--reuse=none,infoentropy,fixed:F] [--tiny] [--json=PATH]");
  absl::ParseCommandLine(argc, argv);
  const std::string device = absl::GetFlag(FLAGS_device);
  const int steps = absl::GetFlag(FLAGS_steps), warmup = absl::GetFlag(FLAGS_warmup);
  if (steps < 1 || warmup < 0) {
    std::cerr << "vla-bench: --steps must be >= 1 and --warmup >= 0\n";
    return 2;
  }
  std::vector<int> batches;
  for (const std::string& s : absl::GetFlag(FLAGS_batch)) {
    int b = 0;
    if (!absl::SimpleAtoi(s, &b) || b < 1) {
      std::cerr << "vla-bench: --batch: \"" << s << "\" is not a positive integer\n";
      return 2;
    }
    batches.push_back(b);
  }
  std::vector<ReuseSetting> reuses;
  for (const std::string& s : absl::GetFlag(FLAGS_reuse)) {
    auto r = ParseReuse(s);
    if (!r.ok()) {
      std::cerr << "vla-bench: " << r.status().message() << "\n";
      return 2;
    }
    if (r->kind != ReuseSetting::kNone && warmup < 1) {
      std::cerr << "vla-bench: --reuse=" << s << " needs --warmup >= 1 (t = 0 is a full prefill)\n";
      return 2;
    }
    reuses.push_back(*r);
  }

  // Backend.
  int device_index = 0;
  std::unique_ptr<Backend> backend;
  if (device == "cpu") {
    backend = MakeCpuBackend();
  } else if (device == "cuda" || device.rfind("cuda:", 0) == 0) {
    if (device.size() > 5 && !absl::SimpleAtoi(device.substr(5), &device_index)) {
      std::cerr << "vla-bench: --device=" << device << ": expected cuda:N\n";
      return 2;
    }
    CudaBackendOptions options;
    if (!absl::GetFlag(FLAGS_cuda_graphs)) options.max_graphs = 0;
    options.split_decode_attention = absl::GetFlag(FLAGS_cuda_split_decode_attention);
    options.fused_gemv = absl::GetFlag(FLAGS_cuda_fused_gemv);
    options.measure_gemm_algorithms = absl::GetFlag(FLAGS_cuda_measure_gemms);
    const std::string kernel = absl::GetFlag(FLAGS_cuda_attention);
    if (kernel == "tensor_core") {
      options.attention_kernel = CudaAttentionKernel::kTensorCore;
    } else if (kernel == "tiled") {
      options.attention_kernel = CudaAttentionKernel::kTiled;
    } else if (kernel == "per_row") {
      options.attention_kernel = CudaAttentionKernel::kPerRow;
    } else {
      std::cerr << "vla-bench: --cuda_attention=" << kernel
                << ": expected tensor_core|tiled|per_row\n";
      return 2;
    }
    auto b = MakeCudaBackend(device_index, options);
    if (!b.ok()) {
      std::cerr << "vla-bench: " << b.status() << "\n";
      return 1;
    }
    backend = std::move(*b);
  } else {
    std::cerr << "vla-bench: --device=" << device << ": expected cpu|cuda[:N]\n";
    return 2;
  }

  checkpoint::OpenVlaConfig cfg;
  if (absl::GetFlag(FLAGS_tiny)) {
    cfg = tools::TinyOpenVlaConfig();
  } else {
    cfg = FullConfig();
  }
  DeviceMemory mem;
  mem.device = device_index;
  const double used_before = mem.used_now();

  // Weight format of this backend, read off a 1x1 random weight.
  auto probe = backend->RandomWeight(1, 1, 0.0f, 1.0f, 0);
  if (!probe.ok()) {
    std::cerr << "vla-bench: " << probe.status() << "\n";
    return 1;
  }
  const Costs costs = ComputeCosts(cfg, probe->dtype(), backend->activation_dtype());
  const std::string weight_dtype = DTypeName(probe->dtype());
  probe = Tensor();

  std::fprintf(stderr, "vla-bench: %s model, %.2f GB of weights on %s; generating them...\n",
               absl::GetFlag(FLAGS_tiny) ? "tiny" : "OpenVLA-7B-shaped",
               costs.total_weight_bytes / 1e9, backend->name().c_str());
  auto t0 = Clock::now();
  auto model_or = openvla::OpenVlaModel::CreateRandom(cfg, backend.get(), absl::GetFlag(FLAGS_seed));
  if (!model_or.ok()) {
    std::cerr << "vla-bench: " << model_or.status() << "\n";
    return 1;
  }
  std::unique_ptr<openvla::OpenVlaModel> model = std::move(*model_or);
  if (absl::Status s = backend->Synchronize(); !s.ok()) {
    std::cerr << "vla-bench: " << s << "\n";
    return 1;
  }
  const double create_ms = MsSince(t0);
  const double used_after_weights = mem.used_now();
  std::fprintf(stderr, "vla-bench: weights ready in %.0f ms\n", create_ms);

  const auto& t = cfg.text;
  const std::vector<int> ids = PromptIds(cfg);
  const int n = openvla::OpenVlaModel::PromptLength(static_cast<int>(ids.size()));
  const int kvd = t.num_key_value_heads * t.head_dim();
  const int capacity = n + openvla::kActionTokens;
  const int64_t kv_bytes = kv_cache::KvPool::BytesFor(t.num_hidden_layers, capacity, kvd,
                                                      backend->activation_dtype());
  const double card_mem = absl::GetFlag(FLAGS_card_memory_bytes);
  std::string card = CardName(device, device_index);
  if (card.empty()) card = absl::GetFlag(FLAGS_card);
  if (card.empty()) card = device == "cpu" ? "cpu" : "unknown";

  nlohmann::json out = {
      {"tool", "vla-bench"},
      {"schema", 1},
      {"date", UtcNow()},
      {"command", command},
      {"device", device},
      {"backend", backend->name()},
      {"cuda_graphs", device != "cpu" && absl::GetFlag(FLAGS_cuda_graphs)},
      {"cuda_split_decode_attention",
       device != "cpu" && absl::GetFlag(FLAGS_cuda_split_decode_attention)},
      {"cuda_attention", device != "cpu" ? absl::GetFlag(FLAGS_cuda_attention) : "-"},
      {"cuda_fused_gemv", device != "cpu" && absl::GetFlag(FLAGS_cuda_fused_gemv)},
      {"cuda_measure_gemms", device != "cpu" && absl::GetFlag(FLAGS_cuda_measure_gemms)},
      {"card", card},
      {"model", absl::GetFlag(FLAGS_tiny) ? "tiny (engine/tools/lib/tiny_model.h), random weights"
                                          : "OpenVLA-7B shapes, random weights on the backend"},
      {"config",
       {{"dino", {{"embed_dim", cfg.dino.embed_dim}, {"blocks_run", cfg.dino.taken_block + 1}}},
        {"siglip",
         {{"embed_dim", cfg.siglip.embed_dim}, {"blocks_run", cfg.siglip.taken_block + 1}}},
        {"llm",
         {{"hidden", t.hidden_size},
          {"layers", t.num_hidden_layers},
          {"heads", t.num_attention_heads},
          {"kv_heads", t.num_key_value_heads},
          {"intermediate", t.intermediate_size},
          {"vocab", t.vocab_size}}},
        {"prompt_length", n},
        {"text_ids_incl_bos", ids.size()},
        {"action_tokens", openvla::kActionTokens}}},
      {"weights",
       {{"bytes_total", costs.total_weight_bytes},
        {"bytes_vision", costs.vision_weight_bytes},
        {"bytes_projector", costs.projector_weight_bytes},
        {"bytes_llm_per_decode_pass", costs.llm_weight_bytes},
        {"bytes_embed_tokens", costs.embed_bytes},
        {"element_bytes", costs.weight_elem_bytes},
        {"create_ms", create_ms}}},
      {"kv",
       {{"bytes_per_session", kv_bytes},
        {"capacity_positions", capacity},
        {"card_memory_bytes", card_mem},
        {"sessions_in_card_memory_kv_only", std::floor(card_mem / kv_bytes)},
        {"sessions_in_card_memory_after_weights",
         std::max(0.0, std::floor((card_mem - costs.total_weight_bytes) / kv_bytes))},
        {"note",
         "derived from the KV bytes per session (2 x layers x capacity x kv_dim x "
         "element size), not measured; 'after_weights' subtracts the weight bytes only "
         "(no activations, workspace or allocator overhead)"}}},
      {"ceilings",
       {{"copy_bytes_per_s", absl::GetFlag(FLAGS_copy_bandwidth)},
        {"gemm_flops_per_s", absl::GetFlag(FLAGS_gemm_rate)},
        {"source", "shared/docs/gpu-machine.md (measured on the H100 of the GPU machine)"}}},
      {"analytic",
       {{"vision_and_projector_flops_per_image", costs.vision_flops_per_image},
        {"prefill_flops_per_session_full", FullPrefillFlops(t, n)},
        {"llm_params_per_token", costs.llm_params_per_token}}},
  };
  out["weight_dtype"] = weight_dtype;
  out["activation_dtype"] = DTypeName(backend->activation_dtype());
  if (mem.available || used_after_weights > 0) {
    out["device_memory"] = {{"used_before_weights_bytes", used_before},
                            {"used_after_weights_bytes", used_after_weights}};
  }
  {
    rusage ru{};
    getrusage(RUSAGE_SELF, &ru);
    out["host_peak_rss_bytes_after_weights"] = static_cast<double>(ru.ru_maxrss) * 1024.0;
  }

  nlohmann::json runs = nlohmann::json::array();
  std::vector<std::string> table;
  bool failed = false;
  std::vector<std::pair<std::string, openvla::DecodeMode>> decodes;
  for (const std::string& d : absl::GetFlag(FLAGS_decode)) {
    auto m = ParseDecodeMode(d);
    if (!m.ok()) {
      std::cerr << "vla-bench: " << m.status().message() << "\n";
      return 2;
    }
    decodes.push_back({d, *m});
  }
  for (const auto& [decode_name, decode_mode] : decodes) {
  for (const ReuseSetting& r : reuses) {
    for (int B : batches) {
      DeviceMemory run_mem;
      run_mem.device = device_index;
      auto rr = RunOne(*model, *backend, costs, r, decode_name, decode_mode, B, steps, warmup,
                       run_mem);
      const std::string label = absl::StrCat(r.name, "/", decode_name);
      if (!rr.ok()) {
        std::cerr << "vla-bench: " << label << " batch " << B << ": " << rr.status() << "\n";
        runs.push_back({{"reuse", r.name}, {"decode", decode_name}, {"batch", B},
                        {"error", rr.status().ToString()}});
        failed = true;
        continue;
      }
      runs.push_back(rr->json);
      table.push_back(absl::StrFormat("%-22s %5d %10.2f %10.2f %10.2f %8.2fx %10.1f %8.1f %6.2f",
                                      label, B, rr->step_p50, rr->total_p50, rr->floor_step,
                                      rr->floor_step > 0 ? rr->step_p50 / rr->floor_step : 0.0,
                                      rr->actions_per_s, rr->reused_mean,
                                      rr->json["decode_passes_per_step_mean"].get<double>()));
      // Write after every run so a run cut short by a timeout leaves what it had.
      if (!absl::GetFlag(FLAGS_json).empty()) {
        nlohmann::json partial = out;
        partial["runs"] = runs;
        std::ofstream f(absl::GetFlag(FLAGS_json));
        f << partial.dump(2) << "\n";
      }
    }
  }
  }
  // Live sessions held at once: KV caches allocated until the count or the memory runs out.
  if (const int want = absl::GetFlag(FLAGS_hold_sessions); want > 0) {
    auto pool = kv_cache::KvPool::Create(backend.get(), int64_t{1} << 62);
    std::vector<std::unique_ptr<kv_cache::KvCache>> held;
    std::string stop = "all allocated";
    for (int i = 0; i < want; ++i) {
      auto kv = pool->Acquire(t.num_hidden_layers, capacity, kvd);
      if (!kv.ok()) {
        stop = kv.status().ToString();
        break;
      }
      held.push_back(std::move(*kv));
    }
    const absl::Status sync = backend->Synchronize();
    out["held_sessions"] = {{"requested", want},
                            {"held", held.size()},
                            {"kv_bytes_held", static_cast<double>(pool->used_bytes())},
                            {"device_used_bytes", mem.used_now()},
                            {"stopped_by", sync.ok() ? stop : sync.ToString()}};
    std::fprintf(stderr, "vla-bench: held %zu of %d sessions' KV caches at once (%.1f GB)\n",
                 held.size(), want, pool->used_bytes() / 1e9);
  }
  out["runs"] = runs;
  const Backend::GraphStats gs = backend->graph_stats();
  out["graph_scopes"] = {{"captures", gs.captures}, {"replays", gs.replays}, {"aborts", gs.aborts}};
  {
    rusage ru{};
    getrusage(RUSAGE_SELF, &ru);
    out["host_peak_rss_bytes"] = static_cast<double>(ru.ru_maxrss) * 1024.0;
  }
  if (!absl::GetFlag(FLAGS_json).empty()) {
    std::ofstream f(absl::GetFlag(FLAGS_json));
    f << out.dump(2) << "\n";
    if (!f) {
      std::cerr << "vla-bench: could not write " << absl::GetFlag(FLAGS_json) << "\n";
      return 1;
    }
  }
  std::printf("vla-bench: %s, %s, prompt %d positions, KV %.2f MB/session (%.0f sessions in %.0f GB "
              "from KV bytes alone)\n",
              card.c_str(), backend->name().c_str(), n, kv_bytes / 1e6,
              std::floor(card_mem / kv_bytes), card_mem / 1e9);
  std::printf("%-22s %5s %10s %10s %10s %9s %10s %8s %6s\n", "reuse/decode", "batch", "step_p50",
              "total_p50", "floor_ms", "x_floor", "actions/s", "reused", "passes");
  for (const auto& line : table) std::printf("%s\n", line.c_str());
  return failed ? 1 : 0;
}

}  // namespace
}  // namespace vla::bench

int main(int argc, char** argv) { return vla::bench::Main(argc, argv); }
