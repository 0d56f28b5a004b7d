// Pipeline with PipelineOptions::random_weights_seed on the CPU backend: a config-only model
// directory (config.json + tokenizer.model, tools/lib/tiny_model.h WriteConfigOnlyModel) at the
// tiny shapes runs whole steps; a directory without either file is a typed error.
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "engine/backend.h"
#include "engine/checkpoint/safetensors_writer.h"
#include "engine/openvla/pipeline.h"
#include "tools/lib/tiny_model.h"
#include "tools/lib/tiny_tokenizer.h"
#include "gtest/gtest.h"
#include "tests/common/random_rgb_image.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

namespace fs = std::filesystem;

using test::RandomImage;

class RandomWeightsPipelineTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::make_unique<vla::testing::ScopedTempDir>("random_weights_test");
    const absl::Status s =
        tools::WriteConfigOnlyModel(dir_->path().string(), tools::ModelShapes::kTiny);
    ASSERT_TRUE(s.ok()) << s;
  }
  absl::StatusOr<std::unique_ptr<Pipeline>> Make(std::optional<uint64_t> seed) const {
    PipelineOptions o;
    o.model_dir = dir_->path().string();
    o.random_weights_seed = seed;
    o.kv_budget_bytes = 64LL << 20;
    return Pipeline::Create(o, MakeCpuBackend());
  }
  // One greedy step of `p` on a fixed image and instruction; the prefill logits are kept.
  static StepResult RunStep(Pipeline& p) {
    StepResult r;
    absl::StatusOr<std::unique_ptr<Session>> session =
        p.NewSession("pick up the red bowl and place it on the plate", "bridge_orig");
    EXPECT_TRUE(session.ok()) << session.status();
    if (!session.ok()) return r;
    const RgbImage image = RandomImage(7);
    StepInput in;
    in.session = session->get();
    in.rgb224 = &image;
    const absl::Status s = p.Step({&in, 1}, {&r, 1}, /*keep_logits=*/true);
    EXPECT_TRUE(s.ok()) << s;
    return r;
  }
  const fs::path& dir() const { return dir_->path(); }

 private:
  std::unique_ptr<vla::testing::ScopedTempDir> dir_;
};

TEST_F(RandomWeightsPipelineTest, ConfigOnlyDirectoryRunsAStep) {
  ASSERT_FALSE(fs::exists(dir() / "model.safetensors"));
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(1);
  ASSERT_TRUE(p.ok()) << p.status();
  const ModelInfo& info = (*p)->info();
  EXPECT_EQ(info.weights, "random (seed 1)");
  const checkpoint::OpenVlaConfig tiny = tools::TinyOpenVlaConfig();
  EXPECT_EQ(info.llm_layers, tiny.text.num_hidden_layers);
  EXPECT_EQ(info.llm_hidden, tiny.text.hidden_size);
  EXPECT_EQ(info.vocab, tiny.text.vocab_size);
  EXPECT_EQ(info.action_dim, kActionTokens);

  const StepResult r = RunStep(**p);
  ASSERT_EQ(r.prefill_logits.size(), static_cast<size_t>(tiny.text.vocab_size));
  for (int t : r.tokens) {
    EXPECT_GE(t, 0);
    EXPECT_LT(t, tiny.text.vocab_size);
  }
  for (double a : r.action) EXPECT_TRUE(std::isfinite(a));
  for (double a : r.action_normalized) {
    EXPECT_GE(a, -1.0);
    EXPECT_LE(a, 1.0);
  }
  EXPECT_EQ(r.decode_passes, kActionTokens - 1);
}

TEST_F(RandomWeightsPipelineTest, TheSeedDeterminesTheWeights) {
  absl::StatusOr<std::unique_ptr<Pipeline>> a = Make(1), b = Make(1), c = Make(2);
  ASSERT_TRUE(a.ok() && b.ok() && c.ok());
  EXPECT_EQ((*c)->info().weights, "random (seed 2)");
  const StepResult ra = RunStep(**a), rb = RunStep(**b), rc = RunStep(**c);
  ASSERT_FALSE(ra.prefill_logits.empty());
  EXPECT_EQ(ra.prefill_logits, rb.prefill_logits);
  EXPECT_EQ(ra.tokens, rb.tokens);
  EXPECT_NE(ra.prefill_logits, rc.prefill_logits);
}

TEST_F(RandomWeightsPipelineTest, WithoutASeedTheWeightsAreNeeded) {
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(std::nullopt);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kNotFound) << p.status();
  EXPECT_NE(p.status().message().find("model.safetensors"), absl::string_view::npos) << p.status();
}

TEST_F(RandomWeightsPipelineTest, MissingConfigIsNotFound) {
  fs::remove(dir() / "config.json");
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(1);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kNotFound) << p.status();
  EXPECT_NE(p.status().message().find("config.json"), absl::string_view::npos) << p.status();
}

TEST_F(RandomWeightsPipelineTest, MissingDirectoryIsNotFound) {
  PipelineOptions o;
  o.model_dir = (dir() / "absent").string();
  o.random_weights_seed = 1;
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Pipeline::Create(o, MakeCpuBackend());
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kNotFound) << p.status();
}

TEST_F(RandomWeightsPipelineTest, MissingTokenizerIsNotFound) {
  fs::remove(dir() / "tokenizer.model");
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(1);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kNotFound) << p.status();
  EXPECT_NE(p.status().message().find("tokenizer.model"), absl::string_view::npos) << p.status();
}

// The 32000-piece tokenizer of the openvla-7b directory does not fit the tiny config.
TEST_F(RandomWeightsPipelineTest, TokenizerOfAnotherVocabularyIsInvalidArgument) {
  absl::StatusOr<std::string> padded = tools::PaddedTinyTokenizer(tools::kLlama2TokenizerPieces);
  ASSERT_TRUE(padded.ok()) << padded.status();
  ASSERT_TRUE(checkpoint::WriteFileAtomically((dir() / "tokenizer.model").string(), *padded).ok());
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(1);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kInvalidArgument) << p.status();
  EXPECT_NE(p.status().message().find("32000 pieces"), absl::string_view::npos) << p.status();
}

}  // namespace
}  // namespace vla::openvla
