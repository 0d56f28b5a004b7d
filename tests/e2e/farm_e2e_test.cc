// End-to-end test of `vla-client farm` against the real vla-server (embedded tiny model): a
// five-episode manifest (synthetic frames, a second seed with VLA-Cache, vtest.avi with
// verified decoding, a directory of PNGs with policy none, and a video that does not exist)
// is run in four invocations — limited to two episodes, SIGKILLed in the middle of an episode,
// interrupted with SIGINT, then resumed to the end — and the files are checked after each:
// complete episodes are skipped and left byte-identical, a killed or interrupted episode is
// rerun from its first step, every step file holds each timestep exactly once, the broken
// episode's error is recorded without stopping the farm, and the summaries agree with the step
// records. Every wait is bounded (each farm run 180 s, a kill's wait for a first step 120 s).
#include <gtest/gtest.h>
#include <signal.h>

#include <chrono>
#include <filesystem>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_split.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"

namespace vla {
namespace {

using nlohmann::json;
using vla::testing::ChildProcess;
using vla::testing::ClientBinary;
using vla::testing::ProcessResult;
using vla::testing::ReadWholeFile;
using vla::testing::RunProcess;
using vla::testing::TestServer;
using vla::testing::VtestPath;
namespace fs = std::filesystem;

constexpr auto kFarmTimeout = std::chrono::seconds(180);
constexpr int kVideoSteps = 12;
const char kInstruction[] = "pick up the black bowl and place it on the plate";

// The JSON objects of a JSON-lines file (a line that does not parse becomes a null).
std::vector<json> ReadLines(const std::string& path) {
  std::vector<json> out;
  const std::optional<std::string> text = ReadWholeFile(path);
  if (!text) return out;
  for (absl::string_view line : absl::StrSplit(*text, '\n', absl::SkipEmpty())) {
    out.push_back(json::parse(line, nullptr, /*allow_exceptions=*/false));
  }
  return out;
}

json ReadJson(const std::string& path) {
  return json::parse(ReadWholeFile(path).value_or(""), nullptr, /*allow_exceptions=*/false);
}

class FarmE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_farm_e2e");
    ASSERT_FALSE(tmp_.empty());
    ASSERT_TRUE(fs::exists(ClientBinary())) << ClientBinary() << " is missing";
    ASSERT_TRUE(fs::exists(VtestPath()))
        << VtestPath() << " is missing: install Debian's opencv-doc (deploy/install-deps.sh) "
        << "or point VLA_VTEST_AVI at a video";
    server_ = std::make_unique<TestServer>(tmp_);
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
    out_ = tmp_ + "/out";
    manifest_ = tmp_ + "/farm/manifest.jsonl";
    ASSERT_NO_FATAL_FAILURE(WriteManifest());
  }

  void TearDown() override { vla::testing::StopServerAndCleanUp(server_, tmp_); }

  // The manifest, and its frame directory (3 PNGs) next to it, named relative to it.
  void WriteManifest() {
    fs::create_directories(tmp_ + "/farm/frames");
    for (int i = 0; i < 3; ++i) {
      const std::string png = clients::EncodePng(clients::SyntheticFrame(i, 224, 224, 11));
      ASSERT_FALSE(png.empty());
      std::ofstream(tmp_ + "/farm/frames/f" + std::to_string(i) + ".png", std::ios::binary) << png;
    }
    const auto entry = [](json j) {
      j["instruction"] = kInstruction;
      j["unnorm_key"] = "bridge_orig";
      return j.dump() + "\n";
    };
    std::ofstream m(manifest_);
    m << "# farm e2e manifest\n"
      << entry({{"id", "syn-0"}, {"frames", "synthetic"}, {"max_steps", 3}})
      << entry({{"id", "syn-7"},
                {"frames", "synthetic:7"},
                {"policy", "vla_cache"},
                {"params", {{"vla_cache_top_k", 100}}},
                {"max_steps", 3}})
      << entry({{"id", "video"},
                {"video", VtestPath()},
                {"decode_mode", "verify"},
                {"max_steps", kVideoSteps}})
      << "\n"
      << entry({{"id", "dir"}, {"frame_dir", "frames"}, {"policy", "none"}})
      << entry({{"id", "broken"}, {"video", "no-such-video.avi"}, {"max_steps", 2}});
  }

  std::vector<std::string> FarmArgs(std::vector<std::string> extra) {
    std::vector<std::string> args = {ClientBinary(),
                                     "--server=" + server_->grpc_address(),
                                     "--timeout_s=60",
                                     "farm",
                                     "--manifest=" + manifest_,
                                     "--out_dir=" + out_};
    args.insert(args.end(), extra.begin(), extra.end());
    return args;
  }

  ProcessResult Farm(std::vector<std::string> extra) {
    return RunProcess(FarmArgs(std::move(extra)), tmp_, kFarmTimeout);
  }

  std::string Steps(const std::string& id) { return out_ + "/episodes/" + id + ".steps.jsonl"; }
  std::string Partial(const std::string& id) { return Steps(id) + ".partial"; }
  std::string Summary(const std::string& id) { return out_ + "/episodes/" + id + ".summary.json"; }

  // Starts a farm run of the remaining episodes one at a time, waits until the video episode
  // has written its first step record in this run (the partial file of an earlier run is
  // truncated first, and a new record differs from the old one in its timings), and sends
  // `sig`. Returns the run's wait status.
  std::optional<int> RunAndSignalDuringVideo(int sig, const std::string& name) {
    const std::string earlier = ReadWholeFile(Partial("video")).value_or("");
    std::unique_ptr<ChildProcess> child = ChildProcess::Spawn(
        FarmArgs({"--concurrency=1"}), tmp_ + "/" + name + ".out", tmp_ + "/" + name + ".err");
    EXPECT_NE(child, nullptr);
    if (child == nullptr) return std::nullopt;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
    bool started = false;
    while (!started && std::chrono::steady_clock::now() < deadline && child->Alive()) {
      started = !ReadLines(Partial("video")).empty() &&
                ReadWholeFile(Partial("video")).value_or("") != earlier;
      if (!started) std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    EXPECT_TRUE(started) << "the video episode wrote no step within 120 s\n"
                         << vla::testing::FileTail(tmp_ + "/" + name + ".out")
                         << vla::testing::FileTail(tmp_ + "/" + name + ".err");
    child->Signal(sig);
    std::optional<int> status = child->WaitFor(std::chrono::seconds(60));
    EXPECT_TRUE(status.has_value()) << "the farm run did not end within 60 s of signal " << sig;
    return status;
  }

  std::string tmp_, out_, manifest_;
  std::unique_ptr<TestServer> server_;
};

// Checks one complete episode's files: `steps` records with timesteps 0..steps-1 once each,
// all naming the episode, and a summary that agrees with them.
void ExpectComplete(const std::string& id, const std::string& steps_path,
                    const std::string& summary_path, int steps, const std::string& policy) {
  SCOPED_TRACE(id);
  const std::vector<json> records = ReadLines(steps_path);
  ASSERT_EQ(static_cast<int>(records.size()), steps);
  double reuse = 0;
  uint64_t prefill = 0, full = 0;
  for (int t = 0; t < steps; ++t) {
    const json& r = records[t];
    ASSERT_TRUE(r.is_object()) << "record " << t;
    EXPECT_EQ(r.at("episode"), id);
    EXPECT_EQ(r.at("timestep"), t);
    EXPECT_EQ(r.at("action").size(), 7u);
    EXPECT_EQ(r.at("tokens").size(), 7u);
    EXPECT_GT(r.at("client_ms").get<double>(), 0.0);
    EXPECT_TRUE(r.at("durations_ms").contains("total"));
    EXPECT_FALSE(r.contains("reused_indices"));
    reuse += r.at("reuse_ratio").get<double>();
    prefill += r.at("prefill_flops").get<uint64_t>();
    full += r.at("full_prefill_flops").get<uint64_t>();
  }
  const json s = ReadJson(summary_path);
  ASSERT_TRUE(s.is_object());
  EXPECT_EQ(s.at("status"), "ok");
  EXPECT_FALSE(s.contains("error"));
  EXPECT_EQ(s.at("id"), id);
  EXPECT_EQ(s.at("steps"), steps);
  EXPECT_EQ(s.at("steps_requested"), steps);
  EXPECT_EQ(s.at("frames_ended_early"), false);
  EXPECT_EQ(s.at("policy"), policy);
  EXPECT_EQ(s.at("unnorm_key"), "bridge_orig");
  EXPECT_EQ(s.at("session_id").get<std::string>().size(), 32u);
  EXPECT_NEAR(s.at("mean_reuse_ratio").get<double>(), reuse / steps, 1e-9);
  EXPECT_EQ(s.at("prefill_flops").get<uint64_t>(), prefill);
  EXPECT_EQ(s.at("full_prefill_flops").get<uint64_t>(), full);
  EXPECT_NEAR(s.at("flops_saved").get<double>(), 1.0 - static_cast<double>(prefill) / full, 1e-9);
  const json& client = s.at("latency_ms").at("client");
  EXPECT_EQ(client.at("count"), steps);
  EXPECT_LE(client.at("p50").get<double>(), client.at("p90").get<double>());
  EXPECT_LE(client.at("p90").get<double>(), client.at("p99").get<double>());
  EXPECT_EQ(s.at("latency_ms").at("server_total").at("count"), steps);
  if (policy == "none") {
    EXPECT_EQ(reuse, 0.0);
    EXPECT_EQ(prefill, full);
  }
}

TEST_F(FarmE2eTest, RunsKilledAndInterruptedFarmsToTheEndSkippingCompleteEpisodes) {
  // 1. Two episodes only: syn-0 and syn-7, in manifest order; the rest stay pending (exit 3).
  ProcessResult r = Farm({"--concurrency=2", "--max_episodes=2"});
  ASSERT_TRUE(r.ExitedWith(3)) << r.Describe();
  ExpectComplete("syn-0", Steps("syn-0"), Summary("syn-0"), 3, "infoentropy");
  ExpectComplete("syn-7", Steps("syn-7"), Summary("syn-7"), 3, "vla_cache");
  for (const char* id : {"video", "dir", "broken"}) {
    EXPECT_FALSE(fs::exists(Summary(id))) << id;
    EXPECT_FALSE(fs::exists(Partial(id))) << id;
  }
  json farm = ReadJson(out_ + "/farm_summary.json");
  EXPECT_EQ(farm.at("complete"), 2) << farm.dump(2);
  EXPECT_EQ(farm.at("pending"), 3);
  EXPECT_EQ(farm.at("this_run").at("ran"), 2);
  std::map<std::string, std::string> done_files;
  for (const std::string id : {"syn-0", "syn-7"}) {
    done_files[Steps(id)] = ReadWholeFile(Steps(id)).value_or("");
    done_files[Summary(id)] = ReadWholeFile(Summary(id)).value_or("");
  }

  // 2. Killed (SIGKILL) while the video episode runs: a partial step file, no summary.
  const std::optional<int> killed = RunAndSignalDuringVideo(SIGKILL, "killed");
  ASSERT_TRUE(killed.has_value());
  EXPECT_TRUE(WIFSIGNALED(*killed) && WTERMSIG(*killed) == SIGKILL);
  EXPECT_TRUE(fs::exists(Partial("video")));
  EXPECT_FALSE(fs::exists(Summary("video")));
  EXPECT_FALSE(fs::exists(Steps("video")));
  EXPECT_LT(ReadLines(Partial("video")).size(), static_cast<size_t>(kVideoSteps));

  // 3. Interrupted (SIGINT) in the video episode again: it stops after the current step, leaves
  //    the episode partial and says so (exit 3, pending).
  const std::optional<int> interrupted = RunAndSignalDuringVideo(SIGINT, "interrupted");
  ASSERT_TRUE(interrupted.has_value());
  EXPECT_TRUE(WIFEXITED(*interrupted) && WEXITSTATUS(*interrupted) == 3)
      << vla::testing::DescribeWaitStatus(*interrupted) << "\n"
      << vla::testing::FileTail(tmp_ + "/interrupted.out")
      << vla::testing::FileTail(tmp_ + "/interrupted.err");
  EXPECT_TRUE(fs::exists(Partial("video")));
  EXPECT_FALSE(fs::exists(Summary("video")));
  farm = ReadJson(out_ + "/farm_summary.json");
  EXPECT_EQ(farm.at("this_run").at("interrupted"), 1) << farm.dump(2);
  EXPECT_EQ(farm.at("this_run").at("skipped"), 2);

  // A stale step file without a summary (as a crash between the rename and the summary would
  // leave it): rerun and replaced.
  std::ofstream(Steps("dir")) << "{\"timestep\": 0, \"episode\": \"dir\"}\n";

  // 4. Resumed to the end: the two complete episodes are skipped, the others run from step 0,
  //    the broken one fails with its error recorded (exit 1).
  r = Farm({"--concurrency=2"});
  ASSERT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.out, "skip syn-0 (complete)")) << r.out;
  EXPECT_TRUE(absl::StrContains(r.out, "skip syn-7 (complete)")) << r.out;
  EXPECT_TRUE(absl::StrContains(r.out, "rerun video (partial step file from an interrupted run)"))
      << r.out;
  EXPECT_TRUE(absl::StrContains(r.out, "rerun dir (step file without a summary)")) << r.out;
  for (const auto& [path, bytes] : done_files) {
    EXPECT_EQ(ReadWholeFile(path).value_or(""), bytes) << path << " changed";
  }
  ExpectComplete("video", Steps("video"), Summary("video"), kVideoSteps, "infoentropy");
  EXPECT_EQ(ReadJson(Summary("video")).at("decode_mode"), "DECODE_MODE_VERIFY");
  ExpectComplete("dir", Steps("dir"), Summary("dir"), 3, "none");
  for (const char* id : {"syn-0", "syn-7", "video", "dir", "broken"}) {
    EXPECT_FALSE(fs::exists(Partial(id))) << id;
  }
  const json broken = ReadJson(Summary("broken"));
  EXPECT_EQ(broken.at("status"), "failed");
  EXPECT_EQ(broken.at("steps"), 0);
  EXPECT_EQ(broken.at("error").at("code"), "NOT_FOUND");
  EXPECT_TRUE(
      absl::StrContains(broken.at("error").at("message").get<std::string>(), "no-such-video.avi"));

  farm = ReadJson(out_ + "/farm_summary.json");
  ASSERT_TRUE(farm.is_object());
  EXPECT_EQ(farm.at("episodes"), 5) << farm.dump(2);
  EXPECT_EQ(farm.at("complete"), 4);
  EXPECT_EQ(farm.at("failed"), 1);
  EXPECT_EQ(farm.at("pending"), 0);
  EXPECT_EQ(farm.at("failures").size(), 1u);
  EXPECT_EQ(farm.at("failures")[0].at("id"), "broken");
  EXPECT_EQ(farm.at("this_run").at("skipped"), 2);
  EXPECT_EQ(farm.at("this_run").at("ran"), 3);
  EXPECT_EQ(farm.at("this_run").at("ok"), 2);
  EXPECT_EQ(farm.at("this_run").at("failed"), 1);
  EXPECT_EQ(farm.at("complete_episodes").at("steps"), 3 + 3 + kVideoSteps + 3);
  const json& by_policy = farm.at("by_policy");
  EXPECT_EQ(by_policy.at("infoentropy").at("episodes"), 2);
  EXPECT_EQ(by_policy.at("infoentropy").at("steps"), 3 + kVideoSteps);
  EXPECT_EQ(by_policy.at("vla_cache").at("episodes"), 1);
  EXPECT_EQ(by_policy.at("none").at("flops_saved"), 0.0);

  // 5. Nothing left to do but the failed episode, skipped on request: no file changes.
  const std::string before = ReadWholeFile(Steps("video")).value_or("");
  r = Farm({"--rerun_failed=false"});
  ASSERT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_EQ(ReadJson(out_ + "/farm_summary.json").at("this_run").at("skipped"), 5);
  EXPECT_EQ(ReadWholeFile(Steps("video")).value_or(""), before);
}

TEST(FarmManifestE2eTest, ABadManifestLineIsNamedAndNothingRuns) {
  const std::string tmp = vla::testing::MakeTempDir("vla_farm_e2e_bad");
  ASSERT_FALSE(tmp.empty());
  std::ofstream(tmp + "/m.jsonl")
      << "{\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"x\"}\n"
      << "{\"id\": \"b\", \"frames\": \"synthetic\", \"instruction\": \"x\", \"max_step\": 3}\n";
  // No server at all: the manifest is parsed before connecting.
  const ProcessResult r = RunProcess({ClientBinary(), "--server=127.0.0.1:1", "farm",
                                      "--manifest=" + tmp + "/m.jsonl", "--out_dir=" + tmp + "/o"},
                                     tmp, std::chrono::seconds(30));
  EXPECT_TRUE(r.ExitedWith(2)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.err, "m.jsonl:2 (episode \"b\"): unknown key \"max_step\""))
      << r.err;
  EXPECT_FALSE(fs::exists(tmp + "/o"));
  std::error_code ec;
  fs::remove_all(tmp, ec);
}

}  // namespace
}  // namespace vla
