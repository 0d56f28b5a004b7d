#include "engine/cuda/graph_scopes.h"

#include <algorithm>
#include <cstring>
#include <utility>

#include "absl/strings/str_cat.h"

namespace vla::cuda {
namespace {

constexpr size_t kAllocAlign = 256;  // as cudaMalloc's
constexpr size_t kStageAlign = 64;   // staged arrays: a mask may grow a little inside its bucket

size_t RoundUp(size_t n, size_t a) { return (n + a - 1) / a * a; }

absl::Status Cuda(cudaError_t e, const char* what) {
  if (e == cudaSuccess) return absl::OkStatus();
  cudaGetLastError();
  return absl::InternalError(absl::StrCat("CUDA graph scope: ", what, ": ", cudaGetErrorName(e),
                                          ": ", cudaGetErrorString(e)));
}

}  // namespace

GraphScopes::Graph::~Graph() {
  if (staged != nullptr) {
    cudaEventSynchronize(staged);
    cudaEventDestroy(staged);
  }
  if (exec != nullptr) cudaGraphExecDestroy(exec);
  if (host_stage != nullptr) cudaFreeHost(host_stage);
}

GraphScopes::GraphScopes(std::shared_ptr<DeviceContext> ctx, int max_graphs)
    : ctx_(std::move(ctx)), max_graphs_(max_graphs) {}

GraphScopes::~GraphScopes() {
  cudaSetDevice(ctx_->device);
  cudaStreamSynchronize(ctx_->stream);
  graphs_.clear();
}

bool GraphScopes::Begin(uint64_t key) {
  if (mode_ != Mode::kOff || max_graphs_ <= 0) return false;
  cudaSetDevice(ctx_->device);
  diverged_ = false;
  seen_ = Layout{};
  alloc_off_ = 0;
  stage_off_ = 0;
  current_key_ = key;
  auto it = graphs_.find(key);
  if (it == graphs_.end()) {
    Evict();
    it = graphs_.emplace(key, std::make_unique<Graph>()).first;
    current_ = it->second.get();
    current_->last_use = ++tick_;
    mode_ = Mode::kRecord;
    return true;
  }
  current_ = it->second.get();
  current_->last_use = ++tick_;
  switch (current_->state) {
    case Graph::State::kUncapturable:
      mode_ = Mode::kRecord;  // eager; the record is only compared, never captured
      return true;
    case Graph::State::kRecorded:
      if (!PrepareCapture(*current_).ok()) {
        current_->state = Graph::State::kUncapturable;
        mode_ = Mode::kRecord;
        return true;
      }
      if (cudaStreamBeginCapture(ctx_->stream, cudaStreamCaptureModeRelaxed) != cudaSuccess) {
        cudaGetLastError();
        current_->state = Graph::State::kUncapturable;
        mode_ = Mode::kRecord;
        return true;
      }
      ctx_->SetCapturing(true);
      mode_ = Mode::kCapture;
      return true;
    case Graph::State::kReady:
      // The previous launch's staging copy must be done before its buffer is rewritten.
      cudaEventSynchronize(current_->staged);
      mode_ = Mode::kReplay;
      return true;
  }
  return false;
}

absl::Status GraphScopes::PrepareCapture(Graph& g) {
  size_t act = 0;
  for (size_t b : g.layout.allocs) act += RoundUp(b, kAllocAlign);
  size_t stage = 0;
  for (size_t b : g.layout.stages) stage += b;
  g.stage_base = act;
  g.stage_bytes = stage;
  void* p = nullptr;
  if (absl::Status s =
          Cuda(cudaMallocAsync(&p, std::max<size_t>(act + stage, 1), ctx_->stream), "arena");
      !s.ok()) {
    return s;
  }
  std::shared_ptr<DeviceContext> ctx = ctx_;
  g.arena =
      std::shared_ptr<uint8_t>(static_cast<uint8_t*>(p), [ctx](uint8_t* q) { ctx->FreeAsync(q); });
  if (stage > 0 && g.host_stage == nullptr) {
    if (absl::Status s = Cuda(
            cudaHostAlloc(reinterpret_cast<void**>(&g.host_stage), stage, cudaHostAllocDefault),
            "pinned staging");
        !s.ok()) {
      return s;
    }
  }
  if (g.staged == nullptr) {
    if (absl::Status s = Cuda(cudaEventCreateWithFlags(&g.staged, cudaEventDisableTiming), "event");
        !s.ok()) {
      return s;
    }
  }
  // The arena must exist before the capture starts (its allocation is not part of the graph).
  return Cuda(cudaStreamSynchronize(ctx_->stream), "arena");
}

void* GraphScopes::Alloc(size_t bytes, std::shared_ptr<void>* owner) {
  const size_t i = seen_.allocs.size();
  seen_.allocs.push_back(bytes);
  if (mode_ == Mode::kRecord) return nullptr;
  const Layout& want = current_->layout;
  if (diverged_ || i >= want.allocs.size() || want.allocs[i] != bytes) {
    diverged_ = true;
    return nullptr;
  }
  uint8_t* p = current_->arena.get() + alloc_off_;
  alloc_off_ += RoundUp(bytes, kAllocAlign);
  *owner = std::shared_ptr<void>(current_->arena, p);
  return p;
}

const void* GraphScopes::Stage(const void* host, size_t bytes) {
  const size_t i = seen_.stages.size();
  if (mode_ == Mode::kRecord) {
    seen_.stages.push_back(RoundUp(bytes, kStageAlign));
    return nullptr;
  }
  const Layout& want = current_->layout;
  if (diverged_ || i >= want.stages.size() || bytes > want.stages[i]) {
    diverged_ = true;
    return nullptr;
  }
  const size_t off = stage_off_;
  stage_off_ += want.stages[i];
  seen_.stages.push_back(want.stages[i]);
  std::memcpy(current_->host_stage + off, host, bytes);
  return current_->arena.get() + current_->stage_base + off;
}

absl::Status GraphScopes::Launch(Graph& g) {
  if (g.stage_bytes > 0) {
    if (absl::Status s = Cuda(cudaMemcpyAsync(g.arena.get() + g.stage_base, g.host_stage,
                                              g.stage_bytes, cudaMemcpyHostToDevice, ctx_->stream),
                              "staging copy");
        !s.ok()) {
      return s;
    }
  }
  if (absl::Status s = Cuda(cudaEventRecord(g.staged, ctx_->stream), "event"); !s.ok()) return s;
  return Cuda(cudaGraphLaunch(g.exec, ctx_->stream), "launch");
}

absl::Status GraphScopes::End() {
  if (mode_ == Mode::kOff) return absl::FailedPreconditionError("EndGraph without BeginGraph");
  Graph& g = *current_;
  const Mode mode = mode_;
  mode_ = Mode::kOff;
  current_ = nullptr;
  const bool same_layout =
      !diverged_ && seen_.allocs == g.layout.allocs && seen_.stages == g.layout.stages;
  switch (mode) {
    case Mode::kRecord:
      // The ops ran eagerly. A recorded (not yet captured) key takes this scope's layout.
      if (g.state == Graph::State::kRecorded) g.layout = seen_;
      return absl::OkStatus();
    case Mode::kCapture: {
      cudaGraph_t graph = nullptr;
      const cudaError_t e = cudaStreamEndCapture(ctx_->stream, &graph);
      ctx_->SetCapturing(false);
      absl::Status s = Cuda(e, "end capture");
      if (s.ok() && same_layout) {
        s = Cuda(cudaGraphInstantiate(&g.exec, graph, 0), "instantiate");
      }
      if (graph != nullptr) cudaGraphDestroy(graph);
      if (!same_layout) {
        ++aborts_;
        graphs_.erase(current_key_);  // recorded afresh next time
        return absl::AbortedError("graph scope diverged from its record while capturing");
      }
      if (!s.ok()) {
        ++aborts_;
        g.state = Graph::State::kUncapturable;
        return absl::AbortedError(absl::StrCat("graph capture failed: ", s.message()));
      }
      g.state = Graph::State::kReady;
      ++captures_;
      return Launch(g);
    }
    case Mode::kReplay:
      if (!same_layout) {
        ++aborts_;
        graphs_.erase(current_key_);
        return absl::AbortedError("graph scope diverged from its captured layout");
      }
      ++replays_;
      return Launch(g);
    case Mode::kOff:
      break;
  }
  return absl::InternalError("unreachable graph scope mode");
}

void GraphScopes::Evict() {
  while (static_cast<int>(graphs_.size()) >= max_graphs_ && !graphs_.empty()) {
    auto oldest = graphs_.begin();
    for (auto it = graphs_.begin(); it != graphs_.end(); ++it) {
      if (it->second->last_use < oldest->second->last_use) oldest = it;
    }
    graphs_.erase(oldest);
  }
}

}  // namespace vla::cuda
