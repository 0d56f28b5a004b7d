#include "server/engine_worker.h"

#include <algorithm>
#include <cstdio>
#include <set>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"

namespace vla::server {

absl::StatusOr<FaultInjection> ParseFaultInjection(absl::string_view spec) {
  static constexpr std::pair<absl::string_view, InjectedFault> kFaults[] = {
      {"device_lost", InjectedFault::kDeviceLost}, {"out_of_memory", InjectedFault::kOutOfMemory}};
  const size_t at = spec.find('@');
  const absl::string_view name = spec.substr(0, at);
  FaultInjection injection;
  if (at != absl::string_view::npos &&
      (!absl::SimpleAtoi(spec.substr(at + 1), &injection.after_steps) ||
       injection.after_steps < 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("fault injection '", spec, "': the step count after '@' must be >= 0"));
  }
  for (const auto& [fault_name, fault] : kFaults) {
    if (name == fault_name) {
      injection.fault = fault;
      return injection;
    }
  }
  return absl::InvalidArgumentError(absl::StrCat(
      "fault injection '", spec, "': the fault is device_lost or out_of_memory (KIND[@STEPS])"));
}

namespace {

// What a job gets once the device is lost (`cause`: the first lost-device error, where known).
absl::Status NoLongerServing(absl::string_view cause) {
  return DeviceLostError(absl::StrCat("the device of this server failed",
                                      cause.empty() ? "" : absl::StrCat(" (", cause, ")"),
                                      "; it no longer serves"));
}

}  // namespace

struct EngineWorker::Job {
  enum Kind { kStart, kStep, kEnd } kind;
  EpisodeConfig config;           // kStart
  std::string session_id, owner;  // kEnd
  episode::StepRequest step;      // kStep (a Step or a Predict)
  Callback<StartReply> start_done;
  Callback<StepReply> step_done;
  Callback<EndReply> end_done;

  void Fail(const absl::Status& s) {
    switch (kind) {
      case kStart:
        start_done(s);
        break;
      case kStep:
        step_done(s);
        break;
      case kEnd:
        end_done(s);
        break;
    }
  }
};

EngineWorker::EngineWorker(WorkerOptions options, std::unique_ptr<openvla::Pipeline> pipeline,
                           Metrics* metrics)
    : options_(options),
      replies_(std::make_unique<ReplyDispatcher>(options.reply_thread)),
      pipeline_(std::move(pipeline)),
      metrics_(metrics),
      pending_fault_(options.inject_fault),
      episodes_({options.session_ttl, options.max_sessions, options.remembered_sessions},
                pipeline_.get()) {}

EngineWorker::~EngineWorker() { Stop(); }

void EngineWorker::Start() {
  thread_ = std::thread([this] { Run(); });
}

void EngineWorker::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && !thread_.joinable()) return;
    stopping_ = true;
  }
  cv_.notify_all();
  if (thread_.joinable()) thread_.join();
  replies_->Drain();  // the replies of the jobs that finished
}

void EngineWorker::Enqueue(std::unique_ptr<Job> job) {
  if (device_lost_) {
    job->Fail(NoLongerServing(""));
    return;
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!stopping_) {
      queue_.push_back(std::move(job));
      cv_.notify_one();
      return;
    }
  }
  job->Fail(absl::UnavailableError("server is draining; no new work is accepted"));
}

void EngineWorker::SubmitStart(EpisodeConfig config, Callback<StartReply> done) {
  auto job = std::make_unique<Job>();
  job->kind = Job::kStart;
  job->config = std::move(config);
  job->start_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::SubmitStep(std::string session_id, int timestep, openvla::RgbImage frame,
                              double decode_image_ms, Clock::time_point received,
                              Callback<StepReply> done, std::string owner) {
  auto job = std::make_unique<Job>();
  job->kind = Job::kStep;
  job->step.session_id = std::move(session_id);
  job->step.owner = std::move(owner);
  job->step.timestep = timestep;
  job->step.frame = std::move(frame);
  job->step.decode_image_ms = decode_image_ms;
  job->step.received = received;
  job->step_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::SubmitPredict(std::string instruction, std::string unnorm_key,
                                 openvla::RgbImage frame, double decode_image_ms,
                                 Clock::time_point received, Callback<StepReply> done) {
  auto job = std::make_unique<Job>();
  job->kind = Job::kStep;
  job->step.predict = true;
  job->step.instruction = std::move(instruction);
  job->step.unnorm_key = std::move(unnorm_key);
  job->step.frame = std::move(frame);
  job->step.decode_image_ms = decode_image_ms;
  job->step.received = received;
  job->step_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::SubmitEnd(std::string session_id, Callback<EndReply> done, std::string owner) {
  auto job = std::make_unique<Job>();
  job->kind = Job::kEnd;
  job->session_id = std::move(session_id);
  job->owner = std::move(owner);
  job->end_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::Run() {
  while (true) {
    std::deque<std::unique_ptr<Job>> jobs;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait_for(lock, std::chrono::seconds(1), [this] { return stopping_ || !queue_.empty(); });
      jobs.swap(queue_);
      if (jobs.empty() && stopping_) break;
    }
    Expire();
    Process(jobs);
  }
}

void EngineWorker::Process(std::deque<std::unique_ptr<Job>>& jobs) {
  while (!jobs.empty() && !device_lost_) {
    MaybeInjectFault();
    std::vector<std::unique_ptr<Job>> batch;
    std::set<std::string> in_batch;  // sessions of the batch (a Predict has its own)
    while (!jobs.empty()) {
      Job& job = *jobs.front();
      if (job.kind != Job::kStep) {
        if (!batch.empty()) break;
        if (job.kind == Job::kStart) RunStart(job);
        if (job.kind == Job::kEnd) RunEnd(job);
        jobs.pop_front();
        continue;
      }
      if (static_cast<int>(batch.size()) >= options_.max_batch) break;
      if (!job.step.predict && in_batch.count(job.step.session_id)) break;
      in_batch.insert(job.step.session_id);
      batch.push_back(std::move(jobs.front()));
      jobs.pop_front();
    }
    if (!batch.empty()) RunSteps(batch);
  }
  for (const auto& job : jobs) job->Fail(NoLongerServing(lost_status_.message()));  // lost
  jobs.clear();
  UpdateGauges();
}

void EngineWorker::OnDeviceLost(std::function<void()> handler) {
  std::lock_guard<std::mutex> lock(mu_);
  on_device_lost_ = std::move(handler);
}

void EngineWorker::CheckDevice(const absl::Status& status) {
  if (!IsDeviceLost(status) || device_lost_) return;
  lost_status_ = status;
  device_lost_ = true;
  std::fprintf(stderr, "vla-server: the device is lost: %s\n",
               std::string(status.message()).c_str());
  std::function<void()> handler;
  {
    std::lock_guard<std::mutex> lock(mu_);
    handler = on_device_lost_;
  }
  if (handler) handler();
}

void EngineWorker::MaybeInjectFault() {
  if (!pending_fault_ || step_batches_ < pending_fault_->after_steps) return;
  const absl::Status s = pipeline_->model().backend()->InjectFault(pending_fault_->fault);
  std::fprintf(stderr, "vla-server: fault injected after %d step batches: %s\n", step_batches_,
               s.ToString().c_str());
  pending_fault_.reset();
}

void EngineWorker::RunStart(Job& job) {
  absl::StatusOr<StartReply> reply = episodes_.Start(job.config);
  CheckDevice(reply.status());
  if (reply.ok() && metrics_) metrics_->SessionEvent("started");
  job.start_done(std::move(reply));
}

void EngineWorker::RunEnd(Job& job) {
  absl::StatusOr<EndReply> reply = episodes_.End(job.session_id, job.owner);
  CheckDevice(reply.status());
  if (reply.ok() && metrics_) metrics_->SessionEvent("ended");
  job.end_done(std::move(reply));
}

void EngineWorker::RunSteps(std::vector<std::unique_ptr<Job>>& jobs) {
  std::vector<episode::StepRequest> requests;
  requests.reserve(jobs.size());
  for (const auto& job : jobs) requests.push_back(std::move(job->step));
  ++step_batches_;
  episodes_.Step(requests, [&](size_t i, episode::StepOutcome outcome) {
    CheckDevice(outcome.reply.status());
    if (outcome.ran) ObserveStep(outcome);
    jobs[i]->step_done(std::move(outcome.reply));
  });
}

void EngineWorker::ObserveStep(const episode::StepOutcome& outcome) {
  if (!metrics_) return;
  const StepReply& reply = *outcome.reply;
  for (const auto& [stage, ms] : reply.durations_ms) metrics_->ObserveStage(stage, ms / 1000.0);
  metrics_->ObserveStep(std::string(selection::PolicyName(outcome.policy)), reply.reused,
                        reply.recomputed, reply.prefill_flops, reply.full_prefill_flops);
  metrics_->ObserveDecode(episode::DecodeModeName(outcome.decode_mode), reply.decode_passes,
                          reply.draft_accepted);
}

void EngineWorker::Expire() {
  const int expired = episodes_.Expire(Clock::now());
  for (int i = 0; metrics_ && i < expired; ++i) metrics_->SessionEvent("expired");
}

void EngineWorker::UpdateGauges() {
  if (!metrics_) return;
  metrics_->SetSessionsActive(static_cast<double>(episodes_.size()));
  metrics_->SetKvBytes(static_cast<double>(pipeline_->kv_pool().used_bytes()),
                       static_cast<double>(pipeline_->kv_pool().budget_bytes()));
}

}  // namespace vla::server
