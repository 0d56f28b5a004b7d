#include "clients/episode_runner.h"

#include <memory>
#include <optional>
#include <string>
#include <utility>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"

namespace vla::clients {
namespace {

absl::Status WithContext(const absl::Status& s, const std::string& what) {
  return absl::Status(s.code(), absl::StrCat(what, ": ", s.message()));
}

// Accumulates the summary of a streamed episode.
class SummaryBuilder {
 public:
  void Add(const vla::v1::StepResponse& step) {
    ++steps_;
    reuse_sum_ += step.stats().reused_tokens() / 256.0;
    prefill_ += step.stats().prefill_flops();
    full_ += step.stats().full_prefill_flops();
    const auto it = step.stats().durations_ms().find("total");
    if (it != step.stats().durations_ms().end()) total_ms_ += it->second;
  }
  vla::v1::EndEpisodeResponse Build(const std::string& session_id) const {
    vla::v1::EndEpisodeResponse r;
    r.set_session_id(session_id);
    r.set_steps(steps_);
    r.set_mean_reuse_ratio(steps_ > 0 ? reuse_sum_ / steps_ : 0.0);
    r.set_total_prefill_flops(prefill_);
    r.set_total_full_prefill_flops(full_);
    r.set_mean_step_ms(steps_ > 0 ? total_ms_ / steps_ : 0.0);
    return r;
  }

 private:
  uint32_t steps_ = 0;
  double reuse_sum_ = 0;
  uint64_t prefill_ = 0;
  uint64_t full_ = 0;
  double total_ms_ = 0;
};

}  // namespace

absl::StatusOr<vla::v1::EndEpisodeResponse> RunEpisode(PolicyClient& client, FrameSource& frames,
                                                       const EpisodeOptions& options,
                                                       const EpisodeCallbacks& callbacks) {
  if (options.steps <= 0) return absl::InvalidArgumentError("steps must be > 0");

  std::unique_ptr<EpisodeStream> stream;
  std::string session_id;
  if (options.stream) {
    stream = client.OpenStream(options.stream_timeout_per_message * (options.steps + 2));
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = stream->Start(options.start);
    if (!started.ok()) return WithContext(started.status(), "StreamEpisode start");
    session_id = started->session_id();
    if (callbacks.on_start) callbacks.on_start(*started);
  } else {
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = client.StartEpisode(options.start);
    if (!started.ok()) return WithContext(started.status(), "StartEpisode");
    session_id = started->session_id();
    if (callbacks.on_start) callbacks.on_start(*started);
  }

  SummaryBuilder summary;
  absl::Status failure;
  for (int t = 0; t < options.steps; ++t) {
    absl::StatusOr<std::optional<vla::v1::Image>> frame = frames.Next();
    if (!frame.ok()) {
      failure = WithContext(frame.status(), absl::StrCat("frame ", t));
      break;
    }
    if (!frame->has_value()) break;  // The source ended early.
    vla::v1::StepRequest req;
    req.set_session_id(session_id);
    req.set_timestep(static_cast<uint32_t>(t));
    *req.mutable_image() = std::move(**frame);
    const absl::Time sent = absl::Now();
    absl::StatusOr<vla::v1::StepResponse> reply =
        options.stream ? stream->Step(req) : client.Step(req);
    const absl::Duration round_trip = absl::Now() - sent;
    if (!reply.ok()) {
      failure = WithContext(reply.status(),
                            absl::StrCat(options.stream ? "StreamEpisode " : "", "Step t=", t));
      break;
    }
    summary.Add(*reply);
    if (callbacks.on_step) callbacks.on_step(*reply);
    if (callbacks.on_step_timed) {
      if (absl::Status s = callbacks.on_step_timed(*reply, round_trip); !s.ok()) {
        failure = WithContext(s, absl::StrCat("step t=", t));
        break;
      }
    }
    if (callbacks.on_step_frame) {
      if (absl::Status s = callbacks.on_step_frame(req.image(), *reply); !s.ok()) {
        failure = WithContext(s, absl::StrCat("step t=", t));
        break;
      }
    }
  }

  if (options.stream) {
    if (!failure.ok()) return failure;  // The stream is cancelled when `stream` is destroyed.
    absl::Status done = stream->Finish();
    if (!done.ok()) return WithContext(done, "StreamEpisode finish");
    return summary.Build(session_id);
  }
  absl::StatusOr<vla::v1::EndEpisodeResponse> ended = client.EndEpisode(session_id);
  if (!failure.ok()) return failure;
  if (!ended.ok()) return WithContext(ended.status(), "EndEpisode");
  return *ended;
}

}  // namespace vla::clients
