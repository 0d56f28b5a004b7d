// config.json values that are well-formed JSON but not sizes a checkpoint can have: they are
// refused with INVALID_ARGUMENT naming the key, never wrapped, truncated or cast with undefined
// behaviour, and never allowed to size a tensor table that exhausts memory. (Found by
// tests/fuzz/checkpoint_fuzzer.)
#include <gtest/gtest.h>

#include <string>

#include "absl/strings/match.h"
#include "engine/checkpoint/model_config.h"

namespace vla {
namespace {

const char kStats[] =
    R"({"bridge_orig":{"action":{"q01":[-1,-1,-1,-1,-1,-1,0],"q99":[1,1,1,1,1,1,1]}}})";

// The openvla-7b towers (from timm_model_ids) and a Llama text config holding `text` and
// `top` (JSON members, may be empty).
absl::StatusOr<checkpoint::OpenVlaConfig> Parse(const std::string& text,
                                               const std::string& top = "") {
  const std::string config =
      R"({"model_type":"openvla",)"
      R"("timm_model_ids":["vit_large_patch14_reg4_dinov2.lvd142m","vit_so400m_patch14_siglip_224"],)" +
      (top.empty() ? "" : top + ",") + R"("text_config":{"vocab_size":32064)" +
      (text.empty() ? "" : "," + text) + "}}";
  return checkpoint::ParseOpenVlaConfig(config, kStats);
}

void ExpectRefused(const std::string& text, const std::string& top, const std::string& names) {
  absl::StatusOr<checkpoint::OpenVlaConfig> c = Parse(text, top);
  ASSERT_FALSE(c.ok()) << text << top << " was accepted";
  EXPECT_EQ(c.status().code(), absl::StatusCode::kInvalidArgument) << c.status();
  EXPECT_TRUE(absl::StrContains(c.status().message(), names)) << c.status();
}

TEST(ConfigLimitsTest, IntegersOutOfRangeAreRefusedNotWrapped) {
  ASSERT_TRUE(Parse("").ok()) << Parse("").status();
  // 2^32 + 4096 would wrap to 4096 in an int.
  ExpectRefused(R"("hidden_size":4294971392)", "", "\"hidden_size\" is out of range");
  ExpectRefused(R"("hidden_size":-4294963200)", "", "\"hidden_size\" is out of range");
  ExpectRefused(R"("hidden_size":1e300)", "", "\"hidden_size\" is out of range");
  ExpectRefused(R"("num_hidden_layers":2.5)", "", "\"num_hidden_layers\" must be an integer");
  ExpectRefused(R"("num_hidden_layers":"32")", "", "\"num_hidden_layers\" must be an integer");
  ExpectRefused(R"("tie_word_embeddings":1)", "", "\"tie_word_embeddings\" must be true or false");
  ExpectRefused(R"("rope_theta":1e300)", "", "\"rope_theta\" is out of range");
}

TEST(ConfigLimitsTest, IntegralFloatsAreAcceptedAsIntegers) {
  absl::StatusOr<checkpoint::OpenVlaConfig> c = Parse(R"("num_hidden_layers":16.0)");
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->text.num_hidden_layers, 16);
}

TEST(ConfigLimitsTest, SizesNoCheckpointHasAreRefused) {
  ExpectRefused(R"("num_hidden_layers":200000000)", "", "inconsistent dimensions");
  ExpectRefused(R"("hidden_size":1048576,"num_attention_heads":32)", "", "inconsistent dimensions");
  ExpectRefused(R"("vocab_size":100000000)", "", "inconsistent dimensions");
  ExpectRefused(R"("max_position_embeddings":0)", "", "inconsistent dimensions");
  ExpectRefused("", R"("pad_to_multiple_of":-64)", "inconsistent dimensions");
  ExpectRefused(R"("rms_norm_eps":0)", "", "rms_norm_eps");
  ExpectRefused("", R"("n_action_bins":1)", "n_action_bins 1");
  ExpectRefused("", R"("n_action_bins":40000)", "n_action_bins 40000");
  ExpectRefused("",
                R"("vla_vision_configs":[{"embed_dim":64,"depth":5000,"num_heads":4,"mlp_hidden":256},)"
                R"({"embed_dim":64,"depth":4,"num_heads":4,"mlp_hidden":256}])",
                "vla_vision_configs[0]: inconsistent tower dimensions");
}

}  // namespace
}  // namespace vla
