// The episodes a server holds: sessions by id, each with its engine session (prompt, KV cache),
// its policy, reuse state and last reply, and the history of the ids that are gone. Start /
// Step (a batch) / End / Expire, each answered with plain structs (episode_types.h).
//
// No threads and no transport: one thread at a time calls every method (the engine thread,
// which also owns the Pipeline). Errors are absl::Status with the codes the transports pass on:
// INVALID_ARGUMENT (bad config or id), NOT_FOUND (unknown, another identity's, or expired
// session), FAILED_PRECONDITION (ended session, timestep out of order), ALREADY_EXISTS,
// RESOURCE_EXHAUSTED (session limit, KV budget), INTERNAL / UNIMPLEMENTED (selection).
#pragma once

#include <chrono>
#include <cstddef>
#include <functional>
#include <map>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/openvla/pipeline.h"
#include "episode/episode_types.h"
#include "episode/session_history.h"

namespace vla::episode {

using Clock = std::chrono::steady_clock;

struct EpisodeOptions {
  std::chrono::seconds session_ttl{600};  // idle time after which a session expires
  int max_sessions = 1024;                // live sessions at most
  // How many expired or ended ids are remembered (the newest), so that a call on one says
  // "expired" / "has ended" rather than "unknown session" (session_history.h).
  int remembered_sessions = 4096;
};

// One Step or Predict of a batch.
struct StepRequest {
  // A Predict runs on a session of its own, made from instruction / unnorm_key, with no reuse
  // (policy none, greedy decoding), and is forgotten after the step.
  bool predict = false;
  std::string session_id;  // Step: the session
  std::string owner;       // Step: the caller's identity (EpisodeConfig::owner)
  int timestep = 0;        // Step: must be the session's next timestep, or the last (a retry)
  std::string instruction, unnorm_key;  // Predict
  openvla::RgbImage frame;              // 224x224
  double decode_image_ms = 0;           // spent on the frame before it was handed over
  Clock::time_point received;           // when the request arrived (the queue / total stages)
};

// The answer to one request of a batch.
struct StepOutcome {
  absl::StatusOr<StepReply> reply;
  // True when the engine ran this request's step now (not for an error or a retry's stored
  // reply); `policy` and `decode_mode` are then the step's (labels for its metrics).
  bool ran = false;
  selection::PolicyKind policy = selection::PolicyKind::kNone;
  openvla::DecodeMode decode_mode = openvla::DecodeMode::kGreedy;
};

class Episodes {
 public:
  // `pipeline` must outlive the table.
  Episodes(EpisodeOptions options, openvla::Pipeline* pipeline);
  ~Episodes();

  // A new session for `config`: validates the policy's parameters, the id (32 lowercase hex
  // characters, or empty for a fresh one) and the prompt, and takes its KV cache.
  absl::StatusOr<StartReply> Start(const EpisodeConfig& config);

  // Runs a batch: each request is resolved to its session and planned; a retry of the last
  // timestep gets the stored reply unchanged; the others run as one Pipeline::Step, then their
  // sessions move on (step_planner.h's CommitStep). `reply(i, outcome)` is called exactly once
  // for requests[i], on this thread: errors and retries as they are found, before the engine
  // runs, then the steps in request order. Requests must name distinct sessions.
  using ReplyFn = std::function<void(size_t index, StepOutcome outcome)>;
  void Step(std::span<StepRequest> requests, const ReplyFn& reply);

  // Ends the session (the same identity only): its summary. The id is remembered as ended.
  absl::StatusOr<EndReply> End(const std::string& session_id, const std::string& owner);

  // Ends every session idle for longer than the TTL at `now`; returns how many.
  int Expire(Clock::time_point now);

  size_t size() const { return sessions_.size(); }
  const EpisodeOptions& options() const { return options_; }

 private:
  struct Session;
  struct Ready;
  // The live session `id` if `owner` started it. Else, to the identity that owned it, a
  // remembered expired id answers NOT_FOUND "session ... expired" and an ended one
  // FAILED_PRECONDITION "session ... has ended"; anything else (an unknown or forgotten id,
  // another identity's session) NOT_FOUND "unknown session ...".
  absl::StatusOr<Session*> Find(const std::string& id, const std::string& owner);
  // The phases of Step: resolve the requests (answering errors and retries), build the
  // engine's inputs, run (Step itself), reply and commit.
  std::vector<Ready> ResolveAll(std::span<StepRequest> requests, Clock::time_point start,
                                const ReplyFn& reply);
  // The session of `request` (a Predict's own in *predict_session), or why there is none.
  absl::StatusOr<Session*> Resolve(StepRequest& request, Clock::time_point now,
                                   std::unique_ptr<Session>* predict_session);
  static bool IsRetry(const Session& session, const StepRequest& request);
  absl::Status Plan(Ready& item);
  static std::vector<openvla::StepInput> BuildInputs(std::vector<Ready>& ready);
  void Reply(Ready& item, const openvla::StepResult& result, Clock::time_point end,
             const ReplyFn& reply);

  EpisodeOptions options_;
  openvla::Pipeline* pipeline_;
  std::map<std::string, std::unique_ptr<Session>> sessions_;
  SessionHistory departed_;  // recently expired or ended ids, for the messages
};

// 32 lowercase hex characters from a cryptographically seeded generator.
std::string NewSessionId();
bool IsValidSessionId(const std::string& id);

}  // namespace vla::episode
