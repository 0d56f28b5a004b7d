// Image preprocessing (openvla-spec.md §1.1-§1.2): tower normalisation and Pillow's bicubic.
#include "engine/openvla/preprocess.h"

#include <cstdint>
#include <functional>
#include <random>
#include <vector>

#include "engine/core/dtype.h"
#include "gtest/gtest.h"

namespace vla::openvla {
namespace {

RgbImage Make(int w, int h, const std::function<uint8_t(int x, int y, int c)>& f) {
  RgbImage im;
  im.width = w;
  im.height = h;
  im.pixels.resize(static_cast<size_t>(w) * h * 3);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x)
      for (int c = 0; c < 3; ++c) im.pixels[(static_cast<size_t>(y) * w + x) * 3 + c] = f(x, y, c);
  return im;
}
uint8_t At(const RgbImage& im, int x, int y, int c) {
  return im.pixels[(static_cast<size_t>(y) * im.width + x) * 3 + c];
}

TEST(PreprocessTest, SpecConstantsAreBf16RoundedImagenet) {
  // §1.2: the nominal ImageNet values rounded to bf16 (nearest even).
  const float nominal_mean[3] = {0.485f, 0.456f, 0.406f};
  const float nominal_std[3] = {0.229f, 0.224f, 0.225f};
  const float mean[3] = {0.484375f, 0.455078125f, 0.40625f};
  const float stdv[3] = {0.228515625f, 0.2236328125f, 0.224609375f};
  for (int c = 0; c < 3; ++c) {
    EXPECT_EQ(RoundToBf16(nominal_mean[c]), mean[c]);
    EXPECT_EQ(RoundToBf16(nominal_std[c]), stdv[c]);
    EXPECT_EQ(kDinoMean[c], mean[c]);
    EXPECT_EQ(kDinoStd[c], stdv[c]);
  }
}

TEST(PreprocessTest, NormalizeForTowersExactValuesPlaneMajor) {
  const uint8_t vals[3] = {0, 128, 255};
  const RgbImage im = Make(224, 224, [&](int x, int y, int c) { return vals[(x + 2 * y + c) % 3]; });
  auto px = NormalizeForTowers(im);
  ASSERT_TRUE(px.ok()) << px.status();
  constexpr int P = 224 * 224;
  ASSERT_EQ(px->size(), static_cast<size_t>(6 * P));
  const float mean[3] = {0.484375f, 0.455078125f, 0.40625f};
  const float stdv[3] = {0.228515625f, 0.2236328125f, 0.224609375f};
  for (int y = 0; y < 224; ++y) {
    for (int x = 0; x < 224; ++x) {
      for (int c = 0; c < 3; ++c) {
        const float v = static_cast<float>(vals[(x + 2 * y + c) % 3]);
        const float dino = (v / 255.0f - mean[c]) / stdv[c];
        const float sig = (v / 255.0f - 0.5f) / 0.5f;
        ASSERT_EQ((*px)[c * P + y * 224 + x], dino) << x << "," << y << "," << c;
        ASSERT_EQ((*px)[(3 + c) * P + y * 224 + x], sig) << x << "," << y << "," << c;
      }
    }
  }
  // Spot values: SigLIP of 0 / 255 is exactly -1 / +1; DINO of 0 in channel 0 is -0.484375/0.228515625.
  EXPECT_EQ((*px)[3 * P + 0], -1.0f);  // (0,0,c=0) holds vals[0] = 0
  EXPECT_EQ((*px)[0], -0.484375f / 0.228515625f);
  EXPECT_NEAR((*px)[0], -2.11965812, 1e-6);
}

TEST(PreprocessTest, NormalizeForTowersRejectsWrongSize) {
  EXPECT_FALSE(NormalizeForTowers(Make(223, 224, [](int, int, int) { return 0; })).ok());
  EXPECT_FALSE(NormalizeForTowers(Make(224, 448, [](int, int, int) { return 0; })).ok());
  RgbImage bad = Make(224, 224, [](int, int, int) { return 0; });
  bad.pixels.pop_back();
  EXPECT_FALSE(NormalizeForTowers(bad).ok());
}

TEST(PreprocessTest, ResizeSameSizeIsIdentity) {
  std::mt19937 rng(3);
  const RgbImage im = Make(224, 224, [&](int, int, int) { return static_cast<uint8_t>(rng()); });
  auto out = ResizeBicubicPil(im, 224, 224);
  ASSERT_TRUE(out.ok());
  EXPECT_EQ(out->width, 224);
  EXPECT_EQ(out->height, 224);
  EXPECT_EQ(out->pixels, im.pixels);
}

TEST(PreprocessTest, ResizeKeepsConstantImageConstant) {
  const RgbImage im = Make(37, 23, [](int, int, int c) { return static_cast<uint8_t>(40 + 90 * c); });
  for (auto [w, h] : std::vector<std::pair<int, int>>{{224, 224}, {5, 3}, {37, 100}, {1, 1}, {80, 23}}) {
    auto out = ResizeBicubicPil(im, w, h);
    ASSERT_TRUE(out.ok());
    ASSERT_EQ(out->width, w);
    ASSERT_EQ(out->height, h);
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x)
        for (int c = 0; c < 3; ++c) ASSERT_EQ(At(*out, x, y, c), 40 + 90 * c) << w << "x" << h;
  }
}

void ExpectRampInRangeAndMonotone(const RgbImage& out, int lo, int hi) {
  for (int y = 0; y < out.height; ++y) {
    for (int x = 0; x < out.width; ++x) {
      for (int c = 0; c < 3; ++c) {
        const int v = At(out, x, y, c);
        EXPECT_GE(v, lo);
        EXPECT_LE(v, hi);
        if (x > 0) EXPECT_GE(v, At(out, x - 1, y, c)) << x << "," << y;
        if (y > 0) EXPECT_EQ(v, At(out, x, y - 1, c)) << "rows of a horizontal ramp differ";
      }
    }
  }
}

// Upscaling a 2-pixel step overshoots: Pillow keeps the negative lobe and renormalises the
// taps that fall inside the image, so the output leaves [20, 220] (but stays monotone).
// Width 2 → 4: scale 0.5, support 2. Output 0: center 0.25, taps x = 0, 1 at 0.25, 1.25:
//   K = 111/128, -9/128 → (20·111 - 220·9)/102 = 2.35 → 2.
// Output 1: center 0.75, taps at -0.25, 0.75: K = 111/128, 29/128 → (20·111 + 220·29)/140 =
//   61.43 → 61. Outputs 2, 3 mirror: 178.57 → 179, 237.65 → 238.
TEST(PreprocessTest, UpscaleRamp2x2To4x4) {
  const RgbImage im = Make(2, 2, [](int x, int, int) { return x == 0 ? 20 : 220; });
  auto out = ResizeBicubicPil(im, 4, 4);
  ASSERT_TRUE(out.ok());
  ExpectRampInRangeAndMonotone(*out, 0, 255);
  const int expected[4] = {2, 61, 179, 238};
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 4; ++x)
      for (int c = 0; c < 3; ++c) EXPECT_EQ(At(*out, x, y, c), expected[x]) << x << "," << y;
}

TEST(PreprocessTest, UpscaleSmoothRampStaysInRange) {
  // A 16-pixel ramp upscaled 4x stays monotone. Away from the edges the Keys kernel reproduces
  // the linear ramp, so values stay within [10, 235]; at the edges the renormalised truncated
  // kernel extrapolates (output 0: center 0.125, taps 0.375, 1.375 → 10·1.112 - 25·0.112 ≈ 8.3).
  const RgbImage im = Make(16, 4, [](int x, int, int) { return static_cast<uint8_t>(10 + 15 * x); });
  auto out = ResizeBicubicPil(im, 64, 8);
  ASSERT_TRUE(out.ok());
  ExpectRampInRangeAndMonotone(*out, 0, 255);
  EXPECT_EQ(At(*out, 0, 0, 0), 8);
  for (int x = 8; x < 56; ++x) {
    // Input coordinate of output x: (x + 0.5)/4 - 0.5; the ramp there is 10 + 15·that.
    const double ideal = 10 + 15 * ((x + 0.5) / 4 - 0.5);
    EXPECT_NEAR(At(*out, x, 3, 1), ideal, 1.0) << x;
  }
}

TEST(PreprocessTest, DownscaleRamp448To224) {
  const RgbImage im =
      Make(448, 448, [](int x, int, int) { return static_cast<uint8_t>(x * 255 / 447); });
  auto out = ResizeBicubicPil(im, 224, 224);
  ASSERT_TRUE(out.ok());
  ExpectRampInRangeAndMonotone(*out, 0, 255);
  // In the interior the ramp is linear, which the Keys kernel reproduces: output pixel x covers
  // input pixels 2x, 2x+1, so it is within 1 of their mean.
  for (int x = 4; x < 220; ++x) {
    const double m = ((2 * x) * 255 / 447 + (2 * x + 1) * 255 / 447) / 2.0;
    EXPECT_NEAR(At(*out, x, 100, 0), m, 1.0) << x;
  }
}

// Pillow bicubic (a = -0.5), width 4 → 2: scale 2, support 2·2 = 4.
// Output 0: center 1.0, taps x = 0..3 at (x - 1 + 0.5)/2 = -0.25, 0.25, 0.75, 1.25:
//   K(0.25) = (1.5·0.25 - 2.5)·0.0625 + 1 = 111/128, K(0.75) = 29/128,
//   K(1.25) = -0.5·(((1.25 - 5)·1.25 + 8)·1.25 - 4) = -9/128; sum 242/128.
//   Weights 111/242, 111/242, 29/242, -9/242 → fixed point (·2^22, rounded half away from 0):
//   1923834 (1923833.65), 1923834, 502623 (502623.21), -155987 (-155986.51).
// Output 1 (center 3.0) is the mirror: -155987, 502623, 1923834, 1923834.
// Result = clip8((2^21 + Σ v·k) >> 22).
TEST(PreprocessTest, BicubicHandComputedWidth4To2) {
  const int64_t k0[4] = {1923834, 1923834, 502623, -155987};
  const int64_t k1[4] = {-155987, 502623, 1923834, 1923834};
  auto fixed = [](const int64_t* k, const int* v) {
    int64_t s = 1 << 21;
    for (int i = 0; i < 4; ++i) s += k[i] * v[i];
    s >>= 22;
    return static_cast<int>(s < 0 ? 0 : (s > 255 ? 255 : s));
  };
  struct Case {
    int v[4];
    int out0, out1;
  };
  const Case cases[] = {
      {{10, 200, 50, 250}, 93, 161},   // 93.017, 161.198
      {{0, 0, 255, 255}, 21, 234},     // 21.074, 233.926
      {{255, 0, 255, 0}, 148, 107},    // 147.521, 107.479: the fixed-point rounding decides
      {{255, 255, 255, 0}, 255, 138},  // 264.5 clips to 255
      {{255, 0, 0, 0}, 117, 0},        // -9.48 clips to 0
  };
  for (const Case& cs : cases) {
    EXPECT_EQ(fixed(k0, cs.v), cs.out0);
    EXPECT_EQ(fixed(k1, cs.v), cs.out1);
    // Horizontal only: 4x3 → 2x3, every row the same.
    const RgbImage im = Make(4, 3, [&](int x, int, int) { return static_cast<uint8_t>(cs.v[x]); });
    auto out = ResizeBicubicPil(im, 2, 3);
    ASSERT_TRUE(out.ok());
    for (int y = 0; y < 3; ++y) {
      for (int c = 0; c < 3; ++c) {
        EXPECT_EQ(At(*out, 0, y, c), cs.out0) << cs.v[0] << "," << cs.v[1] << "," << cs.v[2] << "," << cs.v[3];
        EXPECT_EQ(At(*out, 1, y, c), cs.out1) << cs.v[0] << "," << cs.v[1] << "," << cs.v[2] << "," << cs.v[3];
      }
    }
    // Vertical only: the transpose, 3x4 → 3x2.
    const RgbImage t = Make(3, 4, [&](int, int y, int) { return static_cast<uint8_t>(cs.v[y]); });
    auto out_t = ResizeBicubicPil(t, 3, 2);
    ASSERT_TRUE(out_t.ok());
    for (int x = 0; x < 3; ++x) {
      for (int c = 0; c < 3; ++c) {
        EXPECT_EQ(At(*out_t, x, 0, c), cs.out0);
        EXPECT_EQ(At(*out_t, x, 1, c), cs.out1);
      }
    }
  }
}

TEST(PreprocessTest, ResizeRejectsBadInput) {
  RgbImage bad = Make(4, 4, [](int, int, int) { return 0; });
  bad.pixels.resize(5);
  EXPECT_FALSE(ResizeBicubicPil(bad, 2, 2).ok());
  const RgbImage ok = Make(4, 4, [](int, int, int) { return 0; });
  EXPECT_FALSE(ResizeBicubicPil(ok, 0, 2).ok());
  EXPECT_FALSE(ResizeBicubicPil(ok, 2, -1).ok());
  RgbImage empty;
  EXPECT_FALSE(ResizeBicubicPil(empty, 2, 2).ok());
}

}  // namespace
}  // namespace vla::openvla
