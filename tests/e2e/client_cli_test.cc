// Tests of the client library and the real build/bin/vla-client binary against an in-process
// fake PolicyService (fake_policy_service.h): the client is tested without a model or the
// real server.
#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "clients/episode_runner.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "fake_policy_service.h"
#include "process_util.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla {
namespace {

using ::testing::HasSubstr;
using vla::testing::FakePolicyService;
using vla::testing::kFakeUnnormKey;
using vla::testing::ProcessResult;

std::string ClientBinary() { return std::string(VLA_BINARY_DIR) + "/bin/vla-client"; }

class ClientTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_client");
    ASSERT_FALSE(tmp_.empty());
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(&service_);
    server_ = builder.BuildAndStart();
    ASSERT_NE(server_, nullptr);
    ASSERT_GT(port, 0);
    address_ = absl::StrCat("127.0.0.1:", port);
    clients::ClientOptions options;
    options.rpc_timeout = absl::Seconds(30);
    absl::StatusOr<std::unique_ptr<clients::PolicyClient>> client =
        clients::PolicyClient::Connect(address_, options);
    ASSERT_TRUE(client.ok()) << clients::FormatStatus(client.status());
    client_ = std::move(*client);
  }

  void TearDown() override {
    client_.reset();
    if (server_) server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(5));
    std::error_code ec;
    std::filesystem::remove_all(tmp_, ec);
  }

  ProcessResult RunClient(std::vector<std::string> args) {
    args.insert(args.begin(), {ClientBinary(), "--server=" + address_, "--timeout_s=30"});
    return vla::testing::RunProcess(args, tmp_, std::chrono::seconds(120));
  }

  std::string tmp_;
  FakePolicyService service_;
  std::unique_ptr<grpc::Server> server_;
  std::string address_;
  std::unique_ptr<clients::PolicyClient> client_;
};

std::vector<nlohmann::json> ParseJsonLines(const std::string& out) {
  std::vector<nlohmann::json> result;
  for (absl::string_view line : absl::StrSplit(out, '\n', absl::SkipWhitespace())) {
    result.push_back(nlohmann::json::parse(line, nullptr, false));
  }
  return result;
}

TEST_F(ClientTest, RunEpisodeOverUnaryRpcs) {
  absl::StatusOr<std::unique_ptr<clients::FrameSource>> frames =
      clients::OpenFrameSource("synthetic");
  ASSERT_TRUE(frames.ok());
  clients::EpisodeOptions options;
  options.start.set_instruction("pick up the red block");
  options.steps = 4;
  std::vector<uint32_t> seen;
  int started = 0;
  clients::EpisodeCallbacks cb;
  cb.on_start = [&](const vla::v1::StartEpisodeResponse& r) {
    ++started;
    EXPECT_EQ(r.session_id().size(), 32u);
  };
  cb.on_step = [&](const vla::v1::StepResponse& r) { seen.push_back(r.timestep()); };
  absl::StatusOr<vla::v1::EndEpisodeResponse> summary =
      clients::RunEpisode(*client_, **frames, options, cb);
  ASSERT_TRUE(summary.ok()) << clients::FormatStatus(summary.status());
  EXPECT_EQ(started, 1);
  EXPECT_THAT(seen, ::testing::ElementsAre(0u, 1u, 2u, 3u));
  EXPECT_EQ(summary->steps(), 4u);
}

TEST_F(ClientTest, RunEpisodeOverStreamBuildsSummary) {
  absl::StatusOr<std::unique_ptr<clients::FrameSource>> frames =
      clients::OpenFrameSource("synthetic");
  ASSERT_TRUE(frames.ok());
  clients::EpisodeOptions options;
  options.start.set_instruction("pick up the red block");
  options.steps = 3;
  options.stream = true;
  absl::StatusOr<vla::v1::EndEpisodeResponse> summary =
      clients::RunEpisode(*client_, **frames, options);
  ASSERT_TRUE(summary.ok()) << clients::FormatStatus(summary.status());
  EXPECT_EQ(summary->steps(), 3u);
  // Reuse 0, 101, 102 of 256.
  EXPECT_NEAR(summary->mean_reuse_ratio(), (0 + 101 + 102) / 256.0 / 3, 1e-9);
  EXPECT_DOUBLE_EQ(summary->mean_step_ms(), 1.5);
}

TEST_F(ClientTest, RunEpisodeReportsTheFailingRpc) {
  absl::StatusOr<std::unique_ptr<clients::FrameSource>> frames =
      clients::OpenFrameSource("synthetic");
  ASSERT_TRUE(frames.ok());
  for (const bool stream : {false, true}) {
    clients::EpisodeOptions options;
    options.steps = 2;
    options.stream = stream;
    absl::StatusOr<vla::v1::EndEpisodeResponse> summary =
        clients::RunEpisode(*client_, **frames, options);
    EXPECT_EQ(summary.status().code(), absl::StatusCode::kInvalidArgument) << stream;
    EXPECT_THAT(std::string(summary.status().message()), HasSubstr("instruction"));
  }
}

TEST_F(ClientTest, EpisodeStreamReturnsServerErrorAndStaysFinished) {
  std::unique_ptr<clients::EpisodeStream> stream = client_->OpenStream(absl::Seconds(30));
  vla::v1::StartEpisodeRequest start;
  start.set_instruction("x");
  ASSERT_TRUE(stream->Start(start).ok());
  vla::v1::StepRequest step;
  step.set_timestep(3);
  step.mutable_image()->set_encoded(clients::EncodePng(clients::SyntheticFrame(0)));
  absl::StatusOr<vla::v1::StepResponse> r = stream->Step(step);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(stream->Finish().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_FALSE(stream->Step(step).ok());
}

TEST_F(ClientTest, CliEpisodeJsonLines) {
  for (const bool stream : {false, true}) {
    SCOPED_TRACE(stream ? "stream" : "unary");
    std::vector<std::string> args = {"episode",
                                     "--frames=synthetic",
                                     "--steps=5",
                                     "--json",
                                     "--instruction=pick up the red block",
                                     "--policy=vla_cache",
                                     "--params=k1=40,fastv_ratio=0.25"};
    if (stream) args.push_back("--stream");
    const ProcessResult r = RunClient(args);
    ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
    const std::vector<nlohmann::json> lines = ParseJsonLines(r.out);
    ASSERT_EQ(lines.size(), 5u) << r.out;
    for (size_t t = 0; t < lines.size(); ++t) {
      const nlohmann::json& j = lines[t];
      ASSERT_TRUE(j.is_object()) << r.out;
      EXPECT_EQ(j["timestep"].get<int>(), static_cast<int>(t));
      ASSERT_EQ(j["action"].size(), 7u);
      EXPECT_EQ(j["tokens"].size(), 7u);
      EXPECT_EQ(j["reused"].get<int>() + j["recomputed"].get<int>(), 256);
      EXPECT_EQ(j["full_prefill_flops"].get<uint64_t>(), 4'000'000'000'000ULL);
      EXPECT_TRUE(j["prefill_flops"].is_number_unsigned());
      EXPECT_DOUBLE_EQ(j["durations_ms"]["prefill"].get<double>(), 1.5);
    }
    const vla::v1::ReuseParams params = service_.last_params();
    EXPECT_TRUE(params.has_k1());
    EXPECT_EQ(params.k1(), 40u);
    EXPECT_DOUBLE_EQ(params.fastv_ratio(), 0.25);
    EXPECT_FALSE(params.has_k2());
    // The start line and the summary go to stderr in --json mode.
    EXPECT_THAT(r.err, HasSubstr("policy vla_cache"));
  }
}

TEST_F(ClientTest, CliEpisodeTable) {
  const ProcessResult r =
      RunClient({"episode", "--frames=synthetic", "--steps=3", "--instruction=go"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  EXPECT_THAT(r.out, HasSubstr("reused"));
  EXPECT_THAT(r.out, HasSubstr("3 steps"));
}

TEST_F(ClientTest, CliEpisodeFromDirectoryStopsWhenFramesRunOut) {
  const std::string dir = tmp_ + "/frames";
  std::filesystem::create_directory(dir);
  for (int i = 0; i < 3; ++i) {
    const std::string png = clients::EncodePng(clients::SyntheticFrame(i));
    std::ofstream(dir + "/frame_" + std::to_string(i) + ".png", std::ios::binary) << png;
  }
  std::ofstream(dir + "/notes.txt") << "not a frame";
  const ProcessResult r = RunClient(
      {"episode", "--frames=" + dir, "--steps=5", "--json", "--instruction=go", "--stream"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  EXPECT_EQ(ParseJsonLines(r.out).size(), 3u) << r.out;
  EXPECT_THAT(r.err, HasSubstr("ran out"));
}

TEST_F(ClientTest, CliInfoAndPredict) {
  ProcessResult r = RunClient({"info"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  EXPECT_THAT(r.out, HasSubstr("fake"));
  EXPECT_THAT(r.out, HasSubstr("infoentropy"));
  r = RunClient({"info", "--json"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const nlohmann::json info = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_TRUE(info.is_object()) << r.out;
  EXPECT_EQ(info["action_dim"].get<int>(), 7);
  EXPECT_EQ(info["unnorm_keys"][0].get<std::string>(), kFakeUnnormKey);

  const std::string image = tmp_ + "/frame.png";
  std::ofstream(image, std::ios::binary) << clients::EncodePng(clients::SyntheticFrame(0));
  r = RunClient({"predict", "--image=" + image, "--instruction=go", "--json"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const nlohmann::json pred = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_TRUE(pred.is_object()) << r.out;
  EXPECT_EQ(pred["action"].size(), 7u);
  EXPECT_EQ(pred["reused"].get<int>(), 0);
  r = RunClient({"predict", "--image=" + image, "--instruction=go"});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  EXPECT_THAT(r.out, HasSubstr("action"));
}

TEST_F(ClientTest, CliPrintsGrpcCodeAndExitsNonZero) {
  ProcessResult r = RunClient({"episode", "--frames=synthetic", "--steps=2", "--json"});
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("INVALID_ARGUMENT"));
  EXPECT_THAT(r.err, HasSubstr("instruction"));
  EXPECT_TRUE(r.out.empty());

  r = RunClient({"predict", "--image=/no/such/file.png", "--instruction=go"});
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("NOT_FOUND"));

  const std::string junk = tmp_ + "/junk.png";
  std::ofstream(junk, std::ios::binary) << "not a png";
  r = RunClient({"predict", "--image=" + junk, "--instruction=go"});
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("INVALID_ARGUMENT: image"));

  r = RunClient({"episode", "--frames=/no/such/dir", "--steps=2", "--instruction=go"});
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("NOT_FOUND"));

  r = RunClient(
      {"episode", "--frames=synthetic", "--steps=2", "--instruction=go", "--unnorm_key=nope"});
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("unnorm_key"));
}

TEST_F(ClientTest, CliUsageErrorsExitTwo) {
  EXPECT_TRUE(RunClient({}).ExitedWith(2));
  EXPECT_TRUE(RunClient({"bogus"}).ExitedWith(2));
  EXPECT_TRUE(RunClient({"episode", "--policy=bogus", "--instruction=go"}).ExitedWith(2));
  EXPECT_TRUE(RunClient({"episode", "--params=nope=1", "--instruction=go"}).ExitedWith(2));
  EXPECT_TRUE(RunClient({"episode", "--steps=0", "--instruction=go"}).ExitedWith(2));
  EXPECT_TRUE(RunClient({"predict", "--instruction=go"}).ExitedWith(2));
}

TEST_F(ClientTest, CliCannotConnect) {
  // A port nothing listens on: bind, read the port, close.
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  ASSERT_GE(fd, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ASSERT_EQ(bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  socklen_t len = sizeof(addr);
  ASSERT_EQ(getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len), 0);
  close(fd);
  const ProcessResult r = vla::testing::RunProcess(
      {ClientBinary(), absl::StrCat("--server=127.0.0.1:", ntohs(addr.sin_port)),
       "--connect_timeout_s=1", "info"},
      tmp_, std::chrono::seconds(60));
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_THAT(r.err, HasSubstr("UNAVAILABLE"));
}

}  // namespace
}  // namespace vla
