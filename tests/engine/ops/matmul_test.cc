// MatMul y = x · wᵀ (+ bias), CUDA vs CPU, at the model's shapes and odd ones, with x and y as
// row/column views of larger tensors (the fused QKV output, the ViT body rows). Tolerance
// kTolMatMul = 1e-2 (op_test_util.h): f32 accumulation of identical bf16 inputs on both sides,
// then a bf16 output and possibly a rounded product before the bias.
#include <cmath>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

struct MatMulCase {
  int64_t m, k, n;
  bool bias = false;
  // x is rows [x_row, x_row + m) and columns [x_col, x_col + k) of an [x_row + m, x_cols] tensor
  // (x_cols = 0: exactly k); the same for y with n.
  int64_t x_row = 0, x_col = 0, x_cols = 0;
  int64_t y_row = 0, y_col = 0, y_cols = 0;
  // MatMulAdd: y starts as random values and receives y + x · wᵀ (no bias).
  bool accumulate = false;
};

std::string Describe(const MatMulCase& c) {
  return absl::StrCat(c.accumulate ? "MatMulAdd" : "MatMul", " M=", c.m, " K=", c.k, " N=", c.n, c.bias ? " +bias" : "", " x@[",
                      c.x_row, ",", c.x_col, "] of ", c.x_cols ? c.x_cols : c.k, " cols, y@[",
                      c.y_row, ",", c.y_col, "] of ", c.y_cols ? c.y_cols : c.n,
                      " cols; bf16 tolerance 1e-2 (bf16 output + rounded product before bias)");
}

class MatMulTest : public OpTest {
 protected:
  void Check(const MatMulCase& c) {
    SCOPED_TRACE(Describe(c));
    const int64_t xc = c.x_cols ? c.x_cols : c.k, yc = c.y_cols ? c.y_cols : c.n;
    const float a = std::sqrt(3.0f / static_cast<float>(c.k));  // unit-variance outputs
    const std::vector<float> x = in().Uniform((c.x_row + c.m) * xc, -1.0f, 1.0f);
    const std::vector<float> w = in().Uniform(c.n * c.k, -a, a);
    const std::vector<float> bias = in().Uniform(c.n, -0.5f, 0.5f);
    const std::vector<float> y0 = in().Uniform((c.y_row + c.m) * yc, -2.0f, 2.0f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tx, UploadNew(b, c.x_row + c.m, xc, x));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor tw, WeightF32(b, c.n, c.k, w));
      Tensor tb;
      if (c.bias) {
        VLA_ASSERT_OK_AND_ASSIGN(tb, WeightF32(b, 1, c.n, bias));
      }
      Tensor ty;
      if (c.accumulate) {
        VLA_ASSERT_OK_AND_ASSIGN(ty, UploadNew(b, c.y_row + c.m, yc, y0));
      } else {
        VLA_ASSERT_OK_AND_ASSIGN(ty, Poisoned(b, c.y_row + c.m, yc));
      }
      const Tensor xv = tx.RowSlice(c.x_row, c.x_row + c.m).ColSlice(c.x_col, c.x_col + c.k);
      const Tensor yv = ty.RowSlice(c.y_row, c.y_row + c.m).ColSlice(c.y_col, c.y_col + c.n);
      if (c.accumulate) {
        b.MatMulAdd(xv, tw, yv);
      } else {
        b.MatMul(xv, tw, tb, yv);
      }
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, ty));
    };
    ExpectCudaMatchesCpu(run, yc, kTolMatMul, Describe(c));
  }
};

TEST_F(MatMulTest, ModelShapes) {
  Check({.m = 1, .k = 128, .n = 1088});                 // lm_head of one decode row
  Check({.m = 283, .k = 128, .n = 344});                // tiny Llama gate/up over a prompt
  Check({.m = 283, .k = 344, .n = 128});                // down
  Check({.m = 256, .k = 588, .n = 64, .bias = true});   // patch embedding
  Check({.m = 256, .k = 640, .n = 128, .bias = true});  // projector fc2
  Check({.m = 3, .k = 4096, .n = 77});                  // long reduction
}

TEST_F(MatMulTest, OddShapesWithAndWithoutBias) {
  for (bool bias : {false, true}) {
    Check({.m = 1, .k = 1, .n = 1, .bias = bias});
    Check({.m = 37, .k = 161, .n = 95, .bias = bias});
    Check({.m = 17, .k = 33, .n = 1, .bias = bias});
    Check({.m = 129, .k = 7, .n = 301, .bias = bias});
  }
}

// M <= 8 with K a multiple of 8 takes the CUDA backend's skinny GEMV; the others cuBLASLt.
TEST_F(MatMulTest, DecodeSizedRowsEveryM) {
  for (int64_t m = 1; m <= 9; ++m) {
    Check({.m = m, .k = 344, .n = 131});
    Check({.m = m, .k = 4096, .n = 40, .bias = true});
  }
  Check({.m = 4, .k = 128, .n = 64, .x_col = 128, .x_cols = 384});  // a Q block of a fused QKV
}

TEST_F(MatMulTest, MatMulAddAccumulatesIntoTheResidual) {
  Check({.m = 1, .k = 128, .n = 128, .accumulate = true});    // decode o_proj (GEMV)
  Check({.m = 6, .k = 344, .n = 128, .accumulate = true});    // decode down_proj, 6 sessions
  Check({.m = 283, .k = 344, .n = 128, .accumulate = true});  // prefill (cuBLASLt, beta = 1)
  Check({.m = 37, .k = 161, .n = 95, .accumulate = true});    // odd: K not a multiple of 8
  Check({.m = 3, .k = 33, .n = 20, .y_row = 2, .y_col = 5, .y_cols = 40, .accumulate = true});
}

TEST_F(MatMulTest, ZeroRows) {
  Check({.m = 0, .k = 64, .n = 32});
  Check({.m = 0, .k = 64, .n = 32, .bias = true});
}

TEST_F(MatMulTest, StridedInputs) {
  // x a column block (the attention output inside a wider buffer) and a row block.
  Check({.m = 41, .k = 96, .n = 50, .bias = true, .x_col = 96, .x_cols = 288});
  Check({.m = 41, .k = 96, .n = 50, .x_row = 5, .x_col = 3, .x_cols = 101});
  Check({.m = 1, .k = 128, .n = 129, .x_row = 282, .x_col = 128, .x_cols = 384});
}

TEST_F(MatMulTest, StridedOutputs) {
  // y the K part of a fused [T, 3D] QKV buffer, and the body rows after the ViT prefix tokens.
  Check({.m = 261, .k = 64, .n = 64, .bias = true, .y_col = 64, .y_cols = 192});
  Check({.m = 256, .k = 588, .n = 64, .bias = true, .y_row = 5});
  Check({.m = 37, .k = 45, .n = 19, .y_row = 2, .y_col = 7, .y_cols = 33});
  // clang-format off
  Check({.m = 23, .k = 77, .n = 31, .bias = true, .x_row = 1, .x_col = 9, .x_cols = 90,
         .y_row = 4, .y_col = 31, .y_cols = 93});
  // clang-format on
}

}  // namespace
}  // namespace vla::ops_test
