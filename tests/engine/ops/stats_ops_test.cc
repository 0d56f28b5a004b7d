// The attention-statistics ops, CUDA vs CPU: HeadMean over AttentionProbs-shaped rows and
// RowEntropy of distributions. Tolerance kTolElementwise = 8e-3 (op_test_util.h): f32 sums over
// heads / keys, one bf16 rounding of the stored result plus the rounding of the inputs' sum.
#include <cmath>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

using StatsOpsTest = OpTest;

// Rows of positive values summing to 1 (bf16-rounded).
std::vector<float> Distributions(Inputs& in, int64_t rows, int64_t cols) {
  std::vector<float> x = in.Uniform(rows * cols, 0.0f, 1.0f);
  for (int64_t r = 0; r < rows; ++r) {
    double s = 0;
    for (int64_t c = 0; c < cols; ++c) s += x[r * cols + c];
    for (int64_t c = 0; c < cols; ++c) x[r * cols + c] = RoundToBf16(x[r * cols + c] / s);
  }
  return x;
}

TEST_F(StatsOpsTest, HeadMeanOfProbabilityRows) {
  struct Case {
    int64_t rows, heads, cols;
  };
  for (const Case& c : {Case{1, 1, 1}, Case{34, 32, 291}, Case{7, 3, 300}, Case{2, 16, 263}}) {
    const std::string what = absl::StrCat("HeadMean of ", c.rows, "x", c.heads, " rows over ",
                                          c.cols, " keys; bf16 tolerance 8e-3");
    SCOPED_TRACE(what);
    const std::vector<float> probs = Distributions(in(), c.rows * c.heads, c.cols);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor p, UploadNew(b, c.rows * c.heads, c.cols, probs));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor m, Poisoned(b, c.rows, c.cols));
      b.HeadMean(p, static_cast<int>(c.heads), m);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, m));
    };
    std::vector<float> want, got;
    run(cpu(), &want);
    run(cuda(), &got);
    EXPECT_TRUE(RelClose(got, want, c.cols, kTolElementwise, what));
  }
}

TEST_F(StatsOpsTest, RowEntropyIntoARowOfALargerTensor) {
  struct Case {
    int64_t rows, cols;
  };
  for (const Case& c : {Case{1, 1}, Case{34, 291}, Case{5, 1000}, Case{33, 257}}) {
    const std::string what = absl::StrCat("RowEntropy of ", c.rows, "x", c.cols,
                                          " into row 1 of a 3x", c.rows, " tensor; 8e-3");
    SCOPED_TRACE(what);
    std::vector<float> x = Distributions(in(), c.rows, c.cols);
    if (c.cols > 2) {  // a zero probability contributes 0, not NaN
      x[1] = 0.0f;
    }
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, c.rows, c.cols, x));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor e, Poisoned(b, 3, c.rows));
      b.RowEntropy(t, e.RowSlice(1, 2));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, e));
    };
    std::vector<float> want, got;
    run(cpu(), &want);
    run(cuda(), &got);
    if (c.cols == 1) {
      // One certain outcome: the entropy is −ln(1 + 1e-10) ≈ −1e-10, below f32's resolution
      // next to 1 (CUDA's logf gives 0), so compare absolutely.
      ASSERT_EQ(got.size(), want.size());
      for (size_t i = 0; i < got.size(); ++i) {
        if (std::isnan(want[i])) {  // the poisoned rows around the output row stay untouched
          EXPECT_TRUE(std::isnan(got[i])) << what << ": element " << i;
        } else {
          EXPECT_NEAR(got[i], want[i], 1e-6) << what << ": element " << i;
        }
      }
    } else {
      EXPECT_TRUE(RelClose(got, want, c.rows, kTolElementwise, what));
    }
  }
}

}  // namespace
}  // namespace vla::ops_test
