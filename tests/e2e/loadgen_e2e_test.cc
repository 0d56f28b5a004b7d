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

namespace vla {
namespace {

using vla::testing::ChildProcess;
using vla::testing::DescribeWaitStatus;
using vla::testing::FileTail;
using vla::testing::ProcessResult;
using vla::testing::RunProcess;

constexpr auto kReadyTimeout = std::chrono::seconds(60);
constexpr auto kShutdownTimeout = std::chrono::seconds(30);
constexpr auto kLoadgenTimeout = std::chrono::seconds(120);

std::string ServerBinary() { return std::string(VLA_BINARY_DIR) + "/bin/vla-server"; }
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
    ready_file_ = tmp_ + "/ready.json";
    log_out_ = tmp_ + "/server.out";
    log_err_ = tmp_ + "/server.err";
    server_ = ChildProcess::Spawn(
        {ServerBinary(), "--listen=127.0.0.1:0", "--metrics_listen=127.0.0.1:0",
         "--ready_file=" + ready_file_, std::string("--model=") + VLA_DEFAULT_MODEL_DIR},
        log_out_, log_err_);
    ASSERT_NE(server_, nullptr) << "fork failed";
    ASSERT_NO_FATAL_FAILURE(WaitReady());
  }

  void TearDown() override {
    if (server_ != nullptr && server_->Alive()) {
      server_->Signal(SIGTERM);
      const std::optional<int> status = server_->WaitFor(kShutdownTimeout);
      EXPECT_TRUE(status.has_value()) << "server ignored SIGTERM for 30 s" << ServerLog();
      if (status) {
        EXPECT_TRUE(WIFEXITED(*status) && WEXITSTATUS(*status) == 0)
            << "server after SIGTERM: " << DescribeWaitStatus(*status) << ServerLog();
      }
    }
    if (HasFailure()) std::cerr << ServerLog() << "\n";
    server_.reset();
    if (!tmp_.empty() && !HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  void WaitReady() {
    const auto deadline = std::chrono::steady_clock::now() + kReadyTimeout;
    while (std::chrono::steady_clock::now() < deadline) {
      if (!server_->Alive()) {
        FAIL() << "vla-server exited before it was ready: "
               << DescribeWaitStatus(server_->status().value_or(0)) << ServerLog();
      }
      if (std::optional<std::string> text = vla::testing::ReadWholeFile(ready_file_)) {
        const nlohmann::json j = nlohmann::json::parse(*text, nullptr, /*allow_exceptions=*/false);
        if (j.is_object() && j.contains("grpc") && j["grpc"].is_string()) {
          grpc_address_ = j["grpc"].get<std::string>();
          ASSERT_TRUE(absl::StartsWith(grpc_address_, "127.0.0.1:")) << *text;
          ASSERT_NE(grpc_address_, "127.0.0.1:0") << "ready file must hold the bound port";
          return;
        }
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    FAIL() << "no valid ready file " << ready_file_ << " within 60 s" << ServerLog();
  }

  std::string ServerLog() const {
    return "\n--- server stderr ---\n" + FileTail(log_err_) + "\n--- server stdout ---\n" +
           FileTail(log_out_, 1000);
  }

  ProcessResult RunLoadgen(std::vector<std::string> args) {
    args.insert(args.begin(), {LoadgenBinary(), "--server=" + grpc_address_, "--deadline_s=100"});
    return RunProcess(args, tmp_, kLoadgenTimeout);
  }

  std::string tmp_;
  std::string ready_file_;
  std::string log_out_;
  std::string log_err_;
  std::unique_ptr<ChildProcess> server_;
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

TEST_F(LoadgenE2eTest, RefusesNonLoopbackServer) {
  const ProcessResult r =
      RunProcess({LoadgenBinary(), "--server=10.1.2.3:50051", "--sessions=1", "--steps=1"}, tmp_,
                 std::chrono::seconds(30));
  EXPECT_TRUE(r.ExitedWith(2)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.err, "loopback")) << r.err;
}

}  // namespace
}  // namespace vla
