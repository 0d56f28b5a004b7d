// Static-token detection: PatchSimilarity and StaticSet (VLA-Cache B.3).
#include "selection/similarity.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAre;
using ::testing::IsEmpty;

// A frame whose every pixel is (v, v, v).
std::vector<std::uint8_t> Uniform(std::uint8_t v) {
  return std::vector<std::uint8_t>(kFrameBytes, v);
}

// Sets pixel (py, px) of patch k to (r, g, b).
void SetPixel(std::vector<std::uint8_t>& f, int k, int py, int px, std::uint8_t r, std::uint8_t g,
              std::uint8_t b) {
  const int y = (k / 16) * 14 + py, x = (k % 16) * 14 + px;
  std::uint8_t* p = &f[(static_cast<std::size_t>(y) * 224 + x) * 3];
  p[0] = r;
  p[1] = g;
  p[2] = b;
}

void FillPatch(std::vector<std::uint8_t>& f, int k, std::uint8_t v) {
  for (int py = 0; py < 14; ++py) {
    for (int px = 0; px < 14; ++px) SetPixel(f, k, py, px, v, v, v);
  }
}

TEST(PatchSimilarityTest, IdenticalFramesGiveOneEverywhereAndStaticSetIsFirst130) {
  std::vector<std::uint8_t> f(kFrameBytes);
  for (std::size_t i = 0; i < f.size(); ++i) f[i] = static_cast<std::uint8_t>(1 + i % 251);
  absl::StatusOr<std::array<float, 256>> sim = PatchSimilarity(f, f);
  ASSERT_TRUE(sim.ok()) << sim.status();
  for (int k = 0; k < 256; ++k) EXPECT_EQ((*sim)[k], 1.0f) << "patch " << k;
  std::vector<int> expected(130);
  for (int i = 0; i < 130; ++i) expected[i] = i;
  EXPECT_EQ(StaticSet(*sim), expected);
}

TEST(PatchSimilarityTest, ScalingAPatchKeepsCosineOne) {
  std::vector<std::uint8_t> prev = Uniform(10), cur = Uniform(10);
  FillPatch(cur, 7, 100);  // (100,100,100) vs (10,10,10): parallel vectors
  absl::StatusOr<std::array<float, 256>> sim = PatchSimilarity(prev, cur);
  ASSERT_TRUE(sim.ok());
  EXPECT_FLOAT_EQ((*sim)[7], 1.0f);
}

TEST(PatchSimilarityTest, HandComputedCosine) {
  // Patch 3: prev all ones; cur ones in the top 7 rows, zeros below. dot = 7*14*3 = 294,
  // |prev| = sqrt(588), |cur| = sqrt(294): cos = 294 / sqrt(588 * 294) = 1/sqrt(2).
  std::vector<std::uint8_t> prev = Uniform(1), cur = Uniform(1);
  for (int py = 7; py < 14; ++py) {
    for (int px = 0; px < 14; ++px) SetPixel(cur, 3, py, px, 0, 0, 0);
  }
  // Patch 4: prev red (1,0,0) everywhere, cur green (0,1,0): orthogonal, cos = 0.
  for (int py = 0; py < 14; ++py) {
    for (int px = 0; px < 14; ++px) {
      SetPixel(prev, 4, py, px, 1, 0, 0);
      SetPixel(cur, 4, py, px, 0, 1, 0);
    }
  }
  absl::StatusOr<std::array<float, 256>> sim = PatchSimilarity(prev, cur);
  ASSERT_TRUE(sim.ok());
  EXPECT_NEAR((*sim)[3], 1.0 / std::sqrt(2.0), 1e-6);
  EXPECT_EQ((*sim)[4], 0.0f);
  EXPECT_EQ((*sim)[5], 1.0f);
}

TEST(PatchSimilarityTest, ZeroPatchHasSimilarityZeroAndIsNeverStatic) {
  // 0 / (0 * 0 + 1e-8) = 0: an all-black patch is not static even when unchanged.
  std::vector<std::uint8_t> f = Uniform(50);
  FillPatch(f, 0, 0);
  FillPatch(f, 9, 0);
  absl::StatusOr<std::array<float, 256>> sim = PatchSimilarity(f, f);
  ASSERT_TRUE(sim.ok());
  EXPECT_EQ((*sim)[0], 0.0f);
  EXPECT_EQ((*sim)[9], 0.0f);
  std::vector<int> st = StaticSet(*sim, 0.996f, 256);
  EXPECT_EQ(st.size(), 254u);
  EXPECT_EQ(st.front(), 1);
  EXPECT_EQ(std::count(st.begin(), st.end(), 9), 0);
}

TEST(PatchSimilarityTest, WrongFrameSizeIsAnError) {
  std::vector<std::uint8_t> f = Uniform(1), small(100, 1);
  EXPECT_EQ(PatchSimilarity(f, small).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(PatchSimilarity({}, f).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(StaticSetTest, SortsDescendingWithTiesToLowerIndexAndThresholdInclusive) {
  const std::vector<float> s = {0.999f, 1.0f, 0.996f, 0.995f, 1.0f, 0.997f, NAN};
  EXPECT_THAT(StaticSet(s, 0.996f, 130), ElementsAre(1, 4, 0, 5, 2));
  EXPECT_THAT(StaticSet(s, 0.996f, 3), ElementsAre(1, 4, 0));
  EXPECT_THAT(StaticSet(s, 0.996f, 0), IsEmpty());
  EXPECT_THAT(StaticSet(s, 0.996f, -5), IsEmpty());
  EXPECT_THAT(StaticSet(s, 1.5f, 130), IsEmpty());
}

}  // namespace
}  // namespace vla::selection
