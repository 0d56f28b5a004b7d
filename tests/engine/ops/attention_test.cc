// Attention and AttentionProbs, CUDA vs CPU, in the ways the model calls them:
// - ViT self-attention: q, k, v as ColSlices of one fused QKV buffer, not causal, into a row
//   block of the batch's output;
// - Llama prefill: causal over the prompt, or a subset of query rows at arbitrary absolute
//   positions over a KV cache view (RowSlice(0, Tk) of a longer cache whose tail is NaN);
// - decode: one query row at the last position;
// - grouped-query heads (num_kv_heads < num_heads, also 1), head_dim 32/64/128, masked keys
//   (key_visible) whose K/V rows hold NaN (a dropped token's cache rows are never written, so
//   on a GPU they hold whatever the allocation held), a peaky softmax, 0 query rows.
// Tolerance kTolAttention = 1e-2 (op_test_util.h): f32 scores and softmax, probabilities
// possibly rounded to bf16 before P·V, bf16 output. Every Attention case runs on each CUDA kernel
// (CudaBackendOptions::attention_kernel: tensor cores, tiled, per row; a shape a kernel does not
// support runs on the next one, as in the backend).
#include <cmath>
#include <limits>
#include <numeric>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

struct AttnCase {
  int64_t tk;                       // keys (rows of k and v)
  std::vector<int32_t> q_pos = {};  // one per query row; ignored with `fused` (then 0..tk-1)
  int heads, kv_heads, head_dim;
  bool causal = false;
  double masked = 0.0;     // fraction of keys hidden by key_visible (key 0 never); 0: empty; 1: all
  bool fused = false;      // q, k, v as ColSlices of one [tk, (H + 2 Hkv) hd] buffer
  int64_t cache_rows = 0;  // k, v = RowSlice(0, tk) of [cache_rows, Hkv hd], NaN past tk
  bool nan_in_masked = false;  // masked keys' K and V rows are NaN
  float q_range = 3.0f;        // q uniform in ±q_range, k and v in ±1: scores of std ~q_range/3
  float scale = 0.0f;          // 0: 1/sqrt(head_dim)
  int64_t out_row = 0, out_col = 0, out_cols = 0;  // out view in a poisoned parent (0: exact)
};

std::string Describe(const char* op, const AttnCase& c, size_t tq) {
  return absl::StrCat(op, " Tq=", tq, " Tk=", c.tk, " H=", c.heads, " Hkv=", c.kv_heads,
                      " hd=", c.head_dim, c.causal ? " causal" : " non-causal",
                      " masked=", c.masked, c.fused ? " fused-QKV views" : "",
                      c.cache_rows ? absl::StrCat(" cache view of ", c.cache_rows) : "",
                      c.nan_in_masked ? " NaN in masked K/V" : "", " q_range=", c.q_range,
                      "; bf16 tolerance 1e-2 (bf16 probabilities before P.V + bf16 output)");
}

std::vector<int32_t> Iota(int64_t n) {
  std::vector<int32_t> v(static_cast<size_t>(n));
  std::iota(v.begin(), v.end(), 0);
  return v;
}

class AttentionTest : public OpTest {
 protected:
  // Host inputs of a case: either one fused buffer or q plus a k and v cache.
  struct Host {
    std::vector<int32_t> q_pos;
    std::vector<uint8_t> visible;  // empty: all keys
    std::vector<float> qkv;        // fused: [tk, qd + 2 kvd]
    std::vector<float> q, k, v;    // otherwise: [tq, qd], [kv_rows, kvd] x 2
    int64_t qd, kvd, kv_rows;
  };

  Host MakeHost(const AttnCase& c) {
    Host h;
    h.q_pos = c.fused ? Iota(c.tk) : c.q_pos;
    h.qd = static_cast<int64_t>(c.heads) * c.head_dim;
    h.kvd = static_cast<int64_t>(c.kv_heads) * c.head_dim;
    h.kv_rows = c.cache_rows ? c.cache_rows : c.tk;
    if (c.masked >= 1.0) {
      h.visible.assign(c.tk, 0);
    } else if (c.masked > 0) {
      std::bernoulli_distribution hide(c.masked);
      h.visible.assign(c.tk, 1);
      for (int64_t j = 1; j < c.tk; ++j) h.visible[j] = hide(in().engine()) ? 0 : 1;
    }
    const auto nan_row = [&](int64_t j) {
      return j >= c.tk || (c.nan_in_masked && !h.visible.empty() && !h.visible[j]);
    };
    if (c.fused) {
      const int64_t w = h.qd + 2 * h.kvd;
      for (int64_t j = 0; j < c.tk; ++j) {
        const std::vector<float> q = in().Uniform(h.qd, -c.q_range, c.q_range);
        std::vector<float> kv = in().Uniform(2 * h.kvd, -1.0f, 1.0f);
        if (nan_row(j)) std::fill(kv.begin(), kv.end(), kNaN);
        h.qkv.insert(h.qkv.end(), q.begin(), q.end());
        h.qkv.insert(h.qkv.end(), kv.begin(), kv.end());
      }
      EXPECT_EQ(static_cast<int64_t>(h.qkv.size()), c.tk * w);
    } else {
      h.q = in().Uniform(static_cast<int64_t>(h.q_pos.size()) * h.qd, -c.q_range, c.q_range);
      h.k = in().Uniform(h.kv_rows * h.kvd, -1.0f, 1.0f);
      h.v = in().Uniform(h.kv_rows * h.kvd, -1.0f, 1.0f);
      for (int64_t j = 0; j < h.kv_rows; ++j) {
        if (!nan_row(j)) continue;
        std::fill_n(h.k.begin() + j * h.kvd, h.kvd, kNaN);
        std::fill_n(h.v.begin() + j * h.kvd, h.kvd, kNaN);
      }
    }
    return h;
  }

  static AttentionShape Shape(const AttnCase& c) {
    return {c.heads, c.kv_heads, c.head_dim,
            c.scale > 0 ? c.scale : 1.0f / std::sqrt(static_cast<float>(c.head_dim)), c.causal};
  }

  // Uploads q, k, v of `h` to `b` (as views where the case says so).
  void MakeQkv(Backend& b, const AttnCase& c, const Host& h, Tensor* q, Tensor* k, Tensor* v) {
    if (c.fused) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor qkv, UploadNew(b, c.tk, h.qd + 2 * h.kvd, h.qkv));
      *q = qkv.ColSlice(0, h.qd);
      *k = qkv.ColSlice(h.qd, h.qd + h.kvd);
      *v = qkv.ColSlice(h.qd + h.kvd, h.qd + 2 * h.kvd);
      return;
    }
    VLA_ASSERT_OK_AND_ASSIGN(*q, UploadNew(b, static_cast<int64_t>(h.q_pos.size()), h.qd, h.q));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor kc, UploadNew(b, h.kv_rows, h.kvd, h.k));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor vc, UploadNew(b, h.kv_rows, h.kvd, h.v));
    *k = kc.RowSlice(0, c.tk);
    *v = vc.RowSlice(0, c.tk);
  }

  void CheckAttention(const AttnCase& c) {
    const Host h = MakeHost(c);
    const int64_t tq = static_cast<int64_t>(h.q_pos.size());
    const int64_t out_cols = c.out_cols ? c.out_cols : h.qd;
    const std::string what = Describe("Attention", c, h.q_pos.size());
    SCOPED_TRACE(what);
    auto run = [&](Backend& b, std::vector<float>* out) {
      Tensor q, k, v;
      ASSERT_NO_FATAL_FAILURE(MakeQkv(b, c, h, &q, &k, &v));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(b, c.out_row + tq, out_cols));
      b.Attention(q, h.q_pos, k, v, h.visible, Shape(c),
                  o.RowSlice(c.out_row, c.out_row + tq).ColSlice(c.out_col, c.out_col + h.qd));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, o));
    };
    ExpectCudaMatchesCpu(run, out_cols, kTolAttention, what + ", default kernel");
    std::vector<float> want;
    ASSERT_NO_FATAL_FAILURE(run(cpu(), &want));
    const std::pair<CudaAttentionKernel, const char*> kernels[] = {
        {CudaAttentionKernel::kTensorCore, "tensor-core kernel"},
        {CudaAttentionKernel::kTiled, "tiled kernel"},
        {CudaAttentionKernel::kPerRow, "per-row kernel"}};
    for (const auto& [kernel, name] : kernels) {
      VLA_ASSERT_OK_AND_ASSIGN(std::unique_ptr<Backend> b,
                               MakeCudaBackend(0, CudaBackendOptions{.attention_kernel = kernel}));
      std::vector<float> got;
      ASSERT_NO_FATAL_FAILURE(run(*b, &got));
      EXPECT_TRUE(RelClose(got, want, out_cols, kTolAttention, what + ", " + name));
    }
  }

  void CheckProbs(const AttnCase& c) {
    const Host h = MakeHost(c);
    const int64_t tq = static_cast<int64_t>(h.q_pos.size());
    const std::string what = Describe("AttentionProbs", c, h.q_pos.size());
    SCOPED_TRACE(what);
    std::vector<float> got, want;
    auto run = [&](Backend& b, std::vector<float>* out) {
      Tensor q, k, v;
      ASSERT_NO_FATAL_FAILURE(MakeQkv(b, c, h, &q, &k, &v));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor p, Poisoned(b, tq * c.heads, c.tk));
      b.AttentionProbs(q, h.q_pos, k, h.visible, Shape(c), p);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, p));
    };
    ASSERT_NO_FATAL_FAILURE(run(cuda(), &got));
    ASSERT_NO_FATAL_FAILURE(run(cpu(), &want));
    EXPECT_TRUE(RelClose(got, want, c.tk, kTolAttention, what));
    // Every row is a distribution over its visible keys (all 0 when none is); hidden keys are
    // exactly 0.
    for (int64_t r = 0; r < tq * c.heads && !got.empty(); ++r) {
      double sum = 0;
      bool any_visible = false;
      for (int64_t j = 0; j < c.tk; ++j) {
        const float p = got[r * c.tk + j];
        const bool hidden =
            (c.causal && j > h.q_pos[r / c.heads]) || (!h.visible.empty() && !h.visible[j]);
        if (hidden) {
          ASSERT_EQ(p, 0.0f) << "hidden key " << j << " of row " << r;
        }
        any_visible |= !hidden;
        sum += p;
      }
      ASSERT_NEAR(sum, any_visible ? 1.0 : 0.0, kTolAttention) << "probabilities of row " << r;
    }
  }
  // AttentionBatch over `batch` images stacked by rows (q, k, v ColSlices of one fused
  // [batch * tk, (H + 2 Hkv) hd] buffer, as a ViT tower calls it), CUDA (one tensor-core launch)
  // against the CPU's Attention per item; key_visible, when the case masks, is shared.
  void CheckBatch(const AttnCase& c, int64_t batch) {
    ASSERT_TRUE(c.fused);
    std::vector<Host> items;
    for (int64_t b = 0; b < batch; ++b) items.push_back(MakeHost(c));
    std::vector<float> qkv;
    for (const Host& h : items) qkv.insert(qkv.end(), h.qkv.begin(), h.qkv.end());
    const Host& h = items[0];
    const int64_t w = h.qd + 2 * h.kvd;
    const std::string what =
        absl::StrCat(Describe("AttentionBatch", c, h.q_pos.size()), " batch ", batch);
    SCOPED_TRACE(what);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, batch * c.tk, w, qkv));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(b, batch * c.tk, h.qd));
      b.AttentionBatch(t.ColSlice(0, h.qd), h.q_pos, t.ColSlice(h.qd, h.qd + h.kvd),
                       t.ColSlice(h.qd + h.kvd, w), h.visible, Shape(c), batch, o);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, o));
    };
    ExpectCudaMatchesCpu(run, h.qd, kTolAttention, what);
    // The same batch as `batch` single Attention calls on the CPU: the batch's default.
    std::vector<float> batched, single;
    ASSERT_NO_FATAL_FAILURE(run(cpu(), &batched));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(cpu(), batch * c.tk, w, qkv));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(cpu(), batch * c.tk, h.qd));
    for (int64_t b = 0; b < batch; ++b) {
      const Tensor item = t.RowSlice(b * c.tk, (b + 1) * c.tk);
      cpu().Attention(item.ColSlice(0, h.qd), h.q_pos, item.ColSlice(h.qd, h.qd + h.kvd),
                      item.ColSlice(h.qd + h.kvd, w), h.visible, Shape(c),
                      o.RowSlice(b * c.tk, (b + 1) * c.tk));
    }
    VLA_ASSERT_OK_AND_ASSIGN(single, Fetch(cpu(), o));
    EXPECT_EQ(batched, single) << what << ": the CPU batch differs from its items one by one";
  }
};

// Case tables: one case per statement, wrapped by hand (clang-format would put every field on
// its own line).
// clang-format off
TEST_F(AttentionTest, VitSelfAttentionOnFusedQkv) {
  // DINO (cls + 4 registers + 256 patches, head_dim 16) and SigLIP (256, head_dim 24) towers of
  // the tiny model, a real-size head, and image 1 of a batch of 2 (a row block of the output).
  CheckAttention({.tk = 261, .heads = 4, .kv_heads = 4, .head_dim = 16, .fused = true});
  CheckAttention({.tk = 256, .heads = 4, .kv_heads = 4, .head_dim = 24, .fused = true,
                  .out_row = 256});
  CheckAttention({.tk = 257, .heads = 3, .kv_heads = 3, .head_dim = 64, .fused = true});
  // SigLIP's real head_dim (72: the tiled kernel's 16-query tiles with 36 dim pairs) and the
  // largest supported one (256: the tiled kernel's shared memory past 48 KB).
  CheckAttention({.tk = 256, .heads = 2, .kv_heads = 2, .head_dim = 72, .fused = true});
  CheckAttention({.tk = 41, .heads = 1, .kv_heads = 1, .head_dim = 256, .causal = true,
                  .fused = true});
}

TEST_F(AttentionTest, CausalPrefillOverThePrompt) {
  CheckAttention({.tk = 283, .heads = 4, .kv_heads = 4, .head_dim = 32, .causal = true,
                  .fused = true});
  CheckAttention({.tk = 301, .heads = 8, .kv_heads = 2, .head_dim = 128, .causal = true,
                  .fused = true});
  CheckAttention({.tk = 1, .heads = 2, .kv_heads = 1, .head_dim = 64, .causal = true,
                  .fused = true});
}

TEST_F(AttentionTest, QuerySubsetAtAbsolutePositions) {
  // The rows a reuse plan still computes, over the whole prompt's K/V in the cache.
  CheckAttention({.tk = 300, .q_pos = {5, 17, 290}, .heads = 8, .kv_heads = 2, .head_dim = 128,
                  .causal = true, .cache_rows = 307});
  CheckAttention({.tk = 300, .q_pos = {0, 299, 150, 151}, .heads = 4, .kv_heads = 4,
                  .head_dim = 64, .causal = true, .masked = 0.3, .cache_rows = 307});
  CheckAttention({.tk = 283, .q_pos = in().Ints(45, 0, 282), .heads = 4, .kv_heads = 4,
                  .head_dim = 32, .causal = true, .masked = 0.5});
}

TEST_F(AttentionTest, SingleQueryDecode) {
  CheckAttention({.tk = 299, .q_pos = {298}, .heads = 4, .kv_heads = 4, .head_dim = 64,
                  .causal = true, .cache_rows = 300});
  CheckAttention({.tk = 300, .q_pos = {299}, .heads = 32, .kv_heads = 8, .head_dim = 128,
                  .causal = true, .masked = 0.4, .cache_rows = 307});
  CheckAttention({.tk = 2, .q_pos = {1}, .heads = 1, .kv_heads = 1, .head_dim = 128,
                  .causal = true});
}

TEST_F(AttentionTest, GroupedQueryHeads) {
  for (int kv : {1, 2, 3, 6}) {
    CheckAttention({.tk = 77, .q_pos = in().Ints(9, 0, 76), .heads = 6, .kv_heads = kv,
                    .head_dim = 64, .causal = true});
    CheckAttention({.tk = 77, .q_pos = in().Ints(9, 0, 76), .heads = 6, .kv_heads = kv,
                    .head_dim = 64, .masked = 0.2});
  }
}

TEST_F(AttentionTest, MaskedKeysAreNeverRead) {
  // Masked rows hold NaN in K and V (and the cache past Tk too): an op that multiplies a zero
  // probability by a NaN value, or reads past Tk, returns NaN.
  CheckAttention({.tk = 283, .q_pos = {282}, .heads = 4, .kv_heads = 4, .head_dim = 32,
                  .causal = true, .masked = 0.45, .cache_rows = 290, .nan_in_masked = true});
  CheckAttention({.tk = 300, .q_pos = {5, 17, 290}, .heads = 8, .kv_heads = 2, .head_dim = 128,
                  .causal = true, .masked = 0.3, .cache_rows = 310, .nan_in_masked = true});
  CheckAttention({.tk = 261, .heads = 4, .kv_heads = 4, .head_dim = 16, .causal = true,
                  .masked = 0.5, .fused = true, .nan_in_masked = true});
}

TEST_F(AttentionTest, PeakySoftmaxCustomScaleAndStridedOutput) {
  // Scores of std ~4 (max-subtraction matters), a scale other than 1/sqrt(hd), and out as the
  // middle column block of a wider buffer.
  CheckAttention({.tk = 190, .q_pos = in().Ints(7, 0, 189), .heads = 4, .kv_heads = 2,
                  .head_dim = 64, .causal = true, .q_range = 12.0f});
  CheckAttention({.tk = 190, .q_pos = in().Ints(7, 0, 189), .heads = 4, .kv_heads = 2,
                  .head_dim = 64, .q_range = 1.0f, .scale = 0.5f});
  CheckAttention({.tk = 50, .q_pos = in().Ints(5, 0, 49), .heads = 3, .kv_heads = 3,
                  .head_dim = 64, .causal = true, .out_row = 2, .out_col = 64, .out_cols = 320});
}

TEST_F(AttentionTest, NoVisibleKeyGivesZeros) {
  // Not reachable from the model (BOS is never hidden), but both backends define it: a query
  // row that sees no key gets 0 output and 0 probabilities.
  CheckAttention({.tk = 40, .q_pos = {3, 39}, .heads = 2, .kv_heads = 1, .head_dim = 64,
                  .masked = 1.0});
  CheckProbs({.tk = 40, .q_pos = {3, 39}, .heads = 2, .kv_heads = 1, .head_dim = 64,
              .causal = true, .masked = 1.0});
}

TEST_F(AttentionTest, ZeroQueryRows) {
  CheckAttention({.tk = 64, .q_pos = {}, .heads = 4, .kv_heads = 4, .head_dim = 64,
                  .causal = true});
  CheckProbs({.tk = 64, .q_pos = {}, .heads = 4, .kv_heads = 4, .head_dim = 64, .causal = true});
}

TEST_F(AttentionTest, ProbsOfTextRows) {
  // The capture of the tiny model: the text rows (after BOS and 256 image tokens) over the
  // prompt, with dropped visual tokens masked.
  std::vector<int32_t> text(26);
  std::iota(text.begin(), text.end(), 257);
  CheckProbs({.tk = 283, .q_pos = text, .heads = 4, .kv_heads = 4, .head_dim = 32,
              .causal = true});
  CheckProbs({.tk = 283, .q_pos = text, .heads = 4, .kv_heads = 4, .head_dim = 32,
              .causal = true, .masked = 0.4, .nan_in_masked = true});
}

TEST_F(AttentionTest, ProbsOfAQuerySubset) {
  CheckProbs({.tk = 300, .q_pos = {5, 17, 290}, .heads = 8, .kv_heads = 2, .head_dim = 128,
              .causal = true, .masked = 0.3, .cache_rows = 310, .nan_in_masked = true});
  CheckProbs({.tk = 301, .q_pos = {300}, .heads = 32, .kv_heads = 8, .head_dim = 128,
              .causal = true, .q_range = 12.0f});
  CheckProbs({.tk = 97, .q_pos = {3}, .heads = 2, .kv_heads = 1, .head_dim = 64, .masked = 0.5});
}

TEST_F(AttentionTest, BatchOfImagesInOneLaunch) {
  // The towers' images as one AttentionBatch: DINO (261 tokens, hd 64), SigLIP (256, hd 72), and
  // a causal, masked batch (the contract allows it; the towers use neither).
  CheckBatch({.tk = 261, .heads = 4, .kv_heads = 4, .head_dim = 64, .fused = true}, 3);
  CheckBatch({.tk = 256, .heads = 2, .kv_heads = 2, .head_dim = 72, .fused = true}, 5);
  CheckBatch({.tk = 77, .heads = 4, .kv_heads = 2, .head_dim = 32, .causal = true,
              .masked = 0.3, .fused = true}, 2);
  CheckBatch({.tk = 40, .heads = 2, .kv_heads = 2, .head_dim = 16, .fused = true}, 1);
}

// clang-format on

}  // namespace
}  // namespace vla::ops_test
