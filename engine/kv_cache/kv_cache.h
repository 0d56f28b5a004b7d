// Per-session KV cache blocks from a pool with a byte budget (design.md §3).
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/backend.h"

namespace vla::kv_cache {

class KvPool;

// Keys (post-RoPE) and values of every layer for positions [0, capacity) of one session.
// Row p of k[l] / v[l] is position p. Owned by one session; released to the pool on destruction.
class KvCache {
 public:
  ~KvCache();
  int capacity() const { return capacity_; }
  int num_layers() const { return static_cast<int>(k_.size()); }
  const Tensor& k(int layer) const { return k_[layer]; }
  const Tensor& v(int layer) const { return v_[layer]; }
  int64_t bytes() const { return bytes_; }

 private:
  friend class KvPool;
  KvCache() = default;
  std::vector<Tensor> k_, v_;
  int capacity_ = 0;
  int64_t bytes_ = 0;
  std::shared_ptr<KvPool> pool_;
};

// Hands out caches while the sum of their bytes stays within the budget. Thread-safe.
class KvPool : public std::enable_shared_from_this<KvPool> {
 public:
  static std::shared_ptr<KvPool> Create(Backend* backend, int64_t budget_bytes);

  // RESOURCE_EXHAUSTED when the budget would be exceeded.
  absl::StatusOr<std::unique_ptr<KvCache>> Acquire(int num_layers, int capacity, int kv_dim);
  static int64_t BytesFor(int num_layers, int capacity, int kv_dim, DType dtype);

  int64_t used_bytes() const;
  int64_t budget_bytes() const { return budget_; }

 private:
  KvPool(Backend* backend, int64_t budget) : backend_(backend), budget_(budget) {}
  friend class KvCache;
  void Release(int64_t bytes);

  Backend* backend_;
  const int64_t budget_;
  mutable std::mutex mu_;
  int64_t used_ = 0;
};

}  // namespace vla::kv_cache
