// LayerNorm and RmsNorm, CUDA vs CPU: widths of both towers, the projector and the Llama plus odd
// ones, 0/1/many rows, inputs with a large mean (the variance must not cancel), strided input and
// output views. Tolerance kTolElementwise = 8e-3 (op_test_util.h): one bf16 rounding of the
// output, one of an intermediate.
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

struct NormCase {
  int64_t rows, d;
  float mean = 0.0f, spread = 2.0f;  // inputs uniform in mean ± spread
  float eps = 1e-6f;
  // x is columns [x_col, x_col + d) of [rows, x_cols]; y is rows [y_row, y_row + rows) and
  // columns [y_col, y_col + d) of a poisoned [y_row + rows, y_cols] (0 cols: exactly d).
  int64_t x_col = 0, x_cols = 0, y_row = 0, y_col = 0, y_cols = 0;
};

std::string Describe(const char* op, const NormCase& c) {
  return absl::StrCat(op, " rows=", c.rows, " D=", c.d, " mean=", c.mean, " spread=", c.spread,
                      " eps=", c.eps, " x col ", c.x_col, " of ", c.x_cols ? c.x_cols : c.d,
                      ", y@[", c.y_row, ",", c.y_col, "] of ", c.y_cols ? c.y_cols : c.d,
                      " cols; bf16 tolerance 8e-3 (bf16 output + one intermediate rounding)");
}

class NormTest : public OpTest {
 protected:
  void Check(bool layer_norm, const NormCase& c) {
    const std::string what = Describe(layer_norm ? "LayerNorm" : "RmsNorm", c);
    SCOPED_TRACE(what);
    const int64_t xc = c.x_cols ? c.x_cols : c.d, yc = c.y_cols ? c.y_cols : c.d;
    const std::vector<float> x = in().Uniform(c.rows * xc, c.mean - c.spread, c.mean + c.spread);
    const std::vector<float> w = in().Uniform(c.d, 0.5f, 1.5f);
    const std::vector<float> bias = in().Uniform(c.d, -0.5f, 0.5f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tx, UploadNew(b, c.rows, xc, x));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tw, WeightF32(b, 1, c.d, w));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tb, WeightF32(b, 1, c.d, bias));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor ty, Poisoned(b, c.y_row + c.rows, yc));
      const Tensor xv = tx.ColSlice(c.x_col, c.x_col + c.d);
      const Tensor yv = ty.RowSlice(c.y_row, c.y_row + c.rows).ColSlice(c.y_col, c.y_col + c.d);
      if (layer_norm) {
        b.LayerNorm(xv, tw, tb, c.eps, yv);
      } else {
        b.RmsNorm(xv, tw, c.eps, yv);
      }
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, ty));
    };
    ExpectCudaMatchesCpu(run, yc, kTolElementwise, what);
  }
};

TEST_F(NormTest, LayerNormShapes) {
  for (int64_t d : {64, 96, 161}) {
    for (int64_t rows : {0, 1, 37, 522}) Check(true, {.rows = rows, .d = d});
  }
  Check(true, {.rows = 5, .d = 1024, .eps = 1e-5f});
  Check(true, {.rows = 3, .d = 1, .eps = 1e-5f});  // variance 0: y = b
}

TEST_F(NormTest, LayerNormOfInputsWithALargeMean) {
  // Mean 8, spread ±2: the variance is small next to E[x²], so it must be accumulated in f32
  // (a bf16 or half-precision accumulation of x² would cancel it away).
  Check(true, {.rows = 33, .d = 64, .mean = 8.0f});
  Check(true, {.rows = 7, .d = 1025, .mean = -8.0f});
}

TEST_F(NormTest, EpsMattersForTinyInputs) {
  // Spread ±2e-3: mean(x²) ~ 1.3e-6 is comparable to eps, so eps must sit inside the square root
  // exactly as in the reference.
  Check(true, {.rows = 9, .d = 64, .spread = 2e-3f, .eps = 1e-6f});
  Check(false, {.rows = 9, .d = 128, .spread = 2e-3f, .eps = 1e-6f});
}

TEST_F(NormTest, LayerNormStridedViews) {
  Check(true, {.rows = 29, .d = 64, .x_col = 64, .x_cols = 160});  // DINO part of the fused
  Check(true, {.rows = 29, .d = 96, .y_row = 3, .y_col = 64, .y_cols = 160});
  Check(true, {.rows = 1, .d = 77, .x_col = 5, .x_cols = 90, .y_row = 1, .y_col = 2, .y_cols = 80});
}

TEST_F(NormTest, RmsNormShapes) {
  for (int64_t d : {128, 161, 4096}) {
    for (int64_t rows : {0, 1, 3, 283}) Check(false, {.rows = rows, .d = d});
  }
  Check(false, {.rows = 9, .d = 128, .mean = 5.0f, .eps = 1e-5f});
}

TEST_F(NormTest, RmsNormStridedViews) {
  Check(false, {.rows = 40, .d = 128, .x_col = 128, .x_cols = 384});
  Check(false, {.rows = 40, .d = 128, .y_row = 7, .y_col = 3, .y_cols = 140});
}

}  // namespace
}  // namespace vla::ops_test
