// Elementwise ops, CUDA vs CPU: Gelu (in place), SiluMul (also in place on its gate, as the
// Llama MLP calls it), Add (same shape, broadcast row, a weight operand), MulColumns. In-place ops
// run on views of larger tensors and the whole parent is compared, so a write outside the view
// fails. Tolerance kTolElementwise = 8e-3 (op_test_util.h): one bf16 rounding of the output plus
// one of an intermediate (silu(gate) before the product, the sum before a later read).
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

using ElementwiseTest = OpTest;

// A view of rows [row, row + rows) and columns [col, col + cols) of a [row + rows, total] parent.
struct View {
  int64_t rows, cols;
  int64_t row = 0, col = 0, total = 0;  // total = 0: exactly cols
  int64_t parent_rows() const { return row + rows; }
  int64_t parent_cols() const { return total ? total : cols; }
  Tensor Of(const Tensor& parent) const {
    return parent.RowSlice(row, row + rows).ColSlice(col, col + cols);
  }
  std::string Describe() const {
    return absl::StrCat(rows, "x", cols, " at [", row, ",", col, "] of ", parent_rows(), "x",
                        parent_cols());
  }
};

const std::vector<View>& Views() {
  static const std::vector<View> views = {
      {.rows = 0, .cols = 64},
      {.rows = 1, .cols = 1},
      {.rows = 1, .cols = 1088},
      {.rows = 37, .cols = 161},
      {.rows = 261, .cols = 256},
      {.rows = 283, .cols = 344},
      {.rows = 19, .cols = 96, .row = 3, .col = 64, .total = 160},
      {.rows = 8, .cols = 33, .row = 1, .col = 5, .total = 99},
  };
  return views;
}

const char kWhy[] = "; bf16 tolerance 8e-3 (bf16 output + one intermediate rounding)";

TEST_F(ElementwiseTest, GeluInPlace) {
  for (const View& v : Views()) {
    const std::string what = "Gelu on " + v.Describe() + kWhy;
    SCOPED_TRACE(what);
    std::vector<float> x = in().Uniform(v.parent_rows() * v.parent_cols(), -6.0f, 6.0f);
    if (!x.empty()) {  // the saturated tails
      x.front() = -20.0f;
      x.back() = 20.0f;
    }
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, v.parent_rows(), v.parent_cols(), x));
      b.Gelu(v.Of(t));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, t));
    };
    ExpectCudaMatchesCpu(run, v.parent_cols(), kTolElementwise, what);
  }
}

TEST_F(ElementwiseTest, SiluMul) {
  for (const View& v : Views()) {
    const std::string what = "SiluMul on " + v.Describe() + kWhy;
    SCOPED_TRACE(what);
    const int64_t n = v.parent_rows() * v.parent_cols();
    const std::vector<float> gate = in().Uniform(n, -8.0f, 8.0f);
    const std::vector<float> up = in().Uniform(n, -3.0f, 3.0f);
    for (bool in_place : {false, true}) {
      SCOPED_TRACE(in_place ? "out == gate" : "separate out");
      auto run = [&](Backend& b, std::vector<float>* out) {
        VLA_ASSERT_OK_AND_ASSIGN(Tensor g, UploadNew(b, v.parent_rows(), v.parent_cols(), gate));
        VLA_ASSERT_OK_AND_ASSIGN(Tensor u, UploadNew(b, v.parent_rows(), v.parent_cols(), up));
        Tensor o = g;
        if (!in_place) {
          VLA_ASSERT_OK_AND_ASSIGN(o, Poisoned(b, v.parent_rows(), v.parent_cols()));
        }
        b.SiluMul(v.Of(g), v.Of(u), v.Of(o));
        VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, o));
      };
      ExpectCudaMatchesCpu(run, v.parent_cols(), kTolElementwise, what);
    }
  }
}

TEST_F(ElementwiseTest, SiluMulOfAFusedGateUp) {
  // gate and up as the two column halves of one [M, 2I] buffer.
  const int64_t m = 41, i = 344;
  const std::vector<float> gu = in().Uniform(m * 2 * i, -6.0f, 6.0f);
  auto run = [&](Backend& b, std::vector<float>* out) {
    VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, m, 2 * i, gu));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(b, m, i));
    b.SiluMul(t.ColSlice(0, i), t.ColSlice(i, 2 * i), o);
    VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, o));
  };
  ExpectCudaMatchesCpu(run, i, kTolElementwise, std::string("SiluMul of ColSlices") + kWhy);
}

TEST_F(ElementwiseTest, AddSameShapeAndBroadcastRow) {
  for (const View& v : Views()) {
    const int64_t n = v.parent_rows() * v.parent_cols();
    const std::vector<float> x = in().Uniform(n, -4.0f, 4.0f);
    const std::vector<float> y = in().Uniform(v.rows * v.cols, -4.0f, 4.0f);
    const std::vector<float> row = in().Uniform(v.cols, -4.0f, 4.0f);
    // y as an activation, as a weight (the ViT position embedding), and one broadcast row (a
    // weight, like a bias).
    const char* const names[] = {"activation y", "weight y", "broadcast row y"};
    for (int mode = 0; mode < 3; ++mode) {
      if (mode == 1 && v.rows == 0) continue;  // no zero-row weights
      const std::string what = absl::StrCat("Add ", names[mode], " on ", v.Describe(), kWhy);
      SCOPED_TRACE(what);
      auto run = [&](Backend& b, std::vector<float>* out) {
        VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, v.parent_rows(), v.parent_cols(), x));
        Tensor ty;
        if (mode == 0) {
          VLA_ASSERT_OK_AND_ASSIGN(ty, UploadNew(b, v.rows, v.cols, y));
        } else if (mode == 1) {
          VLA_ASSERT_OK_AND_ASSIGN(ty, WeightF32(b, v.rows, v.cols, y));
        } else {
          VLA_ASSERT_OK_AND_ASSIGN(ty, WeightF32(b, 1, v.cols, row));
        }
        b.Add(v.Of(t), ty);
        VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, t));
      };
      ExpectCudaMatchesCpu(run, v.parent_cols(), kTolElementwise, what);
    }
  }
}

TEST_F(ElementwiseTest, AddOfAStridedOperand) {
  // y a column block of a wider activation.
  const int64_t m = 23, d = 70;
  const std::vector<float> x = in().Uniform(m * d, -2.0f, 2.0f);
  const std::vector<float> y = in().Uniform(m * 3 * d, -2.0f, 2.0f);
  auto run = [&](Backend& b, std::vector<float>* out) {
    VLA_ASSERT_OK_AND_ASSIGN(Tensor tx, UploadNew(b, m, d, x));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor ty, UploadNew(b, m, 3 * d, y));
    b.Add(tx, ty.ColSlice(d, 2 * d));
    VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, tx));
  };
  ExpectCudaMatchesCpu(run, d, kTolElementwise, std::string("Add of a ColSlice") + kWhy);
}

TEST_F(ElementwiseTest, MulColumns) {
  for (const View& v : Views()) {
    const std::string what = "MulColumns on " + v.Describe() + kWhy;
    SCOPED_TRACE(what);
    const std::vector<float> x = in().Uniform(v.parent_rows() * v.parent_cols(), -10.0f, 10.0f);
    const std::vector<float> scale = in().Uniform(v.cols, -0.2f, 1.2f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, v.parent_rows(), v.parent_cols(), x));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor s, WeightF32(b, 1, v.cols, scale));
      b.MulColumns(v.Of(t), s);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, t));
    };
    ExpectCudaMatchesCpu(run, v.parent_cols(), kTolElementwise, what);
  }
}

}  // namespace
}  // namespace vla::ops_test
