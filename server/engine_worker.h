// The engine thread: owns the Pipeline (and so the backend) and the episode table
// (episode/episodes.h). Transports submit jobs with a completion callback and return at once;
// the worker batches the Steps that are waiting (distinct sessions, up to max_batch) into one
// Episodes::Step, which runs one Pipeline::Step.
//
// Callbacks run on the worker's reply thread (ReplyDispatcher: in the order the engine finished
// the jobs, so the engine thread never waits on a send; WorkerOptions::reply_thread false: on
// the engine thread) and must not block. Stop() returns once every callback has run.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "episode/episodes.h"
#include "server/episode_names.h"
#include "server/metrics.h"
#include "server/reply_dispatcher.h"

namespace vla::server {

// Testing what a fault does to a serving process (vla-server --debug_inject_fault): the backend
// is made to have `fault` (Backend::InjectFault) once the worker has run `after_steps` Step
// batches, before its next job.
struct FaultInjection {
  InjectedFault fault = InjectedFault::kDeviceLost;
  int after_steps = 0;
};
// "device_lost@N" | "out_of_memory@N" (N >= 0 Step batches; "@N" may be left out: 0).
absl::StatusOr<FaultInjection> ParseFaultInjection(absl::string_view spec);

struct WorkerOptions {
  int max_batch = 8;
  std::chrono::seconds session_ttl{600};
  int max_sessions = 1024;
  selection::PolicyKind default_policy = selection::PolicyKind::kInfoEntropy;
  // How many expired or ended session ids are remembered (the newest), so that a call on one
  // says "expired" / "has ended" rather than "unknown session" (episode/session_history.h).
  int remembered_sessions = 4096;
  // Completion callbacks on a thread of their own (reply_dispatcher.h) rather than the engine's.
  bool reply_thread = true;
  std::optional<FaultInjection> inject_fault;  // testing only; none by default
};

class EngineWorker {
 public:
  using Clock = std::chrono::steady_clock;
  template <typename T>
  using Callback = std::function<void(absl::StatusOr<T>)>;

  EngineWorker(WorkerOptions options, std::unique_ptr<openvla::Pipeline> pipeline,
               Metrics* metrics);
  ~EngineWorker();  // stops the thread; pending jobs get UNAVAILABLE

  const openvla::ModelInfo& model_info() const { return pipeline_->info(); }
  const WorkerOptions& options() const { return options_; }
  // True once a job failed with a lost device (IsDeviceLost: a sticky CUDA error). From then on
  // every queued and every new job fails UNAVAILABLE at once; the process should stop serving
  // and exit so that its supervisor starts a fresh one (vla-server does).
  bool device_lost() const { return device_lost_.load(); }
  // `handler` runs on the engine thread when the device is found lost, before the reply of the
  // job that found it is sent (vla-server turns its health NOT_SERVING there). Thread-safe.
  void OnDeviceLost(std::function<void()> handler);

  void Start();
  // Refuses new jobs (UNAVAILABLE), finishes the queued ones, joins the thread.
  void Stop();

  void SubmitStart(EpisodeConfig config, Callback<StartReply> done);
  // `frame` is already 224x224. `received` is when the RPC arrived (for the queue/total stages).
  // `owner`: the caller's identity; a session started by another identity (EpisodeConfig::owner)
  // answers NOT_FOUND with the message of an unknown id (SubmitEnd too).
  void SubmitStep(std::string session_id, int timestep, openvla::RgbImage frame,
                  double decode_image_ms, Clock::time_point received, Callback<StepReply> done,
                  std::string owner = "");
  void SubmitPredict(std::string instruction, std::string unnorm_key, openvla::RgbImage frame,
                     double decode_image_ms, Clock::time_point received, Callback<StepReply> done);
  void SubmitEnd(std::string session_id, Callback<EndReply> done, std::string owner = "");

 private:
  struct Job;
  void Run();
  void Enqueue(std::unique_ptr<Job> job);
  // Runs the queued jobs: Start and End in arrival order; consecutive Steps of distinct
  // sessions as one batch.
  void Process(std::deque<std::unique_ptr<Job>>& jobs);
  void RunStart(Job& job);
  void RunEnd(Job& job);
  void RunSteps(std::vector<std::unique_ptr<Job>>& steps);
  void ObserveStep(const episode::StepOutcome& outcome);
  // Enters the lost state when `status` says the device is lost.
  void CheckDevice(const absl::Status& status);
  void MaybeInjectFault();
  void Expire();
  void UpdateGauges();

  // `done` wrapped to run on the reply dispatcher.
  template <typename T>
  Callback<T> OnReplyThread(Callback<T> done) {
    ReplyDispatcher* replies = replies_.get();
    return [replies, done = std::move(done)](absl::StatusOr<T> r) {
      replies->Post([done, r = std::move(r)]() mutable { done(std::move(r)); });
    };
  }

  WorkerOptions options_;
  std::unique_ptr<ReplyDispatcher> replies_;
  std::unique_ptr<openvla::Pipeline> pipeline_;
  Metrics* metrics_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::unique_ptr<Job>> queue_;
  bool stopping_ = false;
  std::atomic<bool> device_lost_{false};
  absl::Status lost_status_;                     // the first lost-device error; engine thread only
  std::function<void()> on_device_lost_;         // guarded by mu_
  std::optional<FaultInjection> pending_fault_;  // options.inject_fault until injected
  int step_batches_ = 0;                         // Step batches run (for pending_fault_)
  std::thread thread_;
  episode::Episodes episodes_;  // engine-thread state
};

}  // namespace vla::server
