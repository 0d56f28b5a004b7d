// The ids of sessions that are gone, so that a late call on one can say why instead of
// "unknown session": expired (its TTL ran out) or ended (EndEpisode, or its stream closed).
// Bounded: the most recent `capacity` ids are kept, the oldest forgotten first, so a flood of
// short sessions costs at most capacity * (id + owner) bytes. Not thread-safe: its episode table
// (episodes.h) owns it.
#pragma once

#include <cstddef>
#include <list>
#include <string>
#include <unordered_map>

namespace vla::episode {

class SessionHistory {
 public:
  enum class Fate { kExpired, kEnded };
  struct Entry {
    Fate fate;
    std::string owner;  // the identity that started the session (EpisodeConfig::owner)
  };

  explicit SessionHistory(size_t capacity) : capacity_(capacity) {}

  // Records that `id` is gone; an id recorded before moves to the newest place.
  void Remember(const std::string& id, Fate fate, std::string owner);
  // The entry of `id`, or nullptr when it was never recorded or has been forgotten. The pointer
  // is valid until the next Remember or Forget.
  const Entry* Find(const std::string& id) const;
  // Drops `id` (a session started again under the same client-chosen id).
  void Forget(const std::string& id);
  size_t size() const { return entries_.size(); }

 private:
  size_t capacity_;
  std::list<std::string> order_;  // oldest first
  struct Slot {
    Entry entry;
    std::list<std::string>::iterator at;
  };
  std::unordered_map<std::string, Slot> entries_;
};

}  // namespace vla::episode
