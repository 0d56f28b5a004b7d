#include "engine/cuda/gemm_planner.h"

#include <algorithm>
#include <cfloat>

#include "absl/strings/str_cat.h"

namespace vla::cuda {
namespace {

int AlignmentOf(const void* p) {
  const auto a = reinterpret_cast<uintptr_t>(p);
  int al = 256;
  while (al > 2 && (a % al) != 0) al /= 2;
  return al;
}

bool Ok(cublasStatus_t s) { return s == CUBLAS_STATUS_SUCCESS; }

template <typename T>
bool SetDesc(cublasLtMatmulDesc_t d, cublasLtMatmulDescAttributes_t attr, const T& value) {
  return Ok(cublasLtMatmulDescSetAttribute(d, attr, &value, sizeof(value)));
}
template <typename T>
void SetPref(cublasLtMatmulPreference_t p, cublasLtMatmulPreferenceAttributes_t attr,
             const T& value) {
  cublasLtMatmulPreferenceSetAttribute(p, attr, &value, sizeof(value));
}

constexpr int kMeasureRuns = 3;  // timed runs per candidate, after one untimed

}  // namespace

GemmPlanner::~GemmPlanner() {
  for (auto& [key, plan] : plans_) Destroy(plan);
}

void GemmPlanner::Destroy(Plan& p) {
  if (p.a) cublasLtMatrixLayoutDestroy(p.a);
  if (p.b) cublasLtMatrixLayoutDestroy(p.b);
  if (p.c) cublasLtMatrixLayoutDestroy(p.c);
  if (p.desc) cublasLtMatmulDescDestroy(p.desc);
  p = Plan{};
}

GemmPlanner::Key GemmPlanner::KeyOf(const GemmOperands& o) {
  const bool has_bias = o.bias != nullptr;
  const int bias_alignment = has_bias ? AlignmentOf(o.bias) : 0;
  return std::make_tuple(o.M, o.N, o.K, o.sx, o.sw, o.sy, has_bias, AlignmentOf(o.w),
                         AlignmentOf(o.x), AlignmentOf(o.y), bias_alignment, o.accumulate);
}

GemmPlanner::Key GemmPlanner::ClassOf(Key key) {
  int64_t& m = std::get<0>(key);
  m = (m + kMeasureRowBucket - 1) / kMeasureRowBucket * kMeasureRowBucket;
  return key;
}

// Row-major y[M,N] = x[M,K] w[N,K]ᵀ is column-major yᵀ[N,M] = op(A) B with A = w viewed as
// K x N (ld = w's stride) transposed, B = x viewed as K x M (ld = x's stride).
absl::Status GemmPlanner::MakePlan(const Key& key, Plan* p) {
  const auto [M, N, K, sx, sw, sy, has_bias, al_w, al_x, al_y, al_b, accumulate] = key;
  bool good = Ok(cublasLtMatmulDescCreate(&p->desc, CUBLAS_COMPUTE_32F, CUDA_R_32F));
  good = good && SetDesc(p->desc, CUBLASLT_MATMUL_DESC_TRANSA, CUBLAS_OP_T);
  good = good && SetDesc(p->desc, CUBLASLT_MATMUL_DESC_TRANSB, CUBLAS_OP_N);
  if (has_bias) {
    good = good && SetDesc(p->desc, CUBLASLT_MATMUL_DESC_EPILOGUE, CUBLASLT_EPILOGUE_BIAS);
    good = good && SetDesc(p->desc, CUBLASLT_MATMUL_DESC_BIAS_DATA_TYPE, CUDA_R_16BF);
  }
  good = good && Ok(cublasLtMatrixLayoutCreate(&p->a, CUDA_R_16BF, K, N, sw));
  good = good && Ok(cublasLtMatrixLayoutCreate(&p->b, CUDA_R_16BF, K, M, sx));
  good = good && Ok(cublasLtMatrixLayoutCreate(&p->c, CUDA_R_16BF, N, M, sy));
  cublasLtMatmulPreference_t pref = nullptr;
  good = good && Ok(cublasLtMatmulPreferenceCreate(&pref));
  if (good) {
    SetPref(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES, uint64_t{workspace_bytes_});
    SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, static_cast<uint32_t>(al_w));
    SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES, static_cast<uint32_t>(al_x));
    SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES, static_cast<uint32_t>(al_y));
    SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES, static_cast<uint32_t>(al_y));
    good = Ok(cublasLtMatmulAlgoGetHeuristic(lt_, p->desc, p->a, p->b, p->c, p->c, pref,
                                             kCandidates, p->heuristic, &p->candidates)) &&
           p->candidates > 0;
  }
  if (pref) cublasLtMatmulPreferenceDestroy(pref);
  if (!good) {
    Destroy(*p);
    return absl::InternalError(
        absl::StrCat("no cuBLASLt algorithm for the product M=", M, " N=", N, " K=", K));
  }
  p->algo = p->heuristic[0].algo;
  return absl::OkStatus();
}

absl::Status GemmPlanner::Run(const Plan& p, const cublasLtMatmulAlgo_t& algo,
                              const GemmOperands& o, void* y, cudaStream_t stream) {
  if (o.bias != nullptr &&
      !SetDesc(p.desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, static_cast<const void*>(o.bias))) {
    return absl::InternalError("cuBLASLt refused the bias pointer");
  }
  const float alpha = 1.f, beta = o.accumulate ? 1.f : 0.f;
  const cublasStatus_t st = cublasLtMatmul(lt_, p.desc, &alpha, o.w, p.a, o.x, p.b, &beta, y, p.c,
                                           y, p.c, &algo, workspace_, workspace_bytes_, stream);
  if (!Ok(st)) {
    return absl::InternalError(absl::StrCat("cublasLtMatmul failed (status ", static_cast<int>(st),
                                            ") for M=", o.M, " N=", o.N, " K=", o.K));
  }
  return absl::OkStatus();
}

absl::Status GemmPlanner::Measure(const GemmOperands& o, cudaStream_t stream, Plan* p) {
  const size_t bytes = static_cast<size_t>((o.M - 1) * o.sy + o.N) * 2;
  void* scratch = nullptr;
  if (cudaMallocAsync(&scratch, bytes, stream) != cudaSuccess) {
    cudaGetLastError();
    return absl::OkStatus();  // no room to measure: keep the heuristic's choice
  }
  cudaMemsetAsync(scratch, 0, bytes, stream);
  cudaEvent_t start = nullptr, stop = nullptr;
  cudaEventCreate(&start);
  cudaEventCreate(&stop);
  float best = FLT_MAX;
  for (int i = 0; i < p->candidates; ++i) {
    const cublasLtMatmulAlgo_t& algo = p->heuristic[i].algo;
    if (!Run(*p, algo, o, scratch, stream).ok()) continue;
    cudaEventRecord(start, stream);
    bool ran = true;
    for (int r = 0; r < kMeasureRuns && ran; ++r) ran = Run(*p, algo, o, scratch, stream).ok();
    cudaEventRecord(stop, stream);
    float ms = 0.f;
    if (!ran || cudaEventSynchronize(stop) != cudaSuccess ||
        cudaEventElapsedTime(&ms, start, stop) != cudaSuccess) {
      continue;
    }
    if (ms < best) {
      best = ms;
      p->algo = algo;
    }
  }
  cudaEventDestroy(start);
  cudaEventDestroy(stop);
  cudaFreeAsync(scratch, stream);
  const cudaError_t e = cudaGetLastError();
  if (e != cudaSuccess) {
    return absl::InternalError(
        absl::StrCat("measuring cuBLASLt algorithms: ", cudaGetErrorString(e)));
  }
  return absl::OkStatus();
}

absl::Status GemmPlanner::Prepare(const GemmOperands& o, cudaStream_t stream, bool may_measure) {
  const Key key = KeyOf(o);
  if (plans_.count(key)) return absl::OkStatus();
  Plan p;
  if (absl::Status s = MakePlan(key, &p); !s.ok()) return s;
  const Key cls = ClassOf(key);
  if (auto it = class_algos_.find(cls); it != class_algos_.end()) {
    cublasLtMatmulHeuristicResult_t check{};
    if (Ok(cublasLtMatmulAlgoCheck(lt_, p.desc, p.a, p.b, p.c, p.c, &it->second, &check)) &&
        check.workspaceSize <= workspace_bytes_) {
      p.algo = it->second;
    }
  } else if (may_measure && o.M >= kMinMeasuredRows && p.candidates > 1) {
    if (absl::Status s = Measure(o, stream, &p); !s.ok()) {
      Destroy(p);
      return s;
    }
    class_algos_[cls] = p.algo;
  }
  plans_.emplace(key, p);
  return absl::OkStatus();
}

absl::Status GemmPlanner::Launch(const GemmOperands& o, cudaStream_t stream) {
  const auto it = plans_.find(KeyOf(o));
  if (it == plans_.end()) return absl::InternalError("GemmPlanner::Launch before Prepare");
  return Run(it->second, it->second.algo, o, o.y, stream);
}

}  // namespace vla::cuda
