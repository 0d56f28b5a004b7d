#include "clients/farm_runner.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "clients/episode_runner.h"
#include "clients/loadgen.h"
#include "clients/output_format.h"

namespace vla::clients {
namespace {

using nlohmann::json;
namespace fs = std::filesystem;

constexpr char kFarmSummaryFile[] = "farm_summary.json";

std::string NowString() {
  return absl::FormatTime("%Y-%m-%dT%H:%M:%E3SZ", absl::Now(), absl::UTCTimeZone());
}

absl::Status Errno(const std::string& what, const std::string& path) {
  return absl::UnavailableError(absl::StrCat(what, " ", path, ": ", std::strerror(errno)));
}

// A file written line by line, each line flushed, synced to disk on Close.
class LineWriter {
 public:
  ~LineWriter() {
    if (file_ != nullptr) std::fclose(file_);
  }
  absl::Status Open(const std::string& path) {
    path_ = path;
    file_ = std::fopen(path.c_str(), "w");
    return file_ == nullptr ? Errno("cannot create", path) : absl::OkStatus();
  }
  absl::Status Write(const std::string& line) {
    if (std::fputs(line.c_str(), file_) < 0 || std::fputc('\n', file_) == EOF ||
        std::fflush(file_) != 0) {
      return Errno("cannot write", path_);
    }
    return absl::OkStatus();
  }
  absl::Status Close() {
    const bool ok = fsync(fileno(file_)) == 0;
    const bool closed = std::fclose(file_) == 0;
    file_ = nullptr;
    return ok && closed ? absl::OkStatus() : Errno("cannot close", path_);
  }

 private:
  std::string path_;
  FILE* file_ = nullptr;
};

// Writes `text` to path.tmp, syncs it and renames it over `path`.
absl::Status WriteFileAtomically(const std::string& path, const std::string& text) {
  const std::string tmp = path + ".tmp";
  LineWriter w;
  if (absl::Status s = w.Open(tmp); !s.ok()) return s;
  if (absl::Status s = w.Write(text); !s.ok()) return s;
  if (absl::Status s = w.Close(); !s.ok()) return s;
  if (std::rename(tmp.c_str(), path.c_str()) != 0) return Errno("cannot rename to", path);
  return absl::OkStatus();
}

// The parsed lines of a step file; INVALID_ARGUMENT naming the line on a bad record.
absl::StatusOr<std::vector<StepFigures>> ReadStepFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open ", path));
  std::vector<StepFigures> steps;
  std::string line;
  int number = 0;
  while (std::getline(in, line)) {
    ++number;
    const json record = json::parse(line, nullptr, /*allow_exceptions=*/false);
    absl::StatusOr<StepFigures> f = record.is_discarded()
                                        ? absl::InvalidArgumentError("not valid JSON")
                                        : StepFiguresFromRecord(record);
    if (!f.ok()) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ":", number, ": ", f.status().message()));
    }
    steps.push_back(*f);
  }
  return steps;
}

json ErrorJson(const absl::Status& s) {
  return {{"code", absl::StatusCodeToString(s.code())}, {"message", std::string(s.message())}};
}

// The steps an episode runs: its own max_steps, else the runner's default (0 = the frames').
int StepLimit(const FarmEpisode& ep, const FarmOptions& options) {
  return ep.max_steps > 0 ? ep.max_steps : options.default_max_steps;
}

// Opens the episode's frames, checking what "video" / "frame_dir" promised.
absl::StatusOr<std::unique_ptr<FrameSource>> OpenEpisodeFrames(const FarmEpisode& ep,
                                                               const FarmOptions& options) {
  std::error_code ec;
  if (ep.frames_kind != FramesKind::kAny && !fs::exists(ep.frames, ec)) {
    return absl::NotFoundError(absl::StrCat("frames: no such file or directory: ", ep.frames));
  }
  if (ep.frames_kind == FramesKind::kVideo && fs::is_directory(ep.frames, ec)) {
    return absl::InvalidArgumentError(
        absl::StrCat("\"video\": ", ep.frames, " is a directory (use \"frame_dir\")"));
  }
  if (ep.frames_kind == FramesKind::kDirectory && !fs::is_directory(ep.frames, ec)) {
    return absl::InvalidArgumentError(
        absl::StrCat("\"frame_dir\": ", ep.frames, " is not a directory"));
  }
  return OpenFrameSource(ep.frames, options.frame_options);
}

enum class Outcome { kOk, kFailed, kInterrupted };

bool Stopping(const FarmOptions& options) {
  return options.stop != nullptr && options.stop->load();
}

// Runs one episode and writes its files. Returns what happened and the log line.
std::pair<Outcome, std::string> RunOneEpisode(PolicyClient& client, const FarmEpisode& ep,
                                              const FarmOptions& options) {
  const EpisodeFiles files = FilesOf(options.out_dir, ep.id);
  std::error_code ec;
  fs::remove(files.summary, ec);  // A stale summary must not outlive this run's step file.
  const std::string started_at = NowString();
  const auto begin = std::chrono::steady_clock::now();
  json summary = {{"id", ep.id},
                  {"episode", RunSpec(ep, options)},
                  {"steps_file", fs::path(files.steps).filename().string()},
                  {"started_at", started_at}};
  std::vector<StepFigures> figures;
  bool interrupted = false;

  LineWriter steps_out;
  absl::Status status = steps_out.Open(files.partial);
  absl::StatusOr<std::unique_ptr<FrameSource>> frames;
  if (status.ok()) {
    frames = OpenEpisodeFrames(ep, options);
    if (!frames.ok()) status = frames.status();
  }
  int steps = StepLimit(ep, options);
  if (status.ok()) {
    summary["frames"] = (*frames)->description();
    if (steps <= 0) steps = static_cast<int>(std::min<int64_t>((*frames)->size(), 1000000));
    if (steps <= 0) {
      status = absl::InvalidArgumentError(
          absl::StrCat("max_steps is needed: ", (*frames)->description(), " has no known length"));
    }
  }
  if (status.ok()) {
    summary["steps_requested"] = steps;
    EpisodeOptions eo;
    eo.start = ep.start;
    eo.steps = steps;
    eo.stream = options.stream;
    eo.stream_timeout_per_message = options.stream_timeout_per_message;
    EpisodeCallbacks cb;
    cb.on_start = [&](const vla::v1::StartEpisodeResponse& r) {
      summary["session_id"] = r.session_id();
      summary["policy"] = PolicyName(r.policy());
      summary["unnorm_key"] = r.unnorm_key();
      summary["decode_mode"] = vla::v1::DecodeMode_Name(r.decode_mode());
    };
    cb.on_step_timed = [&](const vla::v1::StepResponse& step,
                           absl::Duration round_trip) -> absl::Status {
      json record = StepToJson(step);
      record.erase("reused_indices");
      record.erase("important_indices");
      record["episode"] = ep.id;
      record["client_ms"] = absl::ToDoubleMilliseconds(round_trip);
      absl::StatusOr<StepFigures> f = StepFiguresFromRecord(record);
      if (!f.ok()) return f.status();
      if (absl::Status s = steps_out.Write(JsonLine(record)); !s.ok()) return s;
      figures.push_back(*f);
      if (Stopping(options) && static_cast<int>(figures.size()) < steps) {
        interrupted = true;
        return absl::CancelledError("interrupted");
      }
      return absl::OkStatus();
    };
    absl::StatusOr<vla::v1::EndEpisodeResponse> ended = RunEpisode(client, **frames, eo, cb);
    if (!ended.ok()) status = ended.status();
  }
  if (interrupted) {
    // Left as ID.steps.jsonl.partial without a summary: the next run starts it over.
    (void)steps_out.Close();
    return {Outcome::kInterrupted,
            absl::StrCat(ep.id, " interrupted after ", figures.size(), " steps")};
  }
  if (absl::Status s = steps_out.Close(); !s.ok() && status.ok()) status = s;
  if (std::rename(files.partial.c_str(), files.steps.c_str()) != 0 && status.ok()) {
    status = Errno("cannot rename to", files.steps);
  }

  json agg = AggregateSteps(figures);
  summary.update(agg);
  summary["status"] = status.ok() ? "ok" : "failed";
  if (!status.ok()) summary["error"] = ErrorJson(status);
  summary["frames_ended_early"] =
      status.ok() && summary.contains("steps_requested") &&
      static_cast<int>(figures.size()) < summary["steps_requested"].get<int>();
  summary["finished_at"] = NowString();
  summary["wall_s"] =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - begin).count();
  if (absl::Status s = WriteFileAtomically(files.summary, summary.dump(2)); !s.ok()) {
    return {Outcome::kFailed, absl::StrCat(ep.id, " FAILED: its summary: ", FormatStatus(s))};
  }
  if (!status.ok()) {
    return {Outcome::kFailed, absl::StrCat(ep.id, " FAILED after ", figures.size(),
                                           " steps: ", FormatStatus(status))};
  }
  const json& client_ms = agg["latency_ms"]["client"];
  return {Outcome::kOk,
          absl::StrFormat("%s ok: %d steps, mean reuse %.3f, FLOPs saved %.1f%%, client p50 %.1f "
                          "p99 %.1f ms",
                          ep.id, static_cast<int>(figures.size()),
                          agg["mean_reuse_ratio"].get<double>(),
                          100.0 * agg["flops_saved"].get<double>(), client_ms["p50"].get<double>(),
                          client_ms["p99"].get<double>())};
}

// The farm-wide figures, from the files of every episode of the manifest; counts the complete,
// failed and pending episodes into `result`.
json FarmFigures(const FarmManifest& manifest, const FarmOptions& options, FarmRunResult* result) {
  std::vector<StepFigures> all;
  std::map<std::string, std::vector<StepFigures>> by_policy;
  std::map<std::string, int> episodes_by_policy;
  json failures = json::array();
  json pending = json::array();
  for (const FarmEpisode& ep : manifest.episodes) {
    const EpisodeInspection in = InspectEpisode(options.out_dir, ep.id, RunSpec(ep, options));
    if (in.state == EpisodeState::kFailed) {
      ++result->failed;
      failures.push_back({{"id", ep.id}, {"error", in.summary.value("error", json::object())}});
      continue;
    }
    absl::StatusOr<std::vector<StepFigures>> steps =
        in.state == EpisodeState::kComplete ? ReadStepFile(FilesOf(options.out_dir, ep.id).steps)
                                            : absl::NotFoundError("not complete");
    if (!steps.ok()) {
      ++result->pending;
      pending.push_back(
          {{"id", ep.id},
           {"reason", in.state == EpisodeState::kComplete ? std::string(steps.status().message())
                                                          : in.reason}});
      continue;
    }
    ++result->complete;
    const std::string policy = in.summary.value("policy", "default");
    ++episodes_by_policy[policy];
    all.insert(all.end(), steps->begin(), steps->end());
    by_policy[policy].insert(by_policy[policy].end(), steps->begin(), steps->end());
  }
  json policies = json::object();
  for (const auto& [policy, steps] : by_policy) {
    policies[policy] = AggregateSteps(steps);
    policies[policy]["episodes"] = episodes_by_policy[policy];
  }
  json j = {{"episodes", result->episodes}, {"complete", result->complete},
            {"failed", result->failed},     {"pending", result->pending},
            {"failures", failures},         {"pending_episodes", pending},
            {"by_policy", policies}};
  j["complete_episodes"] = AggregateSteps(all);
  return j;
}

}  // namespace

EpisodeFiles FilesOf(const std::string& out_dir, const std::string& id) {
  const std::string base = (fs::path(out_dir) / "episodes" / id).string();
  return {base + ".steps.jsonl", base + ".steps.jsonl.partial", base + ".summary.json"};
}

json RunSpec(const FarmEpisode& episode, const FarmOptions& options) {
  json spec = episode.spec;
  spec["max_steps"] = StepLimit(episode, options);
  return spec;
}

EpisodeInspection InspectEpisode(const std::string& out_dir, const std::string& id,
                                 const json& run_spec) {
  const EpisodeFiles files = FilesOf(out_dir, id);
  EpisodeInspection in;
  std::error_code ec;
  std::ifstream summary_in(files.summary);
  if (!summary_in) {
    if (fs::exists(files.partial, ec)) {
      in.reason = "partial step file from an interrupted run";
    } else if (fs::exists(files.steps, ec)) {
      in.reason = "step file without a summary";
    } else {
      in.reason = "not run yet";
    }
    return in;
  }
  in.summary = json::parse(summary_in, nullptr, /*allow_exceptions=*/false);
  if (!in.summary.is_object() || !in.summary.contains("status") ||
      !in.summary.contains("episode") || !in.summary.contains("steps")) {
    in.summary = json();
    in.reason = "summary unreadable";
    return in;
  }
  if (in.summary["episode"] != run_spec) {
    in.reason = "manifest entry changed since it ran";
    return in;
  }
  if (in.summary["status"] == "failed") {
    in.state = EpisodeState::kFailed;
    in.reason = absl::StrCat("failed: ", in.summary.value("error", json::object()).dump());
    return in;
  }
  if (in.summary["status"] != "ok") {
    in.reason = "summary has an unknown status";
    return in;
  }
  std::ifstream steps_in(files.steps);
  if (!steps_in) {
    in.reason = "summary without a step file";
    return in;
  }
  int64_t lines = 0;
  std::string line;
  while (std::getline(steps_in, line)) ++lines;
  const json& steps = in.summary["steps"];
  if (!steps.is_number_integer() || steps.get<int64_t>() != lines) {
    in.reason = absl::StrCat("step file has ", lines, " records, summary says ", steps.dump());
    return in;
  }
  in.state = EpisodeState::kComplete;
  in.reason = "complete";
  return in;
}

absl::StatusOr<StepFigures> StepFiguresFromRecord(const json& record) {
  const auto number = [&](const char* key) -> absl::StatusOr<double> {
    if (!record.is_object() || !record.contains(key) || !record[key].is_number()) {
      return absl::InvalidArgumentError(absl::StrCat("step record: \"", key, "\" is not a number"));
    }
    return record[key].get<double>();
  };
  const auto count = [&](const char* key) -> absl::StatusOr<uint64_t> {
    if (!record.is_object() || !record.contains(key) || !record[key].is_number_unsigned()) {
      return absl::InvalidArgumentError(
          absl::StrCat("step record: \"", key, "\" is not an unsigned integer"));
    }
    return record[key].get<uint64_t>();
  };
  StepFigures f;
  absl::StatusOr<double> client_ms = number("client_ms");
  absl::StatusOr<double> reuse = number("reuse_ratio");
  absl::StatusOr<double> passes = number("decode_passes");
  absl::StatusOr<uint64_t> prefill = count("prefill_flops");
  absl::StatusOr<uint64_t> full = count("full_prefill_flops");
  for (const absl::Status& s :
       {client_ms.status(), reuse.status(), passes.status(), prefill.status(), full.status()}) {
    if (!s.ok()) return s;
  }
  f.client_ms = *client_ms;
  f.reuse_ratio = *reuse;
  f.decode_passes = *passes;
  f.prefill_flops = *prefill;
  f.full_prefill_flops = *full;
  if (record.contains("durations_ms") && record["durations_ms"].is_object()) {
    const json& d = record["durations_ms"];
    if (d.contains("total") && d["total"].is_number()) f.server_total_ms = d["total"].get<double>();
  }
  return f;
}

json AggregateSteps(const std::vector<StepFigures>& steps) {
  std::vector<double> client, server;
  double reuse = 0, passes = 0;
  uint64_t prefill = 0, full = 0;
  for (const StepFigures& f : steps) {
    client.push_back(f.client_ms);
    if (f.server_total_ms) server.push_back(*f.server_total_ms);
    reuse += f.reuse_ratio;
    passes += f.decode_passes;
    prefill += f.prefill_flops;
    full += f.full_prefill_flops;
  }
  const double n = static_cast<double>(steps.size());
  return {{"steps", steps.size()},
          {"mean_reuse_ratio", steps.empty() ? 0.0 : reuse / n},
          {"mean_decode_passes", steps.empty() ? 0.0 : passes / n},
          {"prefill_flops", prefill},
          {"full_prefill_flops", full},
          {"flops_saved", full > 0 ? 1.0 - static_cast<double>(prefill) / full : 0.0},
          {"latency_ms",
           {{"client", LatencySummaryToJson(Summarize(client))},
            {"server_total", LatencySummaryToJson(Summarize(server))}}}};
}

absl::StatusOr<FarmRunResult> RunFarm(PolicyClient& client, const FarmManifest& manifest,
                                      const FarmOptions& options) {
  if (options.concurrency <= 0) return absl::InvalidArgumentError("concurrency must be > 0");
  std::error_code ec;
  fs::create_directories(fs::path(options.out_dir) / "episodes", ec);
  if (ec) {
    return absl::UnavailableError(
        absl::StrCat("cannot create ", options.out_dir, "/episodes: ", ec.message()));
  }
  std::mutex log_mu;
  auto log = [&](const std::string& line) {
    if (!options.log) return;
    std::lock_guard<std::mutex> lock(log_mu);
    options.log(line);
  };

  FarmRunResult result;
  result.episodes = static_cast<int>(manifest.episodes.size());
  std::vector<const FarmEpisode*> to_run;
  for (const FarmEpisode& ep : manifest.episodes) {
    const EpisodeInspection in = InspectEpisode(options.out_dir, ep.id, RunSpec(ep, options));
    const bool skip = in.state == EpisodeState::kComplete ||
                      (in.state == EpisodeState::kFailed && !options.rerun_failed);
    if (skip) {
      ++result.skipped;
      log(absl::StrCat("skip ", ep.id, " (", in.reason, ")"));
    } else if (options.max_episodes > 0 &&
               static_cast<int>(to_run.size()) >= options.max_episodes) {
      continue;  // Pending: counted from the files below.
    } else {
      if (in.reason != "not run yet") log(absl::StrCat("rerun ", ep.id, " (", in.reason, ")"));
      to_run.push_back(&ep);
    }
  }

  const auto begin = std::chrono::steady_clock::now();
  std::atomic<size_t> next{0};
  std::atomic<int> done{0};
  std::mutex result_mu;
  auto worker = [&] {
    while (!Stopping(options)) {
      const size_t i = next++;
      if (i >= to_run.size()) break;
      const auto [outcome, line] = RunOneEpisode(client, *to_run[i], options);
      const int n = ++done;
      {
        std::lock_guard<std::mutex> lock(result_mu);
        ++result.ran;
        if (outcome == Outcome::kOk) ++result.ran_ok;
        if (outcome == Outcome::kFailed) ++result.ran_failed;
        if (outcome == Outcome::kInterrupted) ++result.interrupted;
      }
      log(absl::StrCat("[", n, "/", to_run.size(), "] ", line));
    }
  };
  std::vector<std::thread> threads;
  const int workers = std::min<int>(options.concurrency, static_cast<int>(to_run.size()));
  for (int i = 0; i < workers; ++i) threads.emplace_back(worker);
  for (std::thread& t : threads) t.join();
  result.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - begin).count();

  json summary = FarmFigures(manifest, options, &result);
  summary["manifest"] = manifest.path;
  summary["finished_at"] = NowString();
  summary["this_run"] = {{"skipped", result.skipped},
                         {"ran", result.ran},
                         {"ok", result.ran_ok},
                         {"failed", result.ran_failed},
                         {"interrupted", result.interrupted},
                         {"wall_s", result.wall_s},
                         {"concurrency", options.concurrency}};
  result.summary = summary;
  const std::string path = (fs::path(options.out_dir) / kFarmSummaryFile).string();
  if (absl::Status s = WriteFileAtomically(path, summary.dump(2)); !s.ok()) return s;
  return result;
}

}  // namespace vla::clients
