// Unit tests of the evaluation-farm manifest parser (clients/farm_manifest.h): both forms,
// every field, path resolution, and an error naming the line and key for each kind of mistake.
#include "clients/farm_manifest.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <string>

#include "vla/v1/policy.pb.h"

namespace vla::clients {
namespace {

using ::testing::HasSubstr;

// The error message of parsing `text` as "m.jsonl"; fails the test if it parses.
std::string ErrorOf(const std::string& text) {
  absl::StatusOr<FarmManifest> m = ParseFarmManifest(text, "m.jsonl", "/data");
  EXPECT_FALSE(m.ok()) << text;
  if (m.ok()) return "";
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();
  return std::string(m.status().message());
}

TEST(FarmManifestTest, ParsesJsonLinesWithCommentsAndEveryField) {
  const std::string text =
      "# an evaluation farm\n"
      "{\"id\": \"ep-1\", \"frames\": \"synthetic\", \"instruction\": \"pick up the bowl\","
      " \"max_steps\": 5}\n"
      "\n"
      "   # indented comment\n"
      "{\"id\": \"ep.2\", \"video\": \"videos/a.avi\", \"instruction\": \"open the drawer\","
      " \"unnorm_key\": \"bridge_orig\", \"policy\": \"vla-cache\", \"params\": "
      "{\"vla_cache_top_k\":"
      " 100, \"similarity_threshold\": 0.99}, \"decode_mode\": \"relaxed\", \"relaxed_bins\": "
      "4}\r\n"
      "{\"id\": \"ep_3\", \"frame_dir\": \"/abs/frames\", \"instruction\": \"x\","
      " \"params\": \"k1=40,k2=60\", \"policy\": \"none\"}\n";
  absl::StatusOr<FarmManifest> m = ParseFarmManifest(text, "m.jsonl", "/data/farm");
  ASSERT_TRUE(m.ok()) << m.status();
  ASSERT_EQ(m->episodes.size(), 3u);

  const FarmEpisode& a = m->episodes[0];
  EXPECT_EQ(a.id, "ep-1");
  EXPECT_EQ(a.frames, "synthetic");
  EXPECT_EQ(a.frames_kind, FramesKind::kAny);
  EXPECT_EQ(a.start.instruction(), "pick up the bowl");
  EXPECT_EQ(a.start.unnorm_key(), "");
  EXPECT_EQ(a.start.policy(), vla::v1::POLICY_UNSPECIFIED);
  EXPECT_EQ(a.start.decode_mode(), vla::v1::DECODE_MODE_UNSPECIFIED);
  EXPECT_EQ(a.max_steps, 5);
  EXPECT_EQ(a.line, 2);

  const FarmEpisode& b = m->episodes[1];
  EXPECT_EQ(b.frames, "/data/farm/videos/a.avi");  // Relative to the manifest's directory.
  EXPECT_EQ(b.frames_kind, FramesKind::kVideo);
  EXPECT_EQ(b.start.unnorm_key(), "bridge_orig");
  EXPECT_EQ(b.start.policy(), vla::v1::POLICY_VLA_CACHE);
  EXPECT_EQ(b.start.params().vla_cache_top_k(), 100u);
  EXPECT_DOUBLE_EQ(b.start.params().similarity_threshold(), 0.99);
  EXPECT_FALSE(b.start.params().has_k1());
  EXPECT_EQ(b.start.decode_mode(), vla::v1::DECODE_MODE_RELAXED);
  EXPECT_EQ(b.start.relaxed_bins(), 4u);
  EXPECT_EQ(b.max_steps, 0);
  EXPECT_EQ(b.line, 5);

  const FarmEpisode& c = m->episodes[2];
  EXPECT_EQ(c.frames, "/abs/frames");
  EXPECT_EQ(c.frames_kind, FramesKind::kDirectory);
  EXPECT_EQ(c.start.params().k1(), 40u);
  EXPECT_EQ(c.start.params().k2(), 60u);
  EXPECT_EQ(c.start.policy(), vla::v1::POLICY_NONE);
  EXPECT_TRUE(c.start.session_id().empty());
}

TEST(FarmManifestTest, ParsesAJsonArrayAndAnEpisodesObject) {
  const std::string array =
      "[\n  {\"id\": \"a\", \"frames\": \"synthetic:7\", \"instruction\": \"x\"},\n"
      "  {\"id\": \"b\", \"frames\": \"clip.mp4\", \"instruction\": \"y\"}\n]\n";
  absl::StatusOr<FarmManifest> m = ParseFarmManifest(array, "m.json", "/base");
  ASSERT_TRUE(m.ok()) << m.status();
  ASSERT_EQ(m->episodes.size(), 2u);
  EXPECT_EQ(m->episodes[0].frames, "synthetic:7");
  EXPECT_EQ(m->episodes[1].frames, "/base/clip.mp4");
  EXPECT_EQ(m->episodes[1].line, 2);

  absl::StatusOr<FarmManifest> o = ParseFarmManifest(
      "{\"episodes\": [{\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"x\"}]}",
      "m.json", "");
  ASSERT_TRUE(o.ok()) << o.status();
  ASSERT_EQ(o->episodes.size(), 1u);
  EXPECT_EQ(o->episodes[0].id, "a");
}

TEST(FarmManifestTest, ABadLineNamesItsLineAndTheProblem) {
  const std::string good = "{\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"x\"}\n";
  EXPECT_THAT(ErrorOf(good + "\n{\"id\": \"b\", \"frames\": \"synthetic\",\n"),
              HasSubstr("m.jsonl:3: not valid JSON: parse error"));
  EXPECT_THAT(ErrorOf(good + "{\"id\": \"b\", \"frames\": \"synthetic\", \"instruction\": \"x\", "
                             "\"intruction\": \"y\"}\n"),
              HasSubstr("m.jsonl:2 (episode \"b\"): unknown key \"intruction\""));
  EXPECT_THAT(ErrorOf(good + "[1, 2]\n"),
              HasSubstr("m.jsonl:2: an episode must be a JSON object, not array"));
  EXPECT_THAT(ErrorOf(good + good), HasSubstr("m.jsonl:2 (episode \"a\"): duplicate \"id\""));
}

TEST(FarmManifestTest, RejectsEachBadField) {
  const auto line = [](const std::string& fields) { return ErrorOf("{" + fields + "}\n"); };
  const std::string ok_frames = "\"frames\": \"synthetic\", \"instruction\": \"x\"";
  EXPECT_THAT(line(ok_frames), HasSubstr("m.jsonl:1: \"id\" is required"));
  EXPECT_THAT(line("\"id\": 7, " + ok_frames), HasSubstr("\"id\" must be a string"));
  for (const char* id : {"", "../up", ".hidden", "a b", "a/b"}) {
    EXPECT_THAT(line("\"id\": \"" + std::string(id) + "\", " + ok_frames),
                HasSubstr("must be 1..128 characters of [A-Za-z0-9._-]"))
        << id;
  }
  EXPECT_THAT(line("\"id\": \"" + std::string(129, 'a') + "\", " + ok_frames),
              HasSubstr("must be 1..128"));
  EXPECT_THAT(line("\"id\": \"a\", \"instruction\": \"x\""), HasSubstr("exactly one of"));
  EXPECT_THAT(line("\"id\": \"a\", \"frames\": \"synthetic\", \"video\": \"v.avi\", "
                   "\"instruction\": \"x\""),
              HasSubstr("exactly one of"));
  EXPECT_THAT(line("\"id\": \"a\", \"frames\": \"\", \"instruction\": \"x\""),
              HasSubstr("\"frames\" must not be empty"));
  EXPECT_THAT(line("\"id\": \"a\", \"frames\": \"synthetic:abc\", \"instruction\": \"x\""),
              HasSubstr("bad synthetic seed"));
  EXPECT_THAT(line("\"id\": \"a\", \"frames\": \"synthetic\""),
              HasSubstr("\"instruction\" is required"));
  EXPECT_THAT(line("\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"\""),
              HasSubstr("\"instruction\" is required"));
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"policy\": \"turbo\""),
              HasSubstr("\"policy\": unknown policy \"turbo\""));
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"params\": {\"k9\": 1}"),
              HasSubstr("\"params\": reuse params: unknown parameter \"k9\""));
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"params\": {\"k1\": \"40\"}"),
              HasSubstr("\"params\": \"k1\" must be a number or a boolean"));
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"params\": [1]"),
              HasSubstr("\"params\" must be"));
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"decode_mode\": \"fast\""),
              HasSubstr("\"decode_mode\": unknown decode mode \"fast\""));
  for (const char* bad : {"0", "-1", "2.5", "\"3\"", "true", "99999999999999999999"}) {
    EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"max_steps\": " + bad),
                HasSubstr("\"max_steps\" must be an integer in [1, 1000000]"))
        << bad;
  }
  EXPECT_THAT(line("\"id\": \"a\", " + ok_frames + ", \"relaxed_bins\": -2"),
              HasSubstr("\"relaxed_bins\" must be an integer"));
}

TEST(FarmManifestTest, ArrayErrorsNameTheEpisodeIndex) {
  absl::StatusOr<FarmManifest> m = ParseFarmManifest(
      "[{\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"x\"}, 3]", "m.json", "");
  ASSERT_FALSE(m.ok());
  EXPECT_THAT(std::string(m.status().message()),
              HasSubstr("m.json: episode 2: an episode must be a JSON object, not number"));
  m = ParseFarmManifest("[{\"id\": \"a\",]", "m.json", "");
  ASSERT_FALSE(m.ok());
  EXPECT_THAT(std::string(m.status().message()), HasSubstr("m.json: not valid JSON: parse error"));
  m = ParseFarmManifest("{\"episodes\": 3}", "m.json", "");
  ASSERT_FALSE(m.ok());
  EXPECT_THAT(std::string(m.status().message()), HasSubstr("\"episodes\" must be an array"));
}

TEST(FarmManifestTest, AnEmptyManifestIsAnError) {
  EXPECT_THAT(ErrorOf(""), HasSubstr("holds no episodes"));
  EXPECT_THAT(ErrorOf("# only a comment\n\n"), HasSubstr("holds no episodes"));
  EXPECT_THAT(ErrorOf("[]"), HasSubstr("holds no episodes"));
}

TEST(FarmManifestTest, TheSpecChangesWithEverySettingAndNotWithTheSpelling) {
  const auto spec = [](const std::string& fields) {
    absl::StatusOr<FarmManifest> m = ParseFarmManifest(
        "{\"id\": \"a\", \"frames\": \"synthetic\", \"instruction\": \"x\"" + fields + "}", "m",
        "");
    EXPECT_TRUE(m.ok()) << m.status();
    return m.ok() ? m->episodes[0].spec : nlohmann::json();
  };
  const nlohmann::json base = spec("");
  EXPECT_EQ(spec(", \"params\": \"k1=40\""), spec(", \"params\": {\"k1\": 40}"));
  EXPECT_EQ(spec(", \"policy\": \"vla-cache\""), spec(", \"policy\": \"VLA_CACHE\""));
  EXPECT_EQ(spec(", \"policy\": \"default\""), base);
  for (const char* change :
       {", \"params\": \"k1=40\"", ", \"policy\": \"none\"", ", \"unnorm_key\": \"k\"",
        ", \"decode_mode\": \"verify\"", ", \"relaxed_bins\": 3", ", \"max_steps\": 4"}) {
    EXPECT_NE(spec(change), base) << change;
  }
}

}  // namespace
}  // namespace vla::clients
