// Plain request/reply structs of the episode layer: what a transport hands to an episode and
// gets back. No protobuf, no gRPC: each transport converts at its edge.
#pragma once

#include <array>
#include <map>
#include <string>
#include <string_view>
#include <vector>

#include "engine/openvla/pipeline.h"
#include "engine/openvla/reuse_plan.h"
#include "selection/policy.h"

namespace vla::episode {

struct EpisodeConfig {
  std::string instruction;
  std::string unnorm_key;  // may be empty: the model's only key
  std::string session_id;  // may be empty: the episode table picks one
  // The identity that starts the session (server/auth.h). Steps and EndEpisode of any other
  // identity answer NOT_FOUND exactly as for an unknown id.
  std::string owner;
  selection::PolicyKind policy = selection::PolicyKind::kInfoEntropy;
  selection::PolicyParams params;
  int max_reuse_age = 0;  // 0: no cap; range: kMaxReuseAge
  openvla::DecodeMode decode_mode = openvla::DecodeMode::kGreedy;
  int relaxed_bins = 9;  // kRelaxed's tolerance in action bins
};

// The staleness cap's range (EpisodeConfig::max_reuse_age; vla.v1.ReuseParams.max_reuse_age),
// the one knob of an episode outside selection::PolicyParams.
inline constexpr std::string_view kMaxReuseAgeName = "max_reuse_age";
inline constexpr double kMaxReuseAgeMax = 1e9;

// One row per decode mode: its wire spelling (logs, metric labels, the vla.v1.DecodeMode value
// DECODE_MODE_<NAME in upper case>).
struct DecodeModeRow {
  openvla::DecodeMode mode;
  std::string_view name;
};
inline constexpr DecodeModeRow kDecodeModes[] = {
    {openvla::DecodeMode::kGreedy, "greedy"},
    {openvla::DecodeMode::kVerify, "verify"},
    {openvla::DecodeMode::kVerifyInPrefill, "verify_in_prefill"},
    {openvla::DecodeMode::kRelaxed, "relaxed"},
};
// The wire spelling of a decode mode.
inline const char* DecodeModeName(openvla::DecodeMode mode) {
  for (const DecodeModeRow& row : kDecodeModes) {
    if (row.mode == mode) return row.name.data();
  }
  return "greedy";
}

struct StartReply {
  std::string session_id;
  int prompt_length = 0;
  int text_tokens = 0;
  selection::PolicyKind policy = selection::PolicyKind::kNone;
  selection::PolicyParams params;
  int max_reuse_age = 0;
  double ttl_seconds = 0;
  std::string unnorm_key;
  openvla::DecodeMode decode_mode = openvla::DecodeMode::kGreedy;
};

struct StepReply {
  std::string session_id;
  int timestep = 0;
  std::array<float, openvla::kActionTokens> action{};
  std::array<int, openvla::kActionTokens> tokens{};
  // Visual tokens skipped in at least one layer (reused or dropped) and computed everywhere:
  // reused + recomputed == kNumVisualTokens.
  int reused = 0, recomputed = openvla::kNumVisualTokens, important = 0, static_count = 0;
  double prefill_flops = 0, full_prefill_flops = 0;
  int decode_passes = openvla::kActionTokens - 1, draft_accepted = 0;
  std::map<std::string, double> durations_ms;
  std::vector<int> reused_indices, important_indices, static_indices;
};

struct EndReply {
  std::string session_id;
  int steps = 0;
  double mean_reuse_ratio = 0;
  double total_prefill_flops = 0, total_full_prefill_flops = 0;
  double mean_step_ms = 0;
};

}  // namespace vla::episode
