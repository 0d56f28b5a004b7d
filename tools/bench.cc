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
//                    attention_entropy, static_combined) planned by the server's own planner
//                    (episode/step_planner.h: PlanStep and CommitStep on each session's
//                    ReuseState) with default params and no staleness cap, on frames of a
//                    deterministic synthetic episode (a static textured table, fixed objects and
//                    a moving gripper, one episode per session), the previous step's attention
//                    statistics captured in the prefill.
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
#include <span>
#include <string>
#include <utility>
#include <variant>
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
#include "tools/lib/tiny_model.h"
#include "nlohmann/json.hpp"

#include "episode/episode_types.h"
#include "episode/step_planner.h"
#include "selection/policy.h"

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
ABSL_FLAG(bool, cuda_measure_gemms, false,
          "cuBLASLt algorithms measured per problem class (CudaBackendOptions::"
          "measure_gemm_algorithms; false: the heuristic's first choice, for comparison)");
ABSL_FLAG(bool, cuda_fused_gemv, true,
          "decode RMSNorm + QKV and RMSNorm + gate/up + SiLU·mul as one skinny kernel each "
          "(CudaBackendOptions::fused_gemv; false: the ops apart, for comparison)");
ABSL_FLAG(int, cuda_skinny_gemv_max_rows, 4,
          "products of at most this many rows (<= 8) on the skinny GEMV kernel, the rest on "
          "cuBLASLt; 0: all on cuBLASLt (CudaBackendOptions::skinny_gemv_max_rows)");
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
  double fraction = 0;           // kFixed
  episode::EpisodeConfig config;  // kPolicy: its policy with default params, no staleness cap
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
  ASSIGN_OR_RETURN(r.config.policy, selection::ParsePolicyKind(s));
  if (!selection::IsReusePolicy(r.config.policy)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--reuse=", s, ": only reuse policies (KV reuse across steps) are benchmarked here"));
  }
  r.kind = ReuseSetting::kPolicy;
  return r;
}

// One benchmark session: an episode with its KV cache and, as in the server, its reuse state
// between steps (episode/step_planner.h).
struct BenchSession {
  std::unique_ptr<kv_cache::KvCache> kv;
  int episode = 0;
  episode::ReuseState reuse;  // next_t, the previous frame and statistics
  episode::StepPlan plan;     // this step's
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

// fixed:<f> at timestep t: round(f * 256) tokens (a fixed spread pattern) reuse their K/V from
// layer 2 on; nothing at t = 0.
openvla::ReusePlan FixedPlan(double fraction, int t, int num_layers) {
  openvla::ReusePlan plan;
  const int n = static_cast<int>(std::lround(fraction * kNumVisualTokens));
  if (t == 0 || n == 0) return plan;
  const int stop = std::min(2, num_layers - 1);
  plan.stop_layer.assign(kNumVisualTokens, openvla::kNeverStops);
  plan.drop.assign(kNumVisualTokens, 0);
  for (int i = 0; i < n; ++i) plan.stop_layer[(i * 97) % kNumVisualTokens] = stop;
  return plan;
}

// The plan of this step for one session; a policy's is made by the server's planner (PlanStep).
absl::Status MakePlan(const ReuseSetting& r, const episode::PlanShape& shape, BenchSession& s,
                      const openvla::RgbImage& frame) {
  s.plan = episode::StepPlan();
  switch (r.kind) {
    case ReuseSetting::kNone:
      return absl::OkStatus();
    case ReuseSetting::kFixed:
      s.plan.reuse = FixedPlan(r.fraction, s.reuse.next_t, shape.num_layers);
      return absl::OkStatus();
    case ReuseSetting::kPolicy:
      ASSIGN_OR_RETURN(s.plan, episode::PlanStep(r.config, s.reuse, frame, shape));
      return absl::OkStatus();
  }
  return absl::OkStatus();
}

// ------------------------------------------------------------------------------- one run ----

// One (reuse, decode mode, batch) run: its sessions and the model they run on.
struct RunContext {
  openvla::OpenVlaModel* model = nullptr;
  Backend* be = nullptr;
  const ReuseSetting* reuse = nullptr;
  openvla::DecodeMode decode_mode = openvla::DecodeMode::kGreedy;
  std::vector<int> ids;  // the prompt
  int prompt_length = 0;
  episode::PlanShape shape;
  std::vector<BenchSession> sessions;
};

// What one step of the batch measured (ms unless named otherwise).
struct StepTimes {
  double step = 0, total = 0, preprocess = 0, selection = 0, vision = 0, prefill = 0, decode = 0;
  std::vector<double> passes;  // greedy: each decode pass
  double flops_mean = 0;       // prefill FLOPs per session
  double reused = 0;           // visual tokens not computed in the last layer, per session
  double passes_run = 0, accepted = 0;
};

absl::StatusOr<RunContext> SetUpRun(openvla::OpenVlaModel& model, Backend& be,
                                    const ReuseSetting& reuse, openvla::DecodeMode decode_mode,
                                    int batch, std::shared_ptr<kv_cache::KvPool>* pool) {
  const auto& t = model.config().text;
  RunContext run;
  run.model = &model;
  run.be = &be;
  run.reuse = &reuse;
  run.decode_mode = decode_mode;
  run.ids = PromptIds(model.config());
  run.prompt_length = openvla::OpenVlaModel::PromptLength(static_cast<int>(run.ids.size()));
  run.shape = {t.num_hidden_layers, run.prompt_length - 1 - kNumVisualTokens, t.hidden_size};
  const int kvd = t.num_key_value_heads * t.head_dim();
  const int capacity = run.prompt_length + openvla::kActionTokens;
  const int64_t kv_bytes = kv_cache::KvPool::BytesFor(t.num_hidden_layers, capacity, kvd,
                                                      be.activation_dtype());
  *pool = kv_cache::KvPool::Create(&be, kv_bytes * batch);
  run.sessions.resize(batch);
  for (int b = 0; b < batch; ++b) {
    ASSIGN_OR_RETURN(run.sessions[b].kv, (*pool)->Acquire(t.num_hidden_layers, capacity, kvd));
    run.sessions[b].episode = b;
  }
  return run;
}

// The prefill items of the batch: each session's plan, its capture (when it asks for one) and,
// verifying in the prefill, its previous tokens as the draft.
std::vector<openvla::PrefillItem> PrefillItems(RunContext& run, const Tensor& visual) {
  const int batch = static_cast<int>(run.sessions.size());
  std::vector<openvla::PrefillItem> pre(batch);
  for (int b = 0; b < batch; ++b) {
    BenchSession& s = run.sessions[b];
    pre[b].kv = s.kv.get();
    pre[b].visual = visual.RowSlice(static_cast<int64_t>(b) * kNumVisualTokens,
                                    static_cast<int64_t>(b + 1) * kNumVisualTokens);
    pre[b].text_ids = run.ids;
    pre[b].plan = s.plan.reuse.empty() ? nullptr : &s.plan.reuse;
    const auto& cap = s.plan.capture;
    const bool want = cap.text_to_vision_mean || cap.layer_entropy || !cap.layers.empty();
    pre[b].capture = want ? &cap : nullptr;
    if (run.decode_mode == openvla::DecodeMode::kVerifyInPrefill &&
        static_cast<int>(s.prev_tokens.size()) == openvla::kActionTokens) {
      pre[b].draft = std::span<const int>(s.prev_tokens.data(), openvla::kActionTokens - 1);
    }
  }
  return pre;
}

// Greedy decoding, one timed pass at a time.
absl::Status DecodeGreedy(RunContext& run, std::vector<openvla::DecodeItem>& dec,
                          StepTimes& times) {
  const int decode_passes = openvla::kActionTokens - 1;
  times.passes.assign(decode_passes, 0);
  for (int k = 0; k < decode_passes; ++k) {
    const auto t0 = Clock::now();
    RETURN_IF_ERROR(run.model->Decode(dec));
    RETURN_IF_ERROR(run.be->Synchronize());
    times.passes[k] = MsSince(t0);
    for (size_t b = 0; b < dec.size(); ++b) {
      run.sessions[b].tokens.push_back(dec[b].next_token);
      dec[b].token = dec[b].next_token;
      dec[b].position++;
    }
  }
  times.passes_run = decode_passes;
  return absl::OkStatus();
}

// The engine's multi-token verification (Pipeline::Step's decode, verbatim in effect).
absl::Status DecodeVerify(RunContext& run, const std::vector<openvla::PrefillItem>& pre,
                          std::vector<openvla::DecodeItem>& dec, StepTimes& times) {
  const size_t batch = run.sessions.size();
  std::vector<openvla::DraftOptions> options(batch);
  std::vector<std::vector<int>> drafts(batch), tokens(batch);
  int prefill_accepted = 0;
  for (size_t b = 0; b < batch; ++b) {
    const BenchSession& s = run.sessions[b];
    options[b].speculate = true;
    options[b].relaxed_bins = run.decode_mode == openvla::DecodeMode::kRelaxed ? 9 : -1;
    if (static_cast<int>(s.prev_tokens.size()) == openvla::kActionTokens) {
      drafts[b] = s.prev_tokens;
    }
    if (!pre[b].draft.empty()) {
      std::vector<int> fed = {run.ids.back()}, pred = {pre[b].next_token};
      fed.insert(fed.end(), pre[b].draft.begin(), pre[b].draft.end());
      pred.insert(pred.end(), pre[b].draft_next_tokens.begin(), pre[b].draft_next_tokens.end());
      prefill_accepted += openvla::AcceptDraft(fed, pred, openvla::kActionTokens, -1, &tokens[b]);
    } else {
      tokens[b] = {pre[b].next_token};
    }
  }
  std::vector<int> run_passes, accepted;
  RETURN_IF_ERROR(run.model->VerifyDecode(dec, openvla::kActionTokens, options, &drafts, &tokens,
                                          &run_passes, &accepted));
  RETURN_IF_ERROR(run.be->Synchronize());
  times.passes_run = 0;
  times.accepted = prefill_accepted;
  for (size_t b = 0; b < batch; ++b) {
    run.sessions[b].tokens = tokens[b];
    times.passes_run = std::max(times.passes_run, static_cast<double>(run_passes[b]));
    times.accepted += accepted[b];
  }
  times.accepted /= static_cast<double>(batch);
  return absl::OkStatus();
}

// One step of every session: preprocessing, plans, vision, prefill and decode, timed by
// stage; then each session's state moves on as the server's does (CommitStep).
absl::StatusOr<StepTimes> RunStep(RunContext& run, bool timed, DeviceMemory& mem,
                                  std::vector<int>* tokens0, std::vector<double>* action0) {
  const int batch = static_cast<int>(run.sessions.size());
  // Frames of this step (generation is the simulator's, not timed).
  std::vector<openvla::RgbImage> frames(batch);
  for (int b = 0; b < batch; ++b) {
    frames[b] = EpisodeFrame(run.sessions[b].reuse.next_t, run.sessions[b].episode);
  }
  StepTimes times;
  const auto t_total = Clock::now();
  auto t0 = Clock::now();
  std::vector<std::vector<float>> pixels(batch);
  std::vector<const std::vector<float>*> px(batch);
  for (int b = 0; b < batch; ++b) {
    ASSIGN_OR_RETURN(pixels[b], openvla::NormalizeForTowers(frames[b]));
    px[b] = &pixels[b];
  }
  times.preprocess = MsSince(t0);

  t0 = Clock::now();
  for (int b = 0; b < batch; ++b) {
    RETURN_IF_ERROR(MakePlan(*run.reuse, run.shape, run.sessions[b], frames[b]));
    times.reused += run.sessions[b].plan.reuse.NumAffected();
  }
  times.reused /= batch;
  times.selection = MsSince(t0);

  const auto t_step = Clock::now();
  t0 = Clock::now();
  ASSIGN_OR_RETURN(Tensor visual, run.model->EncodeImages(px));
  RETURN_IF_ERROR(run.be->Synchronize());
  times.vision = MsSince(t0);
  if (timed) mem.Sample();

  t0 = Clock::now();
  std::vector<openvla::PrefillItem> pre = PrefillItems(run, visual);
  RETURN_IF_ERROR(run.model->Prefill(pre));
  RETURN_IF_ERROR(run.be->Synchronize());
  times.prefill = MsSince(t0);
  if (timed) mem.Sample();

  std::vector<openvla::DecodeItem> dec(batch);
  for (int b = 0; b < batch; ++b) {
    dec[b].kv = pre[b].kv;
    dec[b].plan = pre[b].plan;
    dec[b].token = pre[b].next_token;
    dec[b].position = run.prompt_length;
    run.sessions[b].tokens.assign(1, pre[b].next_token);
  }
  const auto t_dec = Clock::now();
  RETURN_IF_ERROR(run.decode_mode == openvla::DecodeMode::kGreedy
                      ? DecodeGreedy(run, dec, times)
                      : DecodeVerify(run, pre, dec, times));
  times.decode = MsSince(t_dec);
  times.step = MsSince(t_step);
  if (timed) mem.Sample();

  // Action decoding and the sessions' state for the next step (host, part of the total).
  const auto& cfg = run.model->config();
  for (int b = 0; b < batch; ++b) {
    BenchSession& s = run.sessions[b];
    ASSIGN_OR_RETURN(openvla::DecodedAction act,
                     openvla::DecodeActionTokens(s.tokens, cfg, cfg.norm_stats.begin()->first));
    if (b == 0) {
      *tokens0 = s.tokens;
      *action0 = act.action;
    }
    episode::CommitStep(s.plan, std::move(pre[b].stats), std::move(frames[b]), s.reuse);
    s.prev_tokens = s.tokens;
  }
  times.total = MsSince(t_total);
  for (const auto& p : pre) times.flops_mean += p.flops;
  times.flops_mean /= batch;
  return times;
}

// The timed steps of a run, stage by stage.
struct RunSamples {
  std::vector<double> step, total, preprocess, selection, vision, prefill, decode;
  std::vector<std::vector<double>> passes{openvla::kActionTokens - 1};
  std::vector<double> flops_mean, reused, passes_run, accepted;

  void Add(const StepTimes& t, bool greedy) {
    step.push_back(t.step);
    total.push_back(t.total);
    preprocess.push_back(t.preprocess);
    selection.push_back(t.selection);
    vision.push_back(t.vision);
    prefill.push_back(t.prefill);
    decode.push_back(t.decode);
    if (greedy) {
      for (size_t k = 0; k < t.passes.size(); ++k) passes[k].push_back(t.passes[k]);
    }
    flops_mean.push_back(t.flops_mean);
    reused.push_back(t.reused);
    passes_run.push_back(t.passes_run);
    accepted.push_back(t.accepted);
  }
};

// The floors of one step at batch `batch` (see the top of this file), ms.
struct Floors {
  double vision = 0, prefill = 0, prefill_full = 0, decode = 0, step = 0, step_full = 0;
  std::vector<double> pass;
};

Floors ComputeFloors(const Costs& costs, const checkpoint::LlamaConfig& t, int prompt_length,
                     int batch, double mean_flops) {
  const double bw = absl::GetFlag(FLAGS_copy_bandwidth), rate = absl::GetFlag(FLAGS_gemm_rate);
  const int kvd = t.num_key_value_heads * t.head_dim();
  const double full_flops = FullPrefillFlops(t, prompt_length);
  Floors f;
  f.vision = std::max(batch * costs.vision_flops_per_image / rate,
                      (costs.vision_weight_bytes + costs.projector_weight_bytes) / bw) * 1e3;
  f.prefill_full = std::max(batch * full_flops / rate, costs.llm_weight_bytes / bw) * 1e3;
  f.prefill = std::max(batch * mean_flops / rate, costs.llm_weight_bytes / bw) * 1e3;
  const int decode_passes = openvla::kActionTokens - 1;
  f.pass.resize(decode_passes);
  for (int k = 0; k < decode_passes; ++k) {
    const double keys = prompt_length + k + 1;
    const double kv_read = 2.0 * t.num_hidden_layers * keys * kvd * costs.act_bytes;
    const double bytes = costs.llm_weight_bytes + batch * kv_read;
    const double flops = batch * (2 * costs.llm_params_per_token +
                                  2.0 * 2.0 * keys * t.hidden_size * t.num_hidden_layers);
    f.pass[k] = std::max(bytes / bw, flops / rate) * 1e3;
    f.decode += f.pass[k];
  }
  f.step = f.vision + f.prefill + f.decode;
  f.step_full = f.vision + f.prefill_full + f.decode;
  return f;
}

struct RunResult {
  nlohmann::json json;
  double step_p50 = 0, total_p50 = 0, floor_step = 0, actions_per_s = 0, reused_mean = 0;
};

RunResult Report(const RunContext& run, const RunSamples& s, const Costs& costs,
                 const std::string& decode_name, int steps, int warmup) {
  const int batch = static_cast<int>(run.sessions.size());
  const auto& t = run.model->config().text;
  const bool greedy = run.decode_mode == openvla::DecodeMode::kGreedy;
  const double mean_flops = Summarize(s.flops_mean).mean;
  const Floors floors = ComputeFloors(costs, t, run.prompt_length, batch, mean_flops);
  RunResult rr;
  const Summary ss = Summarize(s.step);
  rr.step_p50 = ss.p50;
  rr.total_p50 = Summarize(s.total).p50;
  rr.floor_step = floors.step;
  rr.actions_per_s = ss.p50 > 0 ? batch * 1e3 / ss.p50 : 0;
  rr.reused_mean = Summarize(s.reused).mean;
  nlohmann::json stages = {
      {"preprocess_host", ToJson(Summarize(s.preprocess))},
      {"selection_host", ToJson(Summarize(s.selection))},
      {"vision_and_projector", ToJson(Summarize(s.vision))},
      {"prefill", ToJson(Summarize(s.prefill))},
      {"decode_total", ToJson(Summarize(s.decode))},
  };
  nlohmann::json passes = nlohmann::json::array();
  for (size_t k = 0; k < floors.pass.size() && greedy; ++k) {
    nlohmann::json p = ToJson(Summarize(s.passes[k]));
    p["pass"] = k + 1;
    p["floor_ms"] = floors.pass[k];
    passes.push_back(p);
  }
  stages["decode_passes"] = passes;
  rr.json = {
      {"reuse", run.reuse->name},
      {"decode", decode_name},
      {"decode_passes_per_step_mean", Summarize(s.passes_run).mean},
      {"decode_passes_note", "passes the batch ran per step (the most any session needed)"},
      {"draft_tokens_accepted_mean", Summarize(s.accepted).mean},
      {"batch", batch},
      {"steps", steps},
      {"warmup", warmup},
      {"prompt_length", run.prompt_length},
      {"step_ms", ToJson(ss)},
      {"total_ms", ToJson(Summarize(s.total))},
      {"stages_ms", stages},
      {"actions_per_s", rr.actions_per_s},
      {"actions_per_s_mean", ss.mean > 0 ? batch * 1e3 / ss.mean : 0},
      {"action_note", "one action (7 tokens) per session per step; step_ms p50 of the batch"},
      {"prefill_flops_per_session_full", FullPrefillFlops(t, run.prompt_length)},
      {"prefill_flops_per_session_mean", mean_flops},
      {"reused_visual_tokens_mean", rr.reused_mean},
      {"floor_ms",
       {{"vision_and_projector", floors.vision},
        {"prefill", floors.prefill},
        {"prefill_full_recompute", floors.prefill_full},
        {"decode_total", floors.decode},
        {"step", floors.step},
        {"step_full_recompute", floors.step_full}}},
      {"ratio_to_floor", floors.step > 0 ? ss.p50 / floors.step : 0},
      {"ratio_to_full_recompute_floor", floors.step_full > 0 ? ss.p50 / floors.step_full : 0},
  };
  return rr;
}

absl::StatusOr<RunResult> RunOne(openvla::OpenVlaModel& model, Backend& be, const Costs& costs,
                                 const ReuseSetting& reuse, const std::string& decode_name,
                                 openvla::DecodeMode decode_mode, int batch, int steps, int warmup,
                                 DeviceMemory& mem) {
  std::shared_ptr<kv_cache::KvPool> pool;
  ASSIGN_OR_RETURN(RunContext run, SetUpRun(model, be, reuse, decode_mode, batch, &pool));
  RunSamples samples;
  std::vector<int> tokens0;
  std::vector<double> action0;
  for (int step = 0; step < warmup + steps; ++step) {
    const bool timed = step >= warmup;
    ASSIGN_OR_RETURN(StepTimes t, RunStep(run, timed, mem, &tokens0, &action0));
    if (timed) samples.Add(t, decode_mode == openvla::DecodeMode::kGreedy);
    std::fprintf(stderr, "  [%s B=%d] step %d%s: %.2f ms (vision %.2f, prefill %.2f, decode %.2f), "
                 "%.1f tokens reused\n", reuse.name.c_str(), batch, step, timed ? "" : " (warmup)",
                 t.step, t.vision, t.prefill, t.decode, t.reused);
  }
  RunResult rr = Report(run, samples, costs, decode_name, steps, warmup);
  rr.json["session0_tokens"] = tokens0;
  rr.json["session0_action"] = action0;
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

// ---------------------------------------------------------------------------------- main ----

// A command-line error (exit status 2) or a failure (1), with its message.
struct Failure {
  int exit_code;
  std::string message;
};

// The runs the flags ask for.
struct BenchRuns {
  int steps = 0, warmup = 0;
  std::vector<int> batches;
  std::vector<ReuseSetting> reuses;
  std::vector<std::pair<std::string, openvla::DecodeMode>> decodes;
};

std::optional<Failure> ParseRuns(BenchRuns& runs) {
  runs.steps = absl::GetFlag(FLAGS_steps);
  runs.warmup = absl::GetFlag(FLAGS_warmup);
  if (runs.steps < 1 || runs.warmup < 0) {
    return Failure{2, "--steps must be >= 1 and --warmup >= 0"};
  }
  for (const std::string& s : absl::GetFlag(FLAGS_batch)) {
    int b = 0;
    if (!absl::SimpleAtoi(s, &b) || b < 1) {
      return Failure{2, absl::StrCat("--batch: \"", s, "\" is not a positive integer")};
    }
    runs.batches.push_back(b);
  }
  for (const std::string& s : absl::GetFlag(FLAGS_reuse)) {
    absl::StatusOr<ReuseSetting> r = ParseReuse(s);
    if (!r.ok()) return Failure{2, std::string(r.status().message())};
    if (r->kind != ReuseSetting::kNone && runs.warmup < 1) {
      return Failure{2, absl::StrCat("--reuse=", s, " needs --warmup >= 1 (t = 0 is a full prefill)")};
    }
    runs.reuses.push_back(*std::move(r));
  }
  for (const std::string& d : absl::GetFlag(FLAGS_decode)) {
    absl::StatusOr<openvla::DecodeMode> m = ParseDecodeMode(d);
    if (!m.ok()) return Failure{2, std::string(m.status().message())};
    runs.decodes.push_back({d, *m});
  }
  return std::nullopt;
}

// The backend --device names (and its CUDA device index), or why there is none.
std::variant<std::unique_ptr<Backend>, Failure> MakeBenchBackend(const std::string& device,
                                                                 int* index) {
  if (device == "cpu") return MakeCpuBackend();
  if (device != "cuda" && device.rfind("cuda:", 0) != 0) {
    return Failure{2, absl::StrCat("--device=", device, ": expected cpu|cuda[:N]")};
  }
  if (device.size() > 5 && !absl::SimpleAtoi(device.substr(5), index)) {
    return Failure{2, absl::StrCat("--device=", device, ": expected cuda:N")};
  }
  CudaBackendOptions options;
  if (!absl::GetFlag(FLAGS_cuda_graphs)) options.max_graphs = 0;
  options.split_decode_attention = absl::GetFlag(FLAGS_cuda_split_decode_attention);
  options.fused_gemv = absl::GetFlag(FLAGS_cuda_fused_gemv);
  options.measure_gemm_algorithms = absl::GetFlag(FLAGS_cuda_measure_gemms);
  options.skinny_gemv_max_rows = absl::GetFlag(FLAGS_cuda_skinny_gemv_max_rows);
  const std::string kernel = absl::GetFlag(FLAGS_cuda_attention);
  if (kernel == "tensor_core") {
    options.attention_kernel = CudaAttentionKernel::kTensorCore;
  } else if (kernel == "tiled") {
    options.attention_kernel = CudaAttentionKernel::kTiled;
  } else if (kernel == "per_row") {
    options.attention_kernel = CudaAttentionKernel::kPerRow;
  } else {
    return Failure{2, absl::StrCat("--cuda_attention=", kernel,
                                   ": expected tensor_core|tiled|per_row")};
  }
  absl::StatusOr<std::unique_ptr<Backend>> backend = MakeCudaBackend(*index, options);
  if (!backend.ok()) return Failure{1, backend.status().ToString()};
  return *std::move(backend);
}

// The model of the runs: random weights of the flags' shapes, generated on the backend.
struct BenchModel {
  checkpoint::OpenVlaConfig cfg;
  Costs costs;
  std::string weight_dtype;
  std::unique_ptr<openvla::OpenVlaModel> model;
  double create_ms = 0;
};

absl::StatusOr<BenchModel> MakeBenchModel(Backend& backend) {
  BenchModel m;
  m.cfg = absl::GetFlag(FLAGS_tiny) ? tools::TinyOpenVlaConfig() : FullConfig();
  // Weight format of this backend, read off a 1x1 random weight.
  {
    ASSIGN_OR_RETURN(Tensor probe, backend.RandomWeight(1, 1, 0.0f, 1.0f, 0));
    m.costs = ComputeCosts(m.cfg, probe.dtype(), backend.activation_dtype());
    m.weight_dtype = DTypeName(probe.dtype());
  }
  std::fprintf(stderr, "vla-bench: %s model, %.2f GB of weights on %s; generating them...\n",
               absl::GetFlag(FLAGS_tiny) ? "tiny" : "OpenVLA-7B-shaped",
               m.costs.total_weight_bytes / 1e9, backend.name().c_str());
  const auto t0 = Clock::now();
  ASSIGN_OR_RETURN(m.model,
                   openvla::OpenVlaModel::CreateRandom(m.cfg, &backend, absl::GetFlag(FLAGS_seed)));
  RETURN_IF_ERROR(backend.Synchronize());
  m.create_ms = MsSince(t0);
  std::fprintf(stderr, "vla-bench: weights ready in %.0f ms\n", m.create_ms);
  return m;
}

// The KV footprint of one session of the bench's prompt.
struct KvShape {
  int prompt_length = 0, capacity = 0, kv_dim = 0;
  int64_t bytes = 0;
};

KvShape SessionKv(const checkpoint::OpenVlaConfig& cfg, const Backend& backend) {
  const auto& t = cfg.text;
  KvShape kv;
  kv.prompt_length = openvla::OpenVlaModel::PromptLength(static_cast<int>(PromptIds(cfg).size()));
  kv.kv_dim = t.num_key_value_heads * t.head_dim();
  kv.capacity = kv.prompt_length + openvla::kActionTokens;
  kv.bytes = kv_cache::KvPool::BytesFor(t.num_hidden_layers, kv.capacity, kv.kv_dim,
                                        backend.activation_dtype());
  return kv;
}

// The JSON report's header: the command, the device, the model and its analytic costs.
nlohmann::json DescribeSetup(const std::string& command, const std::string& device,
                             const std::string& card, const Backend& backend, const BenchModel& m,
                             const KvShape& kv) {
  const auto& cfg = m.cfg;
  const auto& t = cfg.text;
  const Costs& costs = m.costs;
  const double card_mem = absl::GetFlag(FLAGS_card_memory_bytes);
  nlohmann::json out = {
      {"tool", "vla-bench"},
      {"schema", 1},
      {"date", UtcNow()},
      {"command", command},
      {"device", device},
      {"backend", backend.name()},
      {"cuda_graphs", device != "cpu" && absl::GetFlag(FLAGS_cuda_graphs)},
      {"cuda_split_decode_attention",
       device != "cpu" && absl::GetFlag(FLAGS_cuda_split_decode_attention)},
      {"cuda_attention", device != "cpu" ? absl::GetFlag(FLAGS_cuda_attention) : "-"},
      {"cuda_fused_gemv", device != "cpu" && absl::GetFlag(FLAGS_cuda_fused_gemv)},
      {"cuda_measure_gemms", device != "cpu" && absl::GetFlag(FLAGS_cuda_measure_gemms)},
      {"cuda_skinny_gemv_max_rows",
       device != "cpu" ? absl::GetFlag(FLAGS_cuda_skinny_gemv_max_rows) : 0},
      {"card", card},
      {"model", absl::GetFlag(FLAGS_tiny) ? "tiny (tools/lib/tiny_model.h), random weights"
                                          : "OpenVLA-7B shapes, random weights on the backend"},
      {"config",
       {{"dino", {{"embed_dim", cfg.dino.embed_dim}, {"blocks_run", cfg.dino.taken_block + 1}}},
        {"siglip", {{"embed_dim", cfg.siglip.embed_dim}, {"blocks_run", cfg.siglip.taken_block + 1}}},
        {"llm",
         {{"hidden", t.hidden_size}, {"layers", t.num_hidden_layers},
          {"heads", t.num_attention_heads}, {"kv_heads", t.num_key_value_heads},
          {"intermediate", t.intermediate_size}, {"vocab", t.vocab_size}}},
        {"prompt_length", kv.prompt_length},
        {"text_ids_incl_bos", PromptIds(cfg).size()},
        {"action_tokens", openvla::kActionTokens}}},
      {"weights",
       {{"bytes_total", costs.total_weight_bytes},
        {"bytes_vision", costs.vision_weight_bytes},
        {"bytes_projector", costs.projector_weight_bytes},
        {"bytes_llm_per_decode_pass", costs.llm_weight_bytes},
        {"bytes_embed_tokens", costs.embed_bytes},
        {"element_bytes", costs.weight_elem_bytes},
        {"create_ms", m.create_ms}}},
      {"kv",
       {{"bytes_per_session", kv.bytes},
        {"capacity_positions", kv.capacity},
        {"card_memory_bytes", card_mem},
        {"sessions_in_card_memory_kv_only", std::floor(card_mem / kv.bytes)},
        {"sessions_in_card_memory_after_weights",
         std::max(0.0, std::floor((card_mem - costs.total_weight_bytes) / kv.bytes))},
        {"note", "derived from the KV bytes per session (2 x layers x capacity x kv_dim x "
                 "element size), not measured; 'after_weights' subtracts the weight bytes only "
                 "(no activations, workspace or allocator overhead)"}}},
      {"ceilings",
       {{"copy_bytes_per_s", absl::GetFlag(FLAGS_copy_bandwidth)},
        {"gemm_flops_per_s", absl::GetFlag(FLAGS_gemm_rate)},
        {"source", "shared/docs/gpu-machine.md (measured on the H100 of the GPU machine)"}}},
      {"analytic",
       {{"vision_and_projector_flops_per_image", costs.vision_flops_per_image},
        {"prefill_flops_per_session_full", FullPrefillFlops(t, kv.prompt_length)},
        {"llm_params_per_token", costs.llm_params_per_token}}},
  };
  out["weight_dtype"] = m.weight_dtype;
  out["activation_dtype"] = DTypeName(backend.activation_dtype());
  return out;
}

double PeakRssBytes() {
  rusage ru{};
  getrusage(RUSAGE_SELF, &ru);
  return static_cast<double>(ru.ru_maxrss) * 1024.0;
}

void WriteJson(const nlohmann::json& j) {
  std::ofstream f(absl::GetFlag(FLAGS_json));
  f << j.dump(2) << "\n";
}

// Every (decode mode, reuse, batch) run, into out["runs"] (the JSON is rewritten after each run
// so a run cut short by a timeout leaves what it had) and one table line each. False if any
// run failed.
bool RunAll(const BenchRuns& runs_wanted, BenchModel& m, Backend& backend, int device_index,
            nlohmann::json& out, std::vector<std::string>& table) {
  nlohmann::json runs = nlohmann::json::array();
  bool ok = true;
  for (const auto& [decode_name, decode_mode] : runs_wanted.decodes) {
    for (const ReuseSetting& r : runs_wanted.reuses) {
      for (int batch : runs_wanted.batches) {
        DeviceMemory run_mem;
        run_mem.device = device_index;
        absl::StatusOr<RunResult> rr = RunOne(*m.model, backend, m.costs, r, decode_name,
                                              decode_mode, batch, runs_wanted.steps,
                                              runs_wanted.warmup, run_mem);
        const std::string label = absl::StrCat(r.name, "/", decode_name);
        if (!rr.ok()) {
          std::cerr << "vla-bench: " << label << " batch " << batch << ": " << rr.status() << "\n";
          runs.push_back({{"reuse", r.name}, {"decode", decode_name}, {"batch", batch},
                          {"error", rr.status().ToString()}});
          ok = false;
          continue;
        }
        runs.push_back(rr->json);
        table.push_back(absl::StrFormat(
            "%-22s %5d %10.2f %10.2f %10.2f %8.2fx %10.1f %8.1f %6.2f", label, batch, rr->step_p50,
            rr->total_p50, rr->floor_step, rr->floor_step > 0 ? rr->step_p50 / rr->floor_step : 0.0,
            rr->actions_per_s, rr->reused_mean,
            rr->json["decode_passes_per_step_mean"].get<double>()));
        if (!absl::GetFlag(FLAGS_json).empty()) {
          nlohmann::json partial = out;
          partial["runs"] = runs;
          WriteJson(partial);
        }
      }
    }
  }
  out["runs"] = runs;
  return ok;
}

// Live sessions held at once: KV caches allocated until the count or the memory runs out.
nlohmann::json HoldSessions(int want, Backend& backend, const checkpoint::LlamaConfig& t,
                            const KvShape& kv, DeviceMemory& mem) {
  auto pool = kv_cache::KvPool::Create(&backend, int64_t{1} << 62);
  std::vector<std::unique_ptr<kv_cache::KvCache>> held;
  std::string stop = "all allocated";
  for (int i = 0; i < want; ++i) {
    auto cache = pool->Acquire(t.num_hidden_layers, kv.capacity, kv.kv_dim);
    if (!cache.ok()) {
      stop = cache.status().ToString();
      break;
    }
    held.push_back(std::move(*cache));
  }
  const absl::Status sync = backend.Synchronize();
  std::fprintf(stderr, "vla-bench: held %zu of %d sessions' KV caches at once (%.1f GB)\n",
               held.size(), want, pool->used_bytes() / 1e9);
  return {{"requested", want},
          {"held", held.size()},
          {"kv_bytes_held", static_cast<double>(pool->used_bytes())},
          {"device_used_bytes", mem.used_now()},
          {"stopped_by", sync.ok() ? stop : sync.ToString()}};
}

void PrintTable(const std::string& card, const Backend& backend, const KvShape& kv,
                const std::vector<std::string>& table) {
  const double card_mem = absl::GetFlag(FLAGS_card_memory_bytes);
  std::printf("vla-bench: %s, %s, prompt %d positions, KV %.2f MB/session (%.0f sessions in %.0f GB "
              "from KV bytes alone)\n",
              card.c_str(), backend.name().c_str(), kv.prompt_length, kv.bytes / 1e6,
              std::floor(card_mem / kv.bytes), card_mem / 1e9);
  std::printf("%-22s %5s %10s %10s %10s %9s %10s %8s %6s\n", "reuse/decode", "batch", "step_p50",
              "total_p50", "floor_ms", "x_floor", "actions/s", "reused", "passes");
  for (const auto& line : table) std::printf("%s\n", line.c_str());
}

int Main(int argc, char** argv) {
  std::string command;
  for (int i = 0; i < argc; ++i) absl::StrAppend(&command, i ? " " : "", argv[i]);
  vla::SetProgramUsage(
      "vla-bench [--device=cpu|cuda[:N]] [--batch=1,8,16,32] [--steps=N] [--warmup=N] "
      "[--reuse=none,infoentropy,fixed:F] [--tiny] [--json=PATH]");
  absl::ParseCommandLine(argc, argv);
  const auto fail = [](const Failure& f) {
    std::cerr << "vla-bench: " << f.message << "\n";
    return f.exit_code;
  };
  BenchRuns runs;
  if (std::optional<Failure> f = ParseRuns(runs)) return fail(*f);
  const std::string device = absl::GetFlag(FLAGS_device);
  int device_index = 0;
  std::variant<std::unique_ptr<Backend>, Failure> made = MakeBenchBackend(device, &device_index);
  if (const Failure* f = std::get_if<Failure>(&made)) return fail(*f);
  std::unique_ptr<Backend> backend = std::get<std::unique_ptr<Backend>>(std::move(made));
  DeviceMemory mem;
  mem.device = device_index;
  const double used_before = mem.used_now();
  absl::StatusOr<BenchModel> model = MakeBenchModel(*backend);
  if (!model.ok()) return fail({1, model.status().ToString()});
  const double used_after_weights = mem.used_now();

  const KvShape kv = SessionKv(model->cfg, *backend);
  std::string card = CardName(device, device_index);
  if (card.empty()) card = absl::GetFlag(FLAGS_card);
  if (card.empty()) card = device == "cpu" ? "cpu" : "unknown";
  nlohmann::json out = DescribeSetup(command, device, card, *backend, *model, kv);
  if (mem.available || used_after_weights > 0) {
    out["device_memory"] = {{"used_before_weights_bytes", used_before},
                            {"used_after_weights_bytes", used_after_weights}};
  }
  out["host_peak_rss_bytes_after_weights"] = PeakRssBytes();

  std::vector<std::string> table;
  const bool ok = RunAll(runs, *model, *backend, device_index, out, table);
  if (const int want = absl::GetFlag(FLAGS_hold_sessions); want > 0) {
    out["held_sessions"] = HoldSessions(want, *backend, model->cfg.text, kv, mem);
  }
  const Backend::GraphStats gs = backend->graph_stats();
  out["graph_scopes"] = {{"captures", gs.captures}, {"replays", gs.replays}, {"aborts", gs.aborts}};
  out["host_peak_rss_bytes"] = PeakRssBytes();
  if (!absl::GetFlag(FLAGS_json).empty()) {
    std::ofstream f(absl::GetFlag(FLAGS_json));
    f << out.dump(2) << "\n";
    if (!f) return fail({1, absl::StrCat("could not write ", absl::GetFlag(FLAGS_json))});
  }
  PrintTable(card, *backend, kv, table);
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace vla::bench

int main(int argc, char** argv) { return vla::bench::Main(argc, argv); }
