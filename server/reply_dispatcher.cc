#include "server/reply_dispatcher.h"

#include <utility>

namespace vla::server {

ReplyDispatcher::ReplyDispatcher(bool threaded) {
  if (threaded) {
    thread_ = std::thread([this] { Run(); });
  } else {
    draining_ = true;
  }
}

ReplyDispatcher::~ReplyDispatcher() { Drain(); }

void ReplyDispatcher::Post(std::function<void()> fn) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!draining_) {
      queue_.push_back(std::move(fn));
      cv_.notify_one();
      return;
    }
  }
  fn();
}

void ReplyDispatcher::Drain() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    draining_ = true;
  }
  cv_.notify_all();
  std::lock_guard<std::mutex> lock(join_mu_);
  if (thread_.joinable() && thread_.get_id() != std::this_thread::get_id()) thread_.join();
}

void ReplyDispatcher::Run() {
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    cv_.wait(lock, [this] { return draining_ || !queue_.empty(); });
    if (queue_.empty()) return;  // draining, and everything posted has run
    std::function<void()> fn = std::move(queue_.front());
    queue_.pop_front();
    lock.unlock();
    fn();
    lock.lock();
  }
}

}  // namespace vla::server
