// Conformance against the independent timm + transformers reference (tests/golden/make_golden.py):
// every stage of every case is compared with a stated tolerance, and the worst error is printed
// next to the allowed one. CPU fp32 tolerances: per-stage relative error <= 1e-4 (max abs
// difference over max abs reference value), identical tokens wherever the reference's top-1/top-2
// logit gap exceeds the logit tolerance, actions within 1e-6.
//
// The data are committed in tests/golden/data/ (format 2, see tests/golden/README.md); the
// environment variable VLA_GOLDEN_DATA points the tests at another directory of the same layout
// (deploy/test.sh runs them on the files it regenerates). Missing data are a failure, never a
// skip.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>

#include "absl/status/status.h"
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

constexpr double kStageTol = 1e-4;
// The CUDA backend (bf16 weights and activations, f32 accumulation) against the f32 reference:
// every model stage within 2e-2 relative, tokens identical wherever the reference's top-1/top-2
// gap exceeds twice the logit error that tolerance allows (2 · 2e-2 · max|logit|).
constexpr double kCudaStageTol = 2e-2;
constexpr double kActionTol = 1e-6;
constexpr int kImage = 224;
constexpr int kActionDim = 7;

// $VLA_GOLDEN_DATA, else the committed tests/golden/data.
fs::path GoldenData() {
  const char* env = std::getenv("VLA_GOLDEN_DATA");
  if (env != nullptr && *env != '\0') return fs::path(env);
  return fs::path(VLA_SOURCE_DIR) / "tests/golden/data";
}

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

// Rows [begin, end) of a row-major [rows, cols] matrix.
std::vector<float> Rows(const std::vector<float>& m, size_t cols, size_t begin, size_t end) {
  if (end * cols > m.size()) return {};
  return std::vector<float>(m.begin() + begin * cols, m.begin() + end * cols);
}

const checkpoint::TensorView* Find(const checkpoint::SafetensorsFile& f, const std::string& name) {
  const checkpoint::TensorView* t = f.Find(name);
  EXPECT_NE(t, nullptr) << name << " missing from the case file";
  return t;
}

std::vector<float> F32(const checkpoint::SafetensorsFile& f, const std::string& name) {
  const checkpoint::TensorView* t = Find(f, name);
  if (t == nullptr) return {};
  auto v = checkpoint::ToFloat32(*t);
  EXPECT_TRUE(v.ok());
  return v.ok() ? *v : std::vector<float>{};
}

template <typename T>
std::vector<T> Raw(const checkpoint::SafetensorsFile& f, const std::string& name, DType dtype,
                   const char* dtype_name) {
  const checkpoint::TensorView* t = Find(f, name);
  if (t == nullptr) return {};
  EXPECT_TRUE(t->dtype == dtype) << name << " must be an " << dtype_name << " tensor";
  if (t->dtype != dtype) return {};
  std::vector<T> v(t->numel());
  std::memcpy(v.data(), t->data, v.size() * sizeof(T));
  return v;
}
std::vector<int64_t> I64(const checkpoint::SafetensorsFile& f, const std::string& name) {
  return Raw<int64_t>(f, name, DType::kI64, "I64");
}
std::vector<double> F64(const checkpoint::SafetensorsFile& f, const std::string& name) {
  return Raw<double>(f, name, DType::kF64, "F64");
}

openvla::RgbImage Image(const checkpoint::SafetensorsFile& f, const std::string& name) {
  openvla::RgbImage rgb;
  const checkpoint::TensorView* t = f.Find(name);
  if (t == nullptr) return rgb;
  EXPECT_TRUE(t->dtype == DType::kU8 && t->shape.size() == 3 && t->shape[2] == 3) << name;
  rgb.height = static_cast<int>(t->shape[0]);
  rgb.width = static_cast<int>(t->shape[1]);
  rgb.pixels.assign(t->data, t->data + t->nbytes);
  return rgb;
}

// One case file with the reference tensors that format 2 stores without duplication rebuilt:
// pixel_values from pixel_lut and the resized image, fused = concat(dino, siglip),
// inputs_embeds = [text row 0, projector, text rows 1..].
struct GoldenCase {
  int index = 0;
  std::unique_ptr<checkpoint::SafetensorsFile> file;
  std::string instruction, unnorm_key;
  std::vector<int> ids;
  openvla::RgbImage input;
  std::vector<uint8_t> resized;  // reference resize [224, 224, 3]
  std::vector<float> pixel_values, dino, siglip, fused, projector, inputs_embeds;
  std::vector<std::vector<float>> layer_out;  // hidden_states.1 .. L-1
  std::vector<float> final_norm_last, prefill_logits, topk, gaps;
  std::vector<int64_t> topk_ids, tokens;
  std::vector<double> action_norm, action;
};

absl::StatusOr<GoldenCase> LoadCase(const fs::path& dir, int c, int num_layers, int hidden) {
  GoldenCase g;
  g.index = c;
  const std::string name = "case" + std::to_string(c) + ".safetensors.gz";
  auto bytes = checkpoint::ReadGzipFile((dir / name).string());
  if (!bytes.ok()) return bytes.status();
  auto file = checkpoint::SafetensorsFile::FromBuffer(std::move(*bytes), name);
  if (!file.ok()) return file.status();
  g.file = std::move(*file);
  const auto& f = *g.file;
  const auto& md = f.metadata();
  for (const char* key : {"golden_format_version", "instruction", "unnorm_key", "input_ids"}) {
    if (!md.count(key)) return absl::InvalidArgumentError(name + ": no metadata " + key);
  }
  if (md.at("golden_format_version") != "2") {
    return absl::InvalidArgumentError(name + ": golden format " + md.at("golden_format_version") +
                                      ", this test reads format 2");
  }
  g.instruction = md.at("instruction");
  g.unnorm_key = md.at("unnorm_key");
  g.ids = nlohmann::json::parse(md.at("input_ids")).get<std::vector<int>>();

  g.input = Image(f, "input_image");
  const openvla::RgbImage resized =
      f.Find("resized_image") != nullptr ? Image(f, "resized_image") : g.input;
  if (resized.width != kImage || resized.height != kImage) {
    return absl::InvalidArgumentError(name + ": no 224x224 image for pixel_values");
  }
  g.resized = resized.pixels;
  const std::vector<float> lut = F32(f, "pixel_lut");  // [6, 256]
  if (lut.size() != 6 * 256) return absl::InvalidArgumentError(name + ": pixel_lut not [6,256]");
  const size_t plane = static_cast<size_t>(kImage) * kImage;
  g.pixel_values.resize(6 * plane);
  for (size_t ch = 0; ch < 6; ++ch) {
    for (size_t p = 0; p < plane; ++p) {
      g.pixel_values[ch * plane + p] = lut[ch * 256 + g.resized[p * 3 + ch % 3]];
    }
  }

  g.dino = F32(f, "dino");
  g.siglip = F32(f, "siglip");
  const size_t P = openvla::kNumVisualTokens;
  if (g.dino.size() % P != 0 || g.siglip.size() % P != 0) {
    return absl::InvalidArgumentError(name + ": dino/siglip are not [256, D]");
  }
  const size_t dd = g.dino.size() / P, ds = g.siglip.size() / P;
  for (size_t r = 0; r < P; ++r) {
    g.fused.insert(g.fused.end(), g.dino.begin() + r * dd, g.dino.begin() + (r + 1) * dd);
    g.fused.insert(g.fused.end(), g.siglip.begin() + r * ds, g.siglip.begin() + (r + 1) * ds);
  }
  g.projector = F32(f, "projector");
  const std::vector<float> text = F32(f, "inputs_embeds.text");  // [1 + T, hidden]
  if (g.projector.size() != P * hidden || text.size() != (g.ids.size()) * hidden) {
    return absl::InvalidArgumentError(name + ": projector / inputs_embeds.text shapes");
  }
  g.inputs_embeds.assign(text.begin(), text.begin() + hidden);
  g.inputs_embeds.insert(g.inputs_embeds.end(), g.projector.begin(), g.projector.end());
  g.inputs_embeds.insert(g.inputs_embeds.end(), text.begin() + hidden, text.end());

  for (int l = 1; l < num_layers; ++l)
    g.layer_out.push_back(F32(f, "hidden_states." + std::to_string(l)));
  g.final_norm_last = F32(f, "hidden_states." + std::to_string(num_layers) + ".last");
  g.prefill_logits = F32(f, "prefill_logits");
  g.topk = F32(f, "decode_logits_topk");
  g.topk_ids = I64(f, "decode_logits_topk_ids");
  g.tokens = I64(f, "tokens");
  g.gaps = F32(f, "logit_gaps");
  g.action_norm = F64(f, "action_norm");
  g.action = F64(f, "action");
  if (g.tokens.size() != kActionDim || g.gaps.size() != kActionDim ||
      g.topk.size() != g.topk_ids.size() || g.topk.size() % kActionDim != 0) {
    return absl::InvalidArgumentError(name + ": token/top-k tensors have unexpected shapes");
  }
  return g;
}

// Parameter: the backend under test, "cpu" (the f32 reference backend) or "cuda".
class GoldenTest : public ::testing::TestWithParam<std::string> {
 protected:
  bool OnCuda() const { return GetParam() == "cuda"; }
  double StageTol() const { return OnCuda() ? kCudaStageTol : kStageTol; }

  void SetUp() override {
    if (OnCuda()) {
      if (CudaDeviceCount() == 0) GTEST_SKIP() << "no CUDA device: the CUDA golden run skips";
      auto cuda = MakeCudaBackend(0);
      if (!cuda.ok() && absl::IsUnavailable(cuda.status())) {
        GTEST_SKIP() << "no CUDA device: " << cuda.status();
      }
      ASSERT_TRUE(cuda.ok()) << cuda.status();
      backend_ = std::move(*cuda);
    } else {
      backend_ = MakeCpuBackend();
    }
    dir_ = GoldenData() / "v2";
    ASSERT_TRUE(fs::exists(dir_ / "model.safetensors.gz"))
        << "golden data absent at " << dir_
        << " (committed in the repository; tests/golden/make_golden.py regenerates it)";
    tmp_ = fs::temp_directory_path() / ("vla_golden_" + std::to_string(::getpid()));
    fs::create_directories(tmp_);
    auto raw = checkpoint::ReadGzipFile((dir_ / "model.safetensors.gz").string());
    ASSERT_TRUE(raw.ok()) << raw.status();
    std::ofstream(tmp_ / "model.safetensors", std::ios::binary) << *raw;
    fs::copy_file(dir_ / "config.json", tmp_ / "config.json", fs::copy_options::overwrite_existing);
    auto model = openvla::OpenVlaModel::Create(tmp_.string(), backend_.get());
    ASSERT_TRUE(model.ok()) << model.status();
    model_ = std::move(*model);
    std::ifstream in(dir_ / "cases.json");
    ASSERT_TRUE(in.good()) << dir_ / "cases.json";
    index_ = nlohmann::json::parse(in);
  }
  void TearDown() override {
    if (!tmp_.empty()) fs::remove_all(tmp_);
  }

  int NumLayers() const { return model_->config().text.num_hidden_layers; }
  int Hidden() const { return model_->config().text.hidden_size; }

  // Reports and checks one stage.
  // `tol` < 0: the backend's stage tolerance.
  void Stage(const std::string& label, const std::vector<float>& got,
             const std::vector<float>& want, double tol = -1) {
    if (tol < 0) tol = StageTol();
    ASSERT_EQ(got.size(), want.size()) << label;
    ASSERT_FALSE(want.empty()) << label;
    const double e = RelErr(got, want);
    std::printf("  %-28s worst relative error %.3e (allowed %.0e)\n", label.c_str(), e, tol);
    EXPECT_LE(e, tol) << label;
    worst_[label] = std::max(worst_[label], e);
    allowed_[label] = tol;
  }

  void PrintWorst(const char* what, int n) {
    std::printf("worst per stage over %d %s:\n", n, what);
    for (const auto& [k, v] : worst_) {
      std::printf("  %-28s %.3e (allowed %.0e)\n", k.c_str(), v, allowed_[k]);
    }
  }

  // The engine's preprocessing of a case image: PIL bicubic resize + the two normalisations.
  std::vector<float> Preprocess(const GoldenCase& g) {
    auto resized = openvla::ResizeBicubicPil(g.input, kImage, kImage);
    EXPECT_TRUE(resized.ok());
    if (!resized.ok()) return {};
    // The resize is compared as its own stage: the bytes must be identical to PIL's.
    size_t differ = 0;
    int worst = 0;
    for (size_t i = 0; i < g.resized.size(); ++i) {
      const int d = std::abs(static_cast<int>(resized->pixels[i]) - g.resized[i]);
      differ += d != 0;
      worst = std::max(worst, d);
    }
    std::printf("  %-28s %zu of %zu bytes differ, worst by %d (allowed 0)\n",
                "resize (PIL bicubic)", differ, g.resized.size(), worst);
    EXPECT_EQ(differ, 0u) << "resize of case " << g.index;
    auto px = openvla::NormalizeForTowers(*resized);
    EXPECT_TRUE(px.ok());
    return px.ok() ? *px : std::vector<float>{};
  }

  // Checks the generated tokens against the reference (stopping at a near-tie flip).
  void CheckTokens(const GoldenCase& g, const std::vector<int>& tokens) {
    ASSERT_EQ(tokens.size(), static_cast<size_t>(kActionDim));
    double max_logit = 0;
    for (float v : g.prefill_logits) max_logit = std::max(max_logit, std::fabs(double{v}));
    const double min_gap = OnCuda() ? 2 * kCudaStageTol * max_logit : 1e-3;
    std::printf("  tokens compared where the reference gap exceeds %.3e\n", min_gap);
    for (int k = 0; k < kActionDim; ++k) {
      if (g.gaps[k] > min_gap) {
        EXPECT_EQ(tokens[k], g.tokens[k])
            << "case " << g.index << " token " << k << " (gap " << g.gaps[k] << ")";
      } else if (tokens[k] != g.tokens[k]) {
        std::printf("  token %d differs on a near-tie (gap %.2e): stopping token comparison\n", k,
                    g.gaps[k]);
        break;
      }
      if (tokens[k] != g.tokens[k]) break;  // later tokens depend on this one
    }
    const bool same = std::equal(tokens.begin(), tokens.end(), g.tokens.begin());
    std::printf("  tokens %s\n", same ? "identical" : "DIFFER");
  }

  std::shared_ptr<kv_cache::KvPool> Pool() {
    return kv_cache::KvPool::Create(backend_.get(), 1LL << 30);
  }

  fs::path dir_, tmp_;
  std::unique_ptr<Backend> backend_;
  std::unique_ptr<openvla::OpenVlaModel> model_;
  nlohmann::json index_;
  std::map<std::string, double> worst_, allowed_;
};

TEST_P(GoldenTest, EveryStageOfEveryCaseMatchesTheReference) {
  const auto& cfg = model_->config();
  const int L = NumLayers(), d = Hidden();
  const int num_cases = static_cast<int>(index_["cases"].size());
  ASSERT_GE(num_cases, 5);
  for (int c = 0; c < num_cases; ++c) {
    auto loaded = LoadCase(dir_, c, L, d);
    ASSERT_TRUE(loaded.ok()) << loaded.status();
    const GoldenCase& g = *loaded;
    std::printf("case %d: \"%s\" (%s), %zu ids\n", c, g.instruction.c_str(), g.unnorm_key.c_str(),
                g.ids.size());
    EXPECT_EQ(g.ids, index_["cases"][c]["input_ids"].get<std::vector<int>>());

    const std::vector<float> px = Preprocess(g);
    Stage("pixel_values", px, g.pixel_values, kStageTol);  // host preprocessing on both

    // Vision, projector and the LLM stages through the dump hook.
    std::map<std::string, std::vector<float>> dumped;
    model_->set_dump([&](std::string_view name, const Tensor& t) {
      dumped[std::string(name)] = HostCopy(*backend_, t);
    });
    std::vector<const std::vector<float>*> pxs = {&px};
    auto visual = model_->EncodeImages(pxs);
    ASSERT_TRUE(visual.ok()) << visual.status();
    Stage("dino", dumped["vit.dino.out"], g.dino);
    Stage("siglip", dumped["vit.siglip.out"], g.siglip);
    Stage("fused", dumped["vit.fused"], g.fused);
    Stage("projector", dumped["projector.out"], g.projector);

    const int N = openvla::OpenVlaModel::PromptLength(static_cast<int>(g.ids.size()));
    auto pool = Pool();
    ASSERT_NE(pool, nullptr);
    const int kv_width = cfg.text.num_key_value_heads * cfg.text.head_dim();
    auto kv = pool->Acquire(L, N + kActionDim, kv_width);
    ASSERT_TRUE(kv.ok());
    std::vector<openvla::PrefillItem> items(1);
    items[0].kv = kv->get();
    items[0].visual = *visual;
    items[0].text_ids = g.ids;
    ASSERT_TRUE(model_->Prefill(items).ok());
    Stage("inputs_embeds", dumped["llm.inputs_embeds"], g.inputs_embeds);
    for (int l = 0; l + 1 < L; ++l) {
      Stage("llm.layer" + std::to_string(l), dumped["llm.l" + std::to_string(l) + ".out"],
            g.layer_out[l]);
    }
    // hidden_states.L is the final norm; the engine normalises only the last row, which is what
    // the reference stores.
    Stage("final_norm(last)", dumped["llm.final_norm"], g.final_norm_last);
    Stage("prefill_logits", items[0].last_logits, g.prefill_logits);
    model_->set_dump(nullptr);

    // Greedy tokens with the KV cache, through the engine's own generation loop.
    std::vector<openvla::DecodeItem> dec(1);
    dec[0].kv = kv->get();
    dec[0].token = items[0].next_token;
    dec[0].position = N;
    std::vector<std::vector<int>> generated;
    ASSERT_TRUE(model_->GreedyDecode(dec, kActionDim, &generated).ok());
    CheckTokens(g, generated[0]);

    // Decode logits: a second cache fed the reference's tokens (teacher forcing), each step's
    // logits at the reference's top-k ids.
    auto kv2 = pool->Acquire(L, N + kActionDim, kv_width);
    ASSERT_TRUE(kv2.ok());
    std::vector<openvla::PrefillItem> again(1);
    again[0].kv = kv2->get();
    again[0].visual = *visual;
    again[0].text_ids = g.ids;
    ASSERT_TRUE(model_->Prefill(again).ok());
    const size_t topk = g.topk.size() / kActionDim;
    std::vector<float> got_top, want_top;
    for (int k = 1; k < kActionDim; ++k) {
      std::vector<openvla::DecodeItem> step(1);
      step[0].kv = kv2->get();
      step[0].token = static_cast<int>(g.tokens[k - 1]);
      step[0].position = N + k - 1;
      step[0].want_logits = true;
      ASSERT_TRUE(model_->Decode(step).ok());
      for (size_t j = 0; j < topk; ++j) {
        got_top.push_back(step[0].logits[g.topk_ids[k * topk + j]]);
        want_top.push_back(g.topk[k * topk + j]);
      }
    }
    Stage("decode_logits(top" + std::to_string(topk) + ")", got_top, want_top);

    // Action decoding of the reference's tokens (independent of any token flip above).
    auto act = openvla::DecodeActionTokens(std::vector<int>(g.tokens.begin(), g.tokens.end()), cfg,
                                           g.unnorm_key);
    ASSERT_TRUE(act.ok()) << act.status();
    double worst = 0;
    for (int k = 0; k < kActionDim; ++k) {
      worst = std::max({worst, std::fabs(act->normalized[k] - g.action_norm[k]),
                        std::fabs(act->action[k] - g.action[k])});
    }
    std::printf("  %-28s worst absolute error %.3e (allowed %.0e)\n", "action", worst, kActionTol);
    EXPECT_LE(worst, kActionTol);
    worst_["action (absolute)"] = std::max(worst_["action (absolute)"], worst);
    allowed_["action (absolute)"] = kActionTol;
  }
  PrintWorst("cases", num_cases);
}

// Several single cases through one batched forward: EncodeImages of B images, one Prefill of B
// prompts of different lengths, batched decode passes. Each item must equal its single-case
// reference at the same tolerances.
TEST_P(GoldenTest, BatchedCasesMatchTheirSingleCaseReferences) {
  const auto& cfg = model_->config();
  const int L = NumLayers(), d = Hidden();
  ASSERT_TRUE(index_.contains("batches") && !index_["batches"].empty())
      << "cases.json lists no batched case";
  int batches = 0;
  for (const auto& b : index_["batches"]) {
    const std::vector<int> members = b["cases"].get<std::vector<int>>();
    ASSERT_GE(members.size(), 2u);
    const size_t B = members.size();
    std::vector<GoldenCase> g;
    std::printf("batch of cases");
    for (int c : members) {
      auto loaded = LoadCase(dir_, c, L, d);
      ASSERT_TRUE(loaded.ok()) << loaded.status();
      g.push_back(std::move(*loaded));
      std::printf(" %d", c);
    }
    std::printf(" (one EncodeImages, one Prefill, batched decode)\n");

    std::vector<std::vector<float>> px(B);
    std::vector<const std::vector<float>*> pxs;
    for (size_t i = 0; i < B; ++i) {
      px[i] = Preprocess(g[i]);
      Stage("batch pixel_values", px[i], g[i].pixel_values, kStageTol);
      pxs.push_back(&px[i]);
    }
    std::map<std::string, std::vector<float>> dumped;
    model_->set_dump([&](std::string_view name, const Tensor& t) {
      dumped[std::string(name)] = HostCopy(*backend_, t);
    });
    auto visual = model_->EncodeImages(pxs);
    ASSERT_TRUE(visual.ok()) << visual.status();
    ASSERT_EQ(visual->rows(), static_cast<int64_t>(B) * openvla::kNumVisualTokens);
    const size_t P = openvla::kNumVisualTokens;
    for (size_t i = 0; i < B; ++i) {
      const auto slice = [&](const char* name, size_t cols) {
        return Rows(dumped[name], cols, i * P, (i + 1) * P);
      };
      Stage("batch dino", slice("vit.dino.out", cfg.dino.embed_dim), g[i].dino);
      Stage("batch siglip", slice("vit.siglip.out", cfg.siglip.embed_dim), g[i].siglip);
      Stage("batch fused", slice("vit.fused", cfg.dino.embed_dim + cfg.siglip.embed_dim),
            g[i].fused);
      Stage("batch projector", slice("projector.out", d), g[i].projector);
    }

    auto pool = Pool();
    ASSERT_NE(pool, nullptr);
    const int kv_width = cfg.text.num_key_value_heads * cfg.text.head_dim();
    std::vector<std::unique_ptr<kv_cache::KvCache>> kvs;
    std::vector<openvla::PrefillItem> items(B);
    std::vector<int> N(B);
    for (size_t i = 0; i < B; ++i) {
      N[i] = openvla::OpenVlaModel::PromptLength(static_cast<int>(g[i].ids.size()));
      auto kv = pool->Acquire(L, N[i] + kActionDim, kv_width);
      ASSERT_TRUE(kv.ok());
      kvs.push_back(std::move(*kv));
      items[i].kv = kvs.back().get();
      items[i].visual = visual->RowSlice(i * P, (i + 1) * P);
      items[i].text_ids = g[i].ids;
    }
    ASSERT_TRUE(model_->Prefill(items).ok());
    size_t row = 0;
    for (size_t i = 0; i < B; ++i) {
      const size_t n = N[i];
      Stage("batch inputs_embeds", Rows(dumped["llm.inputs_embeds"], d, row, row + n),
            g[i].inputs_embeds);
      for (int l = 0; l + 1 < L; ++l) {
        Stage("batch llm.layer" + std::to_string(l),
              Rows(dumped["llm.l" + std::to_string(l) + ".out"], d, row, row + n),
              g[i].layer_out[l]);
      }
      Stage("batch final_norm(last)", Rows(dumped["llm.final_norm"], d, i, i + 1),
            g[i].final_norm_last);
      Stage("batch prefill_logits", items[i].last_logits, g[i].prefill_logits);
      row += n;
    }
    model_->set_dump(nullptr);

    std::vector<openvla::DecodeItem> dec(B);
    for (size_t i = 0; i < B; ++i) {
      dec[i].kv = kvs[i].get();
      dec[i].token = items[i].next_token;
      dec[i].position = N[i];
    }
    std::vector<std::vector<int>> generated;
    ASSERT_TRUE(model_->GreedyDecode(dec, kActionDim, &generated).ok());
    ASSERT_EQ(generated.size(), B);
    for (size_t i = 0; i < B; ++i) {
      std::printf("  item %zu (case %d):", i, members[i]);
      CheckTokens(g[i], generated[i]);
      EXPECT_EQ(generated[i], b["tokens"][i].get<std::vector<int>>()) << "cases.json batch tokens";
    }
    ++batches;
  }
  PrintWorst("batches (every item)", batches);
}

// The loader's declared tensor table against the reference's full-size openvla-7b manifest
// (built on the meta device): every name and shape, nothing missing, nothing extra.
INSTANTIATE_TEST_SUITE_P(Backends, GoldenTest, ::testing::Values("cpu", "cuda"),
                         [](const ::testing::TestParamInfo<std::string>& p) { return p.param; });

TEST(ManifestTest, TensorTableMatchesTheFullSizeManifest) {
  const fs::path manifest = GoldenData() / "openvla7b_manifest.json";
  ASSERT_TRUE(fs::exists(manifest)) << "manifest absent at " << manifest;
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
  int64_t params = 0;
  for (const auto& t : j["tensors"]) {
    const auto shape = t["shape"].get<std::vector<int64_t>>();
    listed[t["name"].get<std::string>()] = shape;
    int64_t n = 1;
    for (int64_t s : shape) n *= s;
    params += n;
    EXPECT_EQ(t["dtype"], "BF16") << t["name"];
  }
  EXPECT_EQ(listed.size(), j["tensors"].size()) << "duplicate names in the manifest";
  int extra = 0, missing = 0, misshaped = 0, unlisted_unused = 0;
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
  for (const auto& [name, shape] : unused) {
    if (!listed.count(name)) {
      ADD_FAILURE() << "the loader's unused-tensor table names a tensor openvla-7b lacks: " << name;
      ++unlisted_unused;
    }
  }
  EXPECT_EQ(params, 7541237184LL) << "spec §7.1 parameter count";
  EXPECT_EQ(j["total_parameters"].get<int64_t>(), params);
  std::printf(
      "manifest: %zu tensors, %lld parameters; table: %zu required + %zu unused; extra %d, "
      "missing %d, misshaped %d, unused not in the manifest %d\n",
      listed.size(), static_cast<long long>(params), required.size(), unused.size(), extra, missing,
      misshaped, unlisted_unused);
}

}  // namespace
}  // namespace vla
