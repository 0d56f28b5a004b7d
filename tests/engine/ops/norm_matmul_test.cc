// RmsNormMatMul and RmsNormGateUp (a Llama layer's norm fused into its QKV and gate/up
// products), CUDA vs CPU. With M <= 8 and aligned operands the CUDA backend runs one skinny
// kernel (the norm in the GEMV's prologue, SiLU·mul in its epilogue); otherwise it composes
// RmsNorm, the GEMM and SiluMul. Every case runs on both CUDA paths (CudaBackendOptions::
// fused_gemv on and off). Tolerance kTolMatMul = 1e-2 (op_test_util.h): f32 accumulation on both
// sides, one bf16 rounding of the output (the composed path also rounds the normalized rows and
// the gate/up products: 3.9e-3 each, well inside).
#include <cmath>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

struct NormMatMulCase {
  int64_t m, k, n;  // x [m, k]; RmsNormMatMul: w [n, k]; RmsNormGateUp: w [2n, k], y [m, n]
  bool gate_up = false;
  int64_t x_row = 0;  // x is rows [x_row, x_row + m) of a longer tensor (a decode batch's tail)
  int64_t y_col = 0, y_cols = 0;  // y is columns [y_col, y_col + n) of [m, y_cols] (0: exact)
  float x_range = 1.0f;           // x uniform in ±x_range: the norm must cancel the scale
};

std::string Describe(const NormMatMulCase& c) {
  return absl::StrCat(c.gate_up ? "RmsNormGateUp" : "RmsNormMatMul", " M=", c.m, " K=", c.k,
                      " N=", c.n, " x rows from ", c.x_row, " y@col ", c.y_col, " of ",
                      c.y_cols ? c.y_cols : c.n, " x_range=", c.x_range,
                      "; tolerance 1e-2 (f32 accumulation, bf16 output)");
}

class NormMatMulTest : public OpTest {
 protected:
  void Check(const NormMatMulCase& c) {
    const std::string what = Describe(c);
    SCOPED_TRACE(what);
    const int64_t wrows = c.gate_up ? 2 * c.n : c.n, yc = c.y_cols ? c.y_cols : c.n;
    const float a = std::sqrt(3.0f / static_cast<float>(c.k));  // unit-variance products
    const std::vector<float> x = in().Uniform((c.x_row + c.m) * c.k, -c.x_range, c.x_range);
    const std::vector<float> g = in().Uniform(c.k, 0.5f, 1.5f);
    const std::vector<float> w = in().Uniform(wrows * c.k, -a, a);
    const float eps = 1e-5f;
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tx, UploadNew(b, c.x_row + c.m, c.k, x));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tg, WeightF32(b, 1, c.k, g));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tw, WeightF32(b, wrows, c.k, w));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor ty, Poisoned(b, c.m, yc));
      const Tensor xv = tx.RowSlice(c.x_row, c.x_row + c.m);
      const Tensor yv = ty.ColSlice(c.y_col, c.y_col + c.n);
      if (c.gate_up) {
        b.RmsNormGateUp(xv, tg, eps, tw, yv);
      } else {
        b.RmsNormMatMul(xv, tg, eps, tw, yv);
      }
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, ty));
    };
    ExpectCudaMatchesCpu(run, yc, kTolMatMul, what + ", fused gemv where M <= 8");
    VLA_ASSERT_OK_AND_ASSIGN(std::unique_ptr<Backend> composed,
                             MakeCudaBackend(0, CudaBackendOptions{.fused_gemv = false}));
    std::vector<float> got, want;
    ASSERT_NO_FATAL_FAILURE(run(*composed, &got));
    ASSERT_NO_FATAL_FAILURE(run(cpu(), &want));
    EXPECT_TRUE(RelClose(got, want, yc, kTolMatMul, what + ", composed"));
  }
};

TEST_F(NormMatMulTest, QkvOfEveryDecodeBatchSize) {
  for (int64_t m = 1; m <= 9; ++m) {
    Check({.m = m, .k = 128, .n = 384});  // the tiny model's fused QKV
    Check({.m = m, .k = 4096, .n = 40});  // OpenVLA's hidden size, a long reduction
  }
}

TEST_F(NormMatMulTest, GateUpOfEveryDecodeBatchSize) {
  for (int64_t m = 1; m <= 9; ++m) Check({.m = m, .k = 128, .n = 344, .gate_up = true});
  Check({.m = 2, .k = 4096, .n = 33, .gate_up = true});
}

TEST_F(NormMatMulTest, PrefillSizedRowsCompose) {
  Check({.m = 283, .k = 128, .n = 384});
  Check({.m = 283, .k = 128, .n = 344, .gate_up = true});
}

TEST_F(NormMatMulTest, ViewsScaleAndOddShapes) {
  Check({.m = 3, .k = 128, .n = 50, .x_row = 5, .y_col = 7, .y_cols = 80});
  Check({.m = 1, .k = 256, .n = 31, .gate_up = true, .x_range = 40.0f});  // large rows
  Check({.m = 1, .k = 256, .n = 31, .x_range = 0.01f});                   // small rows
  Check({.m = 4, .k = 36, .n = 17});  // K not a multiple of 8: composed on every path
  Check({.m = 0, .k = 64, .n = 8, .gate_up = true});
}

}  // namespace
}  // namespace vla::ops_test
