// ReplyDispatcher (server/reply_dispatcher.h): callbacks run once each, in the order posted, on
// one thread other than the poster's; Drain runs everything posted before it; later posts (and
// every post of an unthreaded dispatcher) run inline.
#include "server/reply_dispatcher.h"

#include <gtest/gtest.h>

#include <atomic>
#include <mutex>
#include <thread>
#include <vector>

namespace vla::server {
namespace {

TEST(ReplyDispatcherTest, RunsInOrderOnItsOwnThread) {
  ReplyDispatcher d;
  std::mutex mu;
  std::vector<int> order;
  std::vector<std::thread::id> threads;
  for (int i = 0; i < 100; ++i) {
    d.Post([&, i] {
      std::lock_guard<std::mutex> lock(mu);
      order.push_back(i);
      threads.push_back(std::this_thread::get_id());
    });
  }
  d.Drain();
  ASSERT_EQ(order.size(), 100u);
  for (int i = 0; i < 100; ++i) EXPECT_EQ(order[i], i);
  for (const std::thread::id& t : threads) {
    EXPECT_EQ(t, threads[0]);
    EXPECT_NE(t, std::this_thread::get_id());
  }
}

TEST(ReplyDispatcherTest, PostsAfterDrainRunInline) {
  ReplyDispatcher d;
  d.Drain();
  std::thread::id ran_on;
  d.Post([&] { ran_on = std::this_thread::get_id(); });
  EXPECT_EQ(ran_on, std::this_thread::get_id());
  d.Drain();  // again: nothing to do
}

TEST(ReplyDispatcherTest, UnthreadedRunsInline) {
  ReplyDispatcher d(/*threaded=*/false);
  int n = 0;
  d.Post([&] { ++n; });
  EXPECT_EQ(n, 1);
}

TEST(ReplyDispatcherTest, ConcurrentPostersAndDrainLoseNothing) {
  std::atomic<int> ran{0};
  {
    ReplyDispatcher d;
    std::vector<std::thread> posters;
    for (int t = 0; t < 4; ++t) {
      posters.emplace_back([&] {
        for (int i = 0; i < 500; ++i) d.Post([&] { ran.fetch_add(1); });
      });
    }
    std::thread drainer([&] { d.Drain(); });  // races with the posters: later posts run inline
    for (std::thread& p : posters) p.join();
    drainer.join();
    d.Drain();
  }
  EXPECT_EQ(ran.load(), 2000);
}

}  // namespace
}  // namespace vla::server
