// End-to-end tests of the server's answers to malformed and stale requests, against the real
// build/bin/vla-server: string fields that are not UTF-8 (INVALID_ARGUMENT naming the field, on
// every RPC that has strings, unary and streaming), sessions that expired or ended (the message
// says which), a lost device and a full one (--debug_inject_fault), and --help of every binary
// (lists the program's own flags).
//
// The requests are sent through the generated stub without the client library, so no session
// metadata goes along (metadata must be ASCII), and protobuf serializes the bytes as given.
#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <sys/wait.h>

#include <chrono>
#include <filesystem>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "clients/synthetic_episode.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;
using vla::testing::TestServer;
namespace pb = vla::v1;

// Not UTF-8, each for a different reason.
const std::string kStrayByte = "\xff\xfe";                  // bytes that never occur in UTF-8
const std::string kOverlong = "pick \xc0\xaf up";           // an overlong "/"
const std::string kSurrogate = "id-\xed\xa0\x80";           // U+D800, a UTF-16 surrogate
const std::string kTruncated = "open the drawer \xe2\x82";  // a cut 3-byte sequence

pb::Image Frame(int step) {
  pb::Image image;
  image.set_encoded(clients::EncodePng(clients::SyntheticFrame(step)));
  return image;
}

class HardeningE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_hardening_e2e");
    ASSERT_FALSE(tmp_.empty());
  }

  void TearDown() override {
    if (server_ != nullptr) server_->StopAndExpectCleanExit();
    if (HasFailure() && server_ != nullptr) std::cerr << server_->Log() << "\n";
    server_.reset();
    if (!tmp_.empty() && !HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  void StartServer(std::vector<std::string> extra = {}) {
    server_ = std::make_unique<TestServer>(tmp_, std::move(extra));
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
    stub_ = pb::PolicyService::NewStub(
        grpc::CreateChannel(server_->grpc_address(), grpc::InsecureChannelCredentials()));
  }

  std::unique_ptr<grpc::ClientContext> Context() const {
    auto ctx = std::make_unique<grpc::ClientContext>();
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(120));
    return ctx;
  }

  pb::StartEpisodeRequest StartRequest() const {
    pb::StartEpisodeRequest req;
    req.set_instruction("pick up the red block");
    req.set_unnorm_key("bridge_orig");
    return req;
  }

  grpc::Status Start(const pb::StartEpisodeRequest& req, pb::StartEpisodeResponse* resp) {
    return stub_->StartEpisode(Context().get(), req, resp);
  }

  grpc::Status Step(const std::string& session, uint32_t t) {
    pb::StepRequest req;
    req.set_session_id(session);
    req.set_timestep(t);
    *req.mutable_image() = Frame(static_cast<int>(t));
    pb::StepResponse resp;
    return stub_->Step(Context().get(), req, &resp);
  }

  grpc::Status End(const std::string& session) {
    pb::EndEpisodeRequest req;
    req.set_session_id(session);
    pb::EndEpisodeResponse resp;
    return stub_->EndEpisode(Context().get(), req, &resp);
  }

  // Sends `messages` on one StreamEpisode stream and returns the status it finishes with.
  grpc::Status Stream(const std::vector<pb::StreamEpisodeRequest>& messages) {
    auto ctx = Context();
    auto stream = stub_->StreamEpisode(ctx.get());
    for (const auto& m : messages) {
      if (!stream->Write(m)) break;
      pb::StreamEpisodeResponse resp;
      if (!stream->Read(&resp)) break;
    }
    stream->WritesDone();
    return stream->Finish();
  }

  std::string tmp_;
  std::unique_ptr<TestServer> server_;
  std::unique_ptr<pb::PolicyService::Stub> stub_;
};

#define EXPECT_INVALID_UTF8(status_expr, field)                                            \
  do {                                                                                     \
    const grpc::Status s_ = (status_expr);                                                 \
    EXPECT_EQ(s_.error_code(), grpc::StatusCode::INVALID_ARGUMENT)                         \
        << #status_expr << ": " << s_.error_code() << " \"" << s_.error_message() << "\""; \
    EXPECT_THAT(s_.error_message(), HasSubstr(absl::StrCat(field, ": not valid UTF-8")))   \
        << #status_expr;                                                                   \
  } while (0)

TEST_F(HardeningE2eTest, StringFieldsThatAreNotUtf8AnswerInvalidArgumentNamingTheField) {
  ASSERT_NO_FATAL_FAILURE(StartServer());

  pb::PredictRequest predict;
  *predict.mutable_image() = Frame(0);
  predict.set_instruction(kTruncated);
  pb::PredictResponse predicted;
  EXPECT_INVALID_UTF8(stub_->Predict(Context().get(), predict, &predicted), "instruction");
  predict.set_instruction("open the drawer");
  predict.set_unnorm_key(kStrayByte);
  EXPECT_INVALID_UTF8(stub_->Predict(Context().get(), predict, &predicted), "unnorm_key");

  pb::StartEpisodeResponse started;
  pb::StartEpisodeRequest start = StartRequest();
  start.set_instruction(kOverlong);
  EXPECT_INVALID_UTF8(Start(start, &started), "instruction");
  start = StartRequest();
  start.set_session_id(kSurrogate);
  EXPECT_INVALID_UTF8(Start(start, &started), "session_id");

  EXPECT_INVALID_UTF8(Step(kStrayByte, 0), "session_id");
  EXPECT_INVALID_UTF8(End(kSurrogate), "session_id");

  pb::StreamEpisodeRequest first;
  *first.mutable_start() = StartRequest();
  first.mutable_start()->set_unnorm_key(kOverlong);
  EXPECT_INVALID_UTF8(Stream({first}), "start.unnorm_key");
  *first.mutable_start() = StartRequest();
  pb::StreamEpisodeRequest second;
  second.mutable_step()->set_session_id(kTruncated);
  *second.mutable_step()->mutable_image() = Frame(0);
  EXPECT_INVALID_UTF8(Stream({first, second}), "step.session_id");

  // Valid UTF-8 beyond ASCII is accepted, and the server still serves.
  start = StartRequest();
  start.set_instruction("pick up the caf\xc3\xa9 cup \xe2\x9c\x93");
  ASSERT_TRUE(Start(start, &started).ok());
  EXPECT_TRUE(Step(started.session_id(), 0).ok());
  EXPECT_TRUE(End(started.session_id()).ok());
}

TEST_F(HardeningE2eTest, AStepOnAnEndedSessionSaysItEndedAndAnUnknownIdSaysUnknown) {
  ASSERT_NO_FATAL_FAILURE(StartServer());
  pb::StartEpisodeResponse started;
  ASSERT_TRUE(Start(StartRequest(), &started).ok());
  const std::string id = started.session_id();
  ASSERT_TRUE(Step(id, 0).ok());
  ASSERT_TRUE(End(id).ok());

  const grpc::Status step = Step(id, 1);
  EXPECT_EQ(step.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << step.error_message();
  EXPECT_THAT(step.error_message(), HasSubstr("session " + id + " has ended"));
  const grpc::Status end = End(id);
  EXPECT_EQ(end.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << end.error_message();
  EXPECT_THAT(end.error_message(), HasSubstr("has ended"));

  const std::string unknown(32, 'a');
  const grpc::Status other = Step(unknown, 0);
  EXPECT_EQ(other.error_code(), grpc::StatusCode::NOT_FOUND) << other.error_message();
  EXPECT_THAT(other.error_message(), HasSubstr("unknown session " + unknown));
}

TEST_F(HardeningE2eTest, AStepOnASessionWhoseTtlRanOutSaysItExpired) {
  ASSERT_NO_FATAL_FAILURE(StartServer({"--session_ttl_seconds=1"}));
  pb::StartEpisodeResponse started;
  ASSERT_TRUE(Start(StartRequest(), &started).ok());
  const std::string id = started.session_id();
  // The worker expires idle sessions about once a second. 5 s is past the TTL, the expiry pass
  // and the one further TTL the server used to remember expired ids for.
  std::this_thread::sleep_for(std::chrono::seconds(5));
  const grpc::Status step = Step(id, 0);
  EXPECT_EQ(step.error_code(), grpc::StatusCode::NOT_FOUND) << step.error_message();
  EXPECT_THAT(step.error_message(), HasSubstr("session " + id + " expired"));
  EXPECT_THAT(step.error_message(), Not(HasSubstr("unknown")));
  const grpc::Status end = End(id);
  EXPECT_EQ(end.error_code(), grpc::StatusCode::NOT_FOUND) << end.error_message();
  EXPECT_THAT(end.error_message(), HasSubstr("expired"));
}

// A lost device (as a sticky CUDA error, injected after one Step batch): the Step that meets it
// and every call after it answer UNAVAILABLE, health says NOT_SERVING from before that first
// answer (or the server has gone), and the process exits with status 3 for its supervisor to
// restart it.
TEST_F(HardeningE2eTest, ALostDeviceAnswersUnavailableAndTheServerExitsForARestart) {
  ASSERT_NO_FATAL_FAILURE(StartServer({"--debug_inject_fault=device_lost@1"}));
  auto health = grpc::health::v1::Health::NewStub(
      grpc::CreateChannel(server_->grpc_address(), grpc::InsecureChannelCredentials()));
  pb::StartEpisodeResponse started;
  ASSERT_TRUE(Start(StartRequest(), &started).ok());
  const std::string id = started.session_id();
  ASSERT_TRUE(Step(id, 0).ok());
  const grpc::Status lost = Step(id, 1);
  EXPECT_EQ(lost.error_code(), grpc::StatusCode::UNAVAILABLE) << lost.error_message();
  EXPECT_THAT(lost.error_message(), HasSubstr("injected fault"));
  grpc::health::v1::HealthCheckResponse checked;
  const grpc::Status check =
      health->Check(Context().get(), grpc::health::v1::HealthCheckRequest(), &checked);
  if (check.ok()) {
    EXPECT_EQ(checked.status(), grpc::health::v1::HealthCheckResponse::NOT_SERVING);
  } else {
    EXPECT_EQ(check.error_code(), grpc::StatusCode::UNAVAILABLE) << check.error_message();
  }
  const std::optional<int> status = server_->WaitExit(std::chrono::seconds(30));
  ASSERT_TRUE(status.has_value()) << "the server still runs 30 s after its device was lost"
                                  << server_->Log();
  EXPECT_TRUE(WIFEXITED(*status) && WEXITSTATUS(*status) == 3)
      << vla::testing::DescribeWaitStatus(*status) << server_->Log();
  EXPECT_THAT(server_->Log(), HasSubstr("the device is lost"));
}  // TearDown: the server has exited (nothing to stop); its log is printed on a failure

// A full device (the next allocation fails, injected before the first job): that StartEpisode
// answers RESOURCE_EXHAUSTED, the next one succeeds and steps, and the server stays up.
TEST_F(HardeningE2eTest, AFullDeviceFailsOneStartWithResourceExhausted) {
  ASSERT_NO_FATAL_FAILURE(StartServer({"--debug_inject_fault=out_of_memory@0"}));
  pb::StartEpisodeResponse started;
  const grpc::Status full = Start(StartRequest(), &started);
  EXPECT_EQ(full.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << full.error_message();
  ASSERT_TRUE(Start(StartRequest(), &started).ok());
  EXPECT_TRUE(Step(started.session_id(), 0).ok());
}

// Small but concurrent: unary sessions on their own threads and a stream at the same time, so
// the sanitizer runs (TSan above all) see gRPC's threads, the engine thread and the batching at
// work together. Every call must succeed and every reply must be its own session's.
TEST_F(HardeningE2eTest, ConcurrentUnarySessionsAndAStreamAllSucceed) {
  ASSERT_NO_FATAL_FAILURE(StartServer());
  constexpr int kSessions = 3, kSteps = 2;
  std::vector<std::string> failures(kSessions + 1);
  std::vector<std::thread> threads;
  for (int i = 0; i < kSessions; ++i) {
    threads.emplace_back([&, i] {
      pb::StartEpisodeResponse started;
      grpc::Status s = Start(StartRequest(), &started);
      for (int t = 0; s.ok() && t < kSteps; ++t) {
        pb::StepRequest req;
        req.set_session_id(started.session_id());
        req.set_timestep(t);
        *req.mutable_image() = Frame(t + i);
        pb::StepResponse resp;
        s = stub_->Step(Context().get(), req, &resp);
        if (s.ok() && resp.session_id() != started.session_id()) {
          s = grpc::Status(grpc::StatusCode::INTERNAL, "reply of another session");
        }
      }
      if (s.ok()) s = End(started.session_id());
      if (!s.ok()) failures[i] = absl::StrCat(s.error_code(), " ", s.error_message());
    });
  }
  threads.emplace_back([&] {
    std::vector<pb::StreamEpisodeRequest> messages(1 + kSteps);
    *messages[0].mutable_start() = StartRequest();
    for (int t = 0; t < kSteps; ++t) {
      messages[1 + t].mutable_step()->set_timestep(t);
      *messages[1 + t].mutable_step()->mutable_image() = Frame(t);
    }
    const grpc::Status s = Stream(messages);
    if (!s.ok()) failures[kSessions] = absl::StrCat(s.error_code(), " ", s.error_message());
  });
  for (std::thread& t : threads) t.join();
  for (int i = 0; i <= kSessions; ++i) EXPECT_EQ(failures[i], "") << "client " << i;
}

// --help lists the flags the program defines (it used to print "No flags matched").
TEST_F(HardeningE2eTest, HelpOfEveryBinaryListsItsOwnFlags) {
  const std::vector<std::pair<std::string, std::vector<std::string>>> binaries = {
      {"vla-server",
       {"--model", "--random_weights_seed", "--listen", "--session_ttl_seconds", "--max_batch"}},
      {"vla-client", {"--server", "--instruction", "--steps"}},
      {"vla-loadgen", {"--server", "--sessions", "--steps"}},
      {"vla-bench", {"--device", "--batch"}},
      {"vla-kernel-bench", {"--device", "--iters"}},
      {"vla-make-tiny-model", {"--out", "--seed", "--config_only", "--shapes"}},
      {"vla-llama2-tokenizer-from-json", {"--in", "--out"}},
  };
  for (const auto& [name, flags] : binaries) {
    const std::string path = std::string(VLA_BINARY_DIR) + "/bin/" + name;
    if (!std::filesystem::exists(path)) {
      ADD_FAILURE() << path << " is missing";
      continue;
    }
    const vla::testing::ProcessResult r =
        vla::testing::RunProcess({path, "--help"}, tmp_, std::chrono::seconds(60));
    ASSERT_FALSE(r.timed_out) << name;
    const std::string text = r.out + r.err;
    EXPECT_THAT(text, Not(HasSubstr("No flags matched"))) << name;
    for (const std::string& flag : flags) {
      EXPECT_THAT(text, HasSubstr(flag + " (")) << name << " --help does not list " << flag;
    }
    EXPECT_THAT(text, Not(HasSubstr("--flagfile"))) << name << ": --help should list its own flags";
  }
}

}  // namespace
}  // namespace vla
