// The episodes of REST /act requests that carry a "session_id": one ClientEpisode per (caller,
// session_id), so that a deploy.py-style client that adds a session_id gets that episode's
// next step (KV reuse on) without any other change. An episode idle for the session TTL is
// forgotten (its session has expired in the worker too); the next request with its id starts
// a new one. Thread-safe.
#pragma once

#include <chrono>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "server/engine_worker.h"
#include "server/http/client_episode.h"

namespace vla::server::http {

class ActSessions {
 public:
  // At most `max_episodes` episodes are kept (RESOURCE_EXHAUSTED past that).
  ActSessions(EngineWorker* worker, std::chrono::seconds ttl, size_t max_episodes);

  // Runs `frame` as the next step of `owner`'s episode `session_id` (ClientEpisode::Step: a
  // new prompt or unnorm key starts a new episode under the same id). ABORTED while that
  // episode has a step in flight: its requests must come one at a time.
  void Step(const std::string& owner, const std::string& session_id, const std::string& prompt,
            const std::string& unnorm_key, EngineFrame frame,
            EngineWorker::Callback<StepReply> done);

  size_t size();

 private:
  struct Entry {
    std::unique_ptr<ClientEpisode> episode;
    bool busy = false;
    EngineWorker::Clock::time_point last_used;
  };
  // Drops the idle entries older than the TTL; called with mu_ held.
  void Sweep(EngineWorker::Clock::time_point now);

  EngineWorker* worker_;
  std::chrono::seconds ttl_;
  size_t max_episodes_;
  std::mutex mu_;
  std::map<std::string, Entry> entries_;  // key: owner '\n' session_id
};

}  // namespace vla::server::http
