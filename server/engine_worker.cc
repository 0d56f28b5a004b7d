#include "server/engine_worker.h"

#include <algorithm>
#include <cstdio>
#include <optional>
#include <random>
#include <set>

#include "absl/strings/str_cat.h"
#include "selection/token_plan.h"
#include "server/step_planner.h"

namespace vla::server {
namespace {

double MsBetween(EngineWorker::Clock::time_point a, EngineWorker::Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

}  // namespace

std::string NewSessionId() {
  static thread_local std::mt19937_64 gen([] {
    std::random_device rd;
    std::seed_seq seq{rd(), rd(), rd(), rd(), rd(), rd(), rd(), rd()};
    return std::mt19937_64(seq);
  }());
  char buf[33];
  std::snprintf(buf, sizeof(buf), "%016llx%016llx", static_cast<unsigned long long>(gen()),
                static_cast<unsigned long long>(gen()));
  return buf;
}

bool IsValidSessionId(const std::string& id) {
  if (id.size() != 32) return false;
  return std::all_of(id.begin(), id.end(),
                     [](char c) { return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'); });
}

struct EngineWorker::SessionRecord {
  std::string id;
  EpisodeConfig config;
  std::unique_ptr<openvla::Session> engine;
  ReuseState reuse;  // next_t, previous frame and statistics (step_planner.h)
  std::optional<StepReply> last_reply;
  Clock::time_point last_used;
  // Episode summary.
  double sum_reuse_ratio = 0, sum_prefill = 0, sum_full = 0, sum_ms = 0;
};

struct EngineWorker::Job {
  enum Kind { kStart, kStep, kPredict, kEnd } kind;
  EpisodeConfig config;
  std::string session_id;
  std::string owner;  // kStep / kEnd: the caller's identity
  int timestep = 0;
  openvla::RgbImage frame;
  double decode_image_ms = 0;
  Clock::time_point received;
  Callback<StartReply> start_done;
  Callback<StepReply> step_done;
  Callback<EndReply> end_done;
  // Filled while a step runs.
  SessionRecord* record = nullptr;
  std::unique_ptr<SessionRecord> temp;  // Predict: a session for this call only
  StepPlan plan;
  openvla::InStepPruning pruning;  // plan.in_step: the engine hook into `plan`
  double selection_ms = 0;
  double queue_ms = 0;

  void Fail(const absl::Status& s) {
    switch (kind) {
      case kStart: start_done(s); break;
      case kStep:
      case kPredict: step_done(s); break;
      case kEnd: end_done(s); break;
    }
  }
};

EngineWorker::EngineWorker(WorkerOptions options, std::unique_ptr<openvla::Pipeline> pipeline,
                           Metrics* metrics)
    : options_(options),
      replies_(std::make_unique<ReplyDispatcher>(options.reply_thread)),
      pipeline_(std::move(pipeline)),
      metrics_(metrics),
      gone_(static_cast<size_t>(std::max(0, options.remembered_sessions))) {
  // SparseVLM's previous-step raters read the prefill's input embeddings, which the engine
  // exposes only through its named-intermediate hook (model.h DumpFn, "llm.inputs_embeds":
  // [BOS | 256 visual | text] of every item of the batch, in batch order).
  // Rows per item: the prompt, plus the draft a kVerifyInPrefill session feeds along
  // (pipeline.cc); if the rows do not add up, nothing is captured (the next SparseVLM plan then
  // reports the missing embeddings instead of reading another item's rows).
  pipeline_->model().set_dump([this](std::string_view name, const Tensor& t) {
    if (name != "llm.inputs_embeds" || embed_capture_.empty()) return;
    int64_t total = 0;
    for (const EmbedCapture& c : embed_capture_) total += c.rows;
    if (total != t.rows()) return;
    std::vector<float> host(static_cast<size_t>(t.numel()));
    if (!pipeline_->model().backend()->Download(t, host).ok()) return;
    const int64_t d = t.cols();
    int64_t row = 0;
    for (EmbedCapture& c : embed_capture_) {
      if (c.want) {
        const float* base = host.data() + row * d;
        c.visual.assign(base + d, base + (1 + openvla::kNumVisualTokens) * d);
        c.text.assign(base + (1 + openvla::kNumVisualTokens) * d, base + c.prompt_length * d);
      }
      row += c.rows;
    }
  });
}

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
  job->session_id = std::move(session_id);
  job->owner = std::move(owner);
  job->timestep = timestep;
  job->frame = std::move(frame);
  job->decode_image_ms = decode_image_ms;
  job->received = received;
  job->step_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::SubmitPredict(std::string instruction, std::string unnorm_key,
                                 openvla::RgbImage frame, double decode_image_ms,
                                 Clock::time_point received, Callback<StepReply> done) {
  auto job = std::make_unique<Job>();
  job->kind = Job::kPredict;
  job->config.instruction = std::move(instruction);
  job->config.unnorm_key = std::move(unnorm_key);
  job->config.policy = selection::PolicyKind::kNone;
  job->frame = std::move(frame);
  job->decode_image_ms = decode_image_ms;
  job->received = received;
  job->step_done = OnReplyThread(std::move(done));
  Enqueue(std::move(job));
}

void EngineWorker::SubmitEnd(std::string session_id, Callback<EndReply> done,
                             std::string owner) {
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
  while (!jobs.empty()) {
    // Non-step jobs run in arrival order; consecutive steps of distinct sessions form a batch.
    std::vector<Job*> batch;
    std::set<std::string> in_batch;
    std::vector<std::unique_ptr<Job>> owned;
    while (!jobs.empty()) {
      Job& j = *jobs.front();
      const bool step = j.kind == Job::kStep || j.kind == Job::kPredict;
      if (!step) {
        if (!batch.empty()) break;
        if (j.kind == Job::kStart) RunStart(j);
        if (j.kind == Job::kEnd) RunEnd(j);
        jobs.pop_front();
        continue;
      }
      if (static_cast<int>(batch.size()) >= options_.max_batch) break;
      if (j.kind == Job::kStep && in_batch.count(j.session_id)) break;
      in_batch.insert(j.session_id);
      owned.push_back(std::move(jobs.front()));
      jobs.pop_front();
      batch.push_back(owned.back().get());
    }
    if (!batch.empty()) RunSteps(batch);
  }
  UpdateGauges();
}

void EngineWorker::RunStart(Job& job) {
  EpisodeConfig& c = job.config;
  if (static_cast<int>(sessions_.size()) >= options_.max_sessions) {
    return job.Fail(absl::ResourceExhaustedError(
        absl::StrCat("session limit of ", options_.max_sessions, " live sessions reached")));
  }
  if (absl::Status s = selection::ValidatePolicyParams(c.policy, c.params); !s.ok()) {
    return job.Fail(absl::InvalidArgumentError(absl::StrCat("reuse params: ", s.message())));
  }
  std::string id = c.session_id;
  if (id.empty()) {
    do {
      id = NewSessionId();
    } while (sessions_.count(id));
  } else if (!IsValidSessionId(id)) {
    return job.Fail(absl::InvalidArgumentError(
        "session_id must be 32 lowercase hex characters (or empty to let the server choose)"));
  } else if (sessions_.count(id)) {
    return job.Fail(absl::AlreadyExistsError(absl::StrCat("session ", id, " already exists")));
  }
  auto engine = pipeline_->NewSession(c.instruction, c.unnorm_key);
  if (!engine.ok()) return job.Fail(engine.status());
  (*engine)->decode_mode = c.decode_mode;
  (*engine)->relaxed_bins = c.relaxed_bins;
  auto rec = std::make_unique<SessionRecord>();
  rec->id = id;
  rec->config = c;
  rec->engine = std::move(*engine);
  rec->last_used = Clock::now();
  StartReply reply;
  reply.session_id = id;
  reply.prompt_length = rec->engine->prompt_length;
  reply.text_tokens = rec->engine->prompt_length - 1 - openvla::kNumVisualTokens;
  reply.policy = c.policy;
  reply.params = c.params;
  reply.max_reuse_age = c.max_reuse_age;
  reply.ttl_seconds = static_cast<double>(options_.session_ttl.count());
  reply.unnorm_key = rec->engine->unnorm_key;
  reply.decode_mode = c.decode_mode;
  gone_.Forget(id);  // a client-chosen id may name a session that ended before
  sessions_[id] = std::move(rec);
  if (metrics_) metrics_->SessionEvent("started");
  job.start_done(std::move(reply));
}

absl::StatusOr<EngineWorker::SessionRecord*> EngineWorker::FindSession(const std::string& id,
                                                                        const std::string& owner) {
  auto it = sessions_.find(id);
  if (it != sessions_.end() && it->second->config.owner == owner) return it->second.get();
  if (const SessionHistory::Entry* gone = gone_.Find(id); gone != nullptr && gone->owner == owner) {
    if (gone->fate == SessionHistory::Fate::kEnded) {
      return absl::FailedPreconditionError(absl::StrCat("session ", id, " has ended"));
    }
    return absl::NotFoundError(absl::StrCat("session ", id, " expired (idle for more than its ",
                                            options_.session_ttl.count(), " s TTL)"));
  }
  return absl::NotFoundError(absl::StrCat("unknown session ", id));
}

void EngineWorker::RunEnd(Job& job) {
  absl::StatusOr<SessionRecord*> found = FindSession(job.session_id, job.owner);
  if (!found.ok()) return job.Fail(found.status());
  SessionRecord& r = **found;
  EndReply reply;
  reply.session_id = r.id;
  reply.steps = r.reuse.next_t;
  if (r.reuse.next_t > 0) {
    reply.mean_reuse_ratio = r.sum_reuse_ratio / r.reuse.next_t;
    reply.mean_step_ms = r.sum_ms / r.reuse.next_t;
  }
  reply.total_prefill_flops = r.sum_prefill;
  reply.total_full_prefill_flops = r.sum_full;
  gone_.Remember(job.session_id, SessionHistory::Fate::kEnded, r.config.owner);
  sessions_.erase(job.session_id);
  if (metrics_) metrics_->SessionEvent("ended");
  job.end_done(std::move(reply));
}

void EngineWorker::Expire() {
  const auto now = Clock::now();
  for (auto it = sessions_.begin(); it != sessions_.end();) {
    if (now - it->second->last_used > options_.session_ttl) {
      gone_.Remember(it->first, SessionHistory::Fate::kExpired, it->second->config.owner);
      it = sessions_.erase(it);
      if (metrics_) metrics_->SessionEvent("expired");
    } else {
      ++it;
    }
  }
}

void EngineWorker::UpdateGauges() {
  if (!metrics_) return;
  metrics_->SetSessionsActive(static_cast<double>(sessions_.size()));
  metrics_->SetKvBytes(static_cast<double>(pipeline_->kv_pool().used_bytes()),
                       static_cast<double>(pipeline_->kv_pool().budget_bytes()));
}

void EngineWorker::RunSteps(std::vector<Job*>& jobs) {
  const auto t_start = Clock::now();
  const openvla::ModelInfo& info = pipeline_->info();
  std::vector<Job*> ready;
  for (Job* job : jobs) {
    // Waiting for this thread: receipt to now, less the image decode done before the handoff.
    job->queue_ms = std::max(0.0, MsBetween(job->received, t_start) - job->decode_image_ms);
    SessionRecord* rec = nullptr;
    if (job->kind == Job::kPredict) {
      auto engine = pipeline_->NewSession(job->config.instruction, job->config.unnorm_key);
      if (!engine.ok()) {
        job->Fail(engine.status());
        continue;
      }
      job->temp = std::make_unique<SessionRecord>();
      job->temp->engine = std::move(*engine);
      job->temp->config = job->config;
      rec = job->temp.get();
    } else {
      absl::StatusOr<SessionRecord*> found = FindSession(job->session_id, job->owner);
      if (!found.ok()) {
        job->Fail(found.status());
        continue;
      }
      rec = *found;
      rec->last_used = t_start;
      const int next_t = rec->reuse.next_t;
      if (rec->last_reply && job->timestep == next_t - 1) {
        job->step_done(*rec->last_reply);  // a retry: the stored reply, unchanged
        continue;
      }
      if (job->timestep != next_t) {
        job->Fail(absl::FailedPreconditionError(absl::StrCat(
            "timestep ", job->timestep, " out of order: session ", rec->id, " expects ", next_t,
            next_t > 0 ? absl::StrCat(" (or ", next_t - 1, " to retry)") : "")));
        continue;
      }
    }
    job->record = rec;
    // Selection: pure functions over the frames and the previous step's statistics.
    const auto t_sel = Clock::now();
    const PlanShape shape{info.llm_layers,
                          rec->engine->prompt_length - 1 - openvla::kNumVisualTokens,
                          info.llm_hidden};
    absl::StatusOr<StepPlan> plan = PlanStep(rec->config, rec->reuse, job->frame, shape);
    if (!plan.ok()) {
      job->Fail(absl::Status(plan.status().code() == absl::StatusCode::kUnimplemented
                                 ? absl::StatusCode::kUnimplemented
                                 : absl::StatusCode::kInternal,
                             absl::StrCat("selection failed: ", plan.status().message())));
      continue;
    }
    job->plan = *std::move(plan);
    job->selection_ms = MsBetween(t_sel, Clock::now());
    ready.push_back(job);
  }
  if (ready.empty()) return;

  std::vector<openvla::StepInput> inputs(ready.size());
  std::vector<openvla::StepResult> results(ready.size());
  embed_capture_.clear();
  bool any_capture = false;
  for (size_t i = 0; i < ready.size(); ++i) {
    inputs[i].session = ready[i]->record->engine.get();
    inputs[i].rgb224 = &ready[i]->frame;
    inputs[i].plan = ready[i]->plan.reuse.empty() ? nullptr : &ready[i]->plan.reuse;
    inputs[i].capture = &ready[i]->plan.capture;
    if (ready[i]->plan.in_step) {
      ready[i]->pruning = MakeInStepPruning(ready[i]->plan);
      inputs[i].pruning = &ready[i]->pruning;
    }
    const bool want = ready[i]->kind == Job::kStep && ready[i]->plan.capture_embeddings;
    any_capture = any_capture || want;
    const openvla::Session& session = *ready[i]->record->engine;
    const bool draft_rows = session.decode_mode == openvla::DecodeMode::kVerifyInPrefill &&
                            static_cast<int>(session.previous_tokens.size()) ==
                                openvla::kActionTokens;
    embed_capture_.push_back(EmbedCapture{
        want, session.prompt_length,
        session.prompt_length + (draft_rows ? openvla::kActionTokens - 1 : 0), {}, {}});
  }
  if (!any_capture) embed_capture_.clear();
  absl::Status s = pipeline_->Step(inputs, results);
  std::vector<EmbedCapture> captured = std::move(embed_capture_);
  embed_capture_.clear();
  if (!s.ok()) {
    for (Job* job : ready) {
      MarkStepFailed(job->record->reuse);  // the KV cache may be partly overwritten
      job->Fail(s);
    }
    return;
  }
  const auto t_end = Clock::now();
  for (size_t i = 0; i < ready.size(); ++i) {
    Job& job = *ready[i];
    SessionRecord& rec = *job.record;
    const openvla::StepResult& r = results[i];
    const selection::TokenPlan& plan = job.plan.plan;
    StepReply reply;
    reply.session_id = rec.id;
    reply.timestep = job.timestep;
    for (int k = 0; k < 7; ++k) {
      reply.action[k] = static_cast<float>(r.action[k]);
      reply.tokens[k] = r.tokens[k];
    }
    reply.reused_indices = SkippedTokens(plan);
    reply.reused = static_cast<int>(reply.reused_indices.size());
    reply.recomputed = 256 - reply.reused;
    reply.important_indices = plan.diagnostics.important_set;
    std::sort(reply.important_indices.begin(), reply.important_indices.end());
    reply.static_indices = plan.diagnostics.static_set;
    std::sort(reply.static_indices.begin(), reply.static_indices.end());
    reply.important = static_cast<int>(reply.important_indices.size());
    reply.static_count = static_cast<int>(reply.static_indices.size());
    reply.prefill_flops = r.prefill_flops;
    reply.full_prefill_flops = r.full_prefill_flops;
    reply.decode_passes = r.decode_passes;
    reply.draft_accepted = r.draft_accepted;
    auto& d = reply.durations_ms;
    d["queue"] = job.queue_ms;
    d["decode_image"] = job.decode_image_ms;
    d["selection"] = job.selection_ms;
    d["preprocess"] = r.timings.preprocess_ms;
    d["vision"] = r.timings.vision_ms;
    d["prefill"] = r.timings.prefill_ms;
    d["decode"] = r.timings.decode_ms;
    d["total"] = MsBetween(job.received, t_end);
    if (metrics_) {
      for (const auto& [stage, ms] : d) metrics_->ObserveStage(stage, ms / 1000.0);
      metrics_->ObserveStep(std::string(selection::PolicyName(rec.config.policy)), reply.reused,
                            reply.recomputed, reply.prefill_flops, reply.full_prefill_flops);
      metrics_->ObserveDecode(DecodeModeName(rec.config.decode_mode), reply.decode_passes,
                              reply.draft_accepted);
    }
    if (job.kind == Job::kStep) {
      std::vector<float> visual, text;
      if (i < captured.size()) {
        visual = std::move(captured[i].visual);
        text = std::move(captured[i].text);
      }
      CommitStep(job.plan, r, std::move(job.frame), std::move(visual), std::move(text),
                 rec.reuse);
      rec.sum_reuse_ratio += reply.reused / 256.0;
      rec.sum_prefill += reply.prefill_flops;
      rec.sum_full += reply.full_prefill_flops;
      rec.sum_ms += d["total"];
      rec.last_reply = reply;
    }
    job.step_done(std::move(reply));
  }
}

}  // namespace vla::server
