#include "clients/farm_command.h"

#include <atomic>
#include <csignal>
#include <iostream>
#include <string>

#include "absl/flags/declare.h"
#include "absl/flags/flag.h"
#include "absl/strings/str_format.h"
#include "absl/time/time.h"
#include "clients/farm_manifest.h"
#include "clients/farm_runner.h"
#include "clients/frame_source.h"

ABSL_FLAG(std::string, manifest, "",
          "farm: the episodes, as JSON lines or a JSON array (see README, \"Evaluation farms\"): "
          "id, frames|video|frame_dir, instruction, unnorm_key, policy, params, decode_mode, "
          "max_steps.");
ABSL_FLAG(std::string, out_dir, "",
          "farm: output directory: episodes/ID.steps.jsonl, episodes/ID.summary.json, "
          "farm_summary.json. Rerunning with the same directory resumes.");
ABSL_FLAG(int, concurrency, 4, "farm: episodes run at once (1..1024).");
ABSL_FLAG(int, max_steps, 0,
          "farm: steps of an episode whose entry has no max_steps; 0 = until its frames end.");
ABSL_FLAG(int, max_episodes, 0,
          "farm: run at most this many episodes now (0 = all); the rest stay pending.");
ABSL_FLAG(bool, rerun_failed, true, "farm: run episodes that failed before again.");

ABSL_DECLARE_FLAG(bool, stream);
ABSL_DECLARE_FLAG(double, timeout_s);
ABSL_DECLARE_FLAG(std::string, encoding);
ABSL_DECLARE_FLAG(int, width);
ABSL_DECLARE_FLAG(int, height);

namespace vla::clients {
namespace {

constexpr int kExitOk = 0;
constexpr int kExitFailed = 1;
constexpr int kExitUsage = 2;
constexpr int kExitPending = 3;

std::atomic<bool> g_stop{false};
static_assert(std::atomic<bool>::is_always_lock_free, "used from a signal handler");

extern "C" void OnStopSignal(int sig) {
  g_stop.store(true);
  std::signal(sig, SIG_DFL);  // A second signal ends the process.
}

int FarmUsage(const std::string& why) {
  std::cerr << "vla-client farm: " << why << "\n";
  return kExitUsage;
}

}  // namespace

int RunFarmCommand(const std::function<absl::StatusOr<std::unique_ptr<PolicyClient>>()>& connect) {
  const std::string manifest_path = absl::GetFlag(FLAGS_manifest);
  if (manifest_path.empty()) return FarmUsage("--manifest=FILE is required");
  FarmOptions options;
  options.out_dir = absl::GetFlag(FLAGS_out_dir);
  if (options.out_dir.empty()) return FarmUsage("--out_dir=DIR is required");
  options.concurrency = absl::GetFlag(FLAGS_concurrency);
  if (options.concurrency < 1 || options.concurrency > 1024) {
    return FarmUsage("--concurrency: 1..1024");
  }
  options.default_max_steps = absl::GetFlag(FLAGS_max_steps);
  if (options.default_max_steps < 0) return FarmUsage("--max_steps must be >= 0");
  options.max_episodes = absl::GetFlag(FLAGS_max_episodes);
  if (options.max_episodes < 0) return FarmUsage("--max_episodes must be >= 0");
  options.rerun_failed = absl::GetFlag(FLAGS_rerun_failed);
  options.stream = absl::GetFlag(FLAGS_stream);
  options.stream_timeout_per_message = absl::Seconds(absl::GetFlag(FLAGS_timeout_s));
  absl::StatusOr<WireEncoding> encoding = ParseWireEncoding(absl::GetFlag(FLAGS_encoding));
  if (!encoding.ok()) return FarmUsage(std::string(encoding.status().message()));
  options.frame_options.encoding = *encoding;
  options.frame_options.synthetic_width = absl::GetFlag(FLAGS_width);
  options.frame_options.synthetic_height = absl::GetFlag(FLAGS_height);

  absl::StatusOr<FarmManifest> manifest = LoadFarmManifest(manifest_path);
  if (!manifest.ok()) return FarmUsage(FormatStatus(manifest.status()));

  absl::StatusOr<std::unique_ptr<PolicyClient>> client = connect();
  if (!client.ok()) {
    std::cerr << "vla-client farm: " << FormatStatus(client.status()) << "\n";
    return kExitFailed;
  }
  std::signal(SIGINT, OnStopSignal);
  std::signal(SIGTERM, OnStopSignal);
  options.stop = &g_stop;
  options.log = [](const std::string& line) { std::cout << line << std::endl; };
  std::cout << "farm: " << manifest->episodes.size() << " episodes from " << manifest_path
            << ", concurrency " << options.concurrency << ", output " << options.out_dir
            << std::endl;
  absl::StatusOr<FarmRunResult> r = RunFarm(**client, *manifest, options);
  if (!r.ok()) {
    std::cerr << "vla-client farm: " << FormatStatus(r.status()) << "\n";
    return kExitFailed;
  }
  const nlohmann::json& all = r->summary["complete_episodes"];
  std::cout << absl::StrFormat(
      "farm: %d episodes: %d complete, %d failed, %d pending. This run: %d run (%d ok, %d "
      "failed, %d interrupted), %d skipped, %.1f s\n",
      r->episodes, r->complete, r->failed, r->pending, r->ran, r->ran_ok, r->ran_failed,
      r->interrupted, r->skipped, r->wall_s);
  std::cout << absl::StrFormat(
      "complete episodes: %d steps, mean reuse %.3f, FLOPs saved %.1f%%, client p50 %.1f p90 "
      "%.1f p99 %.1f ms\n",
      all["steps"].get<int>(), all["mean_reuse_ratio"].get<double>(),
      100.0 * all["flops_saved"].get<double>(), all["latency_ms"]["client"]["p50"].get<double>(),
      all["latency_ms"]["client"]["p90"].get<double>(),
      all["latency_ms"]["client"]["p99"].get<double>());
  std::cout << "summary: " << options.out_dir << "/farm_summary.json" << std::endl;
  if (r->failed > 0) return kExitFailed;
  return r->pending > 0 ? kExitPending : kExitOk;
}

}  // namespace vla::clients
