// A typed, shaped view of device or host memory, optionally owning it.
//
// Tensors are 1-D or 2-D row-major with an explicit row stride (in elements), which lets a view
// name a column block of a wider matrix (e.g. the K part of a fused QKV projection) without a
// copy. Storage is shared: copying a Tensor copies the view, not the data.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "engine/core/dtype.h"

namespace vla {

enum class Device { kCpu, kCuda };

class Tensor {
 public:
  Tensor() = default;
  Tensor(std::shared_ptr<void> owner, void* data, DType dtype, Device device, int64_t rows,
         int64_t cols, int64_t stride)
      : owner_(std::move(owner)),
        data_(data),
        dtype_(dtype),
        device_(device),
        rows_(rows),
        cols_(cols),
        stride_(stride) {}

  bool empty() const { return data_ == nullptr || rows_ == 0 || cols_ == 0; }
  DType dtype() const { return dtype_; }
  Device device() const { return device_; }
  int64_t rows() const { return rows_; }
  int64_t cols() const { return cols_; }
  int64_t stride() const { return stride_; }  // elements between consecutive rows
  int64_t numel() const { return rows_ * cols_; }
  bool contiguous() const { return stride_ == cols_; }
  void* data() const { return data_; }
  template <typename T>
  T* ptr() const {
    return static_cast<T*>(data_);
  }
  template <typename T>
  T* row(int64_t r) const {
    return static_cast<T*>(data_) + r * stride_;
  }

  // Rows [begin, end) as a view.
  Tensor RowSlice(int64_t begin, int64_t end) const;
  // Columns [begin, end) as a strided view.
  Tensor ColSlice(int64_t begin, int64_t end) const;
  std::string ShapeString() const;

 private:
  std::shared_ptr<void> owner_;
  void* data_ = nullptr;
  DType dtype_ = DType::kF32;
  Device device_ = Device::kCpu;
  int64_t rows_ = 0, cols_ = 0, stride_ = 0;
};

}  // namespace vla
