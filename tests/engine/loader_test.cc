// Checkpoint loading (OpenVlaModel::Create) with the strict tensor table, and config.json parsing
// (openvla-spec.md §7.2-§7.3).

#include <filesystem>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "engine/backend.h"
#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/checkpoint/safetensors_writer.h"
#include "engine/openvla/model.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

namespace fs = std::filesystem;
using checkpoint::SafetensorsFile;
using checkpoint::SafetensorsWriter;

class LoaderTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new vla::testing::ScopedTempDir("loader_test");
    root_ = &dir_->path();
    ASSERT_TRUE(vla::tools::WriteTinyModel((*root_ / "tiny").string(), 7, 1).ok());
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
    root_ = nullptr;
  }

  // Copies the tiny checkpoint into `name` with its tensors passed through `edit`: the callback
  // gets each tensor and returns false to drop it; `extra` adds tensors at the end.
  std::string Variant(const std::string& name,
                      const std::function<bool(const checkpoint::TensorView&, SafetensorsWriter*)>& edit,
                      const std::function<void(SafetensorsWriter*)>& extra = nullptr) {
    const fs::path src = *root_ / "tiny", dst = *root_ / name;
    fs::remove_all(dst);
    fs::create_directories(dst);
    for (const char* f : {"config.json", "dataset_statistics.json", "tokenizer.model"}) {
      fs::copy_file(src / f, dst / f);
    }
    auto file = SafetensorsFile::Open((src / "model.safetensors").string());
    EXPECT_TRUE(file.ok()) << file.status();
    SafetensorsWriter w;
    for (const auto& [n, v] : (*file)->tensors()) {
      if (!edit(v, &w)) continue;
      EXPECT_TRUE(w.Add(n, v.dtype, v.shape,
                        std::string_view(reinterpret_cast<const char*>(v.data), v.nbytes))
                      .ok());
    }
    if (extra) extra(&w);
    EXPECT_TRUE(w.WriteFile((dst / "model.safetensors").string()).ok());
    return dst.string();
  }

  absl::Status Load(const std::string& dir) {
    auto backend = MakeCpuBackend();
    auto m = OpenVlaModel::Create(dir, backend.get());
    return m.status();
  }

  static vla::testing::ScopedTempDir* dir_;
  static const fs::path* root_;
};
vla::testing::ScopedTempDir* LoaderTest::dir_ = nullptr;
const fs::path* LoaderTest::root_ = nullptr;

bool Contains(const absl::Status& s, const std::string& needle) {
  return std::string(s.message()).find(needle) != std::string::npos;
}

TEST_F(LoaderTest, TinyCheckpointLoads) {
  auto backend = MakeCpuBackend();
  auto m = OpenVlaModel::Create((*root_ / "tiny").string(), backend.get());
  ASSERT_TRUE(m.ok()) << m.status();
  const auto& c = (*m)->config();
  EXPECT_EQ(c.text.hidden_size, 128);
  EXPECT_EQ(c.text.num_hidden_layers, 16);
  EXPECT_EQ(c.dino.embed_dim, 64);
  EXPECT_EQ(c.siglip.embed_dim, 96);
  EXPECT_EQ(c.action_vocab_size(), 1024);
  EXPECT_EQ((*m)->backend(), backend.get());
}

TEST_F(LoaderTest, UnmodifiedCopyLoads) {
  // The copy machinery itself must not break the checkpoint.
  const std::string d = Variant("copy", [](const auto&, auto*) { return true; });
  EXPECT_TRUE(Load(d).ok()) << Load(d);
}

TEST_F(LoaderTest, MissingRequiredTensorIsNamed) {
  const std::string name = "language_model.model.layers.1.mlp.up_proj.weight";
  const std::string d = Variant("missing", [&](const auto& v, auto*) { return v.name != name; });
  const absl::Status s = Load(d);
  ASSERT_FALSE(s.ok());
  EXPECT_TRUE(Contains(s, "\"" + name + "\"")) << s;
  EXPECT_TRUE(Contains(s, "[344, 128]")) << s;  // the shape it should have
}

TEST_F(LoaderTest, MissingUnusedTensorIsAccepted) {
  const std::string d = Variant("missing_unused", [](const auto& v, auto*) {
    return v.name != "vision_backbone.fused_featurizer.attn_pool.latent";
  });
  EXPECT_TRUE(Load(d).ok()) << Load(d);
}

TEST_F(LoaderTest, WrongShapeNamesExpectedAndFound) {
  const std::string name = "projector.fc3.weight";  // [128, 128]
  const std::string d = Variant(
      "wrong_shape",
      [&](const auto& v, auto*) { return v.name != name; },
      [&](SafetensorsWriter* w) {
        std::vector<float> z(128 * 64, 0.01f);
        ASSERT_TRUE(w->AddBf16(name, {128, 64}, z).ok());
      });
  const absl::Status s = Load(d);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_TRUE(Contains(s, "\"" + name + "\"")) << s;
  EXPECT_TRUE(Contains(s, "[128, 64]")) << s;
  EXPECT_TRUE(Contains(s, "[128, 128]")) << s;
}

TEST_F(LoaderTest, WrongShapeOfUnusedTensorIsRejected) {
  const std::string name = "vision_backbone.featurizer.norm.weight";  // [64]
  const std::string d = Variant(
      "wrong_shape_unused", [&](const auto& v, auto*) { return v.name != name; },
      [&](SafetensorsWriter* w) { ASSERT_TRUE(w->AddBf16(name, {65}, std::vector<float>(65)).ok()); });
  const absl::Status s = Load(d);
  ASSERT_FALSE(s.ok());
  EXPECT_TRUE(Contains(s, name)) << s;
  EXPECT_TRUE(Contains(s, "[65]")) << s;
  EXPECT_TRUE(Contains(s, "[64]")) << s;
}

TEST_F(LoaderTest, UnexpectedExtraTensorIsNamed) {
  const std::string name = "vision_backbone.featurizer.mask_token";
  const std::string d = Variant(
      "extra", [](const auto&, auto*) { return true; },
      [&](SafetensorsWriter* w) { ASSERT_TRUE(w->AddBf16(name, {1, 64}, std::vector<float>(64)).ok()); });
  const absl::Status s = Load(d);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_TRUE(Contains(s, "unexpected tensor \"" + name + "\"")) << s;
  EXPECT_TRUE(Contains(s, "[1, 64]")) << s;
}

TEST_F(LoaderTest, ExtraLayerBeyondConfigIsRejected) {
  // A decoder layer past the config's 16 (0..15).
  const std::string name = "language_model.model.layers.16.input_layernorm.weight";
  const std::string d = Variant(
      "extra_layer", [](const auto&, auto*) { return true; },
      [&](SafetensorsWriter* w) { ASSERT_TRUE(w->AddBf16(name, {128}, std::vector<float>(128)).ok()); });
  const absl::Status s = Load(d);
  ASSERT_FALSE(s.ok());
  EXPECT_TRUE(Contains(s, name)) << s;
}

// ---- config.json parsing ----

const char* kStats7 =
    R"({"bridge_orig":{"action":{"q01":[-1,-1,-1,-1,-1,-1,0],"q99":[1,1,1,1,1,1,1]}}})";

std::string MinimalConfig(const std::string& model_type = "openvla", bool with_stats = true) {
  std::string s = R"({"model_type":")" + model_type + R"(",)" +
                  R"("timm_model_ids":["vit_large_patch14_reg4_dinov2.lvd142m","vit_so400m_patch14_siglip_224"],)" +
                  R"("text_config":{"model_type":"llama","vocab_size":32064,"pad_token_id":32000})";
  if (with_stats) s += std::string(R"(,"norm_stats":)") + kStats7;
  return s + "}";
}

TEST(ConfigTest, MinimalConfigFallsBackToLlamaDefaultsAndRealTowers) {
  auto c = checkpoint::ParseOpenVlaConfig(MinimalConfig(), "");
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->text.hidden_size, 4096);
  EXPECT_EQ(c->text.intermediate_size, 11008);
  EXPECT_EQ(c->text.num_hidden_layers, 32);
  EXPECT_EQ(c->text.num_attention_heads, 32);
  EXPECT_EQ(c->text.num_key_value_heads, 32);
  EXPECT_EQ(c->text.rms_norm_eps, 1e-6f);
  EXPECT_EQ(c->text.rope_theta, 10000.0f);
  EXPECT_EQ(c->text.vocab_size, 32064);
  EXPECT_EQ(c->text.pad_token_id, 32000);
  EXPECT_EQ(c->text.bos_token_id, 1);
  EXPECT_EQ(c->text.eos_token_id, 2);
  EXPECT_EQ(c->action_vocab_size(), 32000);
  EXPECT_EQ(c->n_action_bins, 256);
  // DINOv2 ViT-L/14 reg4: 1024 wide, 24 blocks, 16 heads, MLP 4096, cls + 4 registers,
  // LayerScale, second-to-last block.
  EXPECT_EQ(c->dino.embed_dim, 1024);
  EXPECT_EQ(c->dino.depth, 24);
  EXPECT_EQ(c->dino.num_heads, 16);
  EXPECT_EQ(c->dino.mlp_hidden, 4096);
  EXPECT_TRUE(c->dino.class_token);
  EXPECT_EQ(c->dino.num_registers, 4);
  EXPECT_TRUE(c->dino.layer_scale);
  EXPECT_EQ(c->dino.taken_block, 22);
  // SigLIP So400m/14: 1152 wide, 27 blocks, 16 heads, MLP 4304, no prefix tokens.
  EXPECT_EQ(c->siglip.embed_dim, 1152);
  EXPECT_EQ(c->siglip.depth, 27);
  EXPECT_EQ(c->siglip.num_heads, 16);
  EXPECT_EQ(c->siglip.mlp_hidden, 4304);
  EXPECT_FALSE(c->siglip.class_token);
  EXPECT_EQ(c->siglip.num_registers, 0);
  EXPECT_FALSE(c->siglip.layer_scale);
  EXPECT_EQ(c->siglip.taken_block, 25);
  EXPECT_EQ(c->dino.num_patches(), 256);
  EXPECT_EQ(c->fused_dim(), 2176);
  EXPECT_EQ(c->action_dim(), 7);
}

TEST(ConfigTest, MaskDefaultsToAllTrue) {
  auto c = checkpoint::ParseOpenVlaConfig(MinimalConfig(), "");
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_EQ(c->norm_stats.count("bridge_orig"), 1u);
  EXPECT_EQ(c->norm_stats.at("bridge_orig").mask, std::vector<bool>(7, true));
  // An explicit mask is kept.
  const std::string stats =
      R"({"libero":{"action":{"q01":[0,0,0,0,0,0,0],"q99":[1,1,1,1,1,1,1],"mask":[true,true,true,true,true,true,false]}}})";
  auto d = checkpoint::ParseOpenVlaConfig(MinimalConfig(), stats);
  ASSERT_TRUE(d.ok()) << d.status();
  EXPECT_EQ(d->norm_stats.size(), 2u);
  EXPECT_FALSE(d->norm_stats.at("libero").mask[6]);
  EXPECT_TRUE(d->norm_stats.at("libero").mask[5]);
}

TEST(ConfigTest, RejectsBadModelType) {
  auto c = checkpoint::ParseOpenVlaConfig(MinimalConfig("llava"), "");
  ASSERT_FALSE(c.ok());
  EXPECT_EQ(c.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(Contains(c.status(), "llava")) << c.status();
  EXPECT_FALSE(checkpoint::ParseOpenVlaConfig("[]", "").ok());
  EXPECT_FALSE(checkpoint::ParseOpenVlaConfig("not json", "").ok());
}

TEST(ConfigTest, RejectsMissingNormStats) {
  auto c = checkpoint::ParseOpenVlaConfig(MinimalConfig("openvla", false), "");
  ASSERT_FALSE(c.ok());
  EXPECT_TRUE(Contains(c.status(), "norm_stats")) << c.status();
  // dataset_statistics.json alone is enough.
  EXPECT_TRUE(checkpoint::ParseOpenVlaConfig(MinimalConfig("openvla", false), kStats7).ok());
}

TEST(ConfigTest, RejectsUnknownTowersWithoutVisionConfigs) {
  std::string s = MinimalConfig();
  s.replace(s.find("vit_so400m_patch14_siglip_224"), 29, "vit_so400m_patch14_siglip_384");
  EXPECT_FALSE(checkpoint::ParseOpenVlaConfig(s, "").ok());
}

TEST(ConfigTest, RejectsStatsOfDifferentDims) {
  const std::string stats = R"({"x":{"action":{"q01":[0,0],"q99":[1,1]}}})";
  EXPECT_FALSE(checkpoint::ParseOpenVlaConfig(MinimalConfig(), stats).ok());
  const std::string mismatch = R"({"x":{"action":{"q01":[0,0,0,0,0,0,0],"q99":[1,1]}}})";
  EXPECT_FALSE(checkpoint::ParseOpenVlaConfig(MinimalConfig(), mismatch).ok());
}

}  // namespace
}  // namespace vla::openvla
