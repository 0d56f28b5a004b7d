// CUDA graph scopes of the CUDA backend (Backend::BeginGraph / EndGraph).
//
// A scope's key names a sequence of ops whose shapes and tensors repeat (one decode pass at a
// given batch structure). Per key:
//   1st scope: RECORD  — the ops run eagerly; the sizes of every Alloc and staged host array
//                        are recorded (the scope's layout).
//   2nd scope: CAPTURE — one device arena (activations + staged arrays) and one pinned host
//                        buffer are made for the layout, and the ops are captured on the stream
//                        (relaxed mode) with their memory bump-allocated from the arena; End
//                        instantiates the graph, copies the staged arrays up in one copy and
//                        launches it.
//   later:     REPLAY  — the ops only stage their host arrays (same offsets) and hand out the
//                        same arena addresses; nothing is launched; End copies the staged
//                        arrays and launches the graph.
// A scope whose layout differs from the key's record (more bytes somewhere, another count)
// "diverges": its Allocs fail, its launches are skipped and End answers ABORTED — nothing of
// it ran, the caller reruns the ops without a scope — and the key is recorded afresh next time.
// A capture that fails marks its key uncapturable (its scopes then run eagerly, as RECORD).
//
// Tensors allocated inside a captured/replayed scope live in the key's arena: valid until the
// next scope of that key begins (the arena itself lives while any tensor refers to it).
#pragma once

#include <cuda_runtime.h>

#include <cstdint>
#include <map>
#include <memory>
#include <vector>

#include "absl/status/status.h"
#include "engine/cuda/device_context.h"

namespace vla::cuda {

class GraphScopes {
 public:
  enum class Mode { kOff, kRecord, kCapture, kReplay };

  GraphScopes(std::shared_ptr<DeviceContext> ctx, int max_graphs);
  ~GraphScopes();
  GraphScopes(const GraphScopes&) = delete;
  GraphScopes& operator=(const GraphScopes&) = delete;

  // Opens the scope of `key` (never nested: a second Begin before End is refused, false).
  bool Begin(uint64_t key);
  // Closes it: OK (the ops ran or the graph was launched), ABORTED (diverged or the capture
  // failed: nothing ran), or a CUDA error.
  absl::Status End();

  Mode mode() const { return mode_; }
  bool diverged() const { return diverged_; }
  // False in REPLAY: the ops skip their launches (the graph holds them).
  bool launching() const { return mode_ != Mode::kReplay; }
  // Marks the scope diverged (an op that cannot be inside a scope, e.g. a read-back).
  void Diverge() { diverged_ = true; }

  // Memory of a CAPTURE/REPLAY scope: the next arena block for `bytes` (null when diverged);
  // `owner` keeps the arena alive. In RECORD the size is noted and null is returned (the
  // backend allocates as usual).
  void* Alloc(size_t bytes, std::shared_ptr<void>* owner);
  // Staged host array of a CAPTURE/REPLAY scope: copies `bytes` into the pinned buffer and
  // returns the device address it will have when the graph runs (null when diverged). In
  // RECORD the size is noted and null is returned (the backend stages as usual).
  const void* Stage(const void* host, size_t bytes);

  // Statistics (tests, benchmarks).
  int64_t captures() const { return captures_; }
  int64_t replays() const { return replays_; }
  int64_t aborts() const { return aborts_; }

 private:
  struct Layout {
    std::vector<size_t> allocs;  // bytes, in order
    std::vector<size_t> stages;  // reserved bytes, in order
  };
  struct Graph {
    enum class State { kRecorded, kReady, kUncapturable } state = State::kRecorded;
    Layout layout;
    cudaGraphExec_t exec = nullptr;
    std::shared_ptr<uint8_t> arena;  // device: activations then staged arrays
    size_t stage_base = 0, stage_bytes = 0;
    uint8_t* host_stage = nullptr;  // pinned [stage_bytes]
    cudaEvent_t staged = nullptr;   // the last copy out of host_stage has completed
    uint64_t last_use = 0;
    ~Graph();
  };

  absl::Status PrepareCapture(Graph& g);
  absl::Status Launch(Graph& g);
  void Evict();

  std::shared_ptr<DeviceContext> ctx_;
  int max_graphs_;
  std::map<uint64_t, std::unique_ptr<Graph>> graphs_;
  uint64_t tick_ = 0;
  Mode mode_ = Mode::kOff;
  Graph* current_ = nullptr;
  uint64_t current_key_ = 0;
  bool diverged_ = false;
  Layout seen_;  // this scope's layout so far
  size_t alloc_off_ = 0, stage_off_ = 0;  // next arena offsets of this scope
  int64_t captures_ = 0, replays_ = 0, aborts_ = 0;
};

}  // namespace vla::cuda
