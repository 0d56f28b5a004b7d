// Memory and data-movement ops, CUDA vs CPU: Alloc/Upload/Download, UploadWeight, RandomWeight,
// EmbedRows, GatherRows, ScatterRows, Copy, Patchify. Moving bf16-representable values is exact,
// so these compare with tolerance 0 (kTolExact); conversions from f32/f16 sources compare up to
// one bf16 rounding (WithinBf16Rounding).
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/core/counter_rng.h"
#include "engine/core/dtype.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

using MemoryOpsTest = OpTest;

TEST_F(MemoryOpsTest, UploadDownloadRoundTripRoundsToBf16) {
  // Unrounded f32 values, including awkward magnitudes: Download(Upload(x)) is x rounded to the
  // activation dtype (bf16 on CUDA: within 2^-8 relative; f32 on CPU: exact).
  for (const auto& [rows, cols] :
       std::vector<std::pair<int64_t, int64_t>>{{1, 1}, {1, 4099}, {37, 129}, {300, 7}}) {
    SCOPED_TRACE(absl::StrCat(rows, "x", cols));
    std::uniform_real_distribution<float> d(-3.0f, 3.0f);
    std::vector<float> host(rows * cols);
    for (float& x : host) x = d(in().engine());
    host[0] = 1e30f;
    if (host.size() > 3) {
      host[1] = -1e-30f;
      host[2] = 0.0f;
      host[3] = 65504.0f;
    }
    VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(cuda(), rows, cols, host));
    EXPECT_EQ(t.rows(), rows);
    EXPECT_EQ(t.cols(), cols);
    EXPECT_EQ(t.device(), Device::kCuda);
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> back, Fetch(cuda(), t));
    EXPECT_TRUE(WithinBf16Rounding(back, host, "Download(Upload(x))"));
    // bf16-representable values survive exactly.
    const std::vector<float> exact = in().Uniform(rows * cols, -100.0f, 100.0f);
    VLA_ASSERT_OK(cuda().Upload(exact, t));
    VLA_ASSERT_OK_AND_ASSIGN(back, Fetch(cuda(), t));
    EXPECT_TRUE(RelClose(back, exact, cols, kTolExact, "round trip of bf16 values (exact)"));
  }
}

TEST_F(MemoryOpsTest, ZeroRowTensorsAndSizeMismatch) {
  VLA_ASSERT_OK_AND_ASSIGN(Tensor t, cuda().Alloc(0, 64));
  EXPECT_EQ(t.rows(), 0);
  EXPECT_EQ(t.numel(), 0);
  VLA_ASSERT_OK(cuda().Upload(std::span<const float>(), t));
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> back, Fetch(cuda(), t));
  EXPECT_TRUE(back.empty());
  // A host span of the wrong size is an error (CPU: INVALID_ARGUMENT), not a partial copy.
  VLA_ASSERT_OK_AND_ASSIGN(Tensor u, cuda().Alloc(3, 5));
  const std::vector<float> short_host(14, 1.0f);
  EXPECT_FALSE(cuda().Upload(short_host, u).ok());
  std::vector<float> short_out(14);
  EXPECT_FALSE(cuda().Download(u, short_out).ok());
  EXPECT_FALSE(cuda().Alloc(-1, 4).ok());
}

// Not spelled out by backend.h ("Host f32 <-> activation tensor"), but the CPU reference accepts
// strided views in Upload/Download, and so must CUDA for code written against the CPU.
TEST_F(MemoryOpsTest, UploadDownloadOfAColumnSlice) {
  const int64_t rows = 19, cols = 45;
  const std::vector<float> base = in().Uniform(rows * cols, -2.0f, 2.0f);
  const std::vector<float> block = in().Uniform(rows * 10, -2.0f, 2.0f);
  auto run = [&](Backend& b, std::vector<float>* out) {
    VLA_ASSERT_OK_AND_ASSIGN(Tensor t, UploadNew(b, rows, cols, base));
    const Tensor view = t.ColSlice(17, 27);
    VLA_ASSERT_OK(b.Upload(block, view));
    std::vector<float> v(view.numel());
    VLA_ASSERT_OK(b.Synchronize());
    VLA_ASSERT_OK(b.Download(view, v));
    EXPECT_TRUE(RelClose(v, block, 10, kTolExact, "Download(ColSlice) after Upload(ColSlice)"));
    VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, t));
  };
  ExpectCudaMatchesCpu(run, cols, kTolExact, "Upload into ColSlice(17, 27) of [19, 45] (exact)");
}

checkpoint::TensorView View(DType dtype, const std::vector<uint8_t>& bytes, int64_t rows,
                            int64_t cols) {
  checkpoint::TensorView v;
  v.name = "test.weight";
  v.dtype = dtype;
  v.shape = {rows, cols};
  v.data = bytes.data();
  v.nbytes = bytes.size();
  return v;
}

TEST_F(MemoryOpsTest, UploadWeightFromF32Bf16F16) {
  const int64_t rows = 33, cols = 77;
  std::uniform_real_distribution<float> d(-4.0f, 4.0f);
  std::vector<float> values(rows * cols);
  for (float& x : values) x = d(in().engine());  // not bf16-representable
  std::vector<uint8_t> f32(values.size() * 4), bf16(values.size() * 2), f16(values.size() * 2);
  std::memcpy(f32.data(), values.data(), f32.size());
  std::vector<float> bf16_values(values.size()), f16_values(values.size());
  for (size_t i = 0; i < values.size(); ++i) {
    const uint16_t b = F32ToBf16(values[i]), h = F32ToF16(values[i]);
    std::memcpy(&bf16[2 * i], &b, 2);
    std::memcpy(&f16[2 * i], &h, 2);
    bf16_values[i] = Bf16ToF32(b);
    f16_values[i] = F16ToF32(h);
  }
  struct Source {
    const char* name;
    DType dtype;
    const std::vector<uint8_t>* bytes;
  };
  for (const Source& s : {Source{"F32", DType::kF32, &f32}, Source{"BF16", DType::kBF16, &bf16},
                          Source{"F16", DType::kF16, &f16}}) {
    SCOPED_TRACE(s.name);
    const checkpoint::TensorView v = View(s.dtype, *s.bytes, rows, cols);
    VLA_ASSERT_OK_AND_ASSIGN(Tensor wc, cuda().UploadWeight(v, rows, cols));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor wr, cpu().UploadWeight(v, rows, cols));
    EXPECT_EQ(wc.rows(), rows);
    EXPECT_EQ(wc.cols(), cols);
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> got, FetchWeight(cuda(), wc));
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> want, FetchWeight(cpu(), wr));
    EXPECT_TRUE(WithinBf16Rounding(got, want, absl::StrCat("UploadWeight from ", s.name)));
    if (s.dtype == DType::kBF16) {
      EXPECT_TRUE(RelClose(got, bf16_values, cols, kTolExact, "UploadWeight from BF16 (exact)"));
    }
    if (s.dtype == DType::kF16) {
      EXPECT_TRUE(WithinBf16Rounding(got, f16_values, "UploadWeight from F16 vs F16 values"));
    }
  }
  // The view's element count must match rows x cols; integer sources are not weights.
  const checkpoint::TensorView v = View(DType::kF32, f32, rows, cols);
  EXPECT_FALSE(cuda().UploadWeight(v, rows, cols + 1).ok());
  const checkpoint::TensorView ints = View(DType::kI32, f32, rows, cols);
  EXPECT_FALSE(cuda().UploadWeight(ints, rows, cols).ok());
}

TEST_F(MemoryOpsTest, RandomWeightMatchesCpuUpToBf16) {
  struct Case {
    int64_t rows, cols;
    float center, half_width;
    uint64_t seed;
  };
  for (const Case& c :
       {Case{1, 1, 0.0f, 1.0f, 0}, Case{37, 1001, 0.0f, 0.02f, 12345},
        Case{128, 64, 1.0f, 0.05f, 0xdeadbeefcafeull}, Case{3, 4096, 0.1f, 0.02f, seed()}}) {
    SCOPED_TRACE(absl::StrCat(c.rows, "x", c.cols, " seed ", c.seed));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor wc,
                             cuda().RandomWeight(c.rows, c.cols, c.center, c.half_width, c.seed));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor wr,
                             cpu().RandomWeight(c.rows, c.cols, c.center, c.half_width, c.seed));
    EXPECT_EQ(wc.rows(), c.rows);
    EXPECT_EQ(wc.cols(), c.cols);
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> got, FetchWeight(cuda(), wc));
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> want, FetchWeight(cpu(), wr));
    EXPECT_TRUE(WithinBf16Rounding(got, want, "RandomWeight (same seed, element by element)"));
    // The reference itself is CounterUniform of the flat index.
    for (size_t i = 0; i < want.size(); i += 97) {
      ASSERT_EQ(want[i], CounterUniform(c.seed, i, c.center, c.half_width)) << i;
    }
    // Another seed gives other values.
    VLA_ASSERT_OK_AND_ASSIGN(
        Tensor other, cuda().RandomWeight(c.rows, c.cols, c.center, c.half_width, c.seed + 1));
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> got2, FetchWeight(cuda(), other));
    EXPECT_NE(got, got2);
  }
}

TEST_F(MemoryOpsTest, EmbedRowsFromAWeightTable) {
  const int64_t vocab = 1088, d = 131;
  const std::vector<float> table = in().Uniform(vocab * d, -1.0f, 1.0f);
  for (int64_t n : {0, 1, 7, 300}) {
    SCOPED_TRACE(absl::StrCat(n, " ids"));
    std::vector<int32_t> ids = in().Ints(n, 0, vocab - 1);
    if (n > 2) {  // both ends of the table and a repeated id
      ids[0] = 0;
      ids[1] = static_cast<int32_t>(vocab - 1);
      ids[2] = ids[n - 1];
    }
    // Into rows [2, 2 + n) of a larger poisoned tensor, as the prefill fills [BOS | image | text].
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor w, WeightF32(b, vocab, d, table));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor x, Poisoned(b, n + 5, d));
      b.EmbedRows(w, ids, x.RowSlice(2, 2 + n));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, x));
    };
    ExpectCudaMatchesCpu(run, d, kTolExact, "EmbedRows [1088, 131] into a RowSlice (exact)");
  }
}

TEST_F(MemoryOpsTest, GatherRowsWithRepeatsAndStridedSource) {
  const int64_t rows = 301, cols = 75;
  const std::vector<float> src = in().Uniform(rows * (cols + 20), -5.0f, 5.0f);
  for (int64_t n : {0, 1, 13, 290}) {
    SCOPED_TRACE(absl::StrCat(n, " rows"));
    std::vector<int32_t> idx = in().Ints(n, 0, rows - 1);
    if (n > 1) idx[n - 1] = idx[0];
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor s, UploadNew(b, rows, cols + 20, src));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor o, Poisoned(b, n, cols));
      b.GatherRows(s.ColSlice(20, 20 + cols), idx, o);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, o));
    };
    ExpectCudaMatchesCpu(run, cols, kTolExact, "GatherRows from a ColSlice (exact)");
  }
}

TEST_F(MemoryOpsTest, ScatterRowsIntoACacheView) {
  // Like the prefill writing fresh K rows at their positions into a KV cache RowSlice: rows not
  // named keep their values, rows past the view stay poisoned.
  const int64_t capacity = 300, n = 283, cols = 96;
  const std::vector<float> cache = in().Uniform(n * cols, -1.0f, 1.0f);
  for (int64_t m : {0, 1, 17, 283}) {
    SCOPED_TRACE(absl::StrCat(m, " rows"));
    const std::vector<float> src = in().Uniform(m * cols, -1.0f, 1.0f);
    const std::vector<int32_t> idx = in().Distinct(m, static_cast<int32_t>(n));
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor c, Poisoned(b, capacity, cols));
      VLA_ASSERT_OK(b.Upload(cache, c.RowSlice(0, n)));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor s, UploadNew(b, m, cols, src));
      b.ScatterRows(s, idx, c.RowSlice(0, n));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, c));
    };
    ExpectCudaMatchesCpu(run, cols, kTolExact, "ScatterRows into RowSlice(0, 283) (exact)");
  }
  // Into a column block (strided destination).
  const std::vector<float> src = in().Uniform(5 * 16, -1.0f, 1.0f);
  const std::vector<int32_t> idx = {4, 0, 9, 2, 7};
  auto run = [&](Backend& b, std::vector<float>* out) {
    VLA_ASSERT_OK_AND_ASSIGN(Tensor c, Poisoned(b, 10, 50));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor s, UploadNew(b, 5, 16, src));
    b.ScatterRows(s, idx, c.ColSlice(30, 46));
    VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, c));
  };
  ExpectCudaMatchesCpu(run, 50, kTolExact, "ScatterRows into ColSlice(30, 46) (exact)");
}

TEST_F(MemoryOpsTest, CopyStridedOnBothSides) {
  struct Case {
    int64_t rows, cols, src_cols, src_off, dst_cols, dst_off;
  };
  for (const Case& c :
       {Case{1, 1, 1, 0, 1, 0}, Case{256, 64, 64, 0, 160, 0}, Case{256, 96, 96, 0, 160, 64},
        Case{37, 45, 135, 45, 91, 3}, Case{0, 8, 8, 0, 8, 0}, Case{301, 128, 384, 256, 128, 0}}) {
    SCOPED_TRACE(absl::StrCat(c.rows, "x", c.cols, " from cols ", c.src_off, " of ", c.src_cols,
                              " to cols ", c.dst_off, " of ", c.dst_cols));
    const std::vector<float> src = in().Uniform(c.rows * c.src_cols, -3.0f, 3.0f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor s, UploadNew(b, c.rows, c.src_cols, src));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor d, Poisoned(b, c.rows, c.dst_cols));
      b.Copy(s.ColSlice(c.src_off, c.src_off + c.cols), d.ColSlice(c.dst_off, c.dst_off + c.cols));
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, d));
    };
    ExpectCudaMatchesCpu(run, c.dst_cols, kTolExact, "Copy ColSlice -> ColSlice (exact)");
  }
}

TEST_F(MemoryOpsTest, CopyAWeightIntoActivationRows) {
  // The ViT copies its class and register tokens (weights) into rows of the activations.
  const int64_t d = 64;
  const std::vector<float> reg = in().Uniform(4 * d, -1.0f, 1.0f);
  auto run = [&](Backend& b, std::vector<float>* out) {
    VLA_ASSERT_OK_AND_ASSIGN(Tensor w, WeightF32(b, 4, d, reg));
    VLA_ASSERT_OK_AND_ASSIGN(Tensor x, Poisoned(b, 2 * 261, d));
    b.Copy(w, x.RowSlice(1, 5));
    b.Copy(w.RowSlice(0, 1), x.RowSlice(261, 262));
    VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, x));
  };
  ExpectCudaMatchesCpu(run, d, kTolExact, "Copy weight -> activation RowSlice (exact)");
}

TEST_F(MemoryOpsTest, Patchify) {
  struct Case {
    int height, width, patch;
  };
  for (const Case& c : {Case{224, 224, 14}, Case{42, 28, 14}, Case{21, 35, 7}, Case{14, 14, 14}}) {
    SCOPED_TRACE(absl::StrCat(c.height, "x", c.width, " patch ", c.patch));
    const int64_t np = static_cast<int64_t>(c.height / c.patch) * (c.width / c.patch);
    const int64_t pd = 3LL * c.patch * c.patch;
    const std::vector<float> image = in().Uniform(3LL * c.height * c.width, -2.0f, 2.0f);
    auto run = [&](Backend& b, std::vector<float>* out) {
      VLA_ASSERT_OK_AND_ASSIGN(Tensor im, UploadNew(b, 3LL * c.height, c.width, image));
      VLA_ASSERT_OK_AND_ASSIGN(Tensor p, Poisoned(b, np, pd));
      b.Patchify(im, c.height, c.width, c.patch, p);
      VLA_ASSERT_OK_AND_ASSIGN(*out, Fetch(b, p));
    };
    ExpectCudaMatchesCpu(run, pd, kTolExact, "Patchify (exact)");
  }
}

}  // namespace
}  // namespace vla::ops_test
