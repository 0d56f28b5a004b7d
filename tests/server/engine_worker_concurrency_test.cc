// The engine worker under concurrent callers, in process (no gRPC): client threads run their own
// sessions at the same time (their Steps batched together), a late Step on an ended session is
// told so, and Stop() while calls are still arriving answers every one of them exactly once.
// Small on purpose: it is the threaded test the ThreadSanitizer run (tests/sanitize/run.sh tsan)
// relies on for the worker's queue, batching and callbacks.
#include <gtest/gtest.h>

#include <atomic>
#include <future>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "server/engine_worker.h"

namespace vla::server {
namespace {

// A 224x224 frame whose bright square moves with `step` (so reuse has something to decide).
openvla::RgbImage Frame(int step) {
  openvla::RgbImage im{224, 224, std::vector<uint8_t>(224 * 224 * 3, 90)};
  for (int y = 80; y < 120; ++y) {
    for (int x = 40 + 4 * step; x < 80 + 4 * step && x < 224; ++x) {
      for (int c = 0; c < 3; ++c) im.pixels[(y * 224 + x) * 3 + c] = 230;
    }
  }
  return im;
}

// Blocks until the worker's callback delivers a T.
template <typename T>
absl::StatusOr<T> Call(const std::function<void(EngineWorker::Callback<T>)>& submit) {
  std::promise<absl::StatusOr<T>> promise;
  std::future<absl::StatusOr<T>> future = promise.get_future();
  submit([&promise](absl::StatusOr<T> r) { promise.set_value(std::move(r)); });
  return future.get();
}

class EngineWorkerConcurrencyTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto pipeline = openvla::Pipeline::Create(
        openvla::PipelineOptions{.model_dir = VLA_DEFAULT_MODEL_DIR, .kv_budget_bytes = 1LL << 30},
        MakeCpuBackend());
    ASSERT_TRUE(pipeline.ok()) << pipeline.status() << " (build the vla_tiny_model target)";
    worker_ = std::make_unique<EngineWorker>(WorkerOptions{.max_batch = 4}, std::move(*pipeline),
                                             nullptr);
    worker_->Start();
  }

  // One whole episode on the calling thread; "" when every call did what it should.
  std::string Episode(int client, int steps) {
    EpisodeConfig c;
    c.instruction = "pick up the black bowl";
    c.unnorm_key = "bridge_orig";
    c.session_id = std::string(31, 'a') + static_cast<char>('0' + client);
    c.policy = selection::PolicyKind::kInfoEntropy;
    auto started = Call<StartReply>([&](auto done) { worker_->SubmitStart(c, std::move(done)); });
    if (!started.ok()) return absl::StrCat("start: ", started.status().ToString());
    for (int t = 0; t < steps; ++t) {
      auto r = Call<StepReply>([&](auto done) {
        worker_->SubmitStep(c.session_id, t, Frame(t + client), 0.0, EngineWorker::Clock::now(),
                            std::move(done));
      });
      if (!r.ok()) return absl::StrCat("step ", t, ": ", r.status().ToString());
      if (r->session_id != c.session_id || r->timestep != t) return "a reply of another step";
    }
    auto ended = Call<EndReply>([&](auto done) { worker_->SubmitEnd(c.session_id, std::move(done)); });
    if (!ended.ok() || ended->steps != steps) return "end: " + ended.status().ToString();
    auto late = Call<StepReply>([&](auto done) {
      worker_->SubmitStep(c.session_id, steps, Frame(0), 0.0, EngineWorker::Clock::now(),
                          std::move(done));
    });
    if (late.status().code() != absl::StatusCode::kFailedPrecondition) {
      return "a Step after EndEpisode: " + late.status().ToString();
    }
    return "";
  }

  std::unique_ptr<EngineWorker> worker_;
};

TEST_F(EngineWorkerConcurrencyTest, ClientsOnTheirOwnThreadsEachGetTheirOwnEpisode) {
  constexpr int kClients = 4;
  std::vector<std::string> errors(kClients);
  std::vector<std::thread> threads;
  for (int i = 0; i < kClients; ++i) {
    threads.emplace_back([this, i, &errors] { errors[i] = Episode(i, 2); });
  }
  for (std::thread& t : threads) t.join();
  for (int i = 0; i < kClients; ++i) EXPECT_EQ(errors[i], "") << "client " << i;
}

TEST_F(EngineWorkerConcurrencyTest, StopWhileCallsArriveAnswersEveryCallOnce) {
  constexpr int kCallers = 3, kCallsEach = 20;
  std::atomic<int> answered{0}, unavailable{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < kCallers; ++i) {
    threads.emplace_back([&, i] {
      for (int k = 0; k < kCallsEach; ++k) {
        worker_->SubmitEnd(absl::StrCat("unknown-", i, "-", k), [&](absl::StatusOr<EndReply> r) {
          if (r.status().code() == absl::StatusCode::kUnavailable) ++unavailable;
          ++answered;
        });
      }
    });
  }
  worker_->Stop();  // races the callers: a call is either run or refused, never dropped
  for (std::thread& t : threads) t.join();
  EXPECT_EQ(answered.load(), kCallers * kCallsEach);
  const int refused = unavailable.load();
  auto after = Call<EndReply>([&](auto done) { worker_->SubmitEnd("late", std::move(done)); });
  EXPECT_EQ(after.status().code(), absl::StatusCode::kUnavailable) << after.status();
  worker_.reset();
  EXPECT_EQ(answered.load(), kCallers * kCallsEach) << "no call answered twice";
  EXPECT_EQ(unavailable.load(), refused);
}

}  // namespace
}  // namespace vla::server
