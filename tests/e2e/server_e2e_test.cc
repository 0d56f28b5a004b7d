// End-to-end tests of the real build/bin/vla-server process with the embedded tiny model,
// driven through the real build/bin/vla-client binary and through the client library.
//
// Server contract these tests rely on (see docs/design.md §5-§6):
//   vla-server --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 --ready_file=PATH --model=DIR
//   binds ephemeral ports and, once serving, atomically writes PATH (write + rename) with
//   {"grpc": "127.0.0.1:PORT", "metrics": "127.0.0.1:PORT"}; on SIGTERM it drains and exits 0.
//
// Every wait is bounded: server start 60 s, each RPC 60 s, each client run 180 s, shutdown
// 30 s (then SIGKILL), so a broken server fails the test instead of hanging it.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_split.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.pb.h"

namespace vla {
namespace {

using ::testing::HasSubstr;
using vla::clients::PolicyClient;
using vla::testing::DescribeWaitStatus;
using vla::testing::ProcessResult;
using vla::testing::RunProcess;

constexpr auto kClientRunTimeout = std::chrono::seconds(180);
constexpr int kVisualTokens = 256;
constexpr int kActionDim = 7;

const char kInstruction[] = "pick up the red block";

using vla::testing::ServerBinary;
using vla::testing::TestServer;
using vla::testing::ClientBinary;

// CRC-32 (IEEE) as PNG chunks use it.
uint32_t Crc32(const std::string& bytes) {
  uint32_t c = 0xffffffffu;
  for (unsigned char b : bytes) {
    c ^= b;
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xedb88320u & (0u - (c & 1u)));
  }
  return c ^ 0xffffffffu;
}

void AppendBe32(std::string* s, uint32_t v) {
  for (int shift = 24; shift >= 0; shift -= 8) s->push_back(static_cast<char>((v >> shift) & 0xff));
}

void AppendChunk(std::string* png, const std::string& type, const std::string& data) {
  AppendBe32(png, static_cast<uint32_t>(data.size()));
  const std::string body = type + data;
  png->append(body);
  AppendBe32(png, Crc32(body));
}

// A 69-byte, well-formed-looking PNG whose IHDR claims 30000 x 30000 RGB pixels (2.7 GB
// decoded): a decompression bomb header. The server must reject it from the header.
std::string HugePngHeader() {
  std::string png("\x89PNG\r\n\x1a\n", 8);
  std::string ihdr;
  AppendBe32(&ihdr, 30000);                        // width
  AppendBe32(&ihdr, 30000);                        // height
  ihdr += std::string("\x08\x02\x00\x00\x00", 5);  // 8-bit, RGB, deflate, no filter, no interlace
  AppendChunk(&png, "IHDR", ihdr);
  // 12 bytes of a zlib stream that ends far too early.
  AppendChunk(&png, "IDAT", std::string("\x78\x9c\xec\xc1\x01\x0d\x00\x00\x00\xc2\xa0\xf7", 12));
  AppendChunk(&png, "IEND", "");
  return png;
}

vla::v1::Image SyntheticImage(int step) {
  vla::v1::Image image;
  image.set_encoded(clients::EncodePng(clients::SyntheticFrame(step)));
  return image;
}

bool MessageNames(const absl::Status& s, const std::string& word) {
  return absl::StrContains(absl::AsciiStrToLower(s.message()), word);
}

// Checks a status code and that its message names the problem.
#define EXPECT_STATUS(expr, want_code, word)                                                     \
  do {                                                                                           \
    const absl::Status status_ = (expr);                                                         \
    EXPECT_EQ(status_.code(), (want_code)) << #expr << " -> " << clients::FormatStatus(status_); \
    EXPECT_TRUE(MessageNames(status_, word))                                                     \
        << #expr << ": message should name \"" << (word) << "\": " << status_.message();         \
  } while (0)

// A Step on an ended session: FAILED_PRECONDITION while the server remembers it, NOT_FOUND
// after (see the error list in policy.proto).
void ExpectEndedSession(const absl::Status& s) {
  EXPECT_TRUE(s.code() == absl::StatusCode::kFailedPrecondition ||
              s.code() == absl::StatusCode::kNotFound)
      << clients::FormatStatus(s);
  EXPECT_TRUE(MessageNames(s, "session")) << s.message();
}

void ExpectWellFormedStep(const vla::v1::StepResponse& r, uint32_t timestep) {
  EXPECT_EQ(r.timestep(), timestep);
  ASSERT_EQ(r.action_size(), kActionDim);
  for (float a : r.action()) EXPECT_TRUE(std::isfinite(a)) << a;
  EXPECT_EQ(r.tokens_size(), kActionDim);
  EXPECT_EQ(r.stats().reused_tokens() + r.stats().recomputed_tokens(),
            static_cast<uint32_t>(kVisualTokens));
  EXPECT_EQ(static_cast<uint32_t>(r.reused_token_indices_size()), r.stats().reused_tokens());
  EXPECT_LE(r.stats().prefill_flops(), r.stats().full_prefill_flops());
  if (timestep == 0) {
    EXPECT_EQ(r.stats().reused_tokens(), 0u) << "nothing to reuse at t=0";
  }
}

class ServerE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir();
    ASSERT_FALSE(tmp_.empty());
    ASSERT_TRUE(std::filesystem::exists(ServerBinary()))
        << ServerBinary() << " is missing: build the vla-server target";
    ASSERT_TRUE(std::filesystem::exists(ClientBinary()))
        << ClientBinary() << " is missing: build the vla-client target";
    server_ = std::make_unique<TestServer>(tmp_);
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
    grpc_address_ = server_->grpc_address();
    metrics_address_ = server_->metrics_address();

    clients::ClientOptions options;
    options.rpc_timeout = absl::Seconds(60);
    options.connect_timeout = absl::Seconds(30);
    absl::StatusOr<std::unique_ptr<PolicyClient>> client =
        PolicyClient::Connect(grpc_address_, options);
    ASSERT_TRUE(client.ok()) << clients::FormatStatus(client.status()) << ServerLog();
    client_ = std::move(*client);

    absl::StatusOr<vla::v1::GetModelInfoResponse> info = client_->GetModelInfo();
    ASSERT_TRUE(info.ok()) << clients::FormatStatus(info.status()) << ServerLog();
    info_ = *info;
    unnorm_key_ = info_.default_unnorm_key();
    if (unnorm_key_.empty() && info_.unnorm_keys_size() > 0) unnorm_key_ = info_.unnorm_keys(0);
  }

  void TearDown() override {
    client_.reset();
    if (server_ != nullptr) server_->StopAndExpectCleanExit();
    if (HasFailure() && server_ != nullptr) std::cerr << ServerLog() << "\n";
    server_.reset();  // SIGKILLs and reaps a server that is somehow still alive.
    if (!tmp_.empty() && !HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  std::string ServerLog() const { return server_ != nullptr ? server_->Log() : ""; }

  vla::v1::StartEpisodeRequest StartRequest() const {
    vla::v1::StartEpisodeRequest req;
    req.set_instruction(kInstruction);
    req.set_unnorm_key(unnorm_key_);
    return req;
  }

  vla::v1::StepRequest StepRequest(const std::string& session, uint32_t t) const {
    vla::v1::StepRequest req;
    req.set_session_id(session);
    req.set_timestep(t);
    *req.mutable_image() = SyntheticImage(static_cast<int>(t));
    return req;
  }

  ProcessResult RunClient(std::vector<std::string> args) {
    args.insert(args.begin(), {ClientBinary(), "--server=" + grpc_address_, "--timeout_s=60"});
    return RunProcess(args, tmp_, kClientRunTimeout);
  }

  std::string tmp_;
  std::unique_ptr<TestServer> server_;
  std::string grpc_address_;
  std::string metrics_address_;
  std::unique_ptr<PolicyClient> client_;
  vla::v1::GetModelInfoResponse info_;
  std::string unnorm_key_;
};

// Parses and checks the --json output of `vla-client episode`: one object per line.
void CheckEpisodeJson(const std::string& out, int steps) {
  std::vector<std::string> lines = absl::StrSplit(out, '\n', absl::SkipWhitespace());
  ASSERT_EQ(static_cast<int>(lines.size()), steps) << out;
  for (int t = 0; t < steps; ++t) {
    SCOPED_TRACE("line " + std::to_string(t) + ": " + lines[t]);
    const nlohmann::json j = nlohmann::json::parse(lines[t], nullptr, false);
    ASSERT_TRUE(j.is_object());
    for (const char* key : {"timestep", "action", "tokens", "reused", "recomputed", "prefill_flops",
                            "full_prefill_flops", "durations_ms"}) {
      ASSERT_TRUE(j.contains(key)) << "missing key " << key;
    }
    EXPECT_EQ(j["timestep"].get<int>(), t);
    ASSERT_TRUE(j["action"].is_array());
    ASSERT_EQ(j["action"].size(), static_cast<size_t>(kActionDim));
    for (const nlohmann::json& a : j["action"]) {
      ASSERT_TRUE(a.is_number()) << "non-finite action prints as null";
      EXPECT_TRUE(std::isfinite(a.get<double>()));
    }
    ASSERT_TRUE(j["tokens"].is_array());
    ASSERT_EQ(j["tokens"].size(), static_cast<size_t>(kActionDim));
    for (const nlohmann::json& tok : j["tokens"]) EXPECT_TRUE(tok.is_number_integer());
    EXPECT_EQ(j["reused"].get<int>() + j["recomputed"].get<int>(), kVisualTokens);
    if (t == 0) {
      EXPECT_EQ(j["reused"].get<int>(), 0);
    }
    EXPECT_TRUE(j["prefill_flops"].is_number());
    EXPECT_TRUE(j["full_prefill_flops"].is_number());
    EXPECT_LE(j["prefill_flops"].get<double>(), j["full_prefill_flops"].get<double>());
    ASSERT_TRUE(j["durations_ms"].is_object());
    EXPECT_TRUE(j["durations_ms"].contains("total"));
  }
}

TEST_F(ServerE2eTest, ClientEpisodeOverUnaryRpcsPrintsJsonLines) {
  const ProcessResult r =
      RunClient({"episode", "--frames=synthetic", "--steps=5", "--json",
                 std::string("--instruction=") + kInstruction, "--unnorm_key=" + unnorm_key_});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe() << ServerLog();
  CheckEpisodeJson(r.out, 5);
}

// Multi-token verification through the wire: the lossless modes give greedy decoding's tokens
// on the same frames (policy none, so the prefills are identical), and every step accounts for
// its 7 tokens as 1 from the prefill + decode passes + accepted draft tokens.
TEST_F(ServerE2eTest, VerifyDecodeModesGiveGreedyTokensAndReportPasses) {
  auto episode = [&](const std::string& mode) {
    const ProcessResult r = RunClient(
        {"episode", "--frames=synthetic", "--steps=4", "--json", "--policy=none",
         "--decode_mode=" + mode, std::string("--instruction=") + kInstruction,
         "--unnorm_key=" + unnorm_key_});
    EXPECT_TRUE(r.ExitedWith(0)) << r.Describe() << ServerLog();
    std::vector<nlohmann::json> steps;
    for (absl::string_view line : absl::StrSplit(r.out, '\n', absl::SkipWhitespace())) {
      steps.push_back(nlohmann::json::parse(std::string(line), nullptr, false));
    }
    return steps;
  };
  const auto greedy = episode("greedy");
  ASSERT_EQ(greedy.size(), 4u);
  for (const std::string mode : {"verify", "verify_in_prefill"}) {
    SCOPED_TRACE(mode);
    const auto got = episode(mode);
    ASSERT_EQ(got.size(), 4u);
    for (size_t t = 0; t < got.size(); ++t) {
      EXPECT_EQ(got[t]["tokens"], greedy[t]["tokens"]) << "step " << t;
      EXPECT_EQ(greedy[t]["decode_passes"].get<int>(), kActionDim - 1);
      EXPECT_EQ(1 + got[t]["decode_passes"].get<int>() + got[t]["draft_tokens_accepted"].get<int>(),
                kActionDim)
          << "step " << t;
    }
  }
  const ProcessResult bad = RunClient({"episode", "--frames=synthetic", "--steps=1",
                                       "--decode_mode=sometimes",
                                       std::string("--instruction=") + kInstruction});
  EXPECT_FALSE(bad.ExitedWith(0)) << "an unknown decode mode is a usage error";
}

TEST_F(ServerE2eTest, ClientEpisodeOverStreamPrintsJsonLines) {
  const ProcessResult r =
      RunClient({"episode", "--frames=synthetic", "--steps=3", "--json", "--stream",
                 std::string("--instruction=") + kInstruction, "--unnorm_key=" + unnorm_key_});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe() << ServerLog();
  CheckEpisodeJson(r.out, 3);
}

TEST_F(ServerE2eTest, ClientReportsRpcErrorsWithCodeAndNonZeroExit) {
  const ProcessResult r = RunClient({"episode", "--frames=synthetic", "--steps=2", "--json",
                                     "--instruction=", "--unnorm_key=" + unnorm_key_});
  EXPECT_FALSE(r.timed_out) << r.Describe();
  EXPECT_FALSE(r.ExitedWith(0)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("INVALID_ARGUMENT"));
  EXPECT_THAT(absl::AsciiStrToLower(r.err), HasSubstr("instruction"));
  EXPECT_TRUE(r.out.empty()) << r.out;
}

TEST_F(ServerE2eTest, ModelInfoDescribesTheModelAndPredictWorks) {
  EXPECT_FALSE(info_.model_name().empty());
  EXPECT_FALSE(info_.model_dir().empty());
  EXPECT_EQ(info_.weights(), "checkpoint");  // no --random_weights_seed
  EXPECT_FALSE(info_.device().empty());
  EXPECT_GT(info_.vision_dim(), 0u);
  EXPECT_GT(info_.llm_hidden_dim(), 0u);
  EXPECT_GT(info_.num_layers(), 0u);
  EXPECT_GT(info_.vocab_size(), 0u);
  EXPECT_EQ(info_.action_dim(), static_cast<uint32_t>(kActionDim));
  EXPECT_EQ(info_.num_visual_tokens(), static_cast<uint32_t>(kVisualTokens));
  EXPECT_THAT(info_.prompt_template(), HasSubstr("{instruction}"));
  EXPECT_GT(info_.unnorm_keys_size(), 0);
  EXPECT_NE(info_.default_policy(), vla::v1::POLICY_UNSPECIFIED);

  vla::v1::PredictRequest req;
  *req.mutable_image() = SyntheticImage(0);
  req.set_instruction(kInstruction);
  req.set_unnorm_key(unnorm_key_);
  absl::StatusOr<vla::v1::PredictResponse> reply = client_->Predict(req);
  ASSERT_TRUE(reply.ok()) << clients::FormatStatus(reply.status()) << ServerLog();
  ASSERT_EQ(reply->action_size(), kActionDim);
  for (float a : reply->action()) EXPECT_TRUE(std::isfinite(a));
  EXPECT_EQ(reply->tokens_size(), kActionDim);
  EXPECT_EQ(reply->stats().reused_tokens(), 0u);
  EXPECT_EQ(reply->stats().recomputed_tokens(), static_cast<uint32_t>(kVisualTokens));

  // Stateless: the same request gives the same tokens.
  absl::StatusOr<vla::v1::PredictResponse> again = client_->Predict(req);
  ASSERT_TRUE(again.ok()) << clients::FormatStatus(again.status());
  EXPECT_THAT(again->tokens(), ::testing::ElementsAreArray(reply->tokens()));
}

TEST_F(ServerE2eTest, MetricsEndpointServesPrometheusText) {
  // One step first, so that labelled families have samples.
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = client_->StartEpisode(StartRequest());
  ASSERT_TRUE(started.ok()) << clients::FormatStatus(started.status()) << ServerLog();
  absl::StatusOr<vla::v1::StepResponse> step = client_->Step(StepRequest(started->session_id(), 0));
  ASSERT_TRUE(step.ok()) << clients::FormatStatus(step.status()) << ServerLog();

  std::string error;
  const std::optional<std::string> response =
      vla::testing::HttpGet(metrics_address_, "/metrics", std::chrono::seconds(30), &error);
  ASSERT_TRUE(response.has_value()) << error;
  EXPECT_TRUE(absl::StartsWith(*response, "HTTP/1.")) << response->substr(0, 200);
  EXPECT_THAT(response->substr(0, response->find('\n')), HasSubstr("200"));
  EXPECT_THAT(*response, HasSubstr("vla_step_duration_seconds"));
  EXPECT_THAT(*response, HasSubstr("vla_sessions_active"));
  // The session id must never be a label value.
  EXPECT_THAT(*response, ::testing::Not(HasSubstr(started->session_id())));

  EXPECT_TRUE(client_->EndEpisode(started->session_id()).ok());
}

TEST_F(ServerE2eTest, ErrorsAreReportedAndTheServerKeepsServing) {
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = client_->StartEpisode(StartRequest());
  ASSERT_TRUE(started.ok()) << clients::FormatStatus(started.status()) << ServerLog();
  const std::string session = started->session_id();
  EXPECT_EQ(session.size(), 32u) << session;
  EXPECT_TRUE(std::all_of(session.begin(), session.end(), [](char c) {
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f');
  })) << session;
  EXPECT_GT(started->prompt_length(), static_cast<uint32_t>(kVisualTokens));
  EXPECT_NE(started->policy(), vla::v1::POLICY_UNSPECIFIED);

  absl::StatusOr<vla::v1::StepResponse> step0 = client_->Step(StepRequest(session, 0));
  ASSERT_TRUE(step0.ok()) << clients::FormatStatus(step0.status()) << ServerLog();
  ExpectWellFormedStep(*step0, 0);

  // Undecodable image, in Predict and in Step.
  {
    vla::v1::PredictRequest req;
    req.mutable_image()->set_encoded("this is not an image");
    req.set_instruction(kInstruction);
    req.set_unnorm_key(unnorm_key_);
    EXPECT_STATUS(client_->Predict(req).status(), absl::StatusCode::kInvalidArgument, "image");
  }
  {
    vla::v1::StepRequest req = StepRequest(session, 1);
    req.mutable_image()->set_encoded("\xff\xd8\xff garbage that is not a JPEG");
    EXPECT_STATUS(client_->Step(req).status(), absl::StatusCode::kInvalidArgument, "image");
  }
  // A decompression-bomb PNG header: rejected, and the server survives it.
  {
    const std::string png = HugePngHeader();
    ASSERT_EQ(png.size(), 69u);
    vla::v1::StepRequest req = StepRequest(session, 1);
    req.mutable_image()->set_encoded(png);
    EXPECT_STATUS(client_->Step(req).status(), absl::StatusCode::kInvalidArgument, "image");
    ASSERT_TRUE(server_->Alive()) << "the server died on a 30000x30000 PNG header" << ServerLog();
    ASSERT_TRUE(client_->GetModelInfo().ok()) << ServerLog();
  }
  // Raw image whose byte count does not match its size; image missing altogether.
  {
    vla::v1::StepRequest req = StepRequest(session, 1);
    vla::v1::RawImage* raw = req.mutable_image()->mutable_raw();
    raw->set_width(224);
    raw->set_height(224);
    raw->set_rgb(std::string(100, '\0'));
    EXPECT_STATUS(client_->Step(req).status(), absl::StatusCode::kInvalidArgument, "image");
    req.clear_image();
    EXPECT_STATUS(client_->Step(req).status(), absl::StatusCode::kInvalidArgument, "image");
  }
  // Unknown session.
  EXPECT_STATUS(client_->Step(StepRequest("0123456789abcdef0123456789abcdef", 1)).status(),
                absl::StatusCode::kNotFound, "session");
  EXPECT_STATUS(client_->EndEpisode("0123456789abcdef0123456789abcdef").status(),
                absl::StatusCode::kNotFound, "session");
  // Empty instruction; unknown unnorm_key.
  {
    vla::v1::StartEpisodeRequest req = StartRequest();
    req.set_instruction("");
    EXPECT_STATUS(client_->StartEpisode(req).status(), absl::StatusCode::kInvalidArgument,
                  "instruction");
    req = StartRequest();
    req.set_unnorm_key("no_such_dataset_xyz");
    EXPECT_STATUS(client_->StartEpisode(req).status(), absl::StatusCode::kInvalidArgument,
                  "unnorm_key");
  }
  // Wrong timestep: a gap (going back is checked below, once timestep 1 has run).
  EXPECT_STATUS(client_->Step(StepRequest(session, 7)).status(),
                absl::StatusCode::kFailedPrecondition, "timestep");

  // After all that, the session and the server still work, and no failed call advanced the
  // session.
  ASSERT_TRUE(server_->Alive()) << ServerLog();
  absl::StatusOr<vla::v1::StepResponse> step1 = client_->Step(StepRequest(session, 1));
  ASSERT_TRUE(step1.ok()) << clients::FormatStatus(step1.status()) << ServerLog();
  ExpectWellFormedStep(*step1, 1);
  EXPECT_STATUS(client_->Step(StepRequest(session, 0)).status(),
                absl::StatusCode::kFailedPrecondition, "timestep");

  absl::StatusOr<vla::v1::EndEpisodeResponse> ended = client_->EndEpisode(session);
  ASSERT_TRUE(ended.ok()) << clients::FormatStatus(ended.status());
  EXPECT_EQ(ended->steps(), 2u);
  EXPECT_GE(ended->mean_reuse_ratio(), 0.0);
  EXPECT_LE(ended->mean_reuse_ratio(), 1.0);
  // An ended session takes no more steps.
  ExpectEndedSession(client_->Step(StepRequest(session, 2)).status());
}

TEST_F(ServerE2eTest, RetriedTimestepReturnsTheSameReply) {
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = client_->StartEpisode(StartRequest());
  ASSERT_TRUE(started.ok()) << clients::FormatStatus(started.status()) << ServerLog();
  const std::string session = started->session_id();
  ASSERT_TRUE(client_->Step(StepRequest(session, 0)).ok());
  absl::StatusOr<vla::v1::StepResponse> first = client_->Step(StepRequest(session, 1));
  ASSERT_TRUE(first.ok()) << clients::FormatStatus(first.status());
  // The retry carries another frame; the server must answer from its stored reply.
  vla::v1::StepRequest retry = StepRequest(session, 1);
  *retry.mutable_image() = SyntheticImage(40);
  absl::StatusOr<vla::v1::StepResponse> second = client_->Step(retry);
  ASSERT_TRUE(second.ok()) << clients::FormatStatus(second.status());
  EXPECT_EQ(second->timestep(), 1u);
  EXPECT_THAT(second->tokens(), ::testing::ElementsAreArray(first->tokens()));
  EXPECT_THAT(second->action(), ::testing::ElementsAreArray(first->action()));
  EXPECT_EQ(second->stats().reused_tokens(), first->stats().reused_tokens());
  EXPECT_THAT(second->reused_token_indices(),
              ::testing::ElementsAreArray(first->reused_token_indices()));
  // The episode goes on at 2.
  EXPECT_TRUE(client_->Step(StepRequest(session, 2)).ok());
  absl::StatusOr<vla::v1::EndEpisodeResponse> ended = client_->EndEpisode(session);
  ASSERT_TRUE(ended.ok());
  EXPECT_EQ(ended->steps(), 3u);
}

TEST_F(ServerE2eTest, StreamEpisodeRunsThreeSteps) {
  std::unique_ptr<clients::EpisodeStream> stream = client_->OpenStream(absl::Seconds(120));
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = stream->Start(StartRequest());
  ASSERT_TRUE(started.ok()) << clients::FormatStatus(started.status()) << ServerLog();
  EXPECT_EQ(started->session_id().size(), 32u);
  for (uint32_t t = 0; t < 3; ++t) {
    vla::v1::StepRequest req = StepRequest("", t);
    absl::StatusOr<vla::v1::StepResponse> reply = stream->Step(req);
    ASSERT_TRUE(reply.ok()) << "t=" << t << ": " << clients::FormatStatus(reply.status())
                            << ServerLog();
    ExpectWellFormedStep(*reply, t);
  }
  const absl::Status done = stream->Finish();
  EXPECT_TRUE(done.ok()) << clients::FormatStatus(done);
  // The stream's session ended with the stream.
  ExpectEndedSession(client_->Step(StepRequest(started->session_id(), 3)).status());
}

TEST_F(ServerE2eTest, StreamEpisodeErrorFinishesTheStream) {
  std::unique_ptr<clients::EpisodeStream> stream = client_->OpenStream(absl::Seconds(120));
  ASSERT_TRUE(stream->Start(StartRequest()).ok()) << ServerLog();
  vla::v1::StepRequest bad = StepRequest("", 0);
  bad.mutable_image()->set_encoded("not an image");
  EXPECT_STATUS(stream->Step(bad).status(), absl::StatusCode::kInvalidArgument, "image");
  EXPECT_FALSE(stream->Finish().ok());
  EXPECT_TRUE(client_->GetModelInfo().ok()) << ServerLog();
}

TEST_F(ServerE2eTest, SigtermStopsTheServer) {
  client_.reset();
  const std::optional<int> status = server_->Stop();
  ASSERT_TRUE(status.has_value()) << "server ignored SIGTERM for 30 s" << ServerLog();
  EXPECT_TRUE(WIFEXITED(*status)) << DescribeWaitStatus(*status) << ServerLog();
  EXPECT_EQ(WEXITSTATUS(*status), 0) << DescribeWaitStatus(*status) << ServerLog();
}

}  // namespace
}  // namespace vla
