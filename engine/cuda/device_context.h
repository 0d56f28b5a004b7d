// What every tensor of the CUDA backend holds on to: its device and the stream its memory is
// freed on. Frees that arrive while the stream is being captured into a CUDA graph (from any
// thread: a tensor may die anywhere) are held back and issued when the capture ends, so they
// never become nodes of the graph.
#pragma once

#include <cuda_runtime.h>

#include <mutex>
#include <vector>

namespace vla::cuda {

struct DeviceContext {
  int device = 0;
  cudaStream_t stream = nullptr;

  // Frees `p` (from cudaMallocAsync) on the stream, or after the current capture ends.
  void FreeAsync(void* p) {
    std::lock_guard<std::mutex> lock(mu);
    cudaSetDevice(device);
    if (capturing) {
      held_frees.push_back(p);
    } else {
      cudaFreeAsync(p, stream);
    }
  }
  // Marks the start/end of a capture on `stream`; the end issues the held frees.
  void SetCapturing(bool on) {
    std::lock_guard<std::mutex> lock(mu);
    capturing = on;
    if (!on) {
      for (void* p : held_frees) cudaFreeAsync(p, stream);
      held_frees.clear();
    }
  }

  ~DeviceContext() {
    if (stream != nullptr) {
      cudaSetDevice(device);
      cudaStreamSynchronize(stream);
      cudaStreamDestroy(stream);
    }
  }

 private:
  std::mutex mu;
  bool capturing = false;
  std::vector<void*> held_frees;
};

}  // namespace vla::cuda
