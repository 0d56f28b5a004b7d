// Shared pieces of the op tests (design.md §7, §8; llama.cpp test-backend-ops): the CPU reference
// and the CUDA backend under test, seeded inputs, NaN-poisoned outputs and the error metric.
//
// Every test runs an op on both backends from the same host inputs and compares the CUDA result
// with the CPU one. Inputs are drawn already rounded to bf16, so the CUDA backend (bf16 weights
// and activations, rounded on upload) and the CPU reference (f32) see identical values: what is
// left is the CUDA op's own arithmetic and the rounding of its output. Outputs start as NaN
// (uploaded), so an element the op does not write fails the comparison, and an element it writes
// outside its output view (still NaN in the reference) fails too.
//
// Without a CUDA device (CudaDeviceCount() == 0, or MakeCudaBackend answers UNAVAILABLE) every
// test skips with a message starting "no CUDA device:".
#pragma once

#include <cstdint>
#include <memory>
#include <random>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/backend.h"
#include "gtest/gtest.h"

namespace vla::ops_test {

// Tolerances on RelErr = max|got - want| / max|want| over the compared tensor.
//
// Data movement (Copy, GatherRows, ScatterRows, EmbedRows, Patchify) of bf16-representable values
// is exact on any backend.
inline constexpr double kTolExact = 0.0;
// Elementwise and row-wise ops (norms, Gelu, SiluMul, Add, MulColumns, Rope): the CUDA result is
// rounded to bf16 once when stored, a relative error of at most 2^-8 = 3.9e-3 of the element;
// 8e-3 allows one more rounding of an intermediate (a normalised value before its affine weight,
// silu(gate) before the product) and nothing more (a wrong formula is off by far more).
inline constexpr double kTolElementwise = 8e-3;
// MatMul: f32 accumulation on both sides (the order differs: ~1e-6 here), a bf16 output (3.9e-3)
// and possibly a rounded product before the bias is added (another 3.9e-3): 1e-2.
inline constexpr double kTolMatMul = 1e-2;
// Attention and AttentionProbs: scores and softmax in f32, but flash-style kernels round the
// probabilities to bf16 before P·V (3.9e-3 on each weight, averaging out over keys) and the
// output is bf16 (3.9e-3): 1e-2.
inline constexpr double kTolAttention = 1e-2;

// Status helpers for test bodies (and void lambdas inside them).
#define VLA_ASSERT_OK(expr)                                     \
  do {                                                          \
    const ::absl::Status vla_assert_status_ = (expr);           \
    ASSERT_TRUE(vla_assert_status_.ok()) << vla_assert_status_; \
  } while (0)
#define VLA_ASSERT_OK_AND_ASSIGN(lhs, expr) \
  VLA_ASSERT_OK_AND_ASSIGN_IMPL_(VLA_OPS_CONCAT_(vla_statusor_, __LINE__), lhs, expr)
#define VLA_OPS_CONCAT_INNER_(a, b) a##b
#define VLA_OPS_CONCAT_(a, b) VLA_OPS_CONCAT_INNER_(a, b)
#define VLA_ASSERT_OK_AND_ASSIGN_IMPL_(tmp, lhs, expr) \
  auto tmp = (expr);                                   \
  ASSERT_TRUE(tmp.ok()) << tmp.status();               \
  lhs = std::move(tmp).value()

// The CUDA backend on device 0, created once per process and shared by all tests. Returns null
// and sets `skip_reason` ("no CUDA device: ...") when there is no usable device; any other
// creation failure is returned in `error`.
Backend* SharedCudaBackend(std::string* skip_reason, std::string* error);

// Seeded host inputs. Floats are rounded to bf16 so that both backends hold the same values.
class Inputs {
 public:
  explicit Inputs(uint64_t seed) : rng_(seed) {}
  // n values uniform in [lo, hi], rounded to bf16.
  std::vector<float> Uniform(int64_t n, float lo, float hi);
  // n integers uniform in [lo, hi].
  std::vector<int32_t> Ints(int64_t n, int32_t lo, int32_t hi);
  // n distinct integers from [0, range), in random order.
  std::vector<int32_t> Distinct(int64_t n, int32_t range);
  std::mt19937_64& engine() { return rng_; }

 private:
  std::mt19937_64 rng_;
};

// A new activation tensor on `b` holding `host` (rows x cols, row-major).
absl::StatusOr<Tensor> UploadNew(Backend& b, int64_t rows, int64_t cols,
                                 std::span<const float> host);
// A new activation tensor of NaN.
absl::StatusOr<Tensor> Poisoned(Backend& b, int64_t rows, int64_t cols);
// A weight made by UploadWeight from an F32 TensorView of `host`.
absl::StatusOr<Tensor> WeightF32(Backend& b, int64_t rows, int64_t cols,
                                 std::span<const float> host);
// Synchronize, then Download all of `t` (pass a contiguous tensor: the tests read whole parents).
absl::StatusOr<std::vector<float>> Fetch(Backend& b, const Tensor& t);
// A weight read back by EmbedRows of every row into an activation (Download is specified for
// activations only).
absl::StatusOr<std::vector<float>> FetchWeight(Backend& b, const Tensor& w);

// max|got - want| / max|want| over the elements where `want` is finite (max|got - want| when
// max|want| is 0); +inf when `got` is not finite at such an element or `want` is NaN where `got`
// is not (or the sizes differ).
double RelErr(std::span<const float> got, std::span<const float> want);
// RelErr(got, want) <= tol. The message names `what` (op, shape, why this tolerance), the
// worst element as [row, col] for rows of `cols`, and both values.
::testing::AssertionResult RelClose(std::span<const float> got, std::span<const float> want,
                                    int64_t cols, double tol, std::string_view what);
// Every got[i] equals want[i] or a bf16 neighbour of it reachable by rounding to nearest
// (|got - want| <= 2^-8 |want|): what a bf16 store of an f32 value may do.
::testing::AssertionResult WithinBf16Rounding(std::span<const float> got,
                                              std::span<const float> want, std::string_view what);

// Base fixture: skips without a CUDA device; `in()` draws inputs from a seed derived from the
// test's name (override with VLA_OPS_SEED=<n> to explore; the seed is in every failure message
// through the scoped trace).
class OpTest : public ::testing::Test {
 protected:
  void SetUp() override;

  Backend& cpu() { return *cpu_; }
  Backend& cuda() { return *cuda_; }
  Inputs& in() { return *inputs_; }
  uint64_t seed() const { return seed_; }

  // Runs `run(backend, &out)` on the CUDA backend and on the CPU reference and expects
  // RelClose(cuda, cpu, cols, tol, what).
  template <typename Run>
  void ExpectCudaMatchesCpu(Run run, int64_t cols, double tol, const std::string& what) {
    std::vector<float> got, want;
    {
      SCOPED_TRACE("on " + cuda().name());
      ASSERT_NO_FATAL_FAILURE(run(cuda(), &got));
    }
    {
      SCOPED_TRACE("on cpu");
      ASSERT_NO_FATAL_FAILURE(run(cpu(), &want));
    }
    EXPECT_TRUE(RelClose(got, want, cols, tol, what));
  }

 private:
  std::unique_ptr<Backend> cpu_;
  Backend* cuda_ = nullptr;
  uint64_t seed_ = 0;
  std::unique_ptr<Inputs> inputs_;
  std::unique_ptr<::testing::ScopedTrace> trace_;
};

}  // namespace vla::ops_test
