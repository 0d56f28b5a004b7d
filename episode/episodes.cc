#include "episode/episodes.h"

#include <algorithm>
#include <cstdio>
#include <optional>
#include <random>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "episode/step_planner.h"
#include "selection/token_plan.h"

namespace vla::episode {
namespace {

double MsBetween(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

StepOutcome Failed(absl::Status status) { return StepOutcome{std::move(status)}; }

// Text positions of a session's prompt: |W| = prompt length - BOS - the visual tokens.
int TextTokens(const openvla::Session& session) {
  return session.prompt_length - 1 - openvla::kNumVisualTokens;
}

// What the engine and the plan of one step say, as a reply (durations_ms left to the caller).
StepReply AssembleReply(const std::string& session_id, int timestep,
                        const openvla::StepResult& result, const selection::TokenPlan& plan) {
  StepReply reply;
  reply.session_id = session_id;
  reply.timestep = timestep;
  for (int k = 0; k < openvla::kActionTokens; ++k) {
    reply.action[k] = static_cast<float>(result.action[k]);
    reply.tokens[k] = result.tokens[k];
  }
  reply.reused_indices = SkippedTokens(plan);
  reply.reused = static_cast<int>(reply.reused_indices.size());
  reply.recomputed = openvla::kNumVisualTokens - reply.reused;
  reply.important_indices = plan.diagnostics.important_set;
  std::sort(reply.important_indices.begin(), reply.important_indices.end());
  reply.static_indices = plan.diagnostics.static_set;
  std::sort(reply.static_indices.begin(), reply.static_indices.end());
  reply.important = static_cast<int>(reply.important_indices.size());
  reply.static_count = static_cast<int>(reply.static_indices.size());
  reply.prefill_flops = result.prefill_flops;
  reply.full_prefill_flops = result.full_prefill_flops;
  reply.decode_passes = result.decode_passes;
  reply.draft_accepted = result.draft_accepted;
  return reply;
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

struct Episodes::Session {
  std::string id;
  EpisodeConfig config;
  std::unique_ptr<openvla::Session> engine;
  ReuseState reuse;  // next_t, previous frame and statistics (step_planner.h)
  std::optional<StepReply> last_reply;
  Clock::time_point last_used;
  // Episode summary.
  double sum_reuse_ratio = 0, sum_prefill = 0, sum_full = 0, sum_ms = 0;
};

// A request of the running batch that the engine will run.
struct Episodes::Ready {
  size_t index = 0;  // in the batch
  StepRequest* request = nullptr;
  Session* session = nullptr;
  std::unique_ptr<Session> predict_session;  // a Predict's session, for this step only
  StepPlan plan;
  openvla::InStepPruning pruning;  // plan.in_step: the engine's hook into `plan`
  double queue_ms = 0, selection_ms = 0;
};

Episodes::Episodes(EpisodeOptions options, openvla::Pipeline* pipeline)
    : options_(options),
      pipeline_(pipeline),
      departed_(static_cast<size_t>(std::max(0, options.remembered_sessions))) {}

Episodes::~Episodes() = default;

absl::StatusOr<StartReply> Episodes::Start(const EpisodeConfig& config) {
  if (static_cast<int>(sessions_.size()) >= options_.max_sessions) {
    return absl::ResourceExhaustedError(
        absl::StrCat("session limit of ", options_.max_sessions, " live sessions reached"));
  }
  absl::Status params = selection::ValidatePolicyParams(config.policy, config.params);
  if (params.ok()) {
    params = selection::CheckParamRange(kMaxReuseAgeName, config.max_reuse_age, 0, kMaxReuseAgeMax);
  }
  if (!params.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("reuse params: ", params.message()));
  }
  std::string id = config.session_id;
  if (id.empty()) {
    do {
      id = NewSessionId();
    } while (sessions_.count(id));
  } else if (!IsValidSessionId(id)) {
    return absl::InvalidArgumentError(
        "session_id must be 32 lowercase hex characters (or empty to let the server choose)");
  } else if (sessions_.count(id)) {
    return absl::AlreadyExistsError(absl::StrCat("session ", id, " already exists"));
  }
  absl::StatusOr<std::unique_ptr<openvla::Session>> engine =
      pipeline_->NewSession(config.instruction, config.unnorm_key);
  if (!engine.ok()) return engine.status();
  (*engine)->decode_mode = config.decode_mode;
  (*engine)->relaxed_bins = config.relaxed_bins;
  auto session = std::make_unique<Session>();
  session->id = id;
  session->config = config;
  session->engine = std::move(*engine);
  session->last_used = Clock::now();
  StartReply reply;
  reply.session_id = id;
  reply.prompt_length = session->engine->prompt_length;
  reply.text_tokens = TextTokens(*session->engine);
  reply.policy = config.policy;
  reply.params = config.params;
  reply.max_reuse_age = config.max_reuse_age;
  reply.ttl_seconds = static_cast<double>(options_.session_ttl.count());
  reply.unnorm_key = session->engine->unnorm_key;
  reply.decode_mode = config.decode_mode;
  departed_.Forget(id);  // a client-chosen id may name a session that ended before
  sessions_[id] = std::move(session);
  return reply;
}

absl::StatusOr<Episodes::Session*> Episodes::Find(const std::string& id, const std::string& owner) {
  auto it = sessions_.find(id);
  if (it != sessions_.end() && it->second->config.owner == owner) return it->second.get();
  if (const SessionHistory::Entry* gone = departed_.Find(id);
      gone != nullptr && gone->owner == owner) {
    if (gone->fate == SessionHistory::Fate::kEnded) {
      return absl::FailedPreconditionError(absl::StrCat("session ", id, " has ended"));
    }
    return absl::NotFoundError(absl::StrCat("session ", id, " expired (idle for more than its ",
                                            options_.session_ttl.count(), " s TTL)"));
  }
  return absl::NotFoundError(absl::StrCat("unknown session ", id));
}

absl::StatusOr<EndReply> Episodes::End(const std::string& session_id, const std::string& owner) {
  absl::StatusOr<Session*> found = Find(session_id, owner);
  if (!found.ok()) return found.status();
  const Session& session = **found;
  const int steps = session.reuse.next_t;
  EndReply reply;
  reply.session_id = session.id;
  reply.steps = steps;
  if (steps > 0) {
    reply.mean_reuse_ratio = session.sum_reuse_ratio / steps;
    reply.mean_step_ms = session.sum_ms / steps;
  }
  reply.total_prefill_flops = session.sum_prefill;
  reply.total_full_prefill_flops = session.sum_full;
  departed_.Remember(session_id, SessionHistory::Fate::kEnded, session.config.owner);
  sessions_.erase(session_id);
  return reply;
}

int Episodes::Expire(Clock::time_point now) {
  int expired = 0;
  for (auto it = sessions_.begin(); it != sessions_.end();) {
    if (now - it->second->last_used > options_.session_ttl) {
      departed_.Remember(it->first, SessionHistory::Fate::kExpired, it->second->config.owner);
      it = sessions_.erase(it);
      ++expired;
    } else {
      ++it;
    }
  }
  return expired;
}

// ------------------------------------------------------------------------------ Step ----

bool Episodes::IsRetry(const Session& session, const StepRequest& request) {
  return session.last_reply && request.timestep == session.reuse.next_t - 1;
}

absl::StatusOr<Episodes::Session*> Episodes::Resolve(StepRequest& request, Clock::time_point now,
                                                     std::unique_ptr<Session>* predict_session) {
  if (request.predict) {
    absl::StatusOr<std::unique_ptr<openvla::Session>> engine =
        pipeline_->NewSession(request.instruction, request.unnorm_key);
    if (!engine.ok()) return engine.status();
    *predict_session = std::make_unique<Session>();
    (*predict_session)->engine = std::move(*engine);
    (*predict_session)->config.instruction = request.instruction;
    (*predict_session)->config.unnorm_key = request.unnorm_key;
    (*predict_session)->config.policy = selection::PolicyKind::kNone;
    return predict_session->get();
  }
  absl::StatusOr<Session*> found = Find(request.session_id, request.owner);
  if (!found.ok()) return found.status();
  Session* session = *found;
  session->last_used = now;
  const int next_t = session->reuse.next_t;
  if (!IsRetry(*session, request) && request.timestep != next_t) {
    return absl::FailedPreconditionError(absl::StrCat(
        "timestep ", request.timestep, " out of order: session ", session->id, " expects ", next_t,
        next_t > 0 ? absl::StrCat(" (or ", next_t - 1, " to retry)") : ""));
  }
  return session;
}

absl::Status Episodes::Plan(Ready& item) {
  // Selection: pure functions over the frames and the previous step's statistics.
  const Clock::time_point start = Clock::now();
  const openvla::ModelInfo& info = pipeline_->info();
  const PlanShape shape{info.llm_layers, TextTokens(*item.session->engine), info.llm_hidden};
  absl::StatusOr<StepPlan> plan =
      PlanStep(item.session->config, item.session->reuse, item.request->frame, shape);
  if (!plan.ok()) {
    return absl::Status(plan.status().code() == absl::StatusCode::kUnimplemented
                            ? absl::StatusCode::kUnimplemented
                            : absl::StatusCode::kInternal,
                        absl::StrCat("selection failed: ", plan.status().message()));
  }
  item.plan = *std::move(plan);
  item.selection_ms = MsBetween(start, Clock::now());
  return absl::OkStatus();
}

void Episodes::Reply(Ready& item, const openvla::StepResult& result, Clock::time_point end,
                     const ReplyFn& reply) {
  Session& session = *item.session;
  const StepRequest& request = *item.request;
  StepReply step = AssembleReply(session.id, request.timestep, result, item.plan.plan);
  std::map<std::string, double>& d = step.durations_ms;
  d["queue"] = item.queue_ms;
  d["decode_image"] = request.decode_image_ms;
  d["selection"] = item.selection_ms;
  d["preprocess"] = result.timings.preprocess_ms;
  d["vision"] = result.timings.vision_ms;
  d["prefill"] = result.timings.prefill_ms;
  d["decode"] = result.timings.decode_ms;
  d["total"] = MsBetween(request.received, end);
  if (!request.predict) {
    CommitStep(item.plan, result.stats, std::move(item.request->frame), session.reuse);
    session.sum_reuse_ratio += step.reused / static_cast<double>(openvla::kNumVisualTokens);
    session.sum_prefill += step.prefill_flops;
    session.sum_full += step.full_prefill_flops;
    session.sum_ms += d["total"];
    session.last_reply = step;
  }
  reply(item.index, StepOutcome{std::move(step), /*ran=*/true, session.config.policy,
                                session.config.decode_mode});
}

std::vector<Episodes::Ready> Episodes::ResolveAll(std::span<StepRequest> requests,
                                                  Clock::time_point start, const ReplyFn& reply) {
  std::vector<Ready> ready;
  ready.reserve(requests.size());
  for (size_t i = 0; i < requests.size(); ++i) {
    StepRequest& request = requests[i];
    Ready item;
    item.index = i;
    item.request = &request;
    // Waiting for this thread: receipt to now, less the image decode done before the handoff.
    item.queue_ms = std::max(0.0, MsBetween(request.received, start) - request.decode_image_ms);
    absl::StatusOr<Session*> session = Resolve(request, start, &item.predict_session);
    if (!session.ok()) {
      reply(i, Failed(session.status()));
      continue;
    }
    item.session = *session;
    if (!request.predict && IsRetry(*item.session, request)) {
      reply(i, StepOutcome{*item.session->last_reply});  // the stored reply, unchanged
      continue;
    }
    if (absl::Status s = Plan(item); !s.ok()) {
      reply(i, Failed(std::move(s)));
      continue;
    }
    ready.push_back(std::move(item));
  }
  return ready;
}

std::vector<openvla::StepInput> Episodes::BuildInputs(std::vector<Ready>& ready) {
  std::vector<openvla::StepInput> inputs(ready.size());
  for (size_t i = 0; i < ready.size(); ++i) {
    Ready& item = ready[i];
    inputs[i].session = item.session->engine.get();
    inputs[i].rgb224 = &item.request->frame;
    inputs[i].plan = item.plan.reuse.empty() ? nullptr : &item.plan.reuse;
    inputs[i].capture = &item.plan.capture;
    if (item.plan.in_step) {
      item.pruning = MakeInStepPruning(item.plan);  // points into item.plan: `ready` stays put
      inputs[i].pruning = &item.pruning;
    }
  }
  return inputs;
}

void Episodes::Step(std::span<StepRequest> requests, const ReplyFn& reply) {
  std::vector<Ready> ready = ResolveAll(requests, Clock::now(), reply);
  if (ready.empty()) return;
  const std::vector<openvla::StepInput> inputs = BuildInputs(ready);
  std::vector<openvla::StepResult> results(ready.size());
  if (absl::Status s = pipeline_->Step(inputs, results); !s.ok()) {
    for (Ready& item : ready) {
      MarkStepFailed(item.session->reuse);  // the KV cache may be partly overwritten
      reply(item.index, Failed(s));
    }
    return;
  }
  const Clock::time_point end = Clock::now();
  for (size_t i = 0; i < ready.size(); ++i) Reply(ready[i], results[i], end, reply);
}

}  // namespace vla::episode
