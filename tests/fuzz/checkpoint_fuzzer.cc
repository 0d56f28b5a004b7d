// libFuzzer target: bytes as a checkpoint directory, through the loader's real entry points:
// LoadOpenVlaConfig (config.json + dataset_statistics.json), Checkpoint::OpenDir (the index
// json, every safetensors header, mmap), ToFloat32 of every float tensor, and the tensor table
// the config implies (RequiredTensors / UnusedTensors). The files are written to a private
// directory under /dev/shm (tmpfs) for each input.
//
// Input: sections separated by the line "@@@@" ("\n@@@@\n"): config.json,
// dataset_statistics.json, model.safetensors.index.json, then one file per section whose first
// line is its name (model.safetensors, or the shard names the index lists). An empty
// section (or a missing one) writes no file.
#include <unistd.h>

#include <cctype>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <string_view>
#include <vector>

#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/checkpoint/tensor_table.h"

namespace {
namespace fs = std::filesystem;
namespace ck = vla::checkpoint;

constexpr std::string_view kSeparator = "\n@@@@\n";

void Check(bool condition, const char* what) {
  if (!condition) {
    std::fprintf(stderr, "checkpoint_fuzzer: %s\n", what);
    std::abort();
  }
}

const fs::path& Dir() {
  static const fs::path* dir = [] {
    const fs::path base = fs::exists("/dev/shm") ? fs::path("/dev/shm") : fs::temp_directory_path();
    auto* d = new fs::path(base / ("vla-checkpoint-fuzz-" + std::to_string(getpid())));
    fs::create_directories(*d);
    std::atexit([] { std::error_code ec; fs::remove_all(*dir, ec); });
    return d;
  }();
  return *dir;
}

std::vector<std::string_view> Split(std::string_view in) {
  std::vector<std::string_view> parts;
  for (size_t at = 0;;) {
    const size_t next = in.find(kSeparator, at);
    parts.push_back(in.substr(at, next == std::string_view::npos ? std::string_view::npos : next - at));
    if (next == std::string_view::npos) return parts;
    at = next + kSeparator.size();
  }
}

// A file name the fuzzer may create: [A-Za-z0-9._-], not "." or "..", at most 64 characters.
bool SafeName(std::string_view name) {
  if (name.empty() || name.size() > 64 || name == "." || name == "..") return false;
  for (char c : name) {
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '-')) {
      return false;
    }
  }
  return true;
}

void Write(const std::string& name, std::string_view bytes) {
  std::ofstream(Dir() / name, std::ios::binary).write(bytes.data(), bytes.size());
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string_view input(reinterpret_cast<const char*>(data), size);
  std::error_code ec;
  for (const auto& entry : fs::directory_iterator(Dir())) fs::remove(entry.path(), ec);
  const std::vector<std::string_view> parts = Split(input);
  const char* fixed[] = {"config.json", "dataset_statistics.json", "model.safetensors.index.json"};
  for (size_t i = 0; i < parts.size(); ++i) {
    if (parts[i].empty()) continue;
    if (i < 3) {
      Write(fixed[i], parts[i]);
      continue;
    }
    const size_t eol = parts[i].find('\n');
    if (eol == std::string_view::npos) continue;
    const std::string_view name = parts[i].substr(0, eol);
    if (SafeName(name)) Write(std::string(name), parts[i].substr(eol + 1));
  }

  absl::StatusOr<ck::OpenVlaConfig> config = ck::LoadOpenVlaConfig(Dir().string());
  if (config.ok()) {
    const std::vector<ck::TensorSpec> required = ck::RequiredTensors(*config);
    const std::vector<ck::TensorSpec> unused = ck::UnusedTensors(*config);
    Check(!required.empty(), "a valid config requires no tensors");
  }
  absl::StatusOr<std::unique_ptr<ck::Checkpoint>> ckpt = ck::Checkpoint::OpenDir(Dir().string());
  if (ckpt.ok()) {
    for (const auto& [name, view] : (*ckpt)->tensors()) {
      for (int64_t d : view->shape) Check(d >= 0, "a tensor has a negative dimension");
      Check(view->numel() * static_cast<int64_t>(vla::DTypeSize(view->dtype)) ==
                static_cast<int64_t>(view->nbytes),
            "a tensor's bytes do not match its shape");
      absl::StatusOr<std::vector<float>> values = ck::ToFloat32(*view);
      if (values.ok()) Check(values->size() == static_cast<size_t>(view->numel()), "ToFloat32 size");
    }
  }
  return 0;
}
