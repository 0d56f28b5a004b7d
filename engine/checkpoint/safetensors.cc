#include "engine/checkpoint/safetensors.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#include <zlib.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <set>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "engine/core/status_macros.h"
#include "nlohmann/json.hpp"

namespace vla::checkpoint {
namespace {
using json = nlohmann::json;
constexpr uint64_t kMaxHeaderBytes = 100ull << 20;  // the format's own limit is 100 MB

// std::filesystem::exists without its exception (a name too long, a permission denied):
// anything that cannot be checked counts as absent, and the caller's error names the path.
bool Exists(const std::filesystem::path& p) {
  std::error_code ec;
  return std::filesystem::exists(p, ec);
}
}  // namespace

int64_t TensorView::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

SafetensorsFile::~SafetensorsFile() {
  if (mapped_ && base_ != nullptr) munmap(const_cast<uint8_t*>(base_), size_);
}

absl::StatusOr<std::unique_ptr<SafetensorsFile>> SafetensorsFile::Open(const std::string& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return absl::NotFoundError(absl::StrCat("cannot open ", path, ": ", strerror(errno)));
  struct stat st {};
  if (fstat(fd, &st) != 0) {
    ::close(fd);
    return absl::InternalError(absl::StrCat("cannot stat ", path));
  }
  std::unique_ptr<SafetensorsFile> f(new SafetensorsFile());
  f->path_ = path;
  f->size_ = static_cast<size_t>(st.st_size);
  if (f->size_ > 0) {
    void* p = mmap(nullptr, f->size_, PROT_READ, MAP_PRIVATE, fd, 0);
    ::close(fd);
    if (p == MAP_FAILED) return absl::InternalError(absl::StrCat("cannot mmap ", path));
    f->base_ = static_cast<const uint8_t*>(p);
    f->mapped_ = true;
  } else {
    ::close(fd);
  }
  RETURN_IF_ERROR(f->Parse());
  return f;
}

absl::StatusOr<std::unique_ptr<SafetensorsFile>> SafetensorsFile::FromBuffer(std::string bytes,
                                                                             std::string label) {
  std::unique_ptr<SafetensorsFile> f(new SafetensorsFile());
  f->path_ = std::move(label);
  f->owned_ = std::move(bytes);
  f->base_ = reinterpret_cast<const uint8_t*>(f->owned_.data());
  f->size_ = f->owned_.size();
  RETURN_IF_ERROR(f->Parse());
  return f;
}

absl::Status SafetensorsFile::Parse() {
  auto err = [&](const std::string& what) {
    return absl::InvalidArgumentError(absl::StrCat("safetensors ", path_, ": ", what));
  };
  if (size_ < 8) return err("file shorter than the 8-byte header length");
  uint64_t header_len = 0;
  for (int i = 0; i < 8; ++i) header_len |= static_cast<uint64_t>(base_[i]) << (8 * i);
  if (header_len > kMaxHeaderBytes) return err(absl::StrCat("header length ", header_len, " too large"));
  if (header_len > size_ - 8) {
    return err(absl::StrCat("header length ", header_len, " exceeds file size ", size_));
  }
  const std::string_view text(reinterpret_cast<const char*>(base_ + 8), header_len);
  json header = json::parse(text.begin(), text.end(), nullptr, /*allow_exceptions=*/false);
  if (header.is_discarded() || !header.is_object()) return err("header is not a JSON object");
  const uint64_t data_start = 8 + header_len;
  const uint64_t data_size = size_ - data_start;
  std::vector<std::pair<uint64_t, uint64_t>> ranges;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const json& v = it.value();
    if (name == "__metadata__") {
      if (!v.is_object()) return err("__metadata__ is not an object");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string()) return err("__metadata__ values must be strings");
        metadata_[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    auto terr = [&](const std::string& what) { return err(absl::StrCat("tensor \"", name, "\": ", what)); };
    if (!v.is_object() || !v.contains("dtype") || !v.contains("shape") || !v.contains("data_offsets")) {
      return terr("entry needs dtype, shape and data_offsets");
    }
    if (!v["dtype"].is_string()) return terr("dtype is not a string");
    auto dtype = ParseDType(v["dtype"].get<std::string>());
    if (!dtype.ok()) return terr(std::string(dtype.status().message()));
    TensorView t;
    t.name = name;
    t.dtype = *dtype;
    if (!v["shape"].is_array()) return terr("shape is not an array");
    uint64_t numel = 1;
    for (const json& d : v["shape"]) {
      if (!d.is_number_unsigned()) return terr("shape has a non-integer or negative dimension");
      const uint64_t dim = d.get<uint64_t>();
      if (dim != 0 && numel > std::numeric_limits<uint64_t>::max() / 16 / dim) {
        return terr("shape overflows");
      }
      numel *= dim;
      t.shape.push_back(static_cast<int64_t>(dim));
    }
    const json& off = v["data_offsets"];
    if (!off.is_array() || off.size() != 2 || !off[0].is_number_unsigned() ||
        !off[1].is_number_unsigned()) {
      return terr("data_offsets must be two non-negative integers");
    }
    const uint64_t b = off[0].get<uint64_t>(), e = off[1].get<uint64_t>();
    if (b > e || e > data_size) {
      return terr(absl::StrCat("data_offsets [", b, ", ", e, ") outside the data section of ",
                               data_size, " bytes"));
    }
    if (e - b != numel * DTypeSize(t.dtype)) {
      return terr(absl::StrCat("data_offsets span ", e - b, " bytes but shape needs ",
                               numel * DTypeSize(t.dtype)));
    }
    t.data = base_ + data_start + b;
    t.nbytes = e - b;
    ranges.push_back({b, e});
    tensors_.emplace(name, std::move(t));
  }
  std::sort(ranges.begin(), ranges.end());
  for (size_t i = 1; i < ranges.size(); ++i) {
    if (ranges[i].first < ranges[i - 1].second) return err("tensor data ranges overlap");
  }
  return absl::OkStatus();
}

const TensorView* SafetensorsFile::Find(std::string_view name) const {
  auto it = tensors_.find(std::string(name));
  return it == tensors_.end() ? nullptr : &it->second;
}

absl::StatusOr<std::string> ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open ", path));
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

absl::StatusOr<std::unique_ptr<Checkpoint>> Checkpoint::OpenDir(const std::string& dir) {
  namespace fs = std::filesystem;
  auto ckpt = std::make_unique<Checkpoint>();
  const fs::path index_path = fs::path(dir) / "model.safetensors.index.json";
  const fs::path single_path = fs::path(dir) / "model.safetensors";
  std::vector<std::string> shard_files;
  std::map<std::string, std::string> weight_map;
  if (Exists(index_path)) {
    ASSIGN_OR_RETURN(std::string text, ReadFile(index_path.string()));
    json idx = json::parse(text, nullptr, false);
    if (idx.is_discarded() || !idx.contains("weight_map") || !idx["weight_map"].is_object()) {
      return absl::InvalidArgumentError(
          absl::StrCat(index_path.string(), ": not a JSON object with a weight_map"));
    }
    std::set<std::string> files;
    for (auto it = idx["weight_map"].begin(); it != idx["weight_map"].end(); ++it) {
      if (!it.value().is_string()) {
        return absl::InvalidArgumentError(absl::StrCat(index_path.string(), ": weight_map[\"",
                                                       it.key(), "\"] is not a file name"));
      }
      const std::string f = it.value().get<std::string>();
      if (f.empty() || f == "." || f == ".." || f.find('/') != std::string::npos ||
          f.size() > 255) {  // one file of `dir` (NAME_MAX)
        return absl::InvalidArgumentError(absl::StrCat(index_path.string(), ": bad shard name ", f));
      }
      weight_map[it.key()] = f;
      files.insert(f);
    }
    shard_files.assign(files.begin(), files.end());
  } else if (Exists(single_path)) {
    shard_files.push_back("model.safetensors");
  } else {
    return absl::NotFoundError(absl::StrCat("no model.safetensors or model.safetensors.index.json in ",
                                            dir));
  }
  for (const std::string& f : shard_files) {  // every shard must exist before any is parsed
    if (!Exists(fs::path(dir) / f)) {
      return absl::NotFoundError(absl::StrCat("checkpoint shard ", f, " listed by the index is missing in ", dir));
    }
  }
  for (const std::string& f : shard_files) {
    ASSIGN_OR_RETURN(auto file, SafetensorsFile::Open((fs::path(dir) / f).string()));
    for (const auto& [name, view] : file->tensors()) {
      if (!weight_map.empty()) {
        auto it = weight_map.find(name);
        if (it == weight_map.end() || it->second != f) {
          return absl::InvalidArgumentError(absl::StrCat("tensor \"", name, "\" found in shard ", f,
                                                         " but the index does not place it there"));
        }
      }
      if (!ckpt->index_.emplace(name, &view).second) {
        return absl::InvalidArgumentError(absl::StrCat("tensor \"", name, "\" appears twice"));
      }
    }
    ckpt->files_.push_back(std::move(file));
  }
  for (const auto& [name, f] : weight_map) {
    if (!ckpt->index_.count(name)) {
      return absl::InvalidArgumentError(
          absl::StrCat("index lists tensor \"", name, "\" in ", f, " but the shard lacks it"));
    }
  }
  return ckpt;
}

const TensorView* Checkpoint::Find(std::string_view name) const {
  auto it = index_.find(std::string(name));
  return it == index_.end() ? nullptr : it->second;
}

absl::StatusOr<std::string> ReadGzipFile(const std::string& path) {
  gzFile f = gzopen(path.c_str(), "rb");
  if (f == nullptr) return absl::NotFoundError(absl::StrCat("cannot open ", path));
  std::string out;
  char buf[1 << 16];
  int n;
  while ((n = gzread(f, buf, sizeof(buf))) > 0) out.append(buf, n);
  int errnum = 0;
  const char* msg = gzerror(f, &errnum);
  const bool failed = n < 0 || (errnum != Z_OK && errnum != Z_STREAM_END);
  const std::string message = failed ? msg : "";
  gzclose(f);
  if (failed) return absl::DataLossError(absl::StrCat("gzip ", path, ": ", message));
  return out;
}

absl::StatusOr<std::vector<float>> ToFloat32(const TensorView& t) {
  const int64_t n = t.numel();
  std::vector<float> out(static_cast<size_t>(n));
  switch (t.dtype) {
    case DType::kF32:
      std::memcpy(out.data(), t.data, n * 4);
      break;
    case DType::kBF16:
      for (int64_t i = 0; i < n; ++i) {
        uint16_t h;
        std::memcpy(&h, t.data + 2 * i, 2);
        out[i] = Bf16ToF32(h);
      }
      break;
    case DType::kF16:
      for (int64_t i = 0; i < n; ++i) {
        uint16_t h;
        std::memcpy(&h, t.data + 2 * i, 2);
        out[i] = F16ToF32(h);
      }
      break;
    case DType::kF64:
      for (int64_t i = 0; i < n; ++i) {
        double d;
        std::memcpy(&d, t.data + 8 * i, 8);
        out[i] = static_cast<float>(d);
      }
      break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("tensor \"", t.name, "\" has dtype ",
                                                     DTypeName(t.dtype), ", not a float type"));
  }
  return out;
}

}  // namespace vla::checkpoint
