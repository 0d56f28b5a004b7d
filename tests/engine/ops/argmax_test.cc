// ArgmaxRows, CUDA vs CPU and vs the host: exact indices, ties to the lowest index, values that
// differ in f32 but tie after bf16 rounding (round_bf16), all-negative and -inf rows, a strided
// view, 0 and 1 rows. No tolerance: the answer is an index.
#include <cmath>
#include <limits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/core/dtype.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

using ArgmaxTest = OpTest;

// Lowest index of the maximum of each row of `x` (rows of `cols`), after bf16 rounding if asked.
std::vector<int32_t> HostArgmax(const std::vector<float>& x, int64_t cols, bool round_bf16) {
  std::vector<int32_t> out;
  for (size_t r = 0; cols > 0 && r < x.size() / cols; ++r) {
    int32_t best = 0;
    for (int64_t c = 1; c < cols; ++c) {
      const float v = x[r * cols + c], b = x[r * cols + best];
      if ((round_bf16 ? RoundToBf16(v) > RoundToBf16(b) : v > b)) best = static_cast<int32_t>(c);
    }
    out.push_back(best);
  }
  return out;
}

// Runs ArgmaxRows on `b` over rows x cols `x` viewed at columns [col, col + cols) of `total`.
void RunArgmax(Backend& b, const std::vector<float>& x, int64_t rows, int64_t total, int64_t col,
               int64_t cols, bool round_bf16, std::vector<int32_t>* out) {
  VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, rows, total, x));
  VLA_ASSERT_OK_AND_ASSIGN(*out, b.ArgmaxRows(t.ColSlice(col, col + cols), round_bf16));
  VLA_ASSERT_OK(b.Synchronize());
}

TEST_F(ArgmaxTest, TiesGoToTheLowestIndex) {
  for (int64_t cols : {1, 7, 1001, 1088, 32064}) {
    SCOPED_TRACE(absl::StrCat("cols ", cols));
    const int64_t rows = 6;
    std::vector<float> x = in().Uniform(rows * cols, -10.0f, 10.0f);  // bf16 values
    auto row = [&](int64_t r) { return x.begin() + r * cols; };
    // Row 0: the max twice at random places; row 1: at 0 and at the end; row 2: all equal;
    // row 3: all negative; row 4: -inf except one; row 5: max only at the last column.
    const std::vector<int32_t> at = in().Ints(2, 0, static_cast<int32_t>(cols - 1));
    row(0)[at[0]] = 11.0f;
    row(0)[at[1]] = 11.0f;
    row(1)[0] = 12.0f;
    row(1)[cols - 1] = 12.0f;
    std::fill(row(2), row(3), 0.5f);
    for (auto it = row(3); it != row(4); ++it) *it = RoundToBf16(-std::fabs(*it) - 1.0f);
    std::fill(row(4), row(5), -std::numeric_limits<float>::infinity());
    row(4)[cols / 2] = -1e30f;
    row(5)[cols - 1] = 13.0f;
    for (bool round_bf16 : {false, true}) {
      SCOPED_TRACE(round_bf16 ? "round_bf16" : "no rounding");
      const std::vector<int32_t> want = HostArgmax(x, cols, round_bf16);
      std::vector<int32_t> got, ref;
      ASSERT_NO_FATAL_FAILURE(RunArgmax(cuda(), x, rows, cols, 0, cols, round_bf16, &got));
      ASSERT_NO_FATAL_FAILURE(RunArgmax(cpu(), x, rows, cols, 0, cols, round_bf16, &ref));
      EXPECT_EQ(ref, want) << "CPU reference";
      EXPECT_EQ(got, want) << "ArgmaxRows on CUDA (exact index, lowest on ties)";
    }
  }
}

TEST_F(ArgmaxTest, RoundBf16MakesNearValuesTie) {
  // f32 values that differ below bf16 precision: with round_bf16 the first of them wins. The
  // CUDA activations are bf16 already, so its answer is the rounded one either way.
  const int64_t rows = 3, cols = 1088;
  std::uniform_real_distribution<float> d(-5.0f, 5.0f);
  std::vector<float> x(rows * cols);
  for (float& v : x) v = d(in().engine());
  x[0 * cols + 300] = 8.0f;
  x[0 * cols + 700] = 8.01f;  // rounds to 8.0 in bf16
  x[1 * cols + 3] = 6.0f;
  x[1 * cols + 5] = 6.0f + 1.0f / 64;  // half the bf16 spacing 1/32: rounds to even, 6.0
  x[2 * cols + 1087] = 100.0f;
  const std::vector<int32_t> want = HostArgmax(x, cols, true);
  EXPECT_EQ(want[0], 300);
  EXPECT_EQ(want[1], 3);
  EXPECT_EQ(want[2], 1087);
  std::vector<int32_t> got, ref;
  ASSERT_NO_FATAL_FAILURE(RunArgmax(cuda(), x, rows, cols, 0, cols, true, &got));
  ASSERT_NO_FATAL_FAILURE(RunArgmax(cpu(), x, rows, cols, 0, cols, true, &ref));
  EXPECT_EQ(ref, want) << "CPU reference";
  EXPECT_EQ(got, want) << "ArgmaxRows(round_bf16) on CUDA";
  ASSERT_NO_FATAL_FAILURE(RunArgmax(cuda(), x, rows, cols, 0, cols, false, &got));
  EXPECT_EQ(got, want) << "ArgmaxRows on CUDA: bf16 activations tie the same way";
}

TEST_F(ArgmaxTest, StridedViewAndFewRows) {
  for (int64_t rows : {0, 1, 5}) {
    SCOPED_TRACE(absl::StrCat(rows, " rows"));
    const int64_t total = 1200, col = 100, cols = 1088;
    std::vector<float> x = in().Uniform(rows * total, -3.0f, 3.0f);
    for (int64_t r = 0; r < rows; ++r) x[r * total] = 50.0f;  // outside the view: ignored
    std::vector<float> view;
    for (int64_t r = 0; r < rows; ++r) {
      view.insert(view.end(), x.begin() + r * total + col, x.begin() + r * total + col + cols);
    }
    const std::vector<int32_t> want = HostArgmax(view, cols, false);
    std::vector<int32_t> got;
    ASSERT_NO_FATAL_FAILURE(RunArgmax(cuda(), x, rows, total, col, cols, false, &got));
    EXPECT_EQ(got, want) << "ArgmaxRows on a ColSlice (index within the view)";
  }
}

}  // namespace
}  // namespace vla::ops_test
