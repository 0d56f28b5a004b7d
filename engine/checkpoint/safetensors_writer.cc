#include "engine/checkpoint/safetensors_writer.h"

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"

namespace vla::checkpoint {
namespace {

constexpr std::string_view kMetadataKey = "__metadata__";

// Debian's Abseil keeps absl::string_view distinct from std::string_view.
absl::string_view Av(std::string_view s) { return absl::string_view(s.data(), s.size()); }

absl::StatusOr<uint64_t> NumElements(std::string_view name, const std::vector<int64_t>& shape) {
  uint64_t n = 1;
  for (int64_t d : shape) {
    if (d < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("safetensors writer: tensor \"", Av(name), "\" has a negative dimension"));
    }
    if (d != 0 && n > UINT64_MAX / static_cast<uint64_t>(d)) {
      return absl::InvalidArgumentError(
          absl::StrCat("safetensors writer: tensor \"", Av(name), "\" is too large"));
    }
    n *= static_cast<uint64_t>(d);
  }
  return n;
}

void AppendLe(uint64_t v, std::string* out) {
  for (int i = 0; i < 8; ++i) out->push_back(static_cast<char>((v >> (8 * i)) & 0xff));
}

}  // namespace

absl::Status SafetensorsWriter::Add(std::string_view name, DType dtype, std::vector<int64_t> shape,
                                    std::string_view bytes) {
  if (name.empty() || name == kMetadataKey) {
    return absl::InvalidArgumentError(
        absl::StrCat("safetensors writer: invalid tensor name \"", Av(name), "\""));
  }
  if (index_.find(name) != index_.end()) {
    return absl::AlreadyExistsError(
        absl::StrCat("safetensors writer: tensor \"", Av(name), "\" added twice"));
  }
  absl::StatusOr<uint64_t> numel = NumElements(name, shape);
  if (!numel.ok()) return numel.status();
  const uint64_t expected = *numel * DTypeSize(dtype);
  if (bytes.size() != expected) {
    return absl::InvalidArgumentError(
        absl::StrCat("safetensors writer: tensor \"", Av(name), "\" has ", bytes.size(),
                     " bytes, its ", Av(DTypeName(dtype)), " shape needs ", expected));
  }
  index_.emplace(std::string(name), tensors_.size());
  tensors_.push_back({std::string(name), dtype, std::move(shape), std::string(bytes)});
  data_bytes_ += expected;
  return absl::OkStatus();
}

absl::Status SafetensorsWriter::AddBf16(std::string_view name, std::vector<int64_t> shape,
                                        absl::Span<const float> values) {
  std::string bytes(values.size() * 2, '\0');
  for (size_t i = 0; i < values.size(); ++i) {
    const uint16_t h = F32ToBf16(values[i]);
    bytes[2 * i] = static_cast<char>(h & 0xff);
    bytes[2 * i + 1] = static_cast<char>(h >> 8);
  }
  return Add(name, DType::kBF16, std::move(shape), bytes);
}

absl::Status SafetensorsWriter::AddF32(std::string_view name, std::vector<int64_t> shape,
                                       absl::Span<const float> values) {
  std::string bytes(values.size() * 4, '\0');
  for (size_t i = 0; i < values.size(); ++i) {
    uint32_t u;
    std::memcpy(&u, &values[i], 4);
    for (int b = 0; b < 4; ++b) bytes[4 * i + b] = static_cast<char>((u >> (8 * b)) & 0xff);
  }
  return Add(name, DType::kF32, std::move(shape), bytes);
}

void SafetensorsWriter::SetMetadata(std::string_view key, std::string_view value) {
  metadata_[std::string(key)] = std::string(value);
}

absl::StatusOr<std::string> SafetensorsWriter::Serialize() const {
  std::vector<const Entry*> order;
  order.reserve(tensors_.size());
  for (const Entry& e : tensors_) order.push_back(&e);
  if (order_ == TensorOrder::kSortedByName) {
    std::sort(order.begin(), order.end(),
              [](const Entry* a, const Entry* b) { return a->name < b->name; });
  }

  nlohmann::json header = nlohmann::json::object();
  if (!metadata_.empty()) {
    nlohmann::json meta = nlohmann::json::object();
    for (const auto& [k, v] : metadata_) meta[k] = v;
    header[std::string(kMetadataKey)] = std::move(meta);
  }
  uint64_t offset = 0;
  for (const Entry* e : order) {
    const uint64_t end = offset + e->bytes.size();
    header[e->name] = {{"dtype", std::string(DTypeName(e->dtype))},
                       {"shape", e->shape},
                       {"data_offsets", {offset, end}}};
    offset = end;
  }
  std::string header_text;
  try {
    header_text = header.dump();
  } catch (const nlohmann::json::exception& ex) {  // invalid UTF-8 in a name or metadata
    return absl::InvalidArgumentError(
        absl::StrCat("safetensors writer: cannot encode header: ", ex.what()));
  }
  // The data section starts 8-byte aligned: pad the header with spaces (valid JSON whitespace).
  header_text.append((8 - header_text.size() % 8) % 8, ' ');

  std::string out;
  out.reserve(8 + header_text.size() + offset);
  AppendLe(header_text.size(), &out);
  out += header_text;
  for (const Entry* e : order) out += e->bytes;
  return out;
}

absl::Status SafetensorsWriter::WriteFile(const std::string& path) const {
  absl::StatusOr<std::string> bytes = Serialize();
  if (!bytes.ok()) return bytes.status();
  return WriteFileAtomically(path, *bytes);
}

absl::Status WriteFileAtomically(const std::string& path, std::string_view bytes) {
  const std::string tmp = path + ".tmp";
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  if (f == nullptr) {
    return absl::InternalError(absl::StrCat("cannot create ", tmp, ": ", std::strerror(errno)));
  }
  const bool wrote = std::fwrite(bytes.data(), 1, bytes.size(), f) == bytes.size();
  const int write_errno = errno;
  if (std::fclose(f) != 0 || !wrote) {
    std::remove(tmp.c_str());
    return absl::InternalError(
        absl::StrCat("cannot write ", tmp, ": ", std::strerror(wrote ? errno : write_errno)));
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp.c_str());
    return absl::InternalError(
        absl::StrCat("cannot rename ", tmp, " to ", path, ": ", std::strerror(e)));
  }
  return absl::OkStatus();
}

}  // namespace vla::checkpoint
