// Where an episode's camera frames come from: a directory of image files, a video file, or the
// synthetic generator. Each frame is returned ready to send as a vla.v1.Image.
#ifndef VLA_CLIENTS_FRAME_SOURCE_H_
#define VLA_CLIENTS_FRAME_SOURCE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

// How frames that are not already encoded files (video, synthetic) go on the wire.
enum class WireEncoding {
  kPng,   // Lossless PNG (default).
  kJpeg,  // JPEG, quality 95.
  kRaw,   // RawImage RGB.
};
absl::StatusOr<WireEncoding> ParseWireEncoding(const std::string& name);

// Options of OpenFrameSource.
struct FrameSourceOptions {
  WireEncoding encoding = WireEncoding::kPng;
  // Size and seed of synthetic frames.
  int synthetic_width = 224;
  int synthetic_height = 224;
  uint64_t synthetic_seed = 0;
};

// A sequence of frames. Not thread-safe.
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  // The next frame, std::nullopt at the end of the source, or an error naming the file.
  virtual absl::StatusOr<std::optional<vla::v1::Image>> Next() = 0;
  // Number of frames, or -1 when unknown or unbounded.
  virtual int64_t size() const = 0;
  // A short human-readable description, e.g. "dir /data/ep1 (40 files)".
  virtual std::string description() const = 0;
};

// Opens `spec`:
//  - "synthetic" (or "synthetic:SEED"): SyntheticFrame(0), (1), ... forever;
//  - a directory: its regular files with an image extension (.png .jpg .jpeg .bmp .webp .tif
//    .tiff, case-insensitive), sorted by name, each sent as its file bytes unchanged;
//  - any other path: a video file opened with cv::VideoCapture, frames converted to RGB and
//    encoded per options.encoding.
// NOT_FOUND if the path does not exist, INVALID_ARGUMENT if it cannot be read as frames.
absl::StatusOr<std::unique_ptr<FrameSource>> OpenFrameSource(
    const std::string& spec, const FrameSourceOptions& options = FrameSourceOptions());

// Reads a whole file into memory; NOT_FOUND / INVALID_ARGUMENT naming the path on failure.
absl::StatusOr<std::string> ReadFileBytes(const std::string& path);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_FRAME_SOURCE_H_
