// Runs one episode against a server: StartEpisode, one Step per frame, EndEpisode — over unary
// RPCs or one StreamEpisode stream.
#ifndef VLA_CLIENTS_EPISODE_RUNNER_H_
#define VLA_CLIENTS_EPISODE_RUNNER_H_

#include <functional>
#include <string>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

struct EpisodeOptions {
  // The StartEpisode fields (instruction, unnorm_key, optional session_id, policy, params).
  vla::v1::StartEpisodeRequest start;
  // Number of steps; the episode also stops when the frame source ends. Must be > 0.
  int steps = 1;
  // Use StreamEpisode instead of unary calls.
  bool stream = false;
  // Deadline of the whole stream is rpc_timeout_per_message * (steps + 2).
  absl::Duration stream_timeout_per_message = absl::Seconds(60);
};

struct EpisodeCallbacks {
  // Called once after the episode started. May be empty.
  std::function<void(const vla::v1::StartEpisodeResponse&)> on_start;
  // Called after each step, in timestep order. May be empty.
  std::function<void(const vla::v1::StepResponse&)> on_step;
  // Called after on_step with the frame that step sent (e.g. for overlay pictures). May be
  // empty. A non-OK status stops the episode with that error (the session is still ended).
  std::function<absl::Status(const vla::v1::Image& frame, const vla::v1::StepResponse&)>
      on_step_frame;
  // Called after on_step (and before on_step_frame) with the client-measured round trip of
  // that Step (request sent to reply received). May be empty. A non-OK status stops the
  // episode like on_step_frame's.
  std::function<absl::Status(const vla::v1::StepResponse&, absl::Duration round_trip)>
      on_step_timed;
};

// Runs the episode. Returns the summary: EndEpisode's reply for unary episodes; for streams
// (whose protocol has no summary message) one computed from the step replies the same way
// the server does. On error returns the failing RPC's status, its message prefixed with the
// RPC name and timestep (e.g. "Step t=3: image: ..."); a unary episode that fails after
// StartEpisode is ended with a best-effort EndEpisode.
absl::StatusOr<vla::v1::EndEpisodeResponse> RunEpisode(PolicyClient& client, FrameSource& frames,
                                                       const EpisodeOptions& options,
                                                       const EpisodeCallbacks& callbacks = {});

}  // namespace vla::clients

#endif  // VLA_CLIENTS_EPISODE_RUNNER_H_
