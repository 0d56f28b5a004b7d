// Unit tests of the evaluation-farm runner (clients/farm_runner.h) that need no server: the
// resume decision from the files an episode left, the step-record figures and their
// aggregation, and a farm run against a port where nothing listens (every episode fails, each
// with its error recorded, and the runner keeps going). The runs against a real server are in
// tests/e2e/farm_e2e_test.cc.
#include "clients/farm_runner.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "clients/farm_manifest.h"
#include "clients/output_format.h"
#include "clients/policy_client.h"
#include "tests/common/scoped_temp_dir.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {
namespace {

using nlohmann::json;
using ::testing::HasSubstr;
namespace fs = std::filesystem;

// A fresh temporary directory, removed with its contents at the end of the test.
class TempDir {
 public:
  TempDir() : dir_("farm") {}
  std::string path() const { return dir_.path().string(); }

 private:
  vla::testing::ScopedTempDir dir_;
};

void WriteFile(const std::string& path, const std::string& text) {
  fs::create_directories(fs::path(path).parent_path());
  std::ofstream(path, std::ios::binary) << text;
}

FarmEpisode Episode(const std::string& fields) {
  absl::StatusOr<FarmManifest> m =
      ParseFarmManifest("{\"id\": \"ep\", \"instruction\": \"pick\"" + fields + "}", "m.jsonl", "");
  EXPECT_TRUE(m.ok()) << m.status();
  return m.ok() ? m->episodes[0] : FarmEpisode();
}

// A step record as the runner writes it: StepToJson of a real reply plus episode/client_ms.
json Record(uint32_t t, double client_ms, double server_ms, uint64_t prefill, uint64_t full,
            double reuse) {
  vla::v1::StepResponse step;
  step.set_timestep(t);
  for (int i = 0; i < 7; ++i) {
    step.add_action(0.1f * i);
    step.add_tokens(31000 + i);
  }
  step.mutable_stats()->set_prefill_flops(prefill);
  step.mutable_stats()->set_full_prefill_flops(full);
  step.mutable_stats()->set_reuse_ratio(reuse);
  step.mutable_stats()->set_decode_passes(6);
  (*step.mutable_stats()->mutable_durations_ms())["total"] = server_ms;
  json r = StepToJson(step);
  r["episode"] = "ep";
  r["client_ms"] = client_ms;
  return r;
}

// An episode's files as a finished run leaves them, with `lines` step records.
void WriteFinished(const std::string& out, const json& spec, const std::string& status,
                   int summary_steps, int lines) {
  const EpisodeFiles f = FilesOf(out, "ep");
  std::string steps;
  for (int t = 0; t < lines; ++t) steps += JsonLine(Record(t, 10, 9, 50, 100, 0.5)) + "\n";
  WriteFile(f.steps, steps);
  WriteFile(f.summary,
            json({{"id", "ep"}, {"status", status}, {"episode", spec}, {"steps", summary_steps}})
                .dump(2));
}

TEST(FarmResumeTest, DecidesFromTheFilesAnEpisodeLeft) {
  TempDir tmp;
  const FarmOptions options;
  const FarmEpisode ep = Episode(", \"frames\": \"synthetic\", \"max_steps\": 2");
  const json spec = RunSpec(ep, options);
  const EpisodeFiles f = FilesOf(tmp.path(), "ep");
  EXPECT_EQ(f.steps, tmp.path() + "/episodes/ep.steps.jsonl");
  EXPECT_EQ(f.partial, tmp.path() + "/episodes/ep.steps.jsonl.partial");
  EXPECT_EQ(f.summary, tmp.path() + "/episodes/ep.summary.json");

  EpisodeInspection in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "not run yet");

  WriteFile(f.partial, JsonLine(Record(0, 1, 1, 1, 1, 0)) + "\n");
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_THAT(in.reason, HasSubstr("partial step file"));

  fs::remove(f.partial);
  WriteFile(f.steps, JsonLine(Record(0, 1, 1, 1, 1, 0)) + "\n");
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "step file without a summary");

  WriteFinished(tmp.path(), spec, "ok", 2, 2);
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kComplete) << in.reason;
  EXPECT_EQ(in.summary["status"], "ok");

  // A record missing from the step file: rerun.
  WriteFinished(tmp.path(), spec, "ok", 2, 1);
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "step file has 1 records, summary says 2");

  // The summary without its step file: rerun.
  WriteFinished(tmp.path(), spec, "ok", 2, 2);
  fs::remove(f.steps);
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "summary without a step file");

  WriteFinished(tmp.path(), spec, "failed", 0, 0);
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kFailed);

  // A truncated summary (the process died while writing it, were it not renamed into place).
  WriteFile(f.summary, "{\"id\": \"ep\", \"status\": \"o");
  in = InspectEpisode(tmp.path(), "ep", spec);
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "summary unreadable");
}

TEST(FarmResumeTest, AChangedEntryOrDefaultRunsAgain) {
  TempDir tmp;
  FarmOptions options;
  options.default_max_steps = 2;
  const FarmEpisode ep = Episode(", \"frames\": \"synthetic\"");
  WriteFinished(tmp.path(), RunSpec(ep, options), "ok", 2, 2);
  EXPECT_EQ(InspectEpisode(tmp.path(), "ep", RunSpec(ep, options)).state, EpisodeState::kComplete);
  EXPECT_EQ(RunSpec(ep, options)["max_steps"], 2);

  FarmOptions longer = options;
  longer.default_max_steps = 3;
  EpisodeInspection in = InspectEpisode(tmp.path(), "ep", RunSpec(ep, longer));
  EXPECT_EQ(in.state, EpisodeState::kToRun);
  EXPECT_EQ(in.reason, "manifest entry changed since it ran");

  const FarmEpisode other = Episode(", \"frames\": \"synthetic\", \"policy\": \"none\"");
  EXPECT_EQ(InspectEpisode(tmp.path(), "ep", RunSpec(other, options)).state, EpisodeState::kToRun);
  // An entry's own max_steps wins over the default.
  const FarmEpisode own = Episode(", \"frames\": \"synthetic\", \"max_steps\": 2");
  EXPECT_EQ(RunSpec(own, longer)["max_steps"], 2);
}

TEST(FarmFiguresTest, ReadsRecordsAndAggregatesThem) {
  absl::StatusOr<StepFigures> f = StepFiguresFromRecord(Record(3, 12.5, 11.0, 30, 120, 0.75));
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_DOUBLE_EQ(f->client_ms, 12.5);
  ASSERT_TRUE(f->server_total_ms.has_value());
  EXPECT_DOUBLE_EQ(*f->server_total_ms, 11.0);
  EXPECT_EQ(f->prefill_flops, 30u);
  EXPECT_EQ(f->full_prefill_flops, 120u);
  EXPECT_DOUBLE_EQ(f->reuse_ratio, 0.75);
  EXPECT_DOUBLE_EQ(f->decode_passes, 6);

  json no_client = Record(0, 1, 1, 1, 1, 0);
  no_client.erase("client_ms");
  EXPECT_THAT(std::string(StepFiguresFromRecord(no_client).status().message()),
              HasSubstr("\"client_ms\""));
  json bad_flops = Record(0, 1, 1, 1, 1, 0);
  bad_flops["prefill_flops"] = -3;
  EXPECT_FALSE(StepFiguresFromRecord(bad_flops).ok());

  std::vector<StepFigures> steps;
  for (int i = 1; i <= 100; ++i) {
    StepFigures s;
    s.client_ms = i;
    s.server_total_ms = i - 0.5;
    s.reuse_ratio = i <= 50 ? 0.0 : 0.5;
    s.prefill_flops = 75;
    s.full_prefill_flops = 100;
    s.decode_passes = 2;
    steps.push_back(s);
  }
  const json a = AggregateSteps(steps);
  EXPECT_EQ(a["steps"], 100);
  EXPECT_DOUBLE_EQ(a["mean_reuse_ratio"].get<double>(), 0.25);
  EXPECT_DOUBLE_EQ(a["flops_saved"].get<double>(), 0.25);
  EXPECT_EQ(a["prefill_flops"], 7500u);
  EXPECT_DOUBLE_EQ(a["mean_decode_passes"].get<double>(), 2.0);
  EXPECT_DOUBLE_EQ(a["latency_ms"]["client"]["p50"].get<double>(), 50.0);
  EXPECT_DOUBLE_EQ(a["latency_ms"]["client"]["p90"].get<double>(), 90.0);
  EXPECT_DOUBLE_EQ(a["latency_ms"]["client"]["p99"].get<double>(), 99.0);
  EXPECT_DOUBLE_EQ(a["latency_ms"]["server_total"]["p99"].get<double>(), 98.5);

  const json none = AggregateSteps({});
  EXPECT_EQ(none["steps"], 0);
  EXPECT_DOUBLE_EQ(none["flops_saved"].get<double>(), 0.0);
}

// A real client on a port with no server: every episode fails with its own error recorded,
// and the runner finishes the farm.
TEST(FarmRunTest, RecordsEveryEpisodesFailureAndKeepsGoing) {
  TempDir tmp;
  const std::string manifest_text =
      "{\"id\": \"rpc\", \"frames\": \"synthetic\", \"instruction\": \"x\", \"max_steps\": 2}\n"
      "{\"id\": \"missing\", \"video\": \"no/such.avi\", \"instruction\": \"x\"}\n"
      "{\"id\": \"endless\", \"frames\": \"synthetic\", \"instruction\": \"x\"}\n"
      "{\"id\": \"notdir\", \"frame_dir\": \"m.jsonl\", \"instruction\": \"x\"}\n";
  WriteFile(tmp.path() + "/m.jsonl", manifest_text);
  absl::StatusOr<FarmManifest> manifest = LoadFarmManifest(tmp.path() + "/m.jsonl");
  ASSERT_TRUE(manifest.ok()) << manifest.status();

  ClientOptions co;
  co.connect_timeout = absl::ZeroDuration();  // Do not wait: nothing listens there.
  co.rpc_timeout = absl::Seconds(5);
  absl::StatusOr<std::unique_ptr<PolicyClient>> client = PolicyClient::Connect("127.0.0.1:1", co);
  ASSERT_TRUE(client.ok()) << client.status();

  FarmOptions options;
  options.out_dir = tmp.path() + "/out";
  options.concurrency = 2;
  std::vector<std::string> log;
  options.log = [&](const std::string& line) { log.push_back(line); };
  absl::StatusOr<FarmRunResult> r = RunFarm(**client, *manifest, options);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->episodes, 4);
  EXPECT_EQ(r->ran, 4);
  EXPECT_EQ(r->ran_failed, 4);
  EXPECT_EQ(r->failed, 4);
  EXPECT_EQ(r->complete, 0);
  EXPECT_EQ(r->pending, 0);
  EXPECT_EQ(log.size(), 4u);

  const auto error_of = [&](const std::string& id) {
    std::ifstream in_file(FilesOf(options.out_dir, id).summary);
    const json s = json::parse(in_file, nullptr, false);
    EXPECT_EQ(s.value("status", ""), "failed") << id;
    EXPECT_EQ(s.value("steps", -1), 0) << id;
    EXPECT_TRUE(fs::exists(FilesOf(options.out_dir, id).steps)) << id;
    EXPECT_FALSE(fs::exists(FilesOf(options.out_dir, id).partial)) << id;
    return s.value("error", json::object());
  };
  EXPECT_EQ(error_of("rpc")["code"], "UNAVAILABLE");
  EXPECT_THAT(error_of("rpc")["message"].get<std::string>(), HasSubstr("StartEpisode"));
  EXPECT_EQ(error_of("missing")["code"], "NOT_FOUND");
  EXPECT_THAT(error_of("missing")["message"].get<std::string>(), HasSubstr("no/such.avi"));
  EXPECT_EQ(error_of("endless")["code"], "INVALID_ARGUMENT");
  EXPECT_THAT(error_of("endless")["message"].get<std::string>(), HasSubstr("max_steps is needed"));
  EXPECT_EQ(error_of("notdir")["code"], "INVALID_ARGUMENT");
  EXPECT_THAT(error_of("notdir")["message"].get<std::string>(), HasSubstr("is not a directory"));

  std::ifstream farm_in(options.out_dir + "/farm_summary.json");
  const json farm = json::parse(farm_in, nullptr, false);
  ASSERT_TRUE(farm.is_object());
  EXPECT_EQ(farm["failed"], 4);
  EXPECT_EQ(farm["failures"].size(), 4u);
  EXPECT_EQ(farm["this_run"]["failed"], 4);
  EXPECT_EQ(farm["complete_episodes"]["steps"], 0);

  // Failed episodes are skipped when asked, else run again.
  options.rerun_failed = false;
  r = RunFarm(**client, *manifest, options);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->skipped, 4);
  EXPECT_EQ(r->ran, 0);
  options.rerun_failed = true;
  options.max_episodes = 1;
  r = RunFarm(**client, *manifest, options);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->ran, 1);
  EXPECT_EQ(r->failed, 4);
}

}  // namespace
}  // namespace vla::clients
