// Visual entropy (eqs. 2-3, PIL grey) and attention information (eqs. 4-6).
#include "selection/entropy.h"

#include <cmath>
#include <cstdint>
#include <vector>

#include "gtest/gtest.h"

namespace vla::selection {
namespace {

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

TEST(PilLumaTest, MatchesPilFixedPoint) {
  // (19595 R + 38470 G + 7471 B + 32768) >> 16, worked by hand:
  EXPECT_EQ(PilLuma(0, 0, 0), 0);
  EXPECT_EQ(PilLuma(255, 255, 255), 255);  // (65536 * 255 + 32768) >> 16
  EXPECT_EQ(PilLuma(255, 0, 0), 76);       // 5029493 >> 16 = 76.74 -> 76
  EXPECT_EQ(PilLuma(0, 255, 0), 150);      // 9842618 >> 16 = 150.19 -> 150
  EXPECT_EQ(PilLuma(0, 0, 255), 29);       // 1937873 >> 16 = 29.57 -> 29
  EXPECT_EQ(PilLuma(100, 150, 200), 141);  // 9256968 >> 16 = 141.25 -> 141
  for (int v = 0; v < 256; ++v) {
    const auto g = static_cast<std::uint8_t>(v);
    EXPECT_EQ(PilLuma(g, g, g), g);
  }
}

TEST(GreyPilTest, ConvertsEveryPixelAndChecksSize) {
  std::vector<std::uint8_t> f = Uniform(0);
  f[0] = 255;            // pixel 0 red
  f[3 * 500 + 1] = 255;  // pixel 500 green
  absl::StatusOr<std::vector<std::uint8_t>> g = GreyPil(f);
  ASSERT_TRUE(g.ok());
  ASSERT_EQ(g->size(), kGreyBytes);
  EXPECT_EQ((*g)[0], 76);
  EXPECT_EQ((*g)[500], 150);
  EXPECT_EQ((*g)[1], 0);
  EXPECT_EQ(GreyPil(std::vector<std::uint8_t>(10)).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(VisualEntropyTest, UniformPatchesHaveZeroEntropy) {
  absl::StatusOr<std::array<float, 256>> h = VisualEntropy(Uniform(123));
  ASSERT_TRUE(h.ok());
  for (float v : *h) EXPECT_EQ(v, 0.0f);
}

TEST(VisualEntropyTest, HandComputedHistograms) {
  std::vector<std::uint8_t> f = Uniform(7);
  // Patch 0: two grey levels, 98 pixels each: H = 1 bit -> 1/8.
  for (int py = 0; py < 14; ++py) {
    for (int px = 7; px < 14; ++px) SetPixel(f, 0, py, px, 200, 200, 200);
  }
  // Patch 1: four levels, 49 pixels each (pixel j of the patch gets level 10 * (j / 49)):
  // H = 2 bits -> 1/4.
  for (int j = 0; j < 196; ++j) {
    const std::uint8_t v = static_cast<std::uint8_t>(10 * (j / 49));
    SetPixel(f, 1, j / 14, j % 14, v, v, v);
  }
  // Patch 2: 196 distinct levels: H = log2(196) bits.
  for (int j = 0; j < 196; ++j) {
    SetPixel(f, 2, j / 14, j % 14, static_cast<std::uint8_t>(j), static_cast<std::uint8_t>(j),
             static_cast<std::uint8_t>(j));
  }
  // Patch 3: red (luma 76) and grey 76 are the same grey level: H = 0.
  for (int j = 0; j < 196; ++j) {
    if (j % 2) {
      SetPixel(f, 3, j / 14, j % 14, 255, 0, 0);
    } else {
      SetPixel(f, 3, j / 14, j % 14, 76, 76, 76);
    }
  }
  // Patch 4: one pixel differs (1/196 and 195/196).
  SetPixel(f, 4, 5, 5, 0, 0, 0);
  absl::StatusOr<std::array<float, 256>> h = VisualEntropy(f);
  ASSERT_TRUE(h.ok());
  EXPECT_FLOAT_EQ((*h)[0], 0.125f);
  EXPECT_FLOAT_EQ((*h)[1], 0.25f);
  EXPECT_FLOAT_EQ((*h)[2], static_cast<float>(std::log2(196.0) / 8.0));
  EXPECT_EQ((*h)[3], 0.0f);
  const double p = 1.0 / 196.0;
  EXPECT_FLOAT_EQ((*h)[4],
                  static_cast<float>(-(p * std::log2(p) + (1 - p) * std::log2(1 - p)) / 8));
  EXPECT_EQ((*h)[5], 0.0f);
}

TEST(VisualEntropyTest, FromGreyAgreesAndChecksSize) {
  std::vector<std::uint8_t> grey(kGreyBytes, 9);
  grey[0] = 10;  // patch 0
  absl::StatusOr<std::array<float, 256>> h = VisualEntropyFromGrey(grey);
  ASSERT_TRUE(h.ok());
  EXPECT_GT((*h)[0], 0.0f);
  EXPECT_EQ((*h)[1], 0.0f);
  EXPECT_EQ(VisualEntropyFromGrey(std::vector<std::uint8_t>(kFrameBytes)).status().code(),
            absl::StatusCode::kInvalidArgument);
}

// |W| x 256 matrix with every entry `fill`.
std::vector<float> Matrix(int rows, float fill) {
  return std::vector<float>(static_cast<std::size_t>(rows) * 256, fill);
}

TEST(AttentionInformationTest, TwoTextTokensByHand) {
  std::vector<float> a = Matrix(2, 0.0f);
  // Column 0: (0, ln 2) -> q = (1/3, 2/3), H = log2 3 - 2/3, I = 1 - H / log2 2.
  a[256 + 0] = static_cast<float>(std::log(2.0));
  // Column 1: (0.3, 0.3) -> q uniform, I = 0.
  a[1] = 0.3f;
  a[256 + 1] = 0.3f;
  absl::StatusOr<std::array<double, 256>> info = AttentionInformation(a, 2);
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_NEAR((*info)[0], 1.0 - (std::log2(3.0) - 2.0 / 3.0), 1e-7);  // 0.0817041...
  EXPECT_NEAR((*info)[1], 0.0, 1e-15);
  EXPECT_NEAR((*info)[2], 0.0, 1e-15);
}

TEST(AttentionInformationTest, ThreeTextTokensByHand) {
  std::vector<float> a = Matrix(3, 0.0f);
  // Column 5: (0, 0, ln 4) -> q = (1/6, 1/6, 2/3),
  // H = 2 * (1/6) log2 6 + (2/3) log2 (3/2), I = 1 - H / log2 3 = 0.2103099...
  a[2 * 256 + 5] = static_cast<float>(std::log(4.0));
  absl::StatusOr<std::array<double, 256>> info = AttentionInformation(a, 3);
  ASSERT_TRUE(info.ok());
  const double h = (1.0 / 3.0) * std::log2(6.0) + (2.0 / 3.0) * std::log2(1.5);
  EXPECT_NEAR((*info)[5], 1.0 - h / std::log2(3.0), 1e-7);
}

TEST(AttentionInformationTest, SmallSpreadsStayResolvedAndRankByVariance) {
  // Real attention spreads are ~1e-3, giving I ~ Var / (2 ln|W|) ~ 1e-7: float64 keeps them
  // apart. Column 0 spread 2e-3, column 1 spread 1e-3, column 2 none.
  std::vector<float> a = Matrix(2, 0.01f);
  a[256 + 0] = 0.012f;
  a[256 + 1] = 0.011f;
  absl::StatusOr<std::array<double, 256>> info = AttentionInformation(a, 2);
  ASSERT_TRUE(info.ok());
  EXPECT_GT((*info)[0], (*info)[1]);
  EXPECT_GT((*info)[1], 0.0);
  // Second order: I ~ Var_w / (2 ln 2) with Var of (0, 0.002) = 1e-6 -> 7.2e-7 (to ~1%).
  EXPECT_NEAR((*info)[0], 1e-6 / (2 * std::log(2.0)), 1e-8);
}

TEST(AttentionInformationTest, SingleTextTokenIsZero) {
  absl::StatusOr<std::array<double, 256>> info = AttentionInformation(Matrix(1, 0.5f), 1);
  ASSERT_TRUE(info.ok());
  for (double v : *info) EXPECT_EQ(v, 0.0);
}

TEST(AttentionInformationTest, RejectsBadInput) {
  EXPECT_EQ(AttentionInformation({}, 0).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(AttentionInformation(Matrix(2, 0.1f), 3).status().code(),
            absl::StatusCode::kInvalidArgument);
  std::vector<float> a = Matrix(2, 0.1f);
  a[300] = NAN;
  absl::Status s = AttentionInformation(a, 2).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("row 1, column 44"), std::string::npos) << s;
}

}  // namespace
}  // namespace vla::selection
