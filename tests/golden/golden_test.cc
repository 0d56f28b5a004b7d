// Conformance against the independent timm + transformers reference (tests/golden/make_golden.py):
// every stage of every case is compared with a stated tolerance, and the worst error is printed
// next to the allowed one. CPU fp32 tolerances: per-stage relative error <= 1e-4 (max abs
// difference over max abs reference value), identical tokens wherever the reference's top-1/top-2
// logit gap exceeds the logit tolerance, actions within 1e-6.
#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <cstring>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>

#include "engine/backend.h"
#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/openvla/action_decoder.h"
#include "engine/openvla/model.h"
#include "engine/openvla/preprocess.h"
#include "nlohmann/json.hpp"

namespace vla {
namespace {
namespace fs = std::filesystem;

const fs::path kData = fs::path(VLA_SOURCE_DIR) / "tests/golden/data";
constexpr double kStageTol = 1e-4;
constexpr double kActionTol = 1e-6;

double RelErr(const std::vector<float>& got, const std::vector<float>& want) {
  double diff = 0, ref = 0;
  for (size_t i = 0; i < want.size(); ++i) {
    diff = std::max(diff, std::fabs(static_cast<double>(got[i]) - want[i]));
    ref = std::max(ref, std::fabs(static_cast<double>(want[i])));
  }
  return diff / std::max(ref, 1e-30);
}

std::vector<float> HostCopy(Backend& be, const Tensor& t) {
  std::vector<float> v(t.numel());
  EXPECT_TRUE(be.Download(t, v).ok());
  return v;
}

class GoldenTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = kData / "v1";
    if (!fs::exists(dir_ / "model.safetensors.gz")) {
      GTEST_SKIP() << "golden data absent at " << dir_
                   << " (run tests/golden/make_golden.py where torch/timm/transformers exist)";
    }
    tmp_ = fs::temp_directory_path() / ("vla_golden_" + std::to_string(::getpid()));
    fs::create_directories(tmp_);
    auto raw = checkpoint::ReadGzipFile((dir_ / "model.safetensors.gz").string());
    ASSERT_TRUE(raw.ok()) << raw.status();
    std::ofstream(tmp_ / "model.safetensors", std::ios::binary) << *raw;
    fs::copy_file(dir_ / "config.json", tmp_ / "config.json", fs::copy_options::overwrite_existing);
    backend_ = MakeCpuBackend();
    auto model = openvla::OpenVlaModel::Create(tmp_.string(), backend_.get());
    ASSERT_TRUE(model.ok()) << model.status();
    model_ = std::move(*model);
  }
  void TearDown() override {
    if (!tmp_.empty()) fs::remove_all(tmp_);
  }

  // Reports and checks one stage.
  void Stage(const std::string& label, const std::vector<float>& got,
             const std::vector<float>& want, double tol = kStageTol) {
    ASSERT_EQ(got.size(), want.size()) << label;
    const double e = RelErr(got, want);
    std::printf("  %-28s worst relative error %.3e (allowed %.0e)\n", label.c_str(), e, tol);
    EXPECT_LE(e, tol) << label;
    worst_[label] = std::max(worst_[label], e);
  }

  fs::path dir_, tmp_;
  std::unique_ptr<Backend> backend_;
  std::unique_ptr<openvla::OpenVlaModel> model_;
  std::map<std::string, double> worst_;
};

std::vector<float> F32(const checkpoint::SafetensorsFile& f, const std::string& name) {
  const checkpoint::TensorView* t = f.Find(name);
  EXPECT_NE(t, nullptr) << name;
  if (t == nullptr) return {};
  auto v = checkpoint::ToFloat32(*t);
  EXPECT_TRUE(v.ok());
  return *v;
}

std::vector<int64_t> I64(const checkpoint::SafetensorsFile& f, const std::string& name) {
  const checkpoint::TensorView* t = f.Find(name);
  EXPECT_TRUE(t != nullptr && t->dtype == DType::kI64) << name << " must be an I64 tensor";
  if (t != nullptr && t->dtype != DType::kI64) t = nullptr;
  std::vector<int64_t> v(t ? t->numel() : 0);
  if (t) std::memcpy(v.data(), t->data, v.size() * 8);
  return v;
}

std::vector<double> F64(const checkpoint::SafetensorsFile& f, const std::string& name) {
  const checkpoint::TensorView* t = f.Find(name);
  EXPECT_TRUE(t != nullptr && t->dtype == DType::kF64) << name << " must be an F64 tensor";
  if (t != nullptr && t->dtype != DType::kF64) t = nullptr;
  std::vector<double> v(t ? t->numel() : 0);
  if (t) std::memcpy(v.data(), t->data, v.size() * 8);
  return v;
}

TEST_F(GoldenTest, EveryStageOfEveryCaseMatchesTheReference) {
  const auto& cfg = model_->config();
  int cases = 0;
  for (int c = 0; fs::exists(dir_ / ("case" + std::to_string(c) + ".safetensors.gz")); ++c, ++cases) {
    auto bytes = checkpoint::ReadGzipFile((dir_ / ("case" + std::to_string(c) + ".safetensors.gz")).string());
    ASSERT_TRUE(bytes.ok());
    auto file = checkpoint::SafetensorsFile::FromBuffer(std::move(*bytes), "case" + std::to_string(c));
    ASSERT_TRUE(file.ok()) << file.status();
    const auto& g = **file;
    const std::string unnorm_key = g.metadata().at("unnorm_key");
    std::printf("case %d: \"%s\" (%s)\n", c, g.metadata().at("instruction").c_str(), unnorm_key.c_str());

    // Preprocessing: PIL bicubic resize + the two normalisations.
    const checkpoint::TensorView* img = g.Find("input_image");
    ASSERT_NE(img, nullptr);
    openvla::RgbImage rgb;
    rgb.height = static_cast<int>(img->shape[0]);
    rgb.width = static_cast<int>(img->shape[1]);
    rgb.pixels.assign(img->data, img->data + img->nbytes);
    auto resized = openvla::ResizeBicubicPil(rgb, 224, 224);
    ASSERT_TRUE(resized.ok());
    auto px = openvla::NormalizeForTowers(*resized);
    ASSERT_TRUE(px.ok());
    Stage("pixel_values", *px, F32(g, "pixel_values"));

    // Vision, projector and the LLM stages through the dump hook.
    std::map<std::string, std::vector<float>> dumped;
    model_->set_dump([&](std::string_view name, const Tensor& t) {
      dumped[std::string(name)] = HostCopy(*backend_, t);
    });
    std::vector<const std::vector<float>*> pxs = {&*px};
    auto visual = model_->EncodeImages(pxs);
    ASSERT_TRUE(visual.ok()) << visual.status();
    Stage("dino", dumped["vit.dino.out"], F32(g, "dino"));
    Stage("siglip", dumped["vit.siglip.out"], F32(g, "siglip"));
    Stage("fused", dumped["vit.fused"], F32(g, "fused"));
    Stage("projector", dumped["projector.out"], F32(g, "projector"));

    auto ids64 = nlohmann::json::parse(g.metadata().at("input_ids")).get<std::vector<int>>();
    const int N = openvla::OpenVlaModel::PromptLength(static_cast<int>(ids64.size()));
    const int L = cfg.text.num_hidden_layers;
    auto pool = kv_cache::KvPool::Create(backend_.get(), 1LL << 30);
    auto kv = pool->Acquire(L, N + 7, cfg.text.num_key_value_heads * cfg.text.head_dim());
    ASSERT_TRUE(kv.ok());
    openvla::PrefillItem item;
    item.kv = kv->get();
    item.visual = *visual;
    item.text_ids = ids64;
    std::vector<openvla::PrefillItem> items(1);
    items[0] = std::move(item);
    ASSERT_TRUE(model_->Prefill(items).ok());
    Stage("inputs_embeds", dumped["llm.inputs_embeds"], F32(g, "hidden_states.0"));
    for (int l = 0; l + 1 < L; ++l) {
      Stage("llm.layer" + std::to_string(l), dumped["llm.l" + std::to_string(l) + ".out"],
            F32(g, "hidden_states." + std::to_string(l + 1)));
    }
    // hidden_states.L is the final norm of every position; the engine normalises only the
    // last row, which is compared with the reference's last row.
    const std::vector<float> last_norm_ref = F32(g, "hidden_states." + std::to_string(L));
    std::vector<float> last_row(last_norm_ref.end() - cfg.text.hidden_size, last_norm_ref.end());
    Stage("final_norm(last)", dumped["llm.final_norm"], last_row);
    Stage("prefill_logits", items[0].last_logits, F32(g, "prefill_logits"));

    // Greedy tokens with the KV cache, through the engine's own generation loop.
    std::vector<openvla::DecodeItem> d(1);
    d[0].kv = kv->get();
    d[0].token = items[0].next_token;
    d[0].position = N;
    std::vector<std::vector<int>> generated;
    ASSERT_TRUE(model_->GreedyDecode(d, 7, &generated).ok());
    const std::vector<int>& tokens = generated[0];
    const auto want_tokens = I64(g, "tokens");
    const auto gaps = F32(g, "logit_gaps");
    ASSERT_EQ(want_tokens.size(), 7u);
    for (int k = 0; k < 7; ++k) {
      if (gaps[k] > 1e-3) {
        EXPECT_EQ(tokens[k], want_tokens[k]) << "case " << c << " token " << k << " (gap " << gaps[k] << ")";
      } else if (tokens[k] != want_tokens[k]) {
        std::printf("  token %d differs on a near-tie (gap %.2e): stopping token comparison\n", k, gaps[k]);
        break;
      }
      if (tokens[k] != want_tokens[k]) break;  // later tokens depend on this one
    }
    std::printf("  tokens %s\n", tokens == std::vector<int>(want_tokens.begin(), want_tokens.end()) ? "identical" : "DIFFER");

    // Action decoding of the reference's tokens (independent of any token flip above).
    auto act = openvla::DecodeActionTokens(std::vector<int>(want_tokens.begin(), want_tokens.end()),
                                           cfg, unnorm_key);
    ASSERT_TRUE(act.ok()) << act.status();
    const auto want_norm = F64(g, "action_norm"), want_act = F64(g, "action");
    double worst = 0;
    for (int k = 0; k < 7; ++k) {
      worst = std::max({worst, std::fabs(act->normalized[k] - want_norm[k]),
                        std::fabs(act->action[k] - want_act[k])});
    }
    std::printf("  %-28s worst absolute error %.3e (allowed %.0e)\n", "action", worst, kActionTol);
    EXPECT_LE(worst, kActionTol);
  }
  EXPECT_GE(cases, 4);
  std::printf("worst per stage over %d cases:\n", cases);
  for (const auto& [k, v] : worst_) std::printf("  %-28s %.3e\n", k.c_str(), v);
}

// The loader's declared tensor table against the reference's full-size openvla-7b manifest
// (built on the meta device): every name and shape, nothing missing, nothing extra.
TEST(ManifestTest, TensorTableMatchesTheFullSizeManifest) {
  const fs::path manifest = kData / "openvla7b_manifest.json";
  if (!fs::exists(manifest)) GTEST_SKIP() << "manifest absent at " << manifest;
  std::ifstream in(manifest);
  nlohmann::json j = nlohmann::json::parse(in);
  const std::string config = R"({"model_type": "openvla",
    "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
    "text_config": {"model_type": "llama", "vocab_size": 32064, "pad_token_id": 32000},
    "norm_stats": {"bridge_orig": {"action": {"q01": [0,0,0,0,0,0,0], "q99": [1,1,1,1,1,1,1]}}}})";
  auto cfg = checkpoint::ParseOpenVlaConfig(config, "");
  ASSERT_TRUE(cfg.ok()) << cfg.status();
  std::map<std::string, std::vector<int64_t>> required, unused;
  for (const auto& s : checkpoint::RequiredTensors(*cfg)) required[s.name] = s.shape;
  for (const auto& s : checkpoint::UnusedTensors(*cfg)) unused[s.name] = s.shape;
  std::map<std::string, std::vector<int64_t>> listed;
  for (const auto& t : j["tensors"]) listed[t["name"].get<std::string>()] = t["shape"].get<std::vector<int64_t>>();
  int extra = 0, missing = 0, misshaped = 0;
  for (const auto& [name, shape] : listed) {
    auto r = required.find(name);
    auto u = unused.find(name);
    if (r == required.end() && u == unused.end()) {
      ADD_FAILURE() << "manifest tensor not in the loader's table: " << name;
      ++extra;
    } else if ((r != required.end() ? r->second : u->second) != shape) {
      ADD_FAILURE() << "shape differs for " << name;
      ++misshaped;
    }
  }
  for (const auto& [name, shape] : required) {
    if (!listed.count(name)) {
      ADD_FAILURE() << "required tensor missing from the manifest: " << name;
      ++missing;
    }
  }
  std::printf("manifest: %zu tensors; table: %zu required + %zu unused; extra %d, missing %d, misshaped %d\n",
              listed.size(), required.size(), unused.size(), extra, missing, misshaped);
}

}  // namespace
}  // namespace vla
