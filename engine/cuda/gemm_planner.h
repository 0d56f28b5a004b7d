// The CUDA backend's cuBLASLt products: y[M, N] = x[M, K] · w[N, K]ᵀ (+ bias[N]) (+ y), bf16 in
// and out, f32 accumulation.
//
// One plan (descriptors, algorithm) per problem (sizes, strides, alignments, bias, accumulate).
// The algorithm is measured, not guessed: the first time a problem of its class is seen (its
// shape with M rounded up to kMeasureRowBucket rows), up to kCandidates of cuBLASLt's heuristic
// choices run on the real operands and the fastest is kept for the class; later problems of the
// class reuse it when cuBLASLt confirms it supports their M (else the heuristic's first choice).
// Measuring needs a stream that is not being captured into a graph; while one is, the heuristic's
// first choice is used and nothing is remembered for the class.
#pragma once

#include <cublasLt.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <map>
#include <tuple>

#include "absl/status/status.h"

namespace vla::cuda {

struct GemmOperands {
  const void* x = nullptr;
  int64_t sx = 0;
  const void* w = nullptr;
  int64_t sw = 0;
  const void* bias = nullptr;  // [N] or null
  void* y = nullptr;
  int64_t sy = 0;
  int64_t M = 0, N = 0, K = 0;
  bool accumulate = false;  // y += x·wᵀ (beta = 1)
};

class GemmPlanner {
 public:
  static constexpr int kCandidates = 8;
  static constexpr int64_t kMeasureRowBucket = 32;
  // Problems with fewer rows are not measured (decode-sized products, mostly on the skinny GEMV).
  static constexpr int64_t kMinMeasuredRows = 64;

  GemmPlanner(cublasLtHandle_t lt, void* workspace, size_t workspace_bytes)
      : lt_(lt), workspace_(workspace), workspace_bytes_(workspace_bytes) {}
  ~GemmPlanner();
  GemmPlanner(const GemmPlanner&) = delete;
  GemmPlanner& operator=(const GemmPlanner&) = delete;

  // Makes the operands' plan if it is new (measuring when `may_measure`), so that a later Launch
  // needs no cuBLASLt setup; INTERNAL when cuBLASLt has no algorithm for the problem.
  absl::Status Prepare(const GemmOperands& o, cudaStream_t stream, bool may_measure);
  // Enqueues the product with the prepared plan (Prepare must have succeeded for `o`).
  absl::Status Launch(const GemmOperands& o, cudaStream_t stream);

  int64_t measured_classes() const { return static_cast<int64_t>(class_algos_.size()); }

 private:
  using Key = std::tuple<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, bool, int, int, int,
                         int, bool>;
  struct Plan {
    cublasLtMatmulDesc_t desc = nullptr;
    cublasLtMatrixLayout_t a = nullptr, b = nullptr, c = nullptr;
    cublasLtMatmulAlgo_t algo{};
    int candidates = 0;
    cublasLtMatmulHeuristicResult_t heuristic[kCandidates] = {};
  };

  static Key KeyOf(const GemmOperands& o);
  // The problem's class: its key with M rounded up to kMeasureRowBucket.
  static Key ClassOf(Key key);
  absl::Status MakePlan(const Key& key, Plan* p);
  absl::Status Run(const Plan& p, const cublasLtMatmulAlgo_t& algo, const GemmOperands& o, void* y,
                   cudaStream_t stream);
  // The fastest candidate on the real operands (y untouched: a scratch output is used).
  absl::Status Measure(const GemmOperands& o, cudaStream_t stream, Plan* p);
  static void Destroy(Plan& p);

  cublasLtHandle_t lt_;
  void* workspace_;
  size_t workspace_bytes_;
  std::map<Key, Plan> plans_;
  std::map<Key, cublasLtMatmulAlgo_t> class_algos_;
};

}  // namespace vla::cuda
