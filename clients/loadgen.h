// A load generator: N concurrent episodes against a policy server, closed loop (each session
// sends its next Step when the previous reply arrives) or open loop at a target rate, with
// latency percentiles end to end and per server stage, throughput, reuse, errors by gRPC
// code, and an optional isolation check (each session rerun alone must give the same tokens).
#ifndef VLA_CLIENTS_LOADGEN_H_
#define VLA_CLIENTS_LOADGEN_H_

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"
#include "nlohmann/json.hpp"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

struct LoadgenOptions {
  // Concurrent sessions (> 0) and steps per session (> 0).
  int sessions = 1;
  int steps = 5;
  // Frame source spec (see OpenFrameSource). "synthetic" gives session i the synthetic
  // episode with seed i, so that sessions see different frames; a directory or video gives
  // every session the same frames.
  std::string frames = "synthetic";
  FrameSourceOptions frame_options;
  // StartEpisode fields shared by all sessions (session_id must be empty).
  vla::v1::StartEpisodeRequest start;
  // Wall-clock bound of the whole run (concurrent phase plus isolation reruns): no RPC is
  // started after it. (The caller caps the client's per-RPC deadline by it too.)
  absl::Duration deadline = absl::Seconds(600);
  // Open loop when > 0: the target total rate in steps/s. Session i's step t is due
  // (i + t * sessions) / rate seconds after the start; it is sent when due, or as soon as the
  // previous reply arrives if that is later (a session's steps are sequential). End-to-end
  // latency is then measured from the due time, so a server falling behind shows in the
  // percentiles. 0 = closed loop.
  double rate = 0;
  // Rerun each session alone afterwards and compare its tokens with the concurrent run's.
  bool check_isolation = false;
  // Print a progress line on stderr.
  bool progress = true;
};

// Percentile summary of a set of samples, milliseconds.
struct LatencySummary {
  int64_t count = 0;
  double mean = 0, p50 = 0, p90 = 0, p99 = 0, max = 0;
};
// Nearest-rank percentiles of `samples` (sorted in place).
LatencySummary Summarize(std::vector<double>& samples);
// {"count", "mean", "p50", "p90", "p99", "max"}.
nlohmann::json LatencySummaryToJson(const LatencySummary& s);

struct LoadgenResult {
  int sessions = 0;
  int steps_per_session = 0;
  int64_t steps_ok = 0;
  int64_t sessions_ok = 0;  // Sessions that completed every step.
  double wall_s = 0;        // Concurrent phase, first StartEpisode to the last EndEpisode.
  double steps_per_s = 0;
  double actions_per_s = 0;  // Action values (action_dim per step) per second.
  double mean_reuse_ratio = 0;
  double mean_decode_passes = 0;
  LatencySummary end_to_end;                      // Client-measured Step round trips.
  // Per step, end_to_end minus the server's model stages (durations_ms "vision", "prefill",
  // "decode"): what serving adds to the model — gRPC both ways, queueing, image decode,
  // preprocessing, selection, bookkeeping (issue 9's "server overhead per step").
  LatencySummary server_overhead;
  std::map<std::string, LatencySummary> stages;   // From StepStats.durations_ms.
  std::map<std::string, int64_t> errors_by_code;  // e.g. {"UNAVAILABLE": 3}.
  std::vector<std::string> error_samples;         // First few error messages.
  bool isolation_checked = false;
  int64_t isolation_compared_steps = 0;
  std::vector<std::string> isolation_mismatches;  // "session 3 t=2: concurrent [..] solo [..]".
  bool deadline_hit = false;
  double target_rate = 0;  // Open-loop target, steps/s; 0 = closed loop.
  int64_t late_sends = 0;  // Open loop: steps sent after their due time (previous reply late).

  int64_t total_errors() const;
  bool ok() const;  // No errors, every step done, no isolation mismatch, deadline not hit.
};

// Runs the load. An error return is for setup failures (bad frames, too few frames); RPC
// failures are counted in the result.
absl::StatusOr<LoadgenResult> RunLoadgen(PolicyClient& client, const LoadgenOptions& options);

nlohmann::json LoadgenResultToJson(const LoadgenResult& result);
// A short human-readable report (several lines).
std::string FormatLoadgenResult(const LoadgenResult& result);

// True when `target` (HOST:PORT) names a loopback host: localhost, 127.x.x.x, [::1] or ::1.
bool IsLoopbackTarget(const std::string& target);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_LOADGEN_H_
