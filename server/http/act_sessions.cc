#include "server/http/act_sessions.h"

#include "absl/strings/str_cat.h"

namespace vla::server::http {

ActSessions::ActSessions(EngineWorker* worker, std::chrono::seconds ttl, size_t max_episodes)
    : worker_(worker), ttl_(ttl), max_episodes_(max_episodes) {}

size_t ActSessions::size() {
  std::lock_guard<std::mutex> lock(mu_);
  return entries_.size();
}

void ActSessions::Sweep(EngineWorker::Clock::time_point now) {
  for (auto it = entries_.begin(); it != entries_.end();) {
    const bool stale = !it->second.busy && now - it->second.last_used > ttl_;
    it = stale ? entries_.erase(it) : std::next(it);
  }
}

void ActSessions::Step(const std::string& owner, const std::string& session_id,
                       const std::string& prompt, const std::string& unnorm_key, EngineFrame frame,
                       EngineWorker::Callback<StepReply> done) {
  const std::string key = absl::StrCat(owner, "\n", session_id);
  ClientEpisode* episode = nullptr;
  absl::Status refused;
  {
    std::lock_guard<std::mutex> lock(mu_);
    const auto now = EngineWorker::Clock::now();
    Sweep(now);
    auto it = entries_.find(key);
    if (it == entries_.end() && entries_.size() >= max_episodes_) {
      refused = absl::ResourceExhaustedError(absl::StrCat(
          "session_id: the server holds its limit of ", max_episodes_, " /act episodes"));
    } else if (it != entries_.end() && it->second.busy) {
      refused = absl::AbortedError(
          absl::StrCat("session_id: \"", session_id,
                       "\" has a request in flight (send its steps one at a time)"));
    } else {
      if (it == entries_.end()) {
        Entry entry;
        entry.episode = std::make_unique<ClientEpisode>(worker_, owner);
        it = entries_.emplace(key, std::move(entry)).first;
      }
      it->second.busy = true;
      it->second.last_used = now;
      episode = it->second.episode.get();
    }
  }
  if (episode == nullptr) return done(refused);
  // The entry stays while busy (Sweep skips it), so `episode` outlives the step.
  episode->Step(prompt, unnorm_key, std::move(frame),
                [this, key, done = std::move(done)](absl::StatusOr<StepReply> r) {
                  {
                    std::lock_guard<std::mutex> lock(mu_);
                    auto it = entries_.find(key);
                    if (it != entries_.end()) {
                      it->second.busy = false;
                      it->second.last_used = EngineWorker::Clock::now();
                    }
                  }
                  done(std::move(r));
                });
}

}  // namespace vla::server::http
