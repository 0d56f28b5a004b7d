// End-to-end test of build/bin/vla-loadgen against the real build/bin/vla-server with the
// embedded tiny model: 8 concurrent sessions x 3 steps with --check_isolation, then the JSON
// report is checked (counts, no errors, isolation ok). Every wait is bounded: server start
// 60 s, the loadgen run 120 s (and its own --deadline_s), shutdown 30 s.
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>

#include <chrono>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "process_util.h"
#include "test_server.h"

namespace vla {
namespace {

using vla::testing::ProcessResult;
using vla::testing::RunProcess;
using vla::testing::ServerBinary;
using vla::testing::TestServer;

constexpr auto kLoadgenTimeout = std::chrono::seconds(120);

std::string LoadgenBinary() { return std::string(VLA_BINARY_DIR) + "/bin/vla-loadgen"; }

class LoadgenE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_loadgen_e2e");
    ASSERT_FALSE(tmp_.empty());
    ASSERT_TRUE(std::filesystem::exists(ServerBinary()))
        << ServerBinary() << " is missing: build the vla-server target";
    ASSERT_TRUE(std::filesystem::exists(LoadgenBinary()))
        << LoadgenBinary() << " is missing: build the vla-loadgen target";
    server_ = std::make_unique<TestServer>(tmp_);
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
    grpc_address_ = server_->grpc_address();
  }

  void TearDown() override { vla::testing::StopServerAndCleanUp(server_, tmp_); }

  ProcessResult RunLoadgen(std::vector<std::string> args) {
    args.insert(args.begin(), {LoadgenBinary(), "--server=" + grpc_address_, "--deadline_s=100"});
    return RunProcess(args, tmp_, kLoadgenTimeout);
  }

  std::string tmp_;
  std::unique_ptr<TestServer> server_;
  std::string grpc_address_;
};

TEST_F(LoadgenE2eTest, ConcurrentSessionsMatchSoloRunsAndReportJson) {
  const std::string json_path = tmp_ + "/loadgen.json";
  const ProcessResult r =
      RunLoadgen({"--sessions=8", "--steps=3", "--check_isolation", "--json=" + json_path});
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const std::optional<std::string> text = vla::testing::ReadWholeFile(json_path);
  ASSERT_TRUE(text.has_value()) << "no " << json_path << "\n" << r.Describe();
  const nlohmann::json j = nlohmann::json::parse(*text, nullptr, /*allow_exceptions=*/false);
  ASSERT_TRUE(j.is_object()) << *text;

  EXPECT_EQ(j.at("sessions"), 8);
  EXPECT_EQ(j.at("steps_per_session"), 3);
  EXPECT_EQ(j.at("steps_ok"), 24);
  EXPECT_EQ(j.at("sessions_ok"), 8);
  EXPECT_EQ(j.at("errors").at("total"), 0) << *text;
  EXPECT_TRUE(j.at("errors").at("by_code").empty()) << *text;
  EXPECT_EQ(j.at("deadline_hit"), false);
  EXPECT_EQ(j.at("ok"), true);
  EXPECT_GT(j.at("steps_per_s").get<double>(), 0.0);
  EXPECT_NEAR(j.at("actions_per_s").get<double>(), 7 * j.at("steps_per_s").get<double>(), 1e-6);
  const nlohmann::json& e2e = j.at("latency_ms").at("end_to_end");
  EXPECT_EQ(e2e.at("count"), 24);
  EXPECT_GT(e2e.at("p50").get<double>(), 0.0);
  EXPECT_LE(e2e.at("p50").get<double>(), e2e.at("p90").get<double>());
  EXPECT_LE(e2e.at("p90").get<double>(), e2e.at("p99").get<double>());
  EXPECT_LE(e2e.at("p99").get<double>(), e2e.at("max").get<double>());
  const nlohmann::json& stages = j.at("latency_ms").at("stages");
  ASSERT_TRUE(stages.contains("total")) << *text;
  EXPECT_EQ(stages.at("total").at("count"), 24);
  ASSERT_TRUE(stages.contains("prefill")) << *text;
  // The server's total never exceeds the client's round trip.
  EXPECT_LE(stages.at("total").at("p50").get<double>(), e2e.at("max").get<double>());
  const double reuse = j.at("mean_reuse_ratio").get<double>();
  EXPECT_GE(reuse, 0.0);
  EXPECT_LE(reuse, 1.0);

  const nlohmann::json& iso = j.at("isolation");
  EXPECT_EQ(iso.at("checked"), true);
  EXPECT_EQ(iso.at("compared_steps"), 24);
  EXPECT_TRUE(iso.at("mismatches").empty()) << *text;
  EXPECT_EQ(iso.at("ok"), true);
  EXPECT_TRUE(absl::StrContains(r.out, "isolation: 24 steps compared, 0 mismatches")) << r.out;
}

// The CI bar: 64 concurrent sessions (the server batching their Steps, --max_batch=8),
// each rerun alone afterwards, every token equal. 2 steps per session: step 1 is the first that
// reuses the session's cached K/V, where a batch mixing sessions' state would show. ~45 s on an
// idle 2-core machine (BENCHMARKS.md, "Load generator"); bounded by --deadline_s and the
// process limit.
TEST_F(LoadgenE2eTest, SixtyFourSessionsMatchTheirSoloRuns) {
  const std::string json_path = tmp_ + "/loadgen64.json";
  const std::vector<std::string> args = {
      LoadgenBinary(), "--server=" + grpc_address_, "--deadline_s=240", "--sessions=64",
      "--steps=2",     "--check_isolation",         "--progress=false", "--json=" + json_path};
  const ProcessResult r = RunProcess(args, tmp_, std::chrono::seconds(300));
  ASSERT_TRUE(r.ExitedWith(0)) << r.Describe();
  const nlohmann::json j = nlohmann::json::parse(
      vla::testing::ReadWholeFile(json_path).value_or(""), nullptr, /*allow_exceptions=*/false);
  ASSERT_TRUE(j.is_object()) << r.Describe();
  EXPECT_EQ(j.at("sessions_ok"), 64) << j.dump(2);
  EXPECT_EQ(j.at("steps_ok"), 128);
  EXPECT_EQ(j.at("errors").at("total"), 0) << j.dump(2);
  EXPECT_EQ(j.at("deadline_hit"), false);
  EXPECT_EQ(j.at("isolation").at("compared_steps"), 128);
  EXPECT_TRUE(j.at("isolation").at("mismatches").empty()) << j.dump(2);
  // The sessions really overlapped: a Step waited in the server's queue longer than a prefill
  // takes (alone, the queue wait is ~1 ms).
  const nlohmann::json& stages = j.at("latency_ms").at("stages");
  EXPECT_GT(stages.at("queue").at("p50").get<double>(),
            stages.at("prefill").at("p50").get<double>())
      << j.dump(2);
  std::cerr << "64 sessions x 2 steps + isolation reruns: concurrent phase "
            << j.at("wall_s").get<double>() << " s, " << j.at("steps_per_s").get<double>()
            << " steps/s\n";
}

TEST_F(LoadgenE2eTest, RefusesNonLoopbackServer) {
  const ProcessResult r =
      RunProcess({LoadgenBinary(), "--server=10.1.2.3:50051", "--sessions=1", "--steps=1"}, tmp_,
                 std::chrono::seconds(30));
  EXPECT_TRUE(r.ExitedWith(2)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.err, "loopback")) << r.err;
}

}  // namespace
}  // namespace vla
