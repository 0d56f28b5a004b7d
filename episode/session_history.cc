#include "episode/session_history.h"

namespace vla::episode {

void SessionHistory::Remember(const std::string& id, Fate fate, std::string owner) {
  if (capacity_ == 0) return;
  Forget(id);
  while (entries_.size() >= capacity_) {
    entries_.erase(order_.front());
    order_.pop_front();
  }
  order_.push_back(id);
  entries_.emplace(id, Slot{Entry{fate, std::move(owner)}, std::prev(order_.end())});
}

const SessionHistory::Entry* SessionHistory::Find(const std::string& id) const {
  auto it = entries_.find(id);
  return it == entries_.end() ? nullptr : &it->second.entry;
}

void SessionHistory::Forget(const std::string& id) {
  auto it = entries_.find(id);
  if (it == entries_.end()) return;
  order_.erase(it->second.at);
  entries_.erase(it);
}

}  // namespace vla::episode
