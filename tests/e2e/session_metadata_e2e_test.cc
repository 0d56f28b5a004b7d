// The session routing metadata (x-vla-session-id, proto/vla/v1/policy.proto): the client's
// session ids, and the real vla-server refusing a unary session call whose metadata names
// another session than its request (INVALID_ARGUMENT naming both), while matching or absent
// metadata is served. Routing through nginx itself: nginx_affinity_e2e_test.cc.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <filesystem>
#include <memory>
#include <set>
#include <string>

#include "absl/strings/match.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla {
namespace {

using clients::kSessionIdMetadataKey;

TEST(NewSessionIdTest, Is32LowercaseHexAndFresh) {
  std::set<std::string> seen;
  for (int i = 0; i < 1000; ++i) {
    const std::string id = clients::NewSessionId();
    ASSERT_EQ(id.size(), 32u) << id;
    for (char c : id) ASSERT_TRUE((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f')) << id;
    seen.insert(id);
  }
  EXPECT_EQ(seen.size(), 1000u);
}

// One server for the suite (its start is most of the cost).
class SessionMetadataE2eTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    tmp_ = new std::string(testing::MakeTempDir("vla_session_md"));
    server_ = new testing::TestServer(*tmp_, std::vector<std::string>{"--device=cpu"});
    server_->WaitReady();
  }
  static void TearDownTestSuite() {
    server_->StopAndExpectCleanExit();
    delete server_;
    server_ = nullptr;
    std::error_code ec;  // The logs were printed by any failing test.
    if (!tmp_->empty()) std::filesystem::remove_all(*tmp_, ec);
    delete tmp_;
  }
  void SetUp() override {
    ASSERT_FALSE(server_->grpc_address().empty()) << "the server did not start" << server_->Log();
    stub_ = vla::v1::PolicyService::NewStub(
        grpc::CreateChannel(server_->grpc_address(), grpc::InsecureChannelCredentials()));
    vla::v1::GetModelInfoResponse info;
    const grpc::Status s = stub_->GetModelInfo(Context("").get(), {}, &info);
    ASSERT_TRUE(s.ok()) << s.error_message() << server_->Log();
    start_.set_instruction("pick up the red block");
    start_.set_unnorm_key(info.default_unnorm_key().empty() ? info.unnorm_keys(0)
                                                            : info.default_unnorm_key());
  }
  void TearDown() override {
    if (HasFailure()) std::cerr << server_->Log() << "\n";
  }

  // A context with a deadline and, unless `metadata` is empty, the routing metadata.
  static std::unique_ptr<grpc::ClientContext> Context(const std::string& metadata) {
    auto ctx = std::make_unique<grpc::ClientContext>();
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    if (!metadata.empty()) ctx->AddMetadata(kSessionIdMetadataKey, metadata);
    return ctx;
  }

  static void ExpectMismatch(const grpc::Status& s) {
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
    EXPECT_TRUE(absl::StrContains(s.error_message(), "session_id")) << s.error_message();
    EXPECT_TRUE(absl::StrContains(s.error_message(), kSessionIdMetadataKey)) << s.error_message();
  }

  vla::v1::StepRequest Step(const std::string& session, uint32_t t) const {
    vla::v1::StepRequest req;
    req.set_session_id(session);
    req.set_timestep(t);
    req.mutable_image()->set_encoded(clients::EncodePng(clients::SyntheticFrame(0)));
    return req;
  }

  static std::string* tmp_;
  static testing::TestServer* server_;
  std::unique_ptr<vla::v1::PolicyService::Stub> stub_;
  vla::v1::StartEpisodeRequest start_;
};

std::string* SessionMetadataE2eTest::tmp_ = nullptr;
testing::TestServer* SessionMetadataE2eTest::server_ = nullptr;

TEST_F(SessionMetadataE2eTest, MetadataNamingAnotherSessionIsRefusedAndChangesNothing) {
  const std::string id = clients::NewSessionId();
  const std::string other = clients::NewSessionId();
  vla::v1::StartEpisodeResponse started;
  vla::v1::StepResponse step;
  vla::v1::EndEpisodeResponse ended;

  // StartEpisode: metadata that differs from the requested id, or metadata with no id at all
  // (the server would choose one that the proxy did not route by).
  vla::v1::StartEpisodeRequest start = start_;
  start.set_session_id(id);
  ExpectMismatch(stub_->StartEpisode(Context(other).get(), start, &started));
  ExpectMismatch(stub_->StartEpisode(Context(other).get(), start_, &started));
  // Matching metadata starts the session under that id.
  ASSERT_TRUE(stub_->StartEpisode(Context(id).get(), start, &started).ok());
  EXPECT_EQ(started.session_id(), id);

  // Step and EndEpisode with another session's id as metadata are refused before anything runs.
  ExpectMismatch(stub_->Step(Context(other).get(), Step(id, 0), &step));
  vla::v1::EndEpisodeRequest end;
  end.set_session_id(id);
  ExpectMismatch(stub_->EndEpisode(Context(other).get(), end, &ended));

  // The session is untouched: timestep 0 is still next; absent metadata is fine too.
  const grpc::Status s0 = stub_->Step(Context(id).get(), Step(id, 0), &step);
  ASSERT_TRUE(s0.ok()) << s0.error_message();
  EXPECT_EQ(step.timestep(), 0u);
  ASSERT_TRUE(stub_->Step(Context("").get(), Step(id, 1), &step).ok());
  ASSERT_TRUE(stub_->EndEpisode(Context(id).get(), end, &ended).ok());
  EXPECT_EQ(ended.steps(), 2u);
}

// PolicyClient chooses the id of a session it starts with none, and its own calls all pass the
// server's check (each sends the metadata of its session).
TEST_F(SessionMetadataE2eTest, PolicyClientSessionsPassTheCheck) {
  absl::StatusOr<std::unique_ptr<clients::PolicyClient>> client =
      clients::PolicyClient::Connect(server_->grpc_address());
  ASSERT_TRUE(client.ok()) << client.status();
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = (*client)->StartEpisode(start_);
  ASSERT_TRUE(started.ok()) << started.status();
  EXPECT_EQ(started->session_id().size(), 32u);
  absl::StatusOr<vla::v1::StepResponse> step = (*client)->Step(Step(started->session_id(), 0));
  ASSERT_TRUE(step.ok()) << step.status();
  EXPECT_TRUE((*client)->EndEpisode(started->session_id()).ok());

  std::unique_ptr<clients::EpisodeStream> stream = (*client)->OpenStream(absl::Seconds(60));
  absl::StatusOr<vla::v1::StartEpisodeResponse> streamed = stream->Start(start_);
  ASSERT_TRUE(streamed.ok()) << streamed.status();
  EXPECT_NE(streamed->session_id(), started->session_id());
  ASSERT_TRUE(stream->Step(Step("", 0)).ok());
  EXPECT_TRUE(stream->Finish().ok());
}

}  // namespace
}  // namespace vla
