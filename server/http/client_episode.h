// One client's episode over the EngineWorker, for transports whose clients send frames without
// session bookkeeping (openpi's WebSocket, /act with a session_id): the session it runs, under
// which prompt and unnorm key, and its next timestep. Step starts a session when there is none,
// or when the prompt or the key changed (the running one ends first); a failed step ends the
// session, so the next Step starts a new one. Start and first Step are submitted together (the
// worker runs its jobs in order), so a new episode costs no extra round trip.
#pragma once

#include <memory>
#include <mutex>
#include <string>

#include "engine/openvla/preprocess.h"
#include "server/engine_worker.h"

namespace vla::server::http {

// A frame ready for the engine.
struct EngineFrame {
  openvla::RgbImage rgb224;
  double decode_ms = 0;  // wire bytes to rgb224
  EngineWorker::Clock::time_point received;
};

// `image` (at the size sent) resized to the model's 224x224 input as gRPC frames are
// (openvla::ResizeBicubicPil), with `decode_ms` the time since `received` (parse, decode and
// resize).
absl::StatusOr<EngineFrame> ToEngineFrame(const openvla::RgbImage& image,
                                          EngineWorker::Clock::time_point received);

class ClientEpisode {
 public:
  // `owner`: the caller's identity (server/auth.h), which the sessions are bound to.
  ClientEpisode(EngineWorker* worker, std::string owner);
  ~ClientEpisode();  // End()
  ClientEpisode(const ClientEpisode&) = delete;
  ClientEpisode& operator=(const ClientEpisode&) = delete;

  // Runs `frame` as the episode's next step. One Step at a time: the next call comes after
  // `done` ran. `done` runs on the worker's reply thread, as every EngineWorker callback.
  void Step(const std::string& prompt, const std::string& unnorm_key, EngineFrame frame,
            EngineWorker::Callback<StepReply> done);
  // Ends the running session, if any (without waiting for the worker); returns its id ("" if
  // none). The next Step starts a new one.
  std::string End();

 private:
  struct State {
    std::mutex mu;
    std::string session_id;  // "" : none running
    std::string prompt, unnorm_key;
    int next_timestep = 0;
  };
  EngineWorker* worker_;
  std::string owner_;
  std::shared_ptr<State> state_;  // shared with the callbacks in flight
};

}  // namespace vla::server::http
