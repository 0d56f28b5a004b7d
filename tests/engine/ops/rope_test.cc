// Rope (in place, rotate-half, every head), CUDA vs CPU: head_dim 32/64/128, 1-8 heads, prompt
// positions 0..T-1, a query subset at arbitrary positions, far positions (the angle reaches
// thousands of radians, so sin/cos need full range reduction, not fast intrinsics), and the K
// block of a fused QKV buffer as a strided view (the rest of the buffer must stay untouched).
// Tolerance kTolElementwise = 8e-3 (op_test_util.h): the rotated value is rounded to bf16 once;
// the angle itself agrees to ~1e-4 rad between f32 implementations at position 4000.
#include <numeric>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

struct RopeCase {
  std::vector<int32_t> pos;  // one per row
  int heads, head_dim;
  float theta = 10000.0f;
  // x is columns [col, col + heads * head_dim) of a [rows, total] buffer (0: exactly).
  int64_t col = 0, total = 0;
};

std::vector<int32_t> Iota(int n) {
  std::vector<int32_t> v(n);
  std::iota(v.begin(), v.end(), 0);
  return v;
}

class RopeTest : public OpTest {
 protected:
  void Check(const RopeCase& c) {
    const int64_t rows = static_cast<int64_t>(c.pos.size()), width = c.heads * c.head_dim;
    const int64_t total = c.total ? c.total : width;
    const std::string what =
        absl::StrCat("Rope rows=", rows, " heads=", c.heads, " head_dim=", c.head_dim,
                     " theta=", c.theta, " cols [", c.col, ", ", c.col + width, ") of ", total,
                     "; bf16 tolerance 8e-3 (bf16 output of an f32 rotation)");
    SCOPED_TRACE(what);
    const std::vector<float> x = in().Uniform(rows * total, -2.0f, 2.0f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, rows, total, x));
      b.Rope(t.ColSlice(c.col, c.col + width), c.pos, c.head_dim, c.theta);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, t));
    };
    ExpectCudaMatchesCpu(run, total, kTolElementwise, what);
  }
};

TEST_F(RopeTest, PromptPositions) {
  Check({.pos = Iota(283), .heads = 4, .head_dim = 32});  // the tiny Llama
  Check({.pos = Iota(301), .heads = 8, .head_dim = 128});
  Check({.pos = Iota(1), .heads = 3, .head_dim = 64});
  Check({.pos = {}, .heads = 2, .head_dim = 64});
}

TEST_F(RopeTest, QuerySubsetAndFarPositions) {
  Check({.pos = {5, 17, 290}, .heads = 8, .head_dim = 128});
  Check({.pos = {290}, .heads = 3, .head_dim = 64});
  Check({.pos = in().Ints(37, 0, 4095), .heads = 5, .head_dim = 64});
  Check({.pos = in().Ints(11, 0, 4095), .heads = 2, .head_dim = 128, .theta = 500000.0f});
}

TEST_F(RopeTest, KBlockOfAFusedQkv) {
  // [T, (8 + 2 + 2) * 64] with GQA: rotate q (cols 0..511) and k (512..639) but not v.
  const std::vector<int32_t> pos = in().Ints(29, 0, 300);
  Check({.pos = pos, .heads = 8, .head_dim = 64, .col = 0, .total = 768});
  Check({.pos = pos, .heads = 2, .head_dim = 64, .col = 512, .total = 768});
}

}  // namespace
}  // namespace vla::ops_test
