// Checkpoint::OpenDir on shard names the file system refuses: a clear INVALID_ARGUMENT /
// NOT_FOUND, never an exception out of std::filesystem (a 300-character name made
// std::filesystem::exists throw ENAMETOOLONG and the loader terminate; found by
// tests/fuzz/checkpoint_fuzzer).
#include <gtest/gtest.h>

#include <fstream>
#include <string>

#include "absl/strings/match.h"
#include "engine/checkpoint/safetensors.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla {
namespace {

absl::Status OpenWithIndex(const std::string& shard_name) {
  vla::testing::ScopedTempDir dir("checkpoint_names_test");
  std::ofstream(dir.path() / "model.safetensors.index.json")
      << R"({"weight_map": {"a.weight": ")" << shard_name << R"("}})";
  return checkpoint::Checkpoint::OpenDir(dir.path().string()).status();
}

TEST(CheckpointNamesTest, ShardNamesThatAreNotOneFileOfTheDirectoryAreRefused) {
  for (const std::string& name : {std::string(300, 'x'), std::string(""), std::string("."),
                                  std::string(".."), std::string("sub/model.safetensors")}) {
    const absl::Status s = OpenWithIndex(name);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << name << ": " << s;
    EXPECT_TRUE(absl::StrContains(s.message(), "bad shard name")) << s;
  }
}

TEST(CheckpointNamesTest, AMissingShardIsNotFound) {
  const absl::Status s = OpenWithIndex("model-00001-of-00002.safetensors");
  EXPECT_EQ(s.code(), absl::StatusCode::kNotFound) << s;
  EXPECT_TRUE(absl::StrContains(s.message(), "model-00001-of-00002.safetensors")) << s;
}

}  // namespace
}  // namespace vla
