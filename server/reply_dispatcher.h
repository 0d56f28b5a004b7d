// Runs the engine's completion callbacks on a thread of their own, in the order they are
// posted, so the engine thread never waits on a reply being sent: gRPC sends a unary reply
// inline in ServerUnaryReactor::Finish (≈ 0.3 ms each on the 2-core dev machine, BENCHMARKS.md),
// which at a batch of 32 Steps would hold the engine — and so the GPU — for ≈ 10 ms per step.
// Thread-safe. After Drain (or with `threaded` false) Post runs the callback on the caller's
// thread.
#pragma once

#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <thread>

namespace vla::server {

class ReplyDispatcher {
 public:
  explicit ReplyDispatcher(bool threaded = true);
  ~ReplyDispatcher();  // Drain()
  ReplyDispatcher(const ReplyDispatcher&) = delete;
  ReplyDispatcher& operator=(const ReplyDispatcher&) = delete;

  void Post(std::function<void()> fn);
  // Runs everything posted so far, then joins the thread; later Posts run inline.
  void Drain();

 private:
  void Run();

  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> queue_;
  bool draining_ = false;
  std::mutex join_mu_;  // Drain may be called from several threads
  std::thread thread_;
};

}  // namespace vla::server
