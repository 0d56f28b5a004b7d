// One real vla-server process for an e2e test: the embedded tiny model on ephemeral loopback
// ports, a ready file, and the server's logs in the test's temp dir. Every wait is bounded
// (ready 60 s, SIGTERM 30 s, then SIGKILL).
#pragma once

#include <gtest/gtest.h>
#include <signal.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "process_util.h"

namespace vla::testing {

inline std::string ServerBinary() { return std::string(VLA_BINARY_DIR) + "/bin/vla-server"; }
inline std::string ClientBinary() { return std::string(VLA_BINARY_DIR) + "/bin/vla-client"; }

// The static-camera video: VLA_VTEST_AVI, else opencv-doc's copy (deploy/install-deps.sh).
inline std::string VtestPath() {
  if (const char* p = std::getenv("VLA_VTEST_AVI"); p != nullptr && *p) return p;
  return "/usr/share/doc/opencv-doc/examples/data/vtest.avi";
}

class TestServer {
 public:
  // Spawns vla-server with its logs and ready file under `tmp`; `extra` flags are appended (a
  // later flag wins). The server runs on the CPU backend (--device=cpu) unless `extra` says
  // otherwise: the e2e tests compare tokens bit for bit across runs, modes and batches, which
  // the CPU reference guarantees; on CUDA such comparisons hold only up to bf16 rounding (the
  // verify-in-prefill rows go through the prefill's GEMMs, greedy's through the decode GEMV),
  // and tests/engine/ops checks the CUDA backend against the CPU one.
  explicit TestServer(const std::string& tmp, std::vector<std::string> extra = {})
      : ready_file_(tmp + "/ready.json"),
        log_out_(tmp + "/server.out"),
        log_err_(tmp + "/server.err") {
    std::vector<std::string> args = {ServerBinary(),
                                     "--listen=127.0.0.1:0",
                                     "--metrics_listen=127.0.0.1:0",
                                     "--ready_file=" + ready_file_,
                                     std::string("--model=") + VLA_DEFAULT_MODEL_DIR,
                                     "--device=cpu"};
    args.insert(args.end(), extra.begin(), extra.end());
    process_ = ChildProcess::Spawn(args, log_out_, log_err_);
  }
  // A server still running is stopped (SIGTERM, then SIGKILL); reaped either way.
  ~TestServer() {
    if (process_ != nullptr && process_->Alive()) (void)Stop();
  }

  // Polls for the ready file (fails fast if the server exits first) and checks that both
  // addresses are bound loopback ports. Use with ASSERT_NO_FATAL_FAILURE.
  void WaitReady() {
    ASSERT_NE(process_, nullptr) << "fork failed";
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    while (std::chrono::steady_clock::now() < deadline) {
      if (!process_->Alive()) {
        FAIL() << "vla-server exited before it was ready: "
               << DescribeWaitStatus(process_->status().value_or(0)) << Log();
      }
      if (std::optional<std::string> text = ReadWholeFile(ready_file_)) {
        const nlohmann::json j = nlohmann::json::parse(*text, nullptr, /*allow_exceptions=*/false);
        if (j.is_object() && j.contains("grpc") && j["grpc"].is_string() && j.contains("metrics") &&
            j["metrics"].is_string()) {
          grpc_address_ = j["grpc"].get<std::string>();
          metrics_address_ = j["metrics"].get<std::string>();
          ASSERT_TRUE(absl::StartsWith(grpc_address_, "127.0.0.1:")) << *text;
          ASSERT_TRUE(absl::StartsWith(metrics_address_, "127.0.0.1:")) << *text;
          ASSERT_NE(grpc_address_, "127.0.0.1:0") << "ready file must hold the bound port";
          ASSERT_NE(metrics_address_, "127.0.0.1:0") << "ready file must hold the bound port";
          return;
        }
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    FAIL() << "no valid ready file " << ready_file_ << " within 60 s" << Log();
  }

  // SIGTERM, then waits; SIGKILL if it did not exit. Returns the wait status if it exited
  // within 30 s of the SIGTERM.
  std::optional<int> Stop() {
    process_->Signal(SIGTERM);
    std::optional<int> status = process_->WaitFor(std::chrono::seconds(30));
    if (!status) {
      process_->Signal(SIGKILL);
      (void)process_->WaitFor(std::chrono::seconds(10));
    }
    return status;
  }

  // Stops the server and adds a failure unless it exited 0 on SIGTERM within 30 s.
  void StopAndExpectCleanExit() {
    if (process_ == nullptr || !process_->Alive()) return;
    const std::optional<int> status = Stop();
    EXPECT_TRUE(status.has_value()) << "server ignored SIGTERM for 30 s" << Log();
    if (status) {
      EXPECT_TRUE(WIFEXITED(*status) && WEXITSTATUS(*status) == 0)
          << "server after SIGTERM: " << DescribeWaitStatus(*status) << Log();
    }
  }

  // Waits up to `timeout` for the server to exit by itself; its wait status if it did.
  std::optional<int> WaitExit(std::chrono::milliseconds timeout) {
    if (process_ == nullptr) return std::nullopt;
    return process_->WaitFor(timeout);
  }

  // SIGKILL, as a crash would; then reaps it.
  void Kill() {
    if (process_ == nullptr) return;
    process_->Signal(SIGKILL);
    (void)process_->WaitFor(std::chrono::seconds(10));
  }

  bool Alive() { return process_ != nullptr && process_->Alive(); }
  const std::string& grpc_address() const { return grpc_address_; }
  const std::string& metrics_address() const { return metrics_address_; }
  // The tails of the server's stderr and stdout, for failure messages.
  std::string Log() const {
    return "\n--- server stderr ---\n" + FileTail(log_err_) + "\n--- server stdout ---\n" +
           FileTail(log_out_, 1000);
  }

 private:
  std::string ready_file_, log_out_, log_err_;
  std::unique_ptr<ChildProcess> process_;
  std::string grpc_address_, metrics_address_;
};

// The usual end of a test with one server and a temp dir: stops the server (a failure unless it
// exits 0 on SIGTERM), prints its logs if the test failed, and removes `tmp` if it passed.
inline void StopServerAndCleanUp(std::unique_ptr<TestServer>& server, const std::string& tmp) {
  if (server != nullptr) server->StopAndExpectCleanExit();
  const bool failed = ::testing::Test::HasFailure();
  if (failed && server != nullptr) std::cerr << server->Log() << "\n";
  server.reset();
  if (!tmp.empty() && !failed) {
    std::error_code ec;
    std::filesystem::remove_all(tmp, ec);
  }
}

}  // namespace vla::testing
