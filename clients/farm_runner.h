// The evaluation-farm runner behind `vla-client farm`: runs the episodes of a manifest
// (clients/farm_manifest.h) against one server, at most `concurrency` at a time, and writes
//
//   OUT/episodes/ID.steps.jsonl   one JSON line per step: `vla-client episode --json`'s line
//                                 (timestep, action, tokens, stats, durations_ms; without the
//                                 index lists) plus "episode" (the id) and "client_ms" (the
//                                 client-measured Step round trip);
//   OUT/episodes/ID.summary.json  the episode's summary: "status" ok | failed (with "error":
//                                 {code, message}), steps, mean reuse, FLOPs saved, latency
//                                 percentiles (client round trip and server total), the
//                                 session's effective policy, and the manifest entry it ran;
//   OUT/farm_summary.json         the figures over every complete episode of the manifest, by
//                                 policy too, and what this run did.
//
// Resumable: an episode whose summary says ok, whose manifest entry is unchanged and whose
// step file holds that many records is skipped. Anything else is run again from its first
// step: the step file is written as ID.steps.jsonl.partial and renamed when the episode ends,
// and the summary (written to a temporary file and renamed) comes last, so an interrupted
// episode never looks complete. An episode's failure (bad frames, an RPC error) is recorded in
// its summary and never stops the farm.
#ifndef VLA_CLIENTS_FARM_RUNNER_H_
#define VLA_CLIENTS_FARM_RUNNER_H_

#include <atomic>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "clients/farm_manifest.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"
#include "nlohmann/json.hpp"

namespace vla::clients {

struct FarmOptions {
  std::string out_dir;
  // Episodes run at once (> 0).
  int concurrency = 4;
  // Steps of an episode whose manifest entry has no max_steps; 0 = until its frames end (an
  // episode on synthetic frames then fails: they never end).
  int default_max_steps = 0;
  // Run at most this many episodes in this invocation (0 = all that need running); the others
  // stay pending for the next one.
  int max_episodes = 0;
  // Run failed episodes again (else they are skipped like complete ones).
  bool rerun_failed = true;
  // StreamEpisode instead of unary RPCs, and its per-message deadline.
  bool stream = false;
  absl::Duration stream_timeout_per_message = absl::Seconds(60);
  // Wire encoding and synthetic frame size.
  FrameSourceOptions frame_options;
  // When set and true, no new episode starts and running ones stop after their current step
  // (they are left partial, to be rerun).
  const std::atomic<bool>* stop = nullptr;
  // Receives one progress line per episode (started elsewhere, so calls are serialised). May
  // be empty.
  std::function<void(const std::string&)> log;
};

// The files of episode `id` under `out_dir`.
struct EpisodeFiles {
  std::string steps;    // OUT/episodes/ID.steps.jsonl
  std::string partial;  // OUT/episodes/ID.steps.jsonl.partial
  std::string summary;  // OUT/episodes/ID.summary.json
};
EpisodeFiles FilesOf(const std::string& out_dir, const std::string& id);

// The manifest entry as the runner records it: the episode's spec with max_steps resolved
// against default_max_steps. Changing either makes a finished episode run again.
nlohmann::json RunSpec(const FarmEpisode& episode, const FarmOptions& options);

// What the files in out_dir say about an episode.
enum class EpisodeState {
  kComplete,  // Summary ok, same entry, every step record present.
  kFailed,    // Summary says failed, same entry.
  kToRun,     // Not run, interrupted, or its files do not match its summary or entry.
};
struct EpisodeInspection {
  EpisodeState state = EpisodeState::kToRun;
  std::string reason;      // Human-readable, e.g. "partial step file from an interrupted run".
  nlohmann::json summary;  // The parsed summary, when there is one.
};
EpisodeInspection InspectEpisode(const std::string& out_dir, const std::string& id,
                                 const nlohmann::json& run_spec);

// The figures of one step record (a line of a step file).
struct StepFigures {
  double client_ms = 0;
  std::optional<double> server_total_ms;  // durations_ms["total"], when the server sent it.
  double reuse_ratio = 0;
  uint64_t prefill_flops = 0;
  uint64_t full_prefill_flops = 0;
  double decode_passes = 0;
};
// INVALID_ARGUMENT when the record lacks a field or has one of the wrong type.
absl::StatusOr<StepFigures> StepFiguresFromRecord(const nlohmann::json& record);
// {"steps", "mean_reuse_ratio", "prefill_flops", "full_prefill_flops", "flops_saved" (1 -
// prefill / full, 0 when full is 0), "mean_decode_passes", "latency_ms": {"client": {count,
// mean, p50, p90, p99, max}, "server_total": {...}}}.
nlohmann::json AggregateSteps(const std::vector<StepFigures>& steps);

struct FarmRunResult {
  // The manifest's episodes after this run.
  int episodes = 0, complete = 0, failed = 0, pending = 0;
  // This run: episodes skipped (already complete, or failed with rerun_failed off), run, and
  // of those run: ok, failed, interrupted by `stop`.
  int skipped = 0, ran = 0, ran_ok = 0, ran_failed = 0, interrupted = 0;
  double wall_s = 0;
  nlohmann::json summary;  // What OUT/farm_summary.json holds.
};

// Runs the farm. An error return is for the output directory only (cannot create it, cannot
// write farm_summary.json); every episode's failure is in its summary.
absl::StatusOr<FarmRunResult> RunFarm(PolicyClient& client, const FarmManifest& manifest,
                                      const FarmOptions& options);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_FARM_RUNNER_H_
