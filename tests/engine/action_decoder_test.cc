// Token → normalised action → un-normalised action (openvla-spec.md §6.2-§6.3, §10).
#include "engine/openvla/action_decoder.h"

#include <vector>

#include "gtest/gtest.h"

namespace vla::openvla {
namespace {

constexpr int kVocab = 32000;  // 32064 - 64
constexpr int kBins = 256;

// c_k = -1 + (2k + 1)/255 (spec §6.2).
double Center(int k) { return -1.0 + (2.0 * k + 1.0) / 255.0; }

TEST(ActionDecoderTest, SpecSanityVectors) {
  EXPECT_NEAR(TokenToNormalizedAction(31744, kVocab, kBins), 0.996078431, 1e-9);
  EXPECT_NEAR(TokenToNormalizedAction(31744, kVocab, kBins), 254.0 / 255.0, 1e-12);
  EXPECT_NEAR(TokenToNormalizedAction(31745, kVocab, kBins), 254.0 / 255.0, 1e-12);
  EXPECT_NEAR(TokenToNormalizedAction(31999, kVocab, kBins), -254.0 / 255.0, 1e-12);
  EXPECT_NEAR(TokenToNormalizedAction(31999, kVocab, kBins), -0.99608, 1e-5);
  // c127 = 0: d = 128, k = 127.
  EXPECT_NEAR(TokenToNormalizedAction(32000 - 128, kVocab, kBins), 0.0, 1e-15);
  // Neighbouring bins are 2/255 apart; a lower id is a higher bin.
  EXPECT_NEAR(TokenToNormalizedAction(31871, kVocab, kBins), 2.0 / 255.0, 1e-12);
  EXPECT_NEAR(TokenToNormalizedAction(31873, kVocab, kBins), -2.0 / 255.0, 1e-12);
}

TEST(ActionDecoderTest, ClampsOutOfRangeIds) {
  // ids >= 32000 clamp to k = 0 (-0.996), ids below 31744 clamp to k = 254 (+0.996).
  for (int id : {32000, 32001, 32063, 100000}) {
    EXPECT_NEAR(TokenToNormalizedAction(id, kVocab, kBins), Center(0), 1e-12) << id;
  }
  for (int id : {31743, 31000, 2, 0}) {
    EXPECT_NEAR(TokenToNormalizedAction(id, kVocab, kBins), Center(254), 1e-12) << id;
  }
}

TEST(ActionDecoderTest, EveryValidIdIsItsBinCenter) {
  for (int id = 31744; id < 32000; ++id) {
    int k = 32000 - id - 1;
    if (k > 254) k = 254;
    EXPECT_NEAR(TokenToNormalizedAction(id, kVocab, kBins), Center(k), 1e-12) << id;
  }
}

TEST(ActionDecoderTest, OtherVocabularySize) {
  // The tiny model's action vocabulary is 1024: id 1023 → k 0, id 1024-128 → 0.
  EXPECT_NEAR(TokenToNormalizedAction(1023, 1024, kBins), Center(0), 1e-12);
  EXPECT_NEAR(TokenToNormalizedAction(1024 - 128, 1024, kBins), 0.0, 1e-15);
  EXPECT_NEAR(TokenToNormalizedAction(1024 - 256, 1024, kBins), Center(254), 1e-12);
}

TEST(ActionDecoderTest, SglangTokensWithHandChosenStats) {
  // The SGLang example's tokens (spec §10); bridge_orig q01/q99 are not in the spec, so use
  // arbitrary stats with the bridge mask (gripper not normalised).
  const std::vector<int> tokens = {31888, 31869, 31900, 31912, 31823, 31882, 31744};
  // k = 32000 - id - 1 = 111, 130, 99, 87, 176, 117, 255→254.
  checkpoint::ActionStats s;
  s.q01 = {-1.0, 0.0, 2.0, -0.5, 10.0, -3.0, 0.0};
  s.q99 = {1.0, 4.0, 3.0, 0.5, 20.0, 3.0, 1.0};
  s.mask = {true, true, true, true, true, true, false};
  std::vector<double> norm;
  for (int t : tokens) norm.push_back(TokenToNormalizedAction(t, kVocab, kBins));
  // 0.5 (c_k + 1) = (2k + 1)/510, so a = (2k + 1)/510 · (q99 - q01) + q01.
  const std::vector<double> expected = {
      223.0 / 510 * 2 - 1,      // -64/510 = -0.12549...
      261.0 / 510 * 4,          // 2.047058...
      199.0 / 510 * 1 + 2,      // 2.390196...
      175.0 / 510 * 1 - 0.5,    // -0.156862...
      353.0 / 510 * 10 + 10,    // 16.921568...
      235.0 / 510 * 6 - 3,      // -0.235294...
      254.0 / 255,              // gripper passes through: 0.996078
  };
  auto a = UnnormalizeAction(norm, s);
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_EQ(a->size(), 7u);
  for (int i = 0; i < 7; ++i) EXPECT_NEAR((*a)[i], expected[i], 1e-12) << i;
  EXPECT_NEAR((*a)[0], -0.1254902, 1e-7);
  EXPECT_NEAR((*a)[6], 0.996078, 1e-6);
  // The same signs as the SGLang bridge output, which the normalised values alone determine
  // for dims with q01 = -q99; at least check the normalised vector's signs here.
  EXPECT_LT(norm[0], 0);
  EXPECT_GT(norm[1], 0);
  EXPECT_LT(norm[2], 0);
  EXPECT_LT(norm[3], 0);
  EXPECT_GT(norm[4], 0);
  EXPECT_LT(norm[5], 0);
}

TEST(ActionDecoderTest, MaskTrueEverywhereAndEndpoints) {
  checkpoint::ActionStats s;
  s.q01 = {-2.0, 5.0};
  s.q99 = {2.0, 5.0};  // min == max: every value maps to q01
  s.mask = {true, true};
  auto a = UnnormalizeAction({-1.0, 0.3}, s);
  ASSERT_TRUE(a.ok());
  EXPECT_DOUBLE_EQ((*a)[0], -2.0);  // a_norm = -1 → q01
  EXPECT_DOUBLE_EQ((*a)[1], 5.0);
  auto b = UnnormalizeAction({1.0, 0.0}, s);
  ASSERT_TRUE(b.ok());
  EXPECT_DOUBLE_EQ((*b)[0], 2.0);  // a_norm = 1 → q99
}

TEST(ActionDecoderTest, RejectsSizeMismatch) {
  checkpoint::ActionStats s;
  s.q01 = {0, 0, 0};
  s.q99 = {1, 1, 1};
  s.mask = {true, true, true};
  EXPECT_FALSE(UnnormalizeAction({0.0, 0.0}, s).ok());
  s.mask = {true, true};
  EXPECT_FALSE(UnnormalizeAction({0.0, 0.0, 0.0}, s).ok());
}

}  // namespace
}  // namespace vla::openvla

namespace vla::openvla {
namespace {

TEST(ActionDecoderTest, DecodeActionTokensUsesTheKeysStatistics) {
  checkpoint::OpenVlaConfig cfg;
  cfg.text.vocab_size = 32064;
  checkpoint::ActionStats s;
  s.q01 = {0.0, -1.0};
  s.q99 = {2.0, 1.0};
  s.mask = {true, false};
  cfg.norm_stats["k"] = s;
  // 31872: k = 127 → 0.0; 31744: k = 254 → 254/255.
  auto a = DecodeActionTokens({31872, 31744}, cfg, "k");
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_NEAR(a->normalized[0], 0.0, 1e-15);
  EXPECT_NEAR(a->normalized[1], 254.0 / 255.0, 1e-12);
  EXPECT_NEAR(a->action[0], 1.0, 1e-12);               // 0.5 (0 + 1) · 2 + 0
  EXPECT_NEAR(a->action[1], 254.0 / 255.0, 1e-12);     // mask false: passes through
  auto missing = DecodeActionTokens({31872, 31744}, cfg, "absent");
  ASSERT_FALSE(missing.ok());
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_NE(std::string(missing.status().message()).find("absent"), std::string::npos);
  EXPECT_FALSE(DecodeActionTokens({31872}, cfg, "k").ok());  // one token for two dimensions
}

}  // namespace
}  // namespace vla::openvla
