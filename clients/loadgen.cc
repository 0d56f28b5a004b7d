#include "clients/loadgen.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/time/clock.h"

namespace vla::clients {
namespace {

constexpr int kMaxErrorSamples = 10;

// What one session recorded.
struct SessionRecord {
  std::vector<std::vector<int32_t>> tokens;  // Per completed step.
  std::vector<double> e2e_ms;
  std::vector<double> overhead_ms;  // e2e minus the model stages, per step
  std::map<std::string, std::vector<double>> stage_ms;
  double reuse_sum = 0;
  double decode_passes_sum = 0;
  int64_t action_values = 0;
  bool complete = false;
  int64_t late_sends = 0;
  std::vector<absl::Status> errors;
};

// Shared state of a run: the overall deadline and progress counters.
struct RunState {
  absl::Time deadline;
  std::atomic<int64_t> steps_done{0};
  std::atomic<int64_t> errors{0};
  std::atomic<bool> deadline_hit{false};
};

// False (and records it) once the run's deadline has passed: no new RPC is started then.
bool BeforeDeadline(RunState& state) {
  if (absl::Now() < state.deadline) return true;
  state.deadline_hit = true;
  return false;
}

// Runs one session: StartEpisode, the steps, EndEpisode. Stops at the first error.
// `pace` > 0 is the open-loop interval between the session's steps, `first_due` its first
// step's due time.
void RunSession(PolicyClient& client, const LoadgenOptions& options,
                const std::vector<vla::v1::Image>& frames, RunState& state, SessionRecord* rec,
                std::chrono::steady_clock::duration pace = {},
                std::chrono::steady_clock::time_point first_due = {}) {
  auto fail = [&](absl::Status s) {
    rec->errors.push_back(std::move(s));
    ++state.errors;
  };
  if (!BeforeDeadline(state)) return;
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = client.StartEpisode(options.start);
  if (!started.ok()) {
    fail(started.status());
    return;
  }
  const std::string& session = started->session_id();
  int t = 0;
  for (; t < static_cast<int>(frames.size()); ++t) {
    if (!BeforeDeadline(state)) break;
    vla::v1::StepRequest req;
    req.set_session_id(session);
    req.set_timestep(static_cast<uint32_t>(t));
    *req.mutable_image() = frames[t];
    auto begin = std::chrono::steady_clock::now();
    if (pace.count() > 0) {
      const auto due = first_due + t * pace;
      if (begin < due) {
        std::this_thread::sleep_until(due);
      } else if (begin - due > std::chrono::milliseconds(1)) {
        ++rec->late_sends;
      }
      begin = due;
      if (!BeforeDeadline(state)) break;
    }
    absl::StatusOr<vla::v1::StepResponse> reply = client.Step(req);
    const auto end = std::chrono::steady_clock::now();
    if (!reply.ok()) {
      fail(reply.status());
      break;
    }
    rec->e2e_ms.push_back(std::chrono::duration<double, std::milli>(end - begin).count());
    double model_ms = 0;
    for (const auto& [stage, ms] : reply->stats().durations_ms()) {
      rec->stage_ms[stage].push_back(ms);
      if (stage == "vision" || stage == "prefill" || stage == "decode") model_ms += ms;
    }
    rec->overhead_ms.push_back(rec->e2e_ms.back() - model_ms);
    rec->tokens.emplace_back(reply->tokens().begin(), reply->tokens().end());
    rec->reuse_sum += reply->stats().reuse_ratio();
    rec->decode_passes_sum += reply->stats().decode_passes();
    rec->action_values += reply->action_size();
    ++state.steps_done;
  }
  rec->complete = t == static_cast<int>(frames.size());
  absl::StatusOr<vla::v1::EndEpisodeResponse> ended = client.EndEpisode(session);
  if (!ended.ok()) {
    fail(ended.status());
    rec->complete = false;
  }
}

// Loads `steps` frames for session `index`.
absl::StatusOr<std::vector<vla::v1::Image>> LoadFrames(const LoadgenOptions& options, int index) {
  FrameSourceOptions fo = options.frame_options;
  std::string spec = options.frames;
  if (spec == "synthetic") {
    fo.synthetic_seed = static_cast<uint64_t>(index);
  }
  absl::StatusOr<std::unique_ptr<FrameSource>> source = OpenFrameSource(spec, fo);
  if (!source.ok()) return source.status();
  std::vector<vla::v1::Image> frames;
  frames.reserve(options.steps);
  while (static_cast<int>(frames.size()) < options.steps) {
    absl::StatusOr<std::optional<vla::v1::Image>> next = (*source)->Next();
    if (!next.ok()) return next.status();
    if (!next->has_value()) {
      return absl::InvalidArgumentError(absl::StrCat("--frames ", spec, ": only ", frames.size(),
                                                     " frames, --steps=", options.steps));
    }
    frames.push_back(std::move(**next));
  }
  return frames;
}

std::string TokensString(const std::vector<int32_t>& tokens) {
  return absl::StrCat("[", absl::StrJoin(tokens, ","), "]");
}

}  // namespace

LatencySummary Summarize(std::vector<double>& samples) {
  LatencySummary s;
  s.count = static_cast<int64_t>(samples.size());
  if (samples.empty()) return s;
  std::sort(samples.begin(), samples.end());
  double sum = 0;
  for (double v : samples) sum += v;
  s.mean = sum / samples.size();
  auto rank = [&](double q) {
    // Nearest rank: the smallest sample with at least q of the samples at or below it.
    const size_t n = samples.size();
    size_t k = static_cast<size_t>(std::ceil(q * n));
    k = std::clamp<size_t>(k, 1, n);
    return samples[k - 1];
  };
  s.p50 = rank(0.50);
  s.p90 = rank(0.90);
  s.p99 = rank(0.99);
  s.max = samples.back();
  return s;
}

nlohmann::json LatencySummaryToJson(const LatencySummary& s) {
  return {{"count", s.count}, {"mean", s.mean}, {"p50", s.p50},
          {"p90", s.p90},     {"p99", s.p99},   {"max", s.max}};
}

int64_t LoadgenResult::total_errors() const {
  int64_t n = 0;
  for (const auto& [code, count] : errors_by_code) n += count;
  return n;
}

bool LoadgenResult::ok() const {
  return total_errors() == 0 && sessions_ok == sessions && !deadline_hit &&
         isolation_mismatches.empty();
}

absl::StatusOr<LoadgenResult> RunLoadgen(PolicyClient& client, const LoadgenOptions& options) {
  if (options.sessions <= 0) return absl::InvalidArgumentError("--sessions must be > 0");
  if (options.steps <= 0) return absl::InvalidArgumentError("--steps must be > 0");
  if (!options.start.session_id().empty()) {
    return absl::InvalidArgumentError(
        "session_id must be empty (the client picks a fresh id for each session)");
  }
  // Frames are loaded and encoded before the clock starts. Directory and video frames are the
  // same for every session, so they are loaded once.
  std::vector<std::vector<vla::v1::Image>> frames(options.sessions);
  for (int i = 0; i < options.sessions; ++i) {
    if (i > 0 && options.frames != "synthetic") {
      frames[i] = frames[0];
      continue;
    }
    absl::StatusOr<std::vector<vla::v1::Image>> f = LoadFrames(options, i);
    if (!f.ok()) return f.status();
    frames[i] = std::move(*f);
  }

  RunState state;
  state.deadline = absl::Now() + options.deadline;
  const int64_t total_steps = static_cast<int64_t>(options.sessions) * options.steps;
  std::vector<SessionRecord> records(options.sessions);

  // Progress line on stderr, redrawn every 500 ms until the concurrent phase ends.
  std::mutex mu;
  std::condition_variable cv;
  bool finished = false;
  const auto start = std::chrono::steady_clock::now();
  std::thread progress;
  if (options.progress) {
    progress = std::thread([&] {
      std::unique_lock<std::mutex> lock(mu);
      while (true) {
        const bool done =
            cv.wait_for(lock, std::chrono::milliseconds(500), [&] { return finished; });
        const double el =
            std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
        const int64_t n = state.steps_done.load();
        const int width = 30;
        const int filled = static_cast<int>(width * n / std::max<int64_t>(total_steps, 1));
        std::fprintf(stderr, "\r[%s%s] %lld/%lld steps  %.1f s  %.2f steps/s  errors %lld",
                     std::string(filled, '#').c_str(), std::string(width - filled, '.').c_str(),
                     static_cast<long long>(n), static_cast<long long>(total_steps), el,
                     el > 0 ? n / el : 0.0, static_cast<long long>(state.errors.load()));
        if (done) {
          std::fprintf(stderr, "\n");
          break;
        }
      }
    });
  }

  std::vector<std::thread> threads;
  threads.reserve(options.sessions);
  std::chrono::steady_clock::duration pace{};
  if (options.rate > 0) {
    pace = std::chrono::duration_cast<std::chrono::steady_clock::duration>(
        std::chrono::duration<double>(options.sessions / options.rate));
  }
  for (int i = 0; i < options.sessions; ++i) {
    const auto first_due = start + i * pace / options.sessions;
    threads.emplace_back([&, i, first_due] {
      RunSession(client, options, frames[i], state, &records[i], pace, first_due);
    });
  }
  for (std::thread& t : threads) t.join();
  const double wall_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  {
    std::lock_guard<std::mutex> lock(mu);
    finished = true;
  }
  cv.notify_all();
  if (progress.joinable()) progress.join();

  LoadgenResult result;
  result.sessions = options.sessions;
  result.steps_per_session = options.steps;
  result.wall_s = wall_s;
  result.target_rate = options.rate > 0 ? options.rate : 0;
  std::vector<double> e2e, overhead;
  std::map<std::string, std::vector<double>> stages;
  double reuse_sum = 0, passes_sum = 0;
  int64_t action_values = 0;
  auto count_error = [&](const absl::Status& s) {
    ++result.errors_by_code[absl::StatusCodeToString(s.code())];
    if (result.error_samples.size() < kMaxErrorSamples) {
      result.error_samples.push_back(FormatStatus(s));
    }
  };
  for (const SessionRecord& rec : records) {
    result.steps_ok += static_cast<int64_t>(rec.e2e_ms.size());
    if (rec.complete && rec.errors.empty()) ++result.sessions_ok;
    e2e.insert(e2e.end(), rec.e2e_ms.begin(), rec.e2e_ms.end());
    overhead.insert(overhead.end(), rec.overhead_ms.begin(), rec.overhead_ms.end());
    for (const auto& [stage, v] : rec.stage_ms) {
      stages[stage].insert(stages[stage].end(), v.begin(), v.end());
    }
    reuse_sum += rec.reuse_sum;
    passes_sum += rec.decode_passes_sum;
    action_values += rec.action_values;
    result.late_sends += rec.late_sends;
    for (const absl::Status& s : rec.errors) count_error(s);
  }
  result.end_to_end = Summarize(e2e);
  result.server_overhead = Summarize(overhead);
  for (auto& [stage, v] : stages) result.stages[stage] = Summarize(v);
  if (result.steps_ok > 0) {
    result.mean_reuse_ratio = reuse_sum / result.steps_ok;
    result.mean_decode_passes = passes_sum / result.steps_ok;
  }
  if (wall_s > 0) {
    result.steps_per_s = result.steps_ok / wall_s;
    result.actions_per_s = action_values / wall_s;
  }

  if (options.check_isolation) {
    result.isolation_checked = true;
    for (int i = 0; i < options.sessions; ++i) {
      const SessionRecord& conc = records[i];
      if (conc.tokens.empty()) continue;
      // Only the steps the concurrent run completed are compared.
      std::vector<vla::v1::Image> prefix(frames[i].begin(), frames[i].begin() + conc.tokens.size());
      SessionRecord solo;
      RunSession(client, options, prefix, state, &solo);
      for (const absl::Status& s : solo.errors) count_error(s);
      for (size_t t = 0; t < solo.tokens.size(); ++t) {
        ++result.isolation_compared_steps;
        if (solo.tokens[t] != conc.tokens[t]) {
          result.isolation_mismatches.push_back(
              absl::StrCat("session ", i, " t=", t, ": concurrent ", TokensString(conc.tokens[t]),
                           " solo ", TokensString(solo.tokens[t])));
        }
      }
      if (options.progress) {
        std::fprintf(stderr, "\risolation check: %d/%d sessions  mismatches %zu", i + 1,
                     options.sessions, result.isolation_mismatches.size());
      }
    }
    if (options.progress) std::fprintf(stderr, "\n");
  }
  result.deadline_hit = state.deadline_hit.load();
  return result;
}

nlohmann::json LoadgenResultToJson(const LoadgenResult& r) {
  nlohmann::json stages = nlohmann::json::object();
  for (const auto& [stage, s] : r.stages) stages[stage] = LatencySummaryToJson(s);
  nlohmann::json errors = nlohmann::json::object();
  for (const auto& [code, n] : r.errors_by_code) errors[code] = n;
  nlohmann::json j = {
      {"sessions", r.sessions},
      {"steps_per_session", r.steps_per_session},
      {"steps_requested", static_cast<int64_t>(r.sessions) * r.steps_per_session},
      {"steps_ok", r.steps_ok},
      {"sessions_ok", r.sessions_ok},
      {"wall_s", r.wall_s},
      {"steps_per_s", r.steps_per_s},
      {"actions_per_s", r.actions_per_s},
      {"mean_reuse_ratio", r.mean_reuse_ratio},
      {"mean_decode_passes", r.mean_decode_passes},
      {"latency_ms",
       {{"end_to_end", LatencySummaryToJson(r.end_to_end)},
        {"server_overhead", LatencySummaryToJson(r.server_overhead)},
        {"stages", stages}}},
      {"errors", {{"total", r.total_errors()}, {"by_code", errors}, {"samples", r.error_samples}}},
      {"mode", r.target_rate > 0 ? "open_loop" : "closed_loop"},
      {"target_rate", r.target_rate},
      {"late_sends", r.late_sends},
      {"deadline_hit", r.deadline_hit},
      {"ok", r.ok()},
  };
  if (r.isolation_checked) {
    j["isolation"] = {{"checked", true},
                      {"compared_steps", r.isolation_compared_steps},
                      {"mismatches", r.isolation_mismatches},
                      {"ok", r.isolation_mismatches.empty()}};
  } else {
    j["isolation"] = {{"checked", false}};
  }
  return j;
}

std::string FormatLoadgenResult(const LoadgenResult& r) {
  std::string out = absl::StrFormat(
      "sessions %d x %d steps: %lld steps ok in %.2f s  %.2f steps/s  %.1f actions/s\n", r.sessions,
      r.steps_per_session, static_cast<long long>(r.steps_ok), r.wall_s, r.steps_per_s,
      r.actions_per_s);
  if (r.target_rate > 0) {
    absl::StrAppendFormat(&out, "open loop at %.2f steps/s: %lld steps sent late\n", r.target_rate,
                          static_cast<long long>(r.late_sends));
  }
  auto line = [](const std::string& name, const LatencySummary& s) {
    return absl::StrFormat("  %-14s p50 %9.2f  p90 %9.2f  p99 %9.2f  mean %9.2f  max %9.2f ms\n",
                           name, s.p50, s.p90, s.p99, s.mean, s.max);
  };
  out += line("end_to_end", r.end_to_end);
  out += line("overhead", r.server_overhead);  // end_to_end minus vision + prefill + decode
  for (const auto& [stage, s] : r.stages) out += line(stage, s);
  absl::StrAppendFormat(&out, "mean reuse ratio %.3f  mean decode passes %.2f\n",
                        r.mean_reuse_ratio, r.mean_decode_passes);
  absl::StrAppend(&out, "errors ", r.total_errors());
  for (const auto& [code, n] : r.errors_by_code) absl::StrAppend(&out, "  ", code, " ", n);
  absl::StrAppend(&out, "\n");
  for (const std::string& e : r.error_samples) absl::StrAppend(&out, "  ", e, "\n");
  if (r.deadline_hit) absl::StrAppend(&out, "deadline hit: the run was cut short\n");
  if (r.isolation_checked) {
    absl::StrAppendFormat(&out, "isolation: %lld steps compared, %zu mismatches\n",
                          static_cast<long long>(r.isolation_compared_steps),
                          r.isolation_mismatches.size());
    for (const std::string& m : r.isolation_mismatches) absl::StrAppend(&out, "  ", m, "\n");
  }
  return out;
}

bool IsLoopbackTarget(const std::string& target) {
  std::string host;
  if (absl::StartsWith(target, "[")) {
    const size_t close = target.find(']');
    if (close == std::string::npos) return false;
    host = target.substr(1, close - 1);
  } else {
    const size_t colon = target.rfind(':');
    host = colon == std::string::npos ? target : target.substr(0, colon);
  }
  if (host == "localhost" || host == "::1") return true;
  // 127.0.0.0/8 as a dotted quad.
  std::vector<std::string> parts;
  size_t begin = 0;
  while (true) {
    const size_t dot = host.find('.', begin);
    parts.push_back(host.substr(begin, dot == std::string::npos ? std::string::npos : dot - begin));
    if (dot == std::string::npos) break;
    begin = dot + 1;
  }
  if (parts.size() != 4 || parts[0] != "127") return false;
  for (const std::string& p : parts) {
    int v;
    if (p.empty() || !absl::SimpleAtoi(p, &v) || v < 0 || v > 255) return false;
  }
  return true;
}

}  // namespace vla::clients
