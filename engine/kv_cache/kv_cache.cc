#include "engine/kv_cache/kv_cache.h"

#include "absl/strings/str_cat.h"
#include "engine/core/status_macros.h"

namespace vla::kv_cache {

KvCache::~KvCache() {
  if (pool_) pool_->Release(bytes_);
}

std::shared_ptr<KvPool> KvPool::Create(Backend* backend, int64_t budget_bytes) {
  return std::shared_ptr<KvPool>(new KvPool(backend, budget_bytes));
}

int64_t KvPool::BytesFor(int num_layers, int capacity, int kv_dim, DType dtype) {
  return 2LL * num_layers * capacity * kv_dim * static_cast<int64_t>(DTypeSize(dtype));
}

absl::StatusOr<std::unique_ptr<KvCache>> KvPool::Acquire(int num_layers, int capacity, int kv_dim) {
  const int64_t bytes = BytesFor(num_layers, capacity, kv_dim, backend_->activation_dtype());
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (used_ + bytes > budget_) {
      return absl::ResourceExhaustedError(absl::StrCat(
          "KV cache budget exhausted: ", used_, " of ", budget_, " bytes in use, a session needs ",
          bytes));
    }
    used_ += bytes;
  }
  std::unique_ptr<KvCache> cache(new KvCache());
  cache->pool_ = shared_from_this();
  cache->bytes_ = bytes;
  cache->capacity_ = capacity;
  for (int l = 0; l < num_layers; ++l) {
    ASSIGN_OR_RETURN(Tensor k, backend_->Alloc(capacity, kv_dim));
    ASSIGN_OR_RETURN(Tensor v, backend_->Alloc(capacity, kv_dim));
    cache->k_.push_back(std::move(k));
    cache->v_.push_back(std::move(v));
  }
  return cache;
}

int64_t KvPool::used_bytes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return used_;
}

void KvPool::Release(int64_t bytes) {
  std::lock_guard<std::mutex> lock(mu_);
  used_ -= bytes;
}

}  // namespace vla::kv_cache
