// vla-server --random_weights_seed end to end: vla-make-tiny-model --config_only writes a model
// directory without weights (tiny shapes), the real server generates the weights on the CPU
// and serves Steps to the real client library; bad uses of the flag stop the server at start.
#include <gtest/gtest.h>
#include <sys/wait.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.pb.h"

namespace vla {
namespace {

using vla::clients::PolicyClient;
using vla::testing::TestServer;

constexpr int kActionDim = 7;

std::string MakeTinyModelBinary() {
  return std::string(VLA_BINARY_DIR) + "/bin/vla-make-tiny-model";
}

class RandomWeightsE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_random_weights_e2e");
    ASSERT_FALSE(tmp_.empty());
    model_dir_ = tmp_ + "/config-only";
    const vla::testing::ProcessResult made = vla::testing::RunProcess(
        {MakeTinyModelBinary(), "--out=" + model_dir_, "--config_only", "--shapes=tiny"}, tmp_,
        std::chrono::seconds(120));
    ASSERT_TRUE(made.ExitedWith(0)) << made.Describe();
    ASSERT_TRUE(std::filesystem::exists(model_dir_ + "/config.json"));
    ASSERT_FALSE(std::filesystem::exists(model_dir_ + "/model.safetensors"));
  }
  void TearDown() override { vla::testing::StopServerAndCleanUp(server_, tmp_); }

  // Starts the server on the config-only directory with `extra` flags; waits for it to exit
  // (it must, within 60 s) and returns its wait status.
  std::optional<int> RunServerExpectingExit(std::vector<std::string> extra) {
    extra.insert(extra.begin(), "--model=" + model_dir_);
    server_ = std::make_unique<TestServer>(tmp_, extra);
    return server_->WaitExit(std::chrono::seconds(60));
  }

  std::string tmp_, model_dir_;
  std::unique_ptr<TestServer> server_;
};

TEST_F(RandomWeightsE2eTest, ServerWithRandomWeightsAnswersASessionStep) {
  server_ = std::make_unique<TestServer>(
      tmp_, std::vector<std::string>{"--model=" + model_dir_, "--random_weights_seed=1"});
  ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
  clients::ClientOptions options;
  options.rpc_timeout = absl::Seconds(60);
  options.connect_timeout = absl::Seconds(30);
  absl::StatusOr<std::unique_ptr<PolicyClient>> client =
      PolicyClient::Connect(server_->grpc_address(), options);
  ASSERT_TRUE(client.ok()) << clients::FormatStatus(client.status()) << server_->Log();

  absl::StatusOr<vla::v1::GetModelInfoResponse> info = (*client)->GetModelInfo();
  ASSERT_TRUE(info.ok()) << clients::FormatStatus(info.status());
  EXPECT_EQ(info->weights(), "random (seed 1)");
  EXPECT_EQ(info->model_dir(), model_dir_);
  EXPECT_EQ(info->num_layers(), 16u);  // the tiny shapes (tools/lib/tiny_model.h)
  EXPECT_EQ(info->action_dim(), static_cast<uint32_t>(kActionDim));
  ASSERT_GT(info->unnorm_keys_size(), 0);

  vla::v1::StartEpisodeRequest start;
  start.set_instruction("pick up the red block");
  start.set_unnorm_key(info->unnorm_keys(0));
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = (*client)->StartEpisode(start);
  ASSERT_TRUE(started.ok()) << clients::FormatStatus(started.status()) << server_->Log();
  for (uint32_t t = 0; t < 2; ++t) {
    vla::v1::StepRequest step;
    step.set_session_id(started->session_id());
    step.set_timestep(t);
    step.mutable_image()->set_encoded(clients::EncodePng(clients::SyntheticFrame(t)));
    absl::StatusOr<vla::v1::StepResponse> reply = (*client)->Step(step);
    ASSERT_TRUE(reply.ok()) << clients::FormatStatus(reply.status()) << server_->Log();
    ASSERT_EQ(reply->action_size(), kActionDim);
    for (float a : reply->action()) EXPECT_TRUE(std::isfinite(a));
    EXPECT_EQ(reply->tokens_size(), kActionDim);
  }
  EXPECT_TRUE(absl::StrContains(server_->Log(), "weights random (seed 1)")) << server_->Log();
}

TEST_F(RandomWeightsE2eTest, ConfigOnlyDirectoryWithoutTheFlagFailsAtStart) {
  const std::optional<int> status = RunServerExpectingExit({});
  ASSERT_TRUE(status.has_value()) << "server did not exit" << server_->Log();
  EXPECT_TRUE(WIFEXITED(*status) && WEXITSTATUS(*status) == 1) << server_->Log();
  EXPECT_TRUE(absl::StrContains(server_->Log(), "model.safetensors")) << server_->Log();
}

TEST_F(RandomWeightsE2eTest, SeedThatIsNotANumberFailsAtStart) {
  const std::optional<int> status = RunServerExpectingExit({"--random_weights_seed=one"});
  ASSERT_TRUE(status.has_value()) << "server did not exit" << server_->Log();
  EXPECT_TRUE(WIFEXITED(*status) && WEXITSTATUS(*status) == 1) << server_->Log();
  EXPECT_TRUE(absl::StrContains(server_->Log(), "--random_weights_seed=one")) << server_->Log();
}

}  // namespace
}  // namespace vla
