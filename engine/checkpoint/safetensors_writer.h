// Writes safetensors files (https://github.com/huggingface/safetensors format):
//
//   [u64 little-endian N][N bytes of JSON header, space-padded to a multiple of 8][data]
//
// The header maps each tensor name to {"dtype", "shape", "data_offsets": [begin, end]} (offsets
// relative to the start of the data section) and holds an optional "__metadata__" map of
// string → string. Tensors are stored back to back with no gaps, in the order chosen by
// `TensorOrder`; JSON object keys are always written sorted by name.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/types/span.h"
#include "engine/core/dtype.h"

namespace vla::checkpoint {

// Order of the tensors' bytes in the data section.
enum class TensorOrder {
  kSortedByName,  // byte-wise name order (what the reference Python writer does within a dtype)
  kInsertion,     // the order of the Add* calls
};

// Accumulates tensors in memory, then serializes them. Not thread-safe. Every Add* copies the
// bytes, so the caller's buffers may be released right after the call.
class SafetensorsWriter {
 public:
  explicit SafetensorsWriter(TensorOrder order = TensorOrder::kSortedByName) : order_(order) {}

  // Adds a tensor given as raw little-endian element bytes. Fails when the name is empty, is
  // "__metadata__" or was already added, when a dimension is negative, or when
  // `bytes.size() != numel(shape) * DTypeSize(dtype)`. A rank-0 shape is a scalar (1 element).
  absl::Status Add(std::string_view name, DType dtype, std::vector<int64_t> shape,
                   std::string_view bytes);
  // Rounds float32 values to bf16 (nearest even) and adds them as BF16.
  absl::Status AddBf16(std::string_view name, std::vector<int64_t> shape,
                       absl::Span<const float> values);
  // Adds float32 values as F32.
  absl::Status AddF32(std::string_view name, std::vector<int64_t> shape,
                      absl::Span<const float> values);

  // Sets one `__metadata__` entry (last value wins). Written only when at least one is set.
  void SetMetadata(std::string_view key, std::string_view value);

  // Number of tensors added and the sum of their data sizes in bytes.
  size_t num_tensors() const { return tensors_.size(); }
  uint64_t data_bytes() const { return data_bytes_; }

  // The complete file contents.
  absl::StatusOr<std::string> Serialize() const;
  // Writes the file to `path` via a temporary file in the same directory and a rename, so that
  // `path` never holds a partial file. The parent directory must exist.
  absl::Status WriteFile(const std::string& path) const;

 private:
  struct Entry {
    std::string name;
    DType dtype;
    std::vector<int64_t> shape;
    std::string bytes;
  };

  TensorOrder order_;
  std::vector<Entry> tensors_;
  std::map<std::string, size_t, std::less<>> index_;  // name → position in tensors_
  std::map<std::string, std::string> metadata_;
  uint64_t data_bytes_ = 0;
};

// Writes `bytes` to `path` through `path + ".tmp"` and a rename (shared by the checkpoint tools).
absl::Status WriteFileAtomically(const std::string& path, std::string_view bytes);

}  // namespace vla::checkpoint
