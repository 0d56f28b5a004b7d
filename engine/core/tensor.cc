#include "engine/core/tensor.h"

#include "absl/strings/str_cat.h"

namespace vla {

Tensor Tensor::RowSlice(int64_t begin, int64_t end) const {
  char* base = static_cast<char*>(data_) + begin * stride_ * DTypeSize(dtype_);
  return Tensor(owner_, base, dtype_, device_, end - begin, cols_, stride_);
}

Tensor Tensor::ColSlice(int64_t begin, int64_t end) const {
  char* base = static_cast<char*>(data_) + begin * DTypeSize(dtype_);
  return Tensor(owner_, base, dtype_, device_, rows_, end - begin, stride_);
}

std::string Tensor::ShapeString() const {
  return absl::StrCat("[", rows_, ", ", cols_, "] ", DTypeName(dtype_));
}

}  // namespace vla
