// Read-only access to safetensors files through mmap (single file or HF shards + index json).
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/core/dtype.h"

namespace vla::checkpoint {

// A tensor inside a mapped file. `data` stays valid while the owning file is alive.
struct TensorView {
  std::string name;
  DType dtype;
  std::vector<int64_t> shape;
  const uint8_t* data = nullptr;
  size_t nbytes = 0;

  int64_t numel() const;
};

// One mapped safetensors file. Parsing is strict: the header length, JSON, dtypes, shapes and
// offsets are all checked against the file size, and errors name the file and the tensor.
class SafetensorsFile {
 public:
  static absl::StatusOr<std::unique_ptr<SafetensorsFile>> Open(const std::string& path);
  // Parses an in-memory buffer (copied); used by tests and for small files.
  static absl::StatusOr<std::unique_ptr<SafetensorsFile>> FromBuffer(std::string bytes,
                                                                     std::string label);
  ~SafetensorsFile();
  SafetensorsFile(const SafetensorsFile&) = delete;
  SafetensorsFile& operator=(const SafetensorsFile&) = delete;

  const std::map<std::string, TensorView>& tensors() const { return tensors_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  const TensorView* Find(std::string_view name) const;
  const std::string& path() const { return path_; }

 private:
  SafetensorsFile() = default;
  absl::Status Parse();

  std::string path_;
  const uint8_t* base_ = nullptr;
  size_t size_ = 0;
  bool mapped_ = false;
  std::string owned_;
  std::map<std::string, TensorView> tensors_;
  std::map<std::string, std::string> metadata_;
};

// All tensors of a checkpoint directory: `model.safetensors`, or the shards listed by
// `model.safetensors.index.json`. A tensor named twice is an error.
class Checkpoint {
 public:
  static absl::StatusOr<std::unique_ptr<Checkpoint>> OpenDir(const std::string& dir);

  const TensorView* Find(std::string_view name) const;
  const std::map<std::string, const TensorView*>& tensors() const { return index_; }

 private:
  std::vector<std::unique_ptr<SafetensorsFile>> files_;
  std::map<std::string, const TensorView*> index_;
};

// Decompresses a gzip file into memory (golden files and the golden checkpoint are stored gzip'd).
absl::StatusOr<std::string> ReadGzipFile(const std::string& path);
absl::StatusOr<std::string> ReadFile(const std::string& path);

// Converts a tensor of any float dtype (F32/F16/BF16/F64) to float32.
absl::StatusOr<std::vector<float>> ToFloat32(const TensorView& t);

}  // namespace vla::checkpoint
