#include "tests/engine/ops/op_test_util.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <numeric>

#include "absl/strings/str_cat.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/core/dtype.h"

namespace vla::ops_test {

Backend* SharedCudaBackend(std::string* skip_reason, std::string* error) {
  struct Shared {
    std::unique_ptr<Backend> backend;
    std::string skip_reason, error;
  };
  static Shared* shared = [] {
    auto* s = new Shared;
    const int n = CudaDeviceCount();
    if (n == 0) {
      s->skip_reason =
          "no CUDA device: CudaDeviceCount() == 0 (a build without the CUDA backend, or no "
          "GPU/driver visible); the CUDA-vs-CPU op tests need a GPU";
      return s;
    }
    absl::StatusOr<std::unique_ptr<Backend>> b = MakeCudaBackend(0);
    if (b.ok()) {
      s->backend = std::move(*b);
    } else if (absl::IsUnavailable(b.status())) {
      s->skip_reason = absl::StrCat("no CUDA device: MakeCudaBackend(0): ", b.status().ToString());
    } else {
      s->error = absl::StrCat("MakeCudaBackend(0) with ", n, " device(s): ", b.status().ToString());
    }
    return s;
  }();
  *skip_reason = shared->skip_reason;
  *error = shared->error;
  return shared->backend.get();
}

std::vector<float> Inputs::Uniform(int64_t n, float lo, float hi) {
  std::uniform_real_distribution<float> d(lo, hi);
  std::vector<float> v(static_cast<size_t>(n));
  for (float& x : v) x = RoundToBf16(d(rng_));
  return v;
}

std::vector<int32_t> Inputs::Ints(int64_t n, int32_t lo, int32_t hi) {
  std::uniform_int_distribution<int32_t> d(lo, hi);
  std::vector<int32_t> v(static_cast<size_t>(n));
  for (int32_t& x : v) x = d(rng_);
  return v;
}

std::vector<int32_t> Inputs::Distinct(int64_t n, int32_t range) {
  std::vector<int32_t> all(static_cast<size_t>(range));
  std::iota(all.begin(), all.end(), 0);
  std::shuffle(all.begin(), all.end(), rng_);
  all.resize(static_cast<size_t>(n));
  return all;
}

absl::StatusOr<Tensor> UploadNew(Backend& b, int64_t rows, int64_t cols,
                                 std::span<const float> host) {
  absl::StatusOr<Tensor> t = b.Alloc(rows, cols);
  if (!t.ok()) return t.status();
  if (absl::Status s = b.Upload(host, *t); !s.ok()) return s;
  return t;
}

absl::StatusOr<Tensor> Poisoned(Backend& b, int64_t rows, int64_t cols) {
  const std::vector<float> nan(static_cast<size_t>(rows * cols),
                               std::numeric_limits<float>::quiet_NaN());
  return UploadNew(b, rows, cols, nan);
}

absl::StatusOr<Tensor> WeightF32(Backend& b, int64_t rows, int64_t cols,
                                 std::span<const float> host) {
  checkpoint::TensorView v;
  v.name = "test.weight";
  v.dtype = DType::kF32;
  v.shape = {rows, cols};
  v.data = reinterpret_cast<const uint8_t*>(host.data());
  v.nbytes = host.size() * sizeof(float);
  return b.UploadWeight(v, rows, cols);
}

absl::StatusOr<std::vector<float>> Fetch(Backend& b, const Tensor& t) {
  if (absl::Status s = b.Synchronize(); !s.ok()) return s;
  std::vector<float> host(static_cast<size_t>(t.numel()));
  if (absl::Status s = b.Download(t, host); !s.ok()) return s;
  return host;
}

absl::StatusOr<std::vector<float>> FetchWeight(Backend& b, const Tensor& w) {
  absl::StatusOr<Tensor> out = Poisoned(b, w.rows(), w.cols());
  if (!out.ok()) return out.status();
  std::vector<int32_t> ids(static_cast<size_t>(w.rows()));
  std::iota(ids.begin(), ids.end(), 0);
  b.EmbedRows(w, ids, *out);
  return Fetch(b, *out);
}

namespace {

struct Worst {
  double err = 0;       // RelErr
  double max_diff = 0;  // max |got - want|
  double max_want = 0;  // max |want|
  size_t at = 0;        // index of max_diff (or of the first bad element)
  std::string problem;  // set for a non-finite or unwritten-poison mismatch
};

Worst Measure(std::span<const float> got, std::span<const float> want) {
  Worst w;
  if (got.size() != want.size()) {
    w.err = std::numeric_limits<double>::infinity();
    w.problem = absl::StrCat("sizes differ: ", got.size(), " vs ", want.size());
    return w;
  }
  for (size_t i = 0; i < got.size(); ++i) {
    if (std::isnan(want[i])) {
      if (!std::isnan(got[i]) && w.problem.empty()) {
        w.problem = "written outside the op's output (the reference left the NaN poison there)";
        w.at = i;
      }
      continue;
    }
    if (!std::isfinite(got[i]) && std::isfinite(want[i])) {
      if (w.problem.empty()) {
        w.problem = "not finite (an element the op did not write keeps the NaN poison)";
        w.at = i;
      }
      continue;
    }
    if (!std::isfinite(want[i])) {  // +-inf in the reference (ArgmaxRows inputs only)
      if (got[i] != want[i] && w.problem.empty()) {
        w.problem = "infinity differs";
        w.at = i;
      }
      continue;
    }
    const double d = std::fabs(static_cast<double>(got[i]) - want[i]);
    if (d > w.max_diff) {
      w.max_diff = d;
      if (w.problem.empty()) w.at = i;
    }
    w.max_want = std::max(w.max_want, std::fabs(static_cast<double>(want[i])));
  }
  if (!w.problem.empty()) {
    w.err = std::numeric_limits<double>::infinity();
  } else {
    w.err = w.max_want > 0 ? w.max_diff / w.max_want : w.max_diff;
  }
  return w;
}

std::string Where(size_t i, int64_t cols) {
  if (cols <= 0) return absl::StrCat("[", i, "]");
  return absl::StrCat("[", i / cols, ", ", i % cols, "]");
}

}  // namespace

double RelErr(std::span<const float> got, std::span<const float> want) {
  return Measure(got, want).err;
}

::testing::AssertionResult RelClose(std::span<const float> got, std::span<const float> want,
                                    int64_t cols, double tol, std::string_view what) {
  const Worst w = Measure(got, want);
  if (w.err <= tol) return ::testing::AssertionSuccess();
  auto failure = ::testing::AssertionFailure();
  failure << what << ": ";
  if (!w.problem.empty()) {
    failure << "element " << Where(w.at, cols) << " " << w.problem << ": cuda "
            << (w.at < got.size() ? got[w.at] : 0.0f) << ", cpu "
            << (w.at < want.size() ? want[w.at] : 0.0f);
    return failure;
  }
  failure << "relative error max|cuda - cpu| / max|cpu| = " << w.err << " > tolerance " << tol
          << " (max diff " << w.max_diff << " at " << Where(w.at, cols) << ": cuda " << got[w.at]
          << ", cpu " << want[w.at] << "; max|cpu| " << w.max_want << ")";
  return failure;
}

::testing::AssertionResult WithinBf16Rounding(std::span<const float> got,
                                              std::span<const float> want, std::string_view what) {
  if (got.size() != want.size()) {
    return ::testing::AssertionFailure()
           << what << ": sizes differ: " << got.size() << " vs " << want.size();
  }
  // Round to nearest moves a value by at most half a bf16 spacing, <= 2^-8 of its magnitude;
  // the slack covers an f32 input one ulp off a rounding tie (e.g. a device FMA).
  constexpr double kBound = 1.0 / 256 * (1 + 1e-5);
  for (size_t i = 0; i < got.size(); ++i) {
    const double d = std::fabs(static_cast<double>(got[i]) - want[i]);
    if (!(d <= kBound * std::fabs(want[i]))) {
      return ::testing::AssertionFailure()
             << what << ": element " << i << " is " << got[i] << ", want " << want[i]
             << " up to bf16 rounding (|diff| <= 2^-8 |want|)";
    }
  }
  return ::testing::AssertionSuccess();
}

void OpTest::SetUp() {
  std::string skip, error;
  cuda_ = SharedCudaBackend(&skip, &error);
  if (!skip.empty()) GTEST_SKIP() << skip;
  ASSERT_TRUE(error.empty()) << error;
  ASSERT_NE(cuda_, nullptr);
  ASSERT_EQ(cuda_->device(), Device::kCuda) << cuda_->name();
  cpu_ = MakeCpuBackend();

  const ::testing::TestInfo* info = ::testing::UnitTest::GetInstance()->current_test_info();
  const std::string name = absl::StrCat(info->test_suite_name(), ".", info->name());
  seed_ = 1469598103934665603ull;  // FNV-1a of the test name: fresh inputs per test, repeatable
  for (unsigned char c : name) seed_ = (seed_ ^ c) * 1099511628211ull;
  if (const char* env = std::getenv("VLA_OPS_SEED")) seed_ ^= std::strtoull(env, nullptr, 10);
  inputs_ = std::make_unique<Inputs>(seed_);
  trace_ = std::make_unique<::testing::ScopedTrace>(__FILE__, __LINE__,
                                                    absl::StrCat("input seed ", seed_));
}

}  // namespace vla::ops_test
