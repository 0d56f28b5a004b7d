// The episode table on its own (no worker, no thread, no gRPC): Start / Step / End / Expire, the
// order in which a batch is answered, retries, ownership, Predict and the summary.
#include "episode/episodes.h"

#include <gtest/gtest.h>

#include <memory>
#include <string>
#include <vector>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "tests/common/synthetic_rgb_frame.h"
#include "tests/common/tiny_pipeline.h"

namespace vla::episode {
namespace {

using selection::PolicyKind;
using test::SyntheticRgbFrame;

constexpr char kInstruction[] = "pick up the black bowl and place it on the plate";
const std::string kA = "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa";
const std::string kB = "bbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbb";

class EpisodesTest : public test::TinyPipelineTest {
 protected:
  void SetUp() override {
    TinyPipelineTest::SetUp();
    EpisodeOptions options;
    options.max_sessions = 3;
    episodes_ = std::make_unique<Episodes>(options, pipe_);
  }

  static EpisodeConfig Config(const std::string& id, const std::string& owner = "") {
    EpisodeConfig c;
    c.instruction = kInstruction;
    c.unnorm_key = "bridge_orig";
    c.session_id = id;
    c.owner = owner;
    c.policy = PolicyKind::kInfoEntropy;
    return c;
  }
  static StepRequest Request(const std::string& id, int t, const std::string& owner = "") {
    StepRequest r;
    r.session_id = id;
    r.owner = owner;
    r.timestep = t;
    r.frame = SyntheticRgbFrame(t);
    r.received = Clock::now();
    return r;
  }

  // Runs `requests` as one batch; the outcomes in the order they were answered, with indices.
  std::vector<std::pair<size_t, StepOutcome>> Run(std::vector<StepRequest> requests) {
    std::vector<std::pair<size_t, StepOutcome>> answered;
    episodes_->Step(requests, [&](size_t i, StepOutcome outcome) {
      answered.emplace_back(i, std::move(outcome));
    });
    EXPECT_EQ(answered.size(), requests.size());
    return answered;
  }
  absl::StatusOr<StepReply> StepOne(const std::string& id, int t, const std::string& owner = "") {
    std::vector<StepRequest> batch;
    batch.push_back(Request(id, t, owner));
    return Run(std::move(batch)).at(0).second.reply;
  }

  std::unique_ptr<Episodes> episodes_;
};

TEST_F(EpisodesTest, StartValidatesAndAnswersWithTheSessionsShape) {
  absl::StatusOr<StartReply> r = episodes_->Start(Config(kA));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->session_id, kA);
  EXPECT_EQ(r->text_tokens, r->prompt_length - 1 - openvla::kNumVisualTokens);
  EXPECT_EQ(r->unnorm_key, "bridge_orig");
  EXPECT_EQ(r->ttl_seconds, 600);
  EXPECT_EQ(episodes_->Start(Config(kA)).status().code(), absl::StatusCode::kAlreadyExists);
  EXPECT_EQ(episodes_->Start(Config("not-hex")).status().code(),
            absl::StatusCode::kInvalidArgument);
  EpisodeConfig bad = Config("");
  bad.params.k1 = 300;
  EXPECT_EQ(episodes_->Start(bad).status().message(),
            "reuse params: policy param k1 = 300 is outside [0, 256]");
  bad = Config("");
  bad.max_reuse_age = -1;
  EXPECT_EQ(episodes_->Start(bad).status().code(), absl::StatusCode::kInvalidArgument);
  absl::StatusOr<StartReply> fresh = episodes_->Start(Config(""));
  ASSERT_TRUE(fresh.ok());
  EXPECT_TRUE(IsValidSessionId(fresh->session_id));
  ASSERT_TRUE(episodes_->Start(Config(kB)).ok());
  EXPECT_EQ(episodes_->size(), 3u);
  EXPECT_EQ(episodes_->Start(Config("")).status().code(), absl::StatusCode::kResourceExhausted);
}

TEST_F(EpisodesTest, ABatchAnswersErrorsAndRetriesFirstThenTheStepsInOrder) {
  ASSERT_TRUE(episodes_->Start(Config(kA)).ok());
  ASSERT_TRUE(episodes_->Start(Config(kB)).ok());
  ASSERT_TRUE(StepOne(kA, 0).ok());
  std::vector<StepRequest> batch;
  batch.push_back(Request(kB, 0));                  // runs
  batch.push_back(Request("f" + kA.substr(1), 0));  // unknown
  batch.push_back(Request(kA, 0));                  // a retry of t = 0
  auto answered = Run(std::move(batch));
  ASSERT_EQ(answered.size(), 3u);
  EXPECT_EQ(answered[0].first, 1u);
  EXPECT_EQ(answered[0].second.reply.status().code(), absl::StatusCode::kNotFound);
  EXPECT_FALSE(answered[0].second.ran);
  EXPECT_EQ(answered[1].first, 2u);
  ASSERT_TRUE(answered[1].second.reply.ok());
  EXPECT_FALSE(answered[1].second.ran);  // the stored reply
  EXPECT_EQ(answered[1].second.reply->timestep, 0);
  EXPECT_EQ(answered[2].first, 0u);
  ASSERT_TRUE(answered[2].second.reply.ok()) << answered[2].second.reply.status();
  EXPECT_TRUE(answered[2].second.ran);
  EXPECT_EQ(answered[2].second.policy, PolicyKind::kInfoEntropy);
  EXPECT_EQ(answered[2].second.reply->session_id, kB);
  EXPECT_EQ(answered[2].second.reply->durations_ms.count("total"), 1u);
}

TEST_F(EpisodesTest, TimestepsOwnersAndTheEndOfASession) {
  ASSERT_TRUE(episodes_->Start(Config(kA, "alice")).ok());
  EXPECT_EQ(StepOne(kA, 0, "bob").status().message(), "unknown session " + kA);
  EXPECT_EQ(StepOne(kA, 1, "alice").status().code(), absl::StatusCode::kFailedPrecondition);
  for (int t = 0; t < 3; ++t) ASSERT_TRUE(StepOne(kA, t, "alice").ok());
  EXPECT_EQ(episodes_->End(kA, "bob").status().code(), absl::StatusCode::kNotFound);
  absl::StatusOr<EndReply> end = episodes_->End(kA, "alice");
  ASSERT_TRUE(end.ok()) << end.status();
  EXPECT_EQ(end->steps, 3);
  EXPECT_GT(end->mean_reuse_ratio, 0);  // steps 1 and 2 reuse
  EXPECT_GT(end->total_full_prefill_flops, end->total_prefill_flops);
  EXPECT_EQ(episodes_->size(), 0u);
  EXPECT_EQ(StepOne(kA, 3, "alice").status().message(), "session " + kA + " has ended");
  EXPECT_EQ(StepOne(kA, 3, "bob").status().message(), "unknown session " + kA);
}

TEST_F(EpisodesTest, ExpireEndsIdleSessionsAndRemembersThem) {
  ASSERT_TRUE(episodes_->Start(Config(kA)).ok());
  ASSERT_TRUE(episodes_->Start(Config(kB)).ok());
  EXPECT_EQ(episodes_->Expire(Clock::now()), 0);
  EXPECT_EQ(episodes_->Expire(Clock::now() + std::chrono::seconds(601)), 2);
  EXPECT_EQ(episodes_->size(), 0u);
  absl::StatusOr<StepReply> r = StepOne(kA, 0);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kNotFound);
  EXPECT_NE(std::string(r.status().message()).find("expired"), std::string::npos);
}

TEST_F(EpisodesTest, PredictRunsOnASessionOfItsOwn) {
  StepRequest predict;
  predict.predict = true;
  predict.instruction = kInstruction;
  predict.unnorm_key = "bridge_orig";
  predict.frame = SyntheticRgbFrame(0);
  predict.received = Clock::now();
  StepRequest bad = predict;
  bad.unnorm_key = "nope";
  std::vector<StepRequest> batch;
  batch.push_back(std::move(predict));
  batch.push_back(std::move(bad));
  auto answered = Run(std::move(batch));
  EXPECT_EQ(answered[0].first, 1u);
  EXPECT_EQ(answered[0].second.reply.status().code(), absl::StatusCode::kInvalidArgument);
  ASSERT_TRUE(answered[1].second.reply.ok()) << answered[1].second.reply.status();
  EXPECT_EQ(answered[1].second.policy, PolicyKind::kNone);
  EXPECT_EQ(answered[1].second.reply->reused, 0);
  EXPECT_EQ(answered[1].second.reply->session_id, "");
  EXPECT_EQ(episodes_->size(), 0u);
}

}  // namespace
}  // namespace vla::episode
