// ClientEpisode and ActSessions (server/http) over a real EngineWorker on the embedded tiny
// model: the bookkeeping that turns frames without timesteps into sessions and steps.
#include "server/http/client_episode.h"

#include <gtest/gtest.h>

#include <future>
#include <thread>

#include "absl/strings/match.h"
#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "server/http/act_sessions.h"
#include "tests/common/synthetic_rgb_frame.h"

namespace vla::server::http {
namespace {

constexpr char kPrompt[] = "pick up the black bowl and place it on the plate";
constexpr char kKey[] = "bridge_orig";

class ClientEpisodeTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto pipeline = openvla::Pipeline::Create(
        {.model_dir = VLA_DEFAULT_MODEL_DIR, .kv_budget_bytes = 1LL << 30}, MakeCpuBackend());
    ASSERT_TRUE(pipeline.ok()) << pipeline.status() << " (build the vla_tiny_model target)";
    worker_ = std::make_unique<EngineWorker>(WorkerOptions{}, std::move(*pipeline), nullptr);
    worker_->Start();
  }
  void TearDown() override { worker_->Stop(); }

  static EngineFrame Frame(int t) {
    absl::StatusOr<EngineFrame> f =
        ToEngineFrame(test::SyntheticRgbFrame(t, 160), EngineWorker::Clock::now());
    EXPECT_TRUE(f.ok()) << f.status();
    return *std::move(f);
  }
  // One step, waited for.
  absl::StatusOr<StepReply> Step(ClientEpisode& e, int t, const std::string& prompt = kPrompt,
                                 const std::string& key = kKey) {
    std::promise<absl::StatusOr<StepReply>> p;
    e.Step(prompt, key, Frame(t), [&p](absl::StatusOr<StepReply> r) { p.set_value(r); });
    return p.get_future().get();
  }
  absl::StatusOr<StepReply> RawStep(const std::string& id, int t, const std::string& owner) {
    std::promise<absl::StatusOr<StepReply>> p;
    worker_->SubmitStep(
        id, t, Frame(t).rgb224, 0, EngineWorker::Clock::now(),
        [&p](absl::StatusOr<StepReply> r) { p.set_value(r); }, owner);
    return p.get_future().get();
  }

  std::unique_ptr<EngineWorker> worker_;
};

TEST_F(ClientEpisodeTest, StepsRunInOneSessionUntilThePromptChanges) {
  ClientEpisode episode(worker_.get(), "token:robot-a");
  std::vector<StepReply> replies;
  for (int t = 0; t < 4; ++t) {
    absl::StatusOr<StepReply> r = Step(episode, t);
    ASSERT_TRUE(r.ok()) << r.status();
    replies.push_back(*r);
  }
  for (int t = 0; t < 4; ++t) {
    EXPECT_EQ(replies[t].timestep, t);
    EXPECT_EQ(replies[t].session_id, replies[0].session_id);
  }
  EXPECT_TRUE(IsValidSessionId(replies[0].session_id));
  EXPECT_EQ(replies[0].reused, 0);
  EXPECT_GT(replies[1].reused + replies[2].reused + replies[3].reused, 0);  // the default policy
  absl::StatusOr<StepReply> other = Step(episode, 4, "open the drawer");
  ASSERT_TRUE(other.ok()) << other.status();
  EXPECT_EQ(other->timestep, 0);
  EXPECT_NE(other->session_id, replies[0].session_id);
  // The first session has ended, for its owner; another identity cannot reach the new one.
  absl::StatusOr<StepReply> ended = RawStep(replies[0].session_id, 4, "token:robot-a");
  EXPECT_EQ(ended.status().code(), absl::StatusCode::kFailedPrecondition) << ended.status();
  absl::StatusOr<StepReply> foreign = RawStep(other->session_id, 1, "token:robot-b");
  EXPECT_EQ(foreign.status().code(), absl::StatusCode::kNotFound) << foreign.status();
  EXPECT_EQ(episode.End(), other->session_id);
  EXPECT_EQ(episode.End(), "");
}

TEST_F(ClientEpisodeTest, AFailedStartIsReportedAndTheNextStepStartsAnew) {
  ClientEpisode episode(worker_.get(), "anonymous");
  absl::StatusOr<StepReply> bad = Step(episode, 0, kPrompt, "no_such_dataset");
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(bad.status().message(), "no_such_dataset")) << bad.status();
  absl::StatusOr<StepReply> good = Step(episode, 0);
  ASSERT_TRUE(good.ok()) << good.status();
  EXPECT_EQ(good->timestep, 0);
}

TEST_F(ClientEpisodeTest, ActSessionsKeepOneEpisodePerCallerAndId) {
  ActSessions sessions(worker_.get(), std::chrono::seconds(600), 2);
  const auto step = [&](const std::string& owner, const std::string& id, int t) {
    std::promise<absl::StatusOr<StepReply>> p;
    sessions.Step(owner, id, kPrompt, kKey, Frame(t),
                  [&p](absl::StatusOr<StepReply> r) { p.set_value(r); });
    return p.get_future().get();
  };
  absl::StatusOr<StepReply> a0 = step("alice", "ep", 0), a1 = step("alice", "ep", 1);
  absl::StatusOr<StepReply> b0 = step("bob", "ep", 0);
  ASSERT_TRUE(a0.ok() && a1.ok() && b0.ok()) << a0.status() << a1.status() << b0.status();
  EXPECT_EQ(a1->timestep, 1);
  EXPECT_EQ(a1->session_id, a0->session_id);
  EXPECT_EQ(b0->timestep, 0);  // bob's "ep" is not alice's
  EXPECT_NE(b0->session_id, a0->session_id);
  absl::StatusOr<StepReply> full = step("carol", "ep", 0);
  EXPECT_EQ(full.status().code(), absl::StatusCode::kResourceExhausted) << full.status();
  // A second request of one episode while its first is in flight is refused.
  std::promise<absl::StatusOr<StepReply>> first, second;
  sessions.Step("alice", "ep", kPrompt, kKey, Frame(2),
                [&first](absl::StatusOr<StepReply> r) { first.set_value(r); });
  sessions.Step("alice", "ep", kPrompt, kKey, Frame(3),
                [&second](absl::StatusOr<StepReply> r) { second.set_value(r); });
  absl::StatusOr<StepReply> refused = second.get_future().get();
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kAborted) << refused.status();
  absl::StatusOr<StepReply> ran = first.get_future().get();
  ASSERT_TRUE(ran.ok()) << ran.status();
  EXPECT_EQ(ran->timestep, 2);
}

TEST_F(ClientEpisodeTest, AnIdleActEpisodeIsForgottenAfterTheTtl) {
  ActSessions sessions(worker_.get(), std::chrono::seconds(0), 8);
  const auto step = [&](int t) {
    std::promise<absl::StatusOr<StepReply>> p;
    sessions.Step("alice", "ep", kPrompt, kKey, Frame(t),
                  [&p](absl::StatusOr<StepReply> r) { p.set_value(r); });
    return p.get_future().get();
  };
  absl::StatusOr<StepReply> first = step(0);
  ASSERT_TRUE(first.ok()) << first.status();
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  absl::StatusOr<StepReply> again = step(1);
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_EQ(again->timestep, 0);
  EXPECT_NE(again->session_id, first->session_id);
  EXPECT_EQ(sessions.size(), 1u);
}

}  // namespace
}  // namespace vla::server::http
