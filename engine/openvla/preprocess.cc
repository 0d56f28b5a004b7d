#include "engine/openvla/preprocess.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"

namespace vla::openvla {
namespace {

constexpr int kPrecisionBits = 32 - 8 - 2;  // Pillow's PRECISION_BITS for 8-bit images
constexpr double kBicubicSupport = 2.0;

double BicubicFilter(double x) {
  constexpr double a = -0.5;
  if (x < 0.0) x = -x;
  if (x < 1.0) return ((a + 2.0) * x - (a + 3.0)) * x * x + 1;
  if (x < 2.0) return (((x - 5) * x + 8) * x - 4) * a;
  return 0.0;
}

// Per output pixel: the first input index, the tap count, and fixed-point weights.
struct Coeffs {
  int ksize = 0;
  std::vector<int> bounds;  // [out*2]: xmin, count
  std::vector<int32_t> kk;  // [out*ksize]
};

Coeffs PrecomputeCoeffs(int in_size, int out_size) {
  const double scale = static_cast<double>(in_size) / out_size;
  const double filterscale = std::max(scale, 1.0);
  const double support = kBicubicSupport * filterscale;
  Coeffs c;
  c.ksize = static_cast<int>(std::ceil(support)) * 2 + 1;
  c.bounds.resize(out_size * 2);
  c.kk.assign(static_cast<size_t>(out_size) * c.ksize, 0);
  std::vector<double> k(c.ksize);
  for (int xx = 0; xx < out_size; ++xx) {
    const double center = (xx + 0.5) * scale;
    const double ss = 1.0 / filterscale;
    int xmin = static_cast<int>(center - support + 0.5);  // truncation as in C
    if (xmin < 0) xmin = 0;
    int xmax = static_cast<int>(center + support + 0.5);
    if (xmax > in_size) xmax = in_size;
    xmax -= xmin;
    double ww = 0.0;
    for (int x = 0; x < xmax; ++x) {
      const double w = BicubicFilter((x + xmin - center + 0.5) * ss);
      k[x] = w;
      ww += w;
    }
    for (int x = 0; x < xmax; ++x) {
      if (ww != 0.0) k[x] /= ww;
    }
    for (int x = 0; x < c.ksize; ++x) {
      const double v = x < xmax ? k[x] : 0.0;
      c.kk[xx * c.ksize + x] = v < 0 ? static_cast<int32_t>(-0.5 + v * (1 << kPrecisionBits))
                                     : static_cast<int32_t>(0.5 + v * (1 << kPrecisionBits));
    }
    c.bounds[xx * 2] = xmin;
    c.bounds[xx * 2 + 1] = xmax;
  }
  return c;
}

uint8_t Clip8(int64_t in) {
  const int64_t v = in >> kPrecisionBits;
  return static_cast<uint8_t>(v < 0 ? 0 : (v > 255 ? 255 : v));
}

}  // namespace

absl::StatusOr<RgbImage> ResizeBicubicPil(const RgbImage& in, int out_w, int out_h) {
  if (in.width <= 0 || in.height <= 0 ||
      in.pixels.size() != static_cast<size_t>(in.width) * in.height * 3) {
    return absl::InvalidArgumentError(
        absl::StrCat("image buffer of ", in.pixels.size(), " bytes does not match ", in.width, "x",
                     in.height, " RGB"));
  }
  if (out_w <= 0 || out_h <= 0) return absl::InvalidArgumentError("resize to an empty size");
  if (in.width == out_w && in.height == out_h) return in;

  // Horizontal pass (only if the width changes) into an 8-bit intermediate of in.height rows.
  RgbImage tmp;
  if (in.width != out_w) {
    const Coeffs h = PrecomputeCoeffs(in.width, out_w);
    tmp.width = out_w;
    tmp.height = in.height;
    tmp.pixels.resize(static_cast<size_t>(out_w) * in.height * 3);
    for (int y = 0; y < in.height; ++y) {
      const uint8_t* src = in.pixels.data() + static_cast<size_t>(y) * in.width * 3;
      uint8_t* dst = tmp.pixels.data() + static_cast<size_t>(y) * out_w * 3;
      for (int xx = 0; xx < out_w; ++xx) {
        const int xmin = h.bounds[xx * 2], xmax = h.bounds[xx * 2 + 1];
        const int32_t* k = &h.kk[xx * h.ksize];
        for (int ch = 0; ch < 3; ++ch) {
          int64_t ss = 1 << (kPrecisionBits - 1);
          for (int x = 0; x < xmax; ++x) ss += static_cast<int64_t>(src[(x + xmin) * 3 + ch]) * k[x];
          dst[xx * 3 + ch] = Clip8(ss);
        }
      }
    }
  } else {
    tmp = in;
  }
  if (tmp.height == out_h) return tmp;

  // Vertical pass.
  const Coeffs v = PrecomputeCoeffs(tmp.height, out_h);
  RgbImage out;
  out.width = out_w;
  out.height = out_h;
  out.pixels.resize(static_cast<size_t>(out_w) * out_h * 3);
  for (int yy = 0; yy < out_h; ++yy) {
    const int ymin = v.bounds[yy * 2], ymax = v.bounds[yy * 2 + 1];
    const int32_t* k = &v.kk[yy * v.ksize];
    uint8_t* dst = out.pixels.data() + static_cast<size_t>(yy) * out_w * 3;
    for (int xx = 0; xx < out_w * 3; ++xx) {
      int64_t ss = 1 << (kPrecisionBits - 1);
      for (int y = 0; y < ymax; ++y) {
        ss += static_cast<int64_t>(tmp.pixels[static_cast<size_t>(y + ymin) * out_w * 3 + xx]) * k[y];
      }
      dst[xx] = Clip8(ss);
    }
  }
  return out;
}

absl::StatusOr<std::vector<float>> NormalizeForTowers(const RgbImage& rgb) {
  if (rgb.width != kImageSize || rgb.height != kImageSize ||
      rgb.pixels.size() != static_cast<size_t>(kImageSize) * kImageSize * 3) {
    return absl::InvalidArgumentError(
        absl::StrCat("towers need a 224x224 RGB image, got ", rgb.width, "x", rgb.height));
  }
  // Every output is a function of one byte and its channel: a table per (tower, channel) of the
  // same float expression, built once, gives bit-identical values at a lookup per output.
  struct Tables {
    float v[6][256];
    Tables() {
      for (int c = 0; c < 3; ++c) {
        for (int b = 0; b < 256; ++b) {
          const float x = static_cast<float>(b) / 255.0f;
          v[c][b] = (x - kDinoMean[c]) / kDinoStd[c];
          v[3 + c][b] = (x - kSiglipMean[c]) / kSiglipStd[c];
        }
      }
    }
  };
  static const Tables* const tables = new Tables();
  constexpr int kPlane = kImageSize * kImageSize;
  std::vector<float> out(6 * kPlane);
  const uint8_t* px = rgb.pixels.data();
  for (int c = 0; c < 6; ++c) {
    const float* t = tables->v[c];
    const uint8_t* src = px + c % 3;
    float* dst = out.data() + static_cast<size_t>(c) * kPlane;
    for (int i = 0; i < kPlane; ++i) dst[i] = t[src[3 * i]];
  }
  return out;
}

}  // namespace vla::openvla
