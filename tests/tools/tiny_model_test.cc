// The tiny checkpoint generator (tools/lib/tiny_model.h) and the safetensors writer it
// uses: layout, exact tensor table, determinism, sharding, config.json contents. The files are
// parsed here independently of the engine's reader.
#include "tools/lib/tiny_model.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/safetensors_writer.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/core/dtype.h"
#include "engine/tokenizer/tokenizer.h"
#include "tools/lib/tiny_tokenizer.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::tools {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

std::string ReadBytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

// A parsed safetensors file; fails the test on any layout error.
struct Parsed {
  json header;  // without __metadata__
  json metadata;
  std::string data;
};

Parsed ParseSafetensors(const std::string& bytes) {
  Parsed p;
  EXPECT_GE(bytes.size(), 8u);
  if (bytes.size() < 8) return p;
  uint64_t n = 0;
  for (int i = 0; i < 8; ++i) n |= static_cast<uint64_t>(static_cast<uint8_t>(bytes[i])) << (8 * i);
  EXPECT_EQ(n % 8, 0u) << "header not padded to a multiple of 8";
  EXPECT_LE(8 + n, bytes.size());
  if (8 + n > bytes.size()) return p;
  const std::string text = bytes.substr(8, n);
  EXPECT_EQ(text.find_last_not_of(' ') + 1, text.find_last_of('}') + 1) << "padding is not spaces";
  p.header = json::parse(text);
  if (p.header.contains("__metadata__")) {
    p.metadata = p.header["__metadata__"];
    p.header.erase("__metadata__");
  }
  p.data = bytes.substr(8 + n);
  // Offsets tile the data section exactly.
  std::map<uint64_t, uint64_t> ranges;
  for (const auto& [name, t] : p.header.items()) {
    const uint64_t b = t["data_offsets"][0], e = t["data_offsets"][1];
    EXPECT_LE(b, e) << name;
    uint64_t numel = 1;
    for (int64_t d : t["shape"]) numel *= static_cast<uint64_t>(d);
    auto dtype = ParseDType(t["dtype"].get<std::string>());
    EXPECT_TRUE(dtype.ok()) << name;
    if (dtype.ok()) EXPECT_EQ(e - b, numel * DTypeSize(*dtype)) << name;
    ranges[b] = e;
  }
  uint64_t at = 0;
  for (const auto& [b, e] : ranges) {
    EXPECT_EQ(b, at) << "gap or overlap in the data section";
    at = e;
  }
  EXPECT_EQ(at, p.data.size());
  return p;
}

std::vector<float> TensorValues(const Parsed& p, const std::string& name) {
  const json& t = p.header.at(name);
  const uint64_t b = t["data_offsets"][0], e = t["data_offsets"][1];
  std::vector<float> v((e - b) / 2);
  for (size_t i = 0; i < v.size(); ++i) {
    const uint16_t h = static_cast<uint8_t>(p.data[b + 2 * i]) |
                       static_cast<uint16_t>(static_cast<uint8_t>(p.data[b + 2 * i + 1])) << 8;
    v[i] = Bf16ToF32(h);
  }
  return v;
}

std::vector<checkpoint::TensorSpec> ExpectedTensors() {
  const checkpoint::OpenVlaConfig c = TinyOpenVlaConfig();
  std::vector<checkpoint::TensorSpec> all = checkpoint::RequiredTensors(c);
  for (auto& t : checkpoint::UnusedTensors(c)) all.push_back(t);
  return all;
}

class TinyModelTest : public ::testing::Test {
 protected:
  vla::testing::ScopedTempDir dir_{"tiny_model_test"};
  const fs::path& root_ = dir_.path();
};

TEST_F(TinyModelTest, WritesExactlyTheTensorTableInBf16) {
  const fs::path dir = root_ / "m";
  ASSERT_TRUE(WriteTinyModel(dir.string(), 0, 1).ok());
  for (const char* f : {"config.json", "dataset_statistics.json", "tokenizer.model",
                        "model.safetensors", "generation_config.json", "tokenizer_config.json"}) {
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  }
  EXPECT_FALSE(fs::exists(dir / "model.safetensors.index.json"));
  const Parsed p = ParseSafetensors(ReadBytes(dir / "model.safetensors"));
  EXPECT_EQ(p.metadata, json({{"format", "pt"}}));

  const auto expected = ExpectedTensors();
  std::set<std::string> seen;
  for (const auto& t : expected) {
    ASSERT_TRUE(p.header.contains(t.name)) << "missing " << t.name;
    EXPECT_EQ(p.header[t.name]["dtype"], "BF16") << t.name;
    EXPECT_EQ(p.header[t.name]["shape"].get<std::vector<int64_t>>(), t.shape) << t.name;
    seen.insert(t.name);
  }
  EXPECT_EQ(p.header.size(), expected.size()) << "extra tensors in the file";
  EXPECT_EQ(seen.size(), expected.size());
  // Spot checks against the documented tiny dimensions.
  EXPECT_EQ(p.header["language_model.model.embed_tokens.weight"]["shape"], json({1088, 128}));
  EXPECT_EQ(p.header["projector.fc1.weight"]["shape"], json({640, 160}));
  EXPECT_EQ(p.header["vision_backbone.featurizer.reg_token"]["shape"], json({1, 4, 64}));
  EXPECT_TRUE(p.header.contains("vision_backbone.fused_featurizer.blocks.3.mlp.fc2.weight"));
  EXPECT_TRUE(p.header.contains("vision_backbone.fused_featurizer.attn_pool.latent"));
}

TEST_F(TinyModelTest, EveryTensorIsRandomisedAtAUsefulScale) {
  const fs::path dir = root_ / "m";
  ASSERT_TRUE(WriteTinyModel(dir.string(), 3, 1).ok());
  const Parsed p = ParseSafetensors(ReadBytes(dir / "model.safetensors"));
  for (const auto& [name, t] : p.header.items()) {
    const std::vector<float> v = TensorValues(p, name);
    double sum = 0, sq = 0;
    float lo = v[0], hi = v[0];
    for (float x : v) {
      sum += x;
      sq += static_cast<double>(x) * x;
      lo = std::min(lo, x);
      hi = std::max(hi, x);
    }
    const double mean = sum / v.size(), sd = std::sqrt(std::max(0.0, sq / v.size() - mean * mean));
    EXPECT_LT(lo, hi) << name << " is constant";
    const bool around_one = (name.find("norm") != std::string::npos && name.ends_with(".weight")) ||
                            name.ends_with("scale_factor");
    if (around_one) {
      EXPECT_NEAR(mean, 1.0, 0.1) << name;
      EXPECT_GT(sd, 0.03) << name;
    } else {
      EXPECT_NEAR(mean, 0.0, 0.5 * sd + 0.02) << name;
      EXPECT_GT(sd, 0.005) << name;
      EXPECT_LT(sd, 1.5) << name;
    }
  }
  // Linear weights: std about 1/sqrt(fan_in).
  const std::vector<float> w =
      TensorValues(p, "language_model.model.layers.0.mlp.down_proj.weight");
  double sq = 0;
  for (float x : w) sq += static_cast<double>(x) * x;
  EXPECT_NEAR(std::sqrt(sq / w.size()), 1.0 / std::sqrt(344.0), 0.005);
}

TEST(TinyAttentionSharpnessTest, BroadFirstLayersThenSeededSpread) {
  const int layers = TinyOpenVlaConfig().text.num_hidden_layers;
  const int heads = TinyOpenVlaConfig().text.num_attention_heads;
  EXPECT_GE(layers, 16) << "the papers' layer indices 2, 6, 9, 11, 15 must be distinct layers";
  double lo = 1e9, hi = -1e9;
  for (int l = 0; l < layers; ++l) {
    for (int h = 0; h < heads; ++h) {
      const double tau = TinyAttentionSharpness(0, l, h);
      EXPECT_EQ(tau, TinyAttentionSharpness(0, l, h));
      if (l < kTinyBroadLayers) {
        EXPECT_EQ(tau, 1.0) << "layer " << l;
        continue;
      }
      EXPECT_GE(tau, kTinySharpnessMin);
      EXPECT_LT(tau, kTinySharpnessMax);
      lo = std::min(lo, tau);
      hi = std::max(hi, tau);
    }
  }
  EXPECT_GT(hi - lo, 1.0) << "heads and layers should differ in focus";
  EXPECT_NE(TinyAttentionSharpness(0, 5, 1), TinyAttentionSharpness(1, 5, 1));
}

TEST_F(TinyModelTest, QueryAndKeyRowsCarryTheSharpness) {
  const fs::path dir = root_ / "m";
  ASSERT_TRUE(WriteTinyModel(dir.string(), 3, 1).ok());
  const Parsed p = ParseSafetensors(ReadBytes(dir / "model.safetensors"));
  const int head_dim = TinyOpenVlaConfig().text.head_dim();
  for (int layer : {0, 7}) {
    for (const char* proj : {"q_proj", "k_proj", "v_proj"}) {
      const std::string name = "language_model.model.layers." + std::to_string(layer) +
                               ".self_attn." + proj + ".weight";
      const std::vector<float> w = TensorValues(p, name);
      const size_t cols = 128;
      for (int head = 0; head < 4; ++head) {
        double sq = 0;
        for (size_t i = head * head_dim * cols; i < (head + 1) * head_dim * cols; ++i) {
          sq += static_cast<double>(w[i]) * w[i];
        }
        const double rms = std::sqrt(sq / (head_dim * cols));
        const double tau =
            std::string(proj) == "v_proj" ? 1.0 : TinyAttentionSharpness(3, layer, head);
        EXPECT_NEAR(rms, std::sqrt(tau / 128.0), 0.06 * std::sqrt(tau / 128.0))
            << name << " head " << head;
      }
    }
  }
}

TEST_F(TinyModelTest, SameSeedGivesIdenticalBytes) {
  ASSERT_TRUE(WriteTinyModel((root_ / "a").string(), 7, 1).ok());
  ASSERT_TRUE(WriteTinyModel((root_ / "b").string(), 7, 1).ok());
  int files = 0;
  for (const auto& e : fs::directory_iterator(root_ / "a")) {
    const fs::path other = root_ / "b" / e.path().filename();
    ASSERT_TRUE(fs::exists(other)) << other;
    EXPECT_TRUE(ReadBytes(e.path()) == ReadBytes(other)) << e.path().filename();
    ++files;
  }
  EXPECT_GE(files, 6);
}

TEST_F(TinyModelTest, DifferentSeedGivesDifferentWeightsOnly) {
  ASSERT_TRUE(WriteTinyModel((root_ / "a").string(), 0, 1).ok());
  ASSERT_TRUE(WriteTinyModel((root_ / "b").string(), 1, 1).ok());
  const Parsed a = ParseSafetensors(ReadBytes(root_ / "a" / "model.safetensors"));
  const Parsed b = ParseSafetensors(ReadBytes(root_ / "b" / "model.safetensors"));
  ASSERT_EQ(a.header, b.header);  // same names, shapes, offsets
  for (const auto& [name, t] : a.header.items()) {
    EXPECT_NE(TensorValues(a, name), TensorValues(b, name)) << name;
  }
  EXPECT_EQ(ReadBytes(root_ / "a" / "tokenizer.model"), ReadBytes(root_ / "b" / "tokenizer.model"));
  json ca = json::parse(ReadBytes(root_ / "a" / "config.json"));
  json cb = json::parse(ReadBytes(root_ / "b" / "config.json"));
  EXPECT_EQ(ca["vla_generator"]["seed"], 0);
  EXPECT_EQ(cb["vla_generator"]["seed"], 1);
  ca.erase("vla_generator");
  cb.erase("vla_generator");
  EXPECT_EQ(ca, cb);
}

TEST_F(TinyModelTest, ShardedOutputHasAValidIndexAndTheSameTensors) {
  const fs::path single = root_ / "single", sharded = root_ / "sharded";
  ASSERT_TRUE(WriteTinyModel(single.string(), 5, 1).ok());
  ASSERT_TRUE(WriteTinyModel(sharded.string(), 5, 3).ok());
  EXPECT_FALSE(fs::exists(sharded / "model.safetensors"));
  const json index = json::parse(ReadBytes(sharded / "model.safetensors.index.json"));
  const json& map = index.at("weight_map");
  const Parsed whole = ParseSafetensors(ReadBytes(single / "model.safetensors"));
  EXPECT_EQ(map.size(), whole.header.size());

  uint64_t total = 0;
  std::set<std::string> names;
  for (int k = 1; k <= 3; ++k) {
    const std::string file = "model-0000" + std::to_string(k) + "-of-00003.safetensors";
    ASSERT_TRUE(fs::exists(sharded / file)) << file;
    const Parsed shard = ParseSafetensors(ReadBytes(sharded / file));
    EXPECT_GT(shard.header.size(), 0u) << file;
    total += shard.data.size();
    for (const auto& [name, t] : shard.header.items()) {
      EXPECT_EQ(map.value(name, ""), file) << name;
      EXPECT_TRUE(names.insert(name).second) << name << " in two shards";
      EXPECT_EQ(TensorValues(shard, name), TensorValues(whole, name)) << name;
    }
  }
  EXPECT_EQ(names.size(), whole.header.size());
  EXPECT_EQ(index.at("metadata").at("total_size").get<uint64_t>(), total);
  EXPECT_EQ(total, whole.data.size());

  // Regenerating with another shard count leaves no stale weight files behind.
  ASSERT_TRUE(WriteTinyModel(sharded.string(), 5, 1).ok());
  std::vector<std::string> weight_files;
  for (const auto& e : fs::directory_iterator(sharded)) {
    const std::string n = e.path().filename().string();
    if (n.starts_with("model")) weight_files.push_back(n);
  }
  EXPECT_EQ(weight_files, std::vector<std::string>{"model.safetensors"});
}

TEST_F(TinyModelTest, RejectsBadShardCounts) {
  EXPECT_FALSE(WriteTinyModel((root_ / "x").string(), 0, 0).ok());
  EXPECT_FALSE(WriteTinyModel((root_ / "x").string(), 0, 100000).ok());
  EXPECT_FALSE(WriteTinyModel("", 0, 1).ok());
}

TEST_F(TinyModelTest, ConfigJsonSpellsOutEverything) {
  const fs::path dir = root_ / "m";
  ASSERT_TRUE(WriteTinyModel(dir.string(), 0, 1).ok());
  const json c = json::parse(ReadBytes(dir / "config.json"));
  EXPECT_EQ(c["model_type"], "openvla");
  EXPECT_EQ(c["architectures"], json({"OpenVLAForActionPrediction"}));
  EXPECT_EQ(c["vision_backbone_id"], "dinosiglip-vit-so-224px");
  EXPECT_EQ(c["llm_backbone_id"], "llama2-7b-pure");
  EXPECT_EQ(c["arch_specifier"], "no-align+fused-gelu-mlp");
  EXPECT_EQ(c["use_fused_vision_backbone"], true);
  EXPECT_EQ(c["timm_override_act_layers"], json({nullptr, nullptr}));
  EXPECT_EQ(c["image_sizes"], json({224, 224}));
  EXPECT_EQ(c["image_resize_strategy"], "resize-naive");
  EXPECT_EQ(c["pad_token_id"], 1024);
  EXPECT_EQ(c["pad_to_multiple_of"], 64);
  EXPECT_EQ(c["n_action_bins"], 256);
  EXPECT_EQ(c["torch_dtype"], "bfloat16");
  const json& t = c["text_config"];
  EXPECT_EQ(t["hidden_size"], 128);
  EXPECT_EQ(t["intermediate_size"], 344);
  EXPECT_EQ(t["num_hidden_layers"], 16);
  EXPECT_EQ(t["num_attention_heads"], 4);
  EXPECT_EQ(t["num_key_value_heads"], 4);
  EXPECT_EQ(t["vocab_size"], 1088);
  EXPECT_EQ(t["pad_token_id"], 1024);
  EXPECT_DOUBLE_EQ(t["rms_norm_eps"].get<double>(), 1e-6);
  EXPECT_EQ(c["vla_vision_configs"].size(), 2u);
  EXPECT_EQ(c["vla_vision_configs"][0]["num_registers"], 4);
  EXPECT_EQ(c["vla_vision_configs"][1]["layer_scale"], false);
  EXPECT_EQ(c["vla_generator"]["tool"], "vla-make-tiny-model");

  // Dataset statistics: two keys in config.json, one more in dataset_statistics.json.
  const json& ns = c["norm_stats"];
  ASSERT_TRUE(ns.contains("bridge_orig"));
  ASSERT_TRUE(ns.contains("fractal20220817_data"));
  const json extra = json::parse(ReadBytes(dir / "dataset_statistics.json"));
  ASSERT_TRUE(extra.contains("libero_spatial_no_noops"));
  for (const json* stats :
       {&ns["bridge_orig"], &ns["fractal20220817_data"], &extra["libero_spatial_no_noops"]}) {
    const json& a = (*stats)["action"];
    for (const char* k : {"mean", "std", "max", "min", "q01", "q99", "mask"}) {
      EXPECT_EQ(a[k].size(), 7u) << k;
    }
    EXPECT_EQ(a["mask"], json({true, true, true, true, true, true, false}));
    for (int i = 0; i < 7; ++i) {
      EXPECT_LE(a["min"][i].get<double>(), a["q01"][i].get<double>());
      EXPECT_LT(a["q01"][i].get<double>(), a["q99"][i].get<double>());
      EXPECT_LE(a["q99"][i].get<double>(), a["max"][i].get<double>());
    }
    EXPECT_TRUE((*stats)["proprio"].contains("q99"));
    EXPECT_GT((*stats)["num_transitions"].get<int64_t>(), 0);
  }
  // TinyOpenVlaConfig() agrees with the file.
  const checkpoint::OpenVlaConfig cfg = TinyOpenVlaConfig();
  EXPECT_EQ(cfg.norm_stats.size(), 3u);
  EXPECT_EQ(cfg.norm_stats.at("bridge_orig").q99,
            ns["bridge_orig"]["action"]["q99"].get<std::vector<double>>());
}

TEST_F(TinyModelTest, TokenizerMatchesTheTextVocabulary) {
  const fs::path dir = root_ / "m";
  ASSERT_TRUE(WriteTinyModel(dir.string(), 0, 1).ok());
  auto tok = tokenizer::Tokenizer::FromFile((dir / "tokenizer.model").string());
  ASSERT_TRUE(tok.ok()) << tok.status();
  const checkpoint::OpenVlaConfig cfg = TinyOpenVlaConfig();
  EXPECT_EQ((*tok)->vocab_size(), kTinyTokenizerPieces);
  EXPECT_EQ(cfg.text.pad_token_id, (*tok)->vocab_size());
  EXPECT_EQ(cfg.text.vocab_size % 64, 0);
  EXPECT_GT(cfg.text.vocab_size, (*tok)->vocab_size());
  EXPECT_EQ(cfg.action_vocab_size(), (*tok)->vocab_size());
}

// --- Config-only directories (vla-server --random_weights_seed) ---------------------------

// The names of the files in `dir`, sorted, and their total size.
std::set<std::string> FileNames(const fs::path& dir, uint64_t* total_bytes) {
  std::set<std::string> names;
  *total_bytes = 0;
  for (const fs::directory_entry& e : fs::directory_iterator(dir)) {
    names.insert(e.path().filename().string());
    *total_bytes += fs::file_size(e.path());
  }
  return names;
}

TEST_F(TinyModelTest, ConfigOnlyTinyDirectoryHasTheTinyConfigAndNoWeights) {
  const fs::path dir = root_ / "c";
  // An earlier full model in the directory: its weights and statistics go.
  ASSERT_TRUE(WriteTinyModel(dir.string(), 0, 2).ok());
  ASSERT_TRUE(WriteConfigOnlyModel(dir.string(), ModelShapes::kTiny).ok());
  uint64_t bytes = 0;
  const std::set<std::string> names = FileNames(dir, &bytes);
  for (const std::string& n : names) {
    EXPECT_EQ(n.find("safetensors"), std::string::npos) << n;
    EXPECT_NE(n, "dataset_statistics.json");
  }
  EXPECT_TRUE(names.count("config.json") && names.count("tokenizer.model"));
  auto cfg = checkpoint::LoadOpenVlaConfig(dir.string());
  ASSERT_TRUE(cfg.ok()) << cfg.status();
  const checkpoint::OpenVlaConfig tiny = TinyOpenVlaConfig();
  EXPECT_EQ(cfg->text.hidden_size, tiny.text.hidden_size);
  EXPECT_EQ(cfg->text.num_hidden_layers, tiny.text.num_hidden_layers);
  EXPECT_EQ(cfg->text.vocab_size, tiny.text.vocab_size);
  EXPECT_EQ(cfg->dino.embed_dim, tiny.dino.embed_dim);
  EXPECT_EQ(cfg->siglip.embed_dim, tiny.siglip.embed_dim);
  EXPECT_EQ(cfg->norm_stats.size(), 2u);
  EXPECT_EQ(ReadBytes(dir / "tokenizer.model"), TrainTinyTokenizer().value());
  const json c = json::parse(ReadBytes(dir / "config.json"));
  EXPECT_EQ(c["vla_generator"]["shapes"], "tiny");
}

// The openvla-7b directory: the released config.json's keys and numbers (openvla-spec.md §7),
// read back by the engine's loader, and a 32000-piece tokenizer; small enough to travel.
TEST_F(TinyModelTest, ConfigOnlyOpenVla7bDirectoryHasTheFullShapes) {
  const fs::path dir = root_ / "7b";
  ASSERT_TRUE(WriteConfigOnlyModel(dir.string(), ModelShapes::kOpenVla7b).ok());
  uint64_t bytes = 0;
  EXPECT_EQ(FileNames(dir, &bytes), (std::set<std::string>{"config.json", "tokenizer.model"}));
  EXPECT_LT(bytes, 4u << 20);

  auto cfg = checkpoint::LoadOpenVlaConfig(dir.string());
  ASSERT_TRUE(cfg.ok()) << cfg.status();
  EXPECT_EQ(cfg->dino.embed_dim, 1024);
  EXPECT_EQ(cfg->dino.depth, 24);
  EXPECT_EQ(cfg->dino.num_heads, 16);
  EXPECT_EQ(cfg->dino.num_registers, 4);
  EXPECT_EQ(cfg->siglip.embed_dim, 1152);
  EXPECT_EQ(cfg->siglip.depth, 27);
  EXPECT_EQ(cfg->siglip.mlp_hidden, 4304);
  EXPECT_EQ(cfg->dino.image_size, 224);
  EXPECT_EQ(cfg->siglip.patch_size, 14);
  EXPECT_EQ(cfg->text.hidden_size, 4096);
  EXPECT_EQ(cfg->text.num_hidden_layers, 32);
  EXPECT_EQ(cfg->text.num_attention_heads, 32);
  EXPECT_EQ(cfg->text.num_key_value_heads, 32);
  EXPECT_EQ(cfg->text.intermediate_size, 11008);
  EXPECT_EQ(cfg->text.vocab_size, 32064);
  EXPECT_EQ(cfg->text.pad_token_id, 32000);
  EXPECT_FLOAT_EQ(cfg->text.rms_norm_eps, 1e-6f);
  EXPECT_EQ(cfg->pad_to_multiple_of, 64);
  EXPECT_EQ(cfg->n_action_bins, 256);
  EXPECT_EQ(cfg->action_vocab_size(), 32000);
  EXPECT_EQ(cfg->action_dim(), 7);
  EXPECT_TRUE(cfg->norm_stats.count("bridge_orig"));
  const checkpoint::OpenVlaConfig expected = OpenVla7bConfig();
  EXPECT_EQ(cfg->text.vocab_size, expected.text.vocab_size);
  EXPECT_EQ(cfg->norm_stats.size(), expected.norm_stats.size());

  // As released: a minimal text_config and the towers named by timm_model_ids only.
  const json c = json::parse(ReadBytes(dir / "config.json"));
  EXPECT_EQ(c["text_config"], json({{"model_type", "llama"},
                                    {"pad_token_id", 32000},
                                    {"torch_dtype", "bfloat16"},
                                    {"vocab_size", 32064}}));
  EXPECT_FALSE(c.contains("vla_vision_configs"));
  EXPECT_EQ(c["timm_model_ids"],
            json({"vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"}));
  EXPECT_EQ(c["pad_token_id"], 32000);
  EXPECT_EQ(c["vla_generator"]["shapes"], "openvla-7b");

  auto tok = tokenizer::Tokenizer::FromFile((dir / "tokenizer.model").string());
  ASSERT_TRUE(tok.ok()) << tok.status();
  EXPECT_EQ((*tok)->vocab_size(), cfg->action_vocab_size());
}

TEST(ModelShapesTest, ParsesTheTwoNames) {
  EXPECT_EQ(ParseModelShapes("tiny").value(), ModelShapes::kTiny);
  EXPECT_EQ(ParseModelShapes("openvla-7b").value(), ModelShapes::kOpenVla7b);
  EXPECT_EQ(ParseModelShapes("7b").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(WriteConfigOnlyModel("", ModelShapes::kTiny).ok());
}

// --- SafetensorsWriter ------------------------------------------------------------------------

TEST(SafetensorsWriterTest, LayoutOrderAndMetadata) {
  checkpoint::SafetensorsWriter w(checkpoint::TensorOrder::kSortedByName);
  ASSERT_TRUE(w.AddF32("b", {2}, std::vector<float>{1.0f, -2.0f}).ok());
  ASSERT_TRUE(w.AddBf16("a", {1, 3}, std::vector<float>{1.0f, 0.5f, 3.0f}).ok());
  ASSERT_TRUE(w.Add("c", DType::kI64, {}, std::string("\x07\0\0\0\0\0\0\0", 8)).ok());
  w.SetMetadata("format", "pt");
  EXPECT_EQ(w.num_tensors(), 3u);
  EXPECT_EQ(w.data_bytes(), 6u + 8u + 8u);
  auto bytes = w.Serialize();
  ASSERT_TRUE(bytes.ok());
  const Parsed p = ParseSafetensors(*bytes);
  EXPECT_EQ(p.metadata, json({{"format", "pt"}}));
  EXPECT_EQ(p.header["a"]["data_offsets"], json({0, 6}));  // sorted: a, b, c
  EXPECT_EQ(p.header["b"]["data_offsets"], json({6, 14}));
  EXPECT_EQ(p.header["c"]["data_offsets"], json({14, 22}));
  EXPECT_EQ(p.header["c"]["shape"], json::array());
  EXPECT_EQ(p.header["a"]["dtype"], "BF16");
  EXPECT_EQ(TensorValues(p, "a"), (std::vector<float>{1.0f, 0.5f, 3.0f}));
  float b1;
  std::memcpy(&b1, p.data.data() + 10, 4);
  EXPECT_EQ(b1, -2.0f);

  checkpoint::SafetensorsWriter ins(checkpoint::TensorOrder::kInsertion);
  ASSERT_TRUE(ins.AddF32("z", {1}, std::vector<float>{1.0f}).ok());
  ASSERT_TRUE(ins.AddF32("y", {1}, std::vector<float>{2.0f}).ok());
  const Parsed q = ParseSafetensors(*ins.Serialize());
  EXPECT_EQ(q.header["z"]["data_offsets"], json({0, 4}));
  EXPECT_FALSE(q.header.contains("__metadata__"));
}

TEST(SafetensorsWriterTest, RejectsInvalidTensors) {
  checkpoint::SafetensorsWriter w;
  EXPECT_FALSE(w.AddF32("", {1}, std::vector<float>{1.0f}).ok());
  EXPECT_FALSE(w.AddF32("__metadata__", {1}, std::vector<float>{1.0f}).ok());
  EXPECT_FALSE(w.AddF32("x", {2}, std::vector<float>{1.0f}).ok());  // size mismatch
  EXPECT_FALSE(w.AddF32("x", {-1}, std::vector<float>{}).ok());
  EXPECT_TRUE(w.AddF32("x", {1}, std::vector<float>{1.0f}).ok());
  EXPECT_EQ(w.AddF32("x", {1}, std::vector<float>{1.0f}).code(), absl::StatusCode::kAlreadyExists);
  EXPECT_TRUE(w.AddBf16("empty", {0, 4}, std::vector<float>{}).ok());
  EXPECT_FALSE(w.WriteFile("/nonexistent-dir/x.safetensors").ok());
}

}  // namespace
}  // namespace vla::tools
