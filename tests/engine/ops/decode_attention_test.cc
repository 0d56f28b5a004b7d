// DecodeAttention (one decode step of several sessions), CUDA vs CPU: every session's new K/V row
// lands at its position in its own cache (compared exactly, with the rest of the cache, whose
// rows past the position are NaN and must stay so) and its query attends causally over cache rows
// [0, position] with its own mask. Positions differ per session (0, 17, 290, ...), the caches
// are views of longer allocations, q / k_new / v_new are ColSlices of one fused QKV row block.
// Tolerance kTolAttention = 1e-2 on the output (op_test_util.h); the caches are exact.
// Both CUDA kernels run every case: one block per (row, head), and split over keys
// (CudaBackendOptions::split_decode_attention: several blocks per head merged by a second kernel;
// cases below cover one and many splits, splits with several tiles of keys, splits whose keys are
// all masked or past the position, the scalar-load path (hd % 8 != 0) and an odd head_dim, which
// falls back to the first kernel). With AttentionShape::rope_theta the op rotates q and k_new
// itself (RoPE at each row's position) before writing and attending: the caches then hold rotated
// rows, rounded to bf16 on CUDA (kTolElementwise instead of exact).
#include <cmath>
#include <limits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

struct DecodeCase {
  std::vector<int32_t> positions;  // one per session
  int heads, kv_heads, head_dim;
  double masked = 0.0;     // per session: fraction of keys below the position hidden (0: empty)
  int64_t extra_rows = 5;  // cache capacity = position + 1 + extra_rows
  float rope_theta = 0.0f;  // > 0: the op applies RoPE to q and k_new first
};

class DecodeAttentionTest : public OpTest {
 protected:
  void Check(const DecodeCase& c) {
    const int64_t b = static_cast<int64_t>(c.positions.size());
    const int64_t qd = static_cast<int64_t>(c.heads) * c.head_dim;
    const int64_t kvd = static_cast<int64_t>(c.kv_heads) * c.head_dim, w = qd + 2 * kvd;
    const std::string what =
        absl::StrCat("DecodeAttention B=", b, " H=", c.heads, " Hkv=", c.kv_heads,
                     " hd=", c.head_dim, " masked=", c.masked, " rope_theta=", c.rope_theta,
                     "; bf16 tolerance 1e-2 (bf16 probabilities + bf16 output)");
    SCOPED_TRACE(what);
    const std::vector<float> qkv = in().Uniform(b * w, -3.0f, 3.0f);
    std::vector<std::vector<float>> k_cache(b), v_cache(b);
    std::vector<std::vector<uint8_t>> visible(b);
    for (int64_t s = 0; s < b; ++s) {
      const int64_t p = c.positions[s], cap = p + 1 + c.extra_rows;
      k_cache[s] = in().Uniform(cap * kvd, -1.0f, 1.0f);
      v_cache[s] = in().Uniform(cap * kvd, -1.0f, 1.0f);
      // The row at the position (to be written) and the rows past it hold NaN.
      std::fill(k_cache[s].begin() + p * kvd, k_cache[s].end(), kNaN);
      std::fill(v_cache[s].begin() + p * kvd, v_cache[s].end(), kNaN);
      if (c.masked > 0 && s % 2 == 0) {  // odd sessions keep an empty mask
        std::bernoulli_distribution hide(c.masked);
        visible[s].assign(p + 1, 1);
        for (int64_t j = 1; j < p; ++j) visible[s][j] = hide(in().engine()) ? 0 : 1;
      }
    }
    auto run = [&](Backend& be, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor fused, UploadNew(be, b, w, qkv));
      std::vector<Tensor> kc(b), vc(b);
      std::vector<DecodeSession> sessions(b);
      for (int64_t s = 0; s < b; ++s) {
        const int64_t cap = c.positions[s] + 1 + c.extra_rows;
        VLA_ASSERT_OK_AND_ASSIGN(kc[s], UploadNew(be, cap, kvd, k_cache[s]));
        VLA_ASSERT_OK_AND_ASSIGN(vc[s], UploadNew(be, cap, kvd, v_cache[s]));
        sessions[s].k_cache = kc[s].RowSlice(0, cap - 1);  // a view shorter than the allocation
        sessions[s].v_cache = vc[s].RowSlice(0, cap - 1);
        sessions[s].position = c.positions[s];
        sessions[s].key_visible = visible[s];
      }
      VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(be, b, qd));
      const AttentionShape shape{c.heads,    c.kv_heads,
                                 c.head_dim, 1.0f / std::sqrt(static_cast<float>(c.head_dim)),
                                 true,       c.rope_theta};
      be.DecodeAttention(fused.ColSlice(0, qd), fused.ColSlice(qd, qd + kvd),
                         fused.ColSlice(qd + kvd, w), sessions, shape, o);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(be, o));
      for (int64_t s = 0; s < b; ++s) {
        VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> k, Fetch(be, kc[s]));
        VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> v, Fetch(be, vc[s]));
        out->insert(out->end(), k.begin(), k.end());
        out->insert(out->end(), v.begin(), v.end());
      }
    };
    std::vector<float> want;
    ASSERT_NO_FATAL_FAILURE(run(cpu(), &want));
    for (const bool split : {false, true}) {
      const std::string kernel = split ? "split over keys" : "one block per (row, head)";
      SCOPED_TRACE(kernel);
      VLA_ASSERT_OK_AND_ASSIGN(
          std::unique_ptr<Backend> be,
          MakeCudaBackend(0, CudaBackendOptions{.split_decode_attention = split}));
      std::vector<float> got;
      ASSERT_NO_FATAL_FAILURE(run(*be, &got));
      ASSERT_EQ(got.size(), want.size());
      const auto out_end = static_cast<std::ptrdiff_t>(b * qd);
      EXPECT_TRUE(RelClose({got.data(), got.data() + out_end}, {want.data(), want.data() + out_end},
                           qd, kTolAttention, what + ", " + kernel + ": attention output"));
      EXPECT_TRUE(RelClose({got.data() + out_end, got.data() + got.size()},
                           {want.data() + out_end, want.data() + want.size()}, kvd,
                           c.rope_theta > 0 ? kTolElementwise : kTolExact,
                           what + ", " + kernel + ": caches after the write"));
    }
  }
};

TEST_F(DecodeAttentionTest, OneSession) {
  Check({.positions = {282}, .heads = 4, .kv_heads = 4, .head_dim = 32});  // the tiny Llama
  Check({.positions = {0}, .heads = 4, .kv_heads = 4, .head_dim = 32});    // only its own key
  Check({.positions = {299}, .heads = 32, .kv_heads = 8, .head_dim = 128, .masked = 0.3});
}

// clang-format off
TEST_F(DecodeAttentionTest, SessionsAtDifferentPositions) {
  Check({.positions = {5, 17, 290}, .heads = 8, .kv_heads = 2, .head_dim = 128});
  Check({.positions = {283, 0, 290, 1, 77}, .heads = 4, .kv_heads = 4, .head_dim = 32,
         .masked = 0.4});
  Check({.positions = {300, 299, 298}, .heads = 6, .kv_heads = 3, .head_dim = 64, .masked = 0.5,
         .extra_rows = 1});
}

// The split kernel's edges: many splits with several 128-key tiles each (one session, two heads,
// GQA), one split (rows x heads past 2 blocks per SM: the direct-write path), nearly every key
// masked (whole splits empty), hd % 8 != 0 (scalar loads), an odd hd (the first kernel).
TEST_F(DecodeAttentionTest, SplitOverKeysEdges) {
  Check({.positions = {4000}, .heads = 2, .kv_heads = 1, .head_dim = 128, .masked = 0.2});
  Check({.positions = {290, 291, 292, 293, 294, 295, 296, 297, 298, 299, 300, 301}, .heads = 32,
         .kv_heads = 32, .head_dim = 128});
  Check({.positions = {700, 3}, .heads = 4, .kv_heads = 4, .head_dim = 64, .masked = 0.97});
  Check({.positions = {130, 9}, .heads = 3, .kv_heads = 3, .head_dim = 36, .masked = 0.3});
  Check({.positions = {50}, .heads = 2, .kv_heads = 2, .head_dim = 33});
}
TEST_F(DecodeAttentionTest, RopeRotatesQueriesAndKeysFirst) {
  Check({.positions = {282}, .heads = 4, .kv_heads = 4, .head_dim = 32, .rope_theta = 10000.f});
  Check({.positions = {5, 290, 0}, .heads = 8, .kv_heads = 2, .head_dim = 128, .masked = 0.3,
         .rope_theta = 10000.f});
  Check({.positions = {4000}, .heads = 2, .kv_heads = 1, .head_dim = 64, .rope_theta = 500.f});
}
// clang-format on

}  // namespace
}  // namespace vla::ops_test
