#include "server/http/client_episode.h"

#include <utility>

namespace vla::server::http {

absl::StatusOr<EngineFrame> ToEngineFrame(const openvla::RgbImage& image,
                                          EngineWorker::Clock::time_point received) {
  absl::StatusOr<openvla::RgbImage> resized =
      openvla::ResizeBicubicPil(image, openvla::kImageSize, openvla::kImageSize);
  if (!resized.ok()) return resized.status();
  EngineFrame frame;
  frame.rgb224 = *std::move(resized);
  frame.received = received;
  frame.decode_ms =
      std::chrono::duration<double, std::milli>(EngineWorker::Clock::now() - received).count();
  return frame;
}

ClientEpisode::ClientEpisode(EngineWorker* worker, std::string owner)
    : worker_(worker), owner_(std::move(owner)), state_(std::make_shared<State>()) {}

ClientEpisode::~ClientEpisode() { End(); }

std::string ClientEpisode::End() {
  std::string id;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    id = std::exchange(state_->session_id, "");
  }
  // Outside the lock: a worker that is stopping runs the callback on this thread.
  if (!id.empty())
    worker_->SubmitEnd(
        id, [](absl::StatusOr<EndReply>) {}, owner_);
  return id;
}

void ClientEpisode::Step(const std::string& prompt, const std::string& unnorm_key,
                         EngineFrame frame, EngineWorker::Callback<StepReply> done) {
  std::string ended, id;
  int timestep = 0;
  bool start = false;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    State& s = *state_;
    if (!s.session_id.empty() && (s.prompt != prompt || s.unnorm_key != unnorm_key)) {
      ended = std::exchange(s.session_id, "");
    }
    if (s.session_id.empty()) {
      s.session_id = NewSessionId();
      s.prompt = prompt;
      s.unnorm_key = unnorm_key;
      s.next_timestep = 0;
      start = true;
    }
    id = s.session_id;
    timestep = s.next_timestep;
  }
  if (!ended.empty())
    worker_->SubmitEnd(
        ended, [](absl::StatusOr<EndReply>) {}, owner_);
  // The Start's outcome, read by the Step's callback (the worker answers them in order).
  auto started = std::make_shared<absl::Status>();
  if (start) {
    EpisodeConfig config;
    config.instruction = prompt;
    config.unnorm_key = unnorm_key;
    config.session_id = id;
    config.owner = owner_;
    config.policy = worker_->options().default_policy;
    worker_->SubmitStart(std::move(config),
                         [started](absl::StatusOr<StartReply> r) { *started = r.status(); });
  }
  EngineWorker* worker = worker_;
  worker_->SubmitStep(
      id, timestep, std::move(frame.rgb224), frame.decode_ms, frame.received,
      [state = state_, started, id, timestep, worker, owner = owner_,
       done = std::move(done)](absl::StatusOr<StepReply> r) {
        if (!started->ok()) r = *started;  // the session never started: say why
        bool end = false;
        {
          std::lock_guard<std::mutex> lock(state->mu);
          if (state->session_id == id) {
            if (r.ok()) {
              state->next_timestep = timestep + 1;
            } else {
              state->session_id.clear();
              end = started->ok();
            }
          }
        }
        if (end)
          worker->SubmitEnd(
              id, [](absl::StatusOr<EndReply>) {}, owner);
        done(std::move(r));
      },
      owner_);
}

}  // namespace vla::server::http
