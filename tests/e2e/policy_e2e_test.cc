// Every reuse policy over whole episodes through the real vla-server and vla-client binaries
// (embedded tiny model): the synthetic episode and a real static-camera video (OpenCV's
// vtest.avi, Debian package opencv-doc, installed by deploy/install-deps.sh). And the overlay
// pictures of `vla-client episode --overlay_dir`.
//
// Kept short (5 steps per episode, one server per test) so that CI stays fast; the exactness of
// reuse and the FLOPs of each plan are checked in process by tests/episode/.
#include <gtest/gtest.h>
#include <signal.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_split.h"
#include "clients/overlay.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"

namespace vla {
namespace {

using vla::testing::ProcessResult;
using vla::testing::RunProcess;
using vla::testing::ServerBinary;
using vla::testing::TestServer;

constexpr int kSteps = 5;
constexpr int kVisualTokens = 256;
const char kInstruction[] = "pick up the black bowl and place it on the plate";

using vla::testing::ClientBinary;
using vla::testing::VtestPath;

class E2eBase : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_policy_e2e");
    ASSERT_FALSE(tmp_.empty());
    ASSERT_TRUE(std::filesystem::exists(ServerBinary())) << ServerBinary();
    ASSERT_TRUE(std::filesystem::exists(ClientBinary())) << ClientBinary();
    ASSERT_TRUE(std::filesystem::exists(VtestPath()))
        << VtestPath() << " is missing: install Debian's opencv-doc (deploy/install-deps.sh) "
        << "or point VLA_VTEST_AVI at a static-camera video";
    server_ = std::make_unique<TestServer>(tmp_);
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
    address_ = server_->grpc_address();
  }
  void TearDown() override {
    if (HasFailure() && server_) std::cerr << server_->Log() << "\n";
    server_.reset();
    if (!HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  ProcessResult Episode(const std::string& policy, const std::string& frames,
                        std::vector<std::string> extra = {}) {
    std::vector<std::string> args = {ClientBinary(),
                                     "--server=" + address_,
                                     "--timeout_s=120",
                                     "episode",
                                     "--frames=" + frames,
                                     "--steps=" + std::to_string(kSteps),
                                     "--json",
                                     "--policy=" + policy,
                                     std::string("--instruction=") + kInstruction,
                                     "--unnorm_key=bridge_orig"};
    args.insert(args.end(), extra.begin(), extra.end());
    return RunProcess(args, tmp_, std::chrono::seconds(300));
  }

  std::string tmp_;
  std::unique_ptr<TestServer> server_;
  std::string address_;
};

std::vector<nlohmann::json> Lines(const std::string& out) {
  std::vector<nlohmann::json> lines;
  for (absl::string_view l : absl::StrSplit(out, '\n', absl::SkipWhitespace())) {
    lines.push_back(nlohmann::json::parse(l, nullptr, false));
  }
  return lines;
}

// The per-step contract of issue 10 for one episode of `policy`.
void CheckEpisode(const std::string& policy, const ProcessResult& r) {
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const std::vector<nlohmann::json> lines = Lines(r.out);
  ASSERT_EQ(static_cast<int>(lines.size()), kSteps) << r.out;
  for (int t = 0; t < kSteps; ++t) {
    SCOPED_TRACE("t=" + std::to_string(t) + ": " + r.out);
    const nlohmann::json& j = lines[t];
    ASSERT_TRUE(j.is_object());
    EXPECT_EQ(j["timestep"].get<int>(), t);
    const int reused = j["reused"].get<int>();
    EXPECT_EQ(reused + j["recomputed"].get<int>(), kVisualTokens);
    EXPECT_EQ(static_cast<int>(j["reused_indices"].size()), reused);
    const double flops = j["prefill_flops"].get<double>();
    const double full = j["full_prefill_flops"].get<double>();
    EXPECT_GT(flops, 0);
    // FastV and SparseVLM prune within the step (the server's default): step 0 drops tokens
    // too ("reused" counts the tokens not computed in at least one layer).
    const bool in_step = policy == "fastv" || policy == "sparsevlm";
    if (t == 0 && !in_step) EXPECT_EQ(reused, 0) << "step 0 has nothing to reuse";
    if (policy == "none") EXPECT_EQ(reused, 0) << "policy none reuses nothing";
    if (policy != "none" && (t > 0 || in_step)) {
      EXPECT_GT(reused, 0) << "a static camera should let " << policy << " skip tokens";
    }
    // The plan's FLOPs: a full prefill exactly when nothing is skipped, less otherwise
    // (tests/episode/reuse_exactness_test.cc checks the exact count per plan).
    if (reused == 0) {
      EXPECT_EQ(flops, full);
    } else {
      EXPECT_LT(flops, full);
    }
  }
}

class PolicyEpisodeE2eTest : public E2eBase, public ::testing::WithParamInterface<const char*> {};

TEST_P(PolicyEpisodeE2eTest, SyntheticEpisodeAndStaticCameraVideo) {
  const std::string policy = GetParam();
  {
    SCOPED_TRACE("synthetic");
    CheckEpisode(policy, Episode(policy, "synthetic"));
  }
  {
    SCOPED_TRACE("vtest.avi");
    CheckEpisode(policy, Episode(policy, VtestPath()));
  }
}

INSTANTIATE_TEST_SUITE_P(AllPolicies, PolicyEpisodeE2eTest,
                         ::testing::Values("none", "infoentropy", "visual_entropy",
                                           "attention_entropy", "static_combined", "vla_cache",
                                           "fastv", "sparsevlm"),
                         [](const ::testing::TestParamInfo<const char*>& info) {
                           return std::string(info.param);
                         });

class OverlayE2eTest : public E2eBase {};

// "Greenness" of a patch of an overlay picture (scale 2: patch k is a 28x28 square).
double Greenness(const cv::Mat& rgb, int k) {
  const cv::Rect r((k % 16) * 28 + 2, (k / 16) * 28 + 2, 24, 24);
  const cv::Scalar m = cv::mean(rgb(r));
  return m[1] - 0.5 * (m[0] + m[2]);
}

TEST_F(OverlayE2eTest, OnePngPerStepTintedByRole) {
  const std::string dir = tmp_ + "/overlays";
  const ProcessResult r = Episode("infoentropy", VtestPath(), {"--overlay_dir=" + dir});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const std::vector<nlohmann::json> lines = Lines(r.out);
  ASSERT_EQ(static_cast<int>(lines.size()), kSteps);
  std::vector<cv::Mat> pictures;
  for (int t = 0; t < kSteps; ++t) {
    const std::string path = dir + "/" + clients::OverlayFileName(t);
    std::optional<std::string> bytes = vla::testing::ReadWholeFile(path);
    ASSERT_TRUE(bytes.has_value()) << path << " was not written";
    const cv::Mat rgb = clients::DecodeToRgb(*bytes);
    ASSERT_FALSE(rgb.empty()) << path << " is not a decodable PNG";
    EXPECT_EQ(rgb.cols, 448);
    EXPECT_GT(rgb.rows, 448) << "the legend strip is below the image";
    pictures.push_back(rgb);
  }
  // Reused patches of the last step are tinted green; in step 0 (nothing reused) they are not.
  const nlohmann::json& last = lines.back();
  ASSERT_GT(last["reused"].get<int>(), 0);
  double tinted = 0, plain = 0;
  for (const nlohmann::json& k : last["reused_indices"]) {
    tinted += Greenness(pictures.back(), k.get<int>());
    plain += Greenness(pictures.front(), k.get<int>());
  }
  const double n = static_cast<double>(last["reused_indices"].size());
  EXPECT_GT(tinted / n, plain / n + 20) << "reused patches should be tinted green";
}

}  // namespace
}  // namespace vla
