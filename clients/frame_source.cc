#include "clients/frame_source.h"

#include <algorithm>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <memory>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <optional>
#include <sstream>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "clients/synthetic_episode.h"

namespace vla::clients {
namespace {

namespace fs = std::filesystem;

// Converts an RGB CV_8UC3 frame to a wire image.
absl::StatusOr<vla::v1::Image> ToWire(const cv::Mat& rgb, WireEncoding encoding) {
  vla::v1::Image image;
  switch (encoding) {
    case WireEncoding::kPng:
    case WireEncoding::kJpeg: {
      std::string bytes = encoding == WireEncoding::kPng ? EncodePng(rgb) : EncodeJpeg(rgb, 95);
      if (bytes.empty()) return absl::InternalError("image: encoding a frame failed");
      image.set_encoded(std::move(bytes));
      return image;
    }
    case WireEncoding::kRaw: {
      cv::Mat contiguous = rgb.isContinuous() ? rgb : rgb.clone();
      vla::v1::RawImage* raw = image.mutable_raw();
      raw->set_width(contiguous.cols);
      raw->set_height(contiguous.rows);
      raw->set_rgb(reinterpret_cast<const char*>(contiguous.data),
                   contiguous.total() * contiguous.elemSize());
      return image;
    }
  }
  return absl::InternalError("image: unknown wire encoding");
}

class SyntheticSource : public FrameSource {
 public:
  explicit SyntheticSource(const FrameSourceOptions& options) : options_(options) {}
  absl::StatusOr<std::optional<vla::v1::Image>> Next() override {
    const cv::Mat rgb = SyntheticFrame(step_++, options_.synthetic_width, options_.synthetic_height,
                                       options_.synthetic_seed);
    absl::StatusOr<vla::v1::Image> image = ToWire(rgb, options_.encoding);
    if (!image.ok()) return image.status();
    return std::optional<vla::v1::Image>(std::move(*image));
  }
  int64_t size() const override { return -1; }
  std::string description() const override {
    return absl::StrCat("synthetic (seed ", options_.synthetic_seed, ", ", options_.synthetic_width,
                        "x", options_.synthetic_height, ")");
  }

 private:
  FrameSourceOptions options_;
  int step_ = 0;
};

class DirectorySource : public FrameSource {
 public:
  DirectorySource(std::string dir, std::vector<std::string> files)
      : dir_(std::move(dir)), files_(std::move(files)) {}
  absl::StatusOr<std::optional<vla::v1::Image>> Next() override {
    if (next_ >= files_.size()) return std::optional<vla::v1::Image>();
    absl::StatusOr<std::string> bytes = ReadFileBytes(files_[next_++]);
    if (!bytes.ok()) return bytes.status();
    vla::v1::Image image;
    image.set_encoded(std::move(*bytes));
    return std::optional<vla::v1::Image>(std::move(image));
  }
  int64_t size() const override { return static_cast<int64_t>(files_.size()); }
  std::string description() const override {
    return absl::StrCat("dir ", dir_, " (", files_.size(), " files)");
  }

 private:
  std::string dir_;
  std::vector<std::string> files_;
  size_t next_ = 0;
};

class VideoSource : public FrameSource {
 public:
  VideoSource(std::string path, std::unique_ptr<cv::VideoCapture> cap, WireEncoding encoding)
      : path_(std::move(path)), cap_(std::move(cap)), encoding_(encoding) {
    const double n = cap_->get(cv::CAP_PROP_FRAME_COUNT);
    frames_ = n > 0 ? static_cast<int64_t>(n) : -1;
  }
  absl::StatusOr<std::optional<vla::v1::Image>> Next() override {
    cv::Mat frame;
    if (!cap_->read(frame) || frame.empty()) return std::optional<vla::v1::Image>();
    cv::Mat rgb;
    if (frame.channels() == 1) {
      cv::cvtColor(frame, rgb, cv::COLOR_GRAY2RGB);
    } else if (frame.channels() == 4) {
      cv::cvtColor(frame, rgb, cv::COLOR_BGRA2RGB);
    } else {
      cv::cvtColor(frame, rgb, cv::COLOR_BGR2RGB);
    }
    if (rgb.depth() != CV_8U) rgb.convertTo(rgb, CV_8U);
    absl::StatusOr<vla::v1::Image> image = ToWire(rgb, encoding_);
    if (!image.ok()) return image.status();
    return std::optional<vla::v1::Image>(std::move(*image));
  }
  int64_t size() const override { return frames_; }
  std::string description() const override {
    return absl::StrCat("video ", path_,
                        frames_ >= 0 ? absl::StrCat(" (", frames_, " frames)") : std::string());
  }

 private:
  std::string path_;
  std::unique_ptr<cv::VideoCapture> cap_;
  WireEncoding encoding_;
  int64_t frames_;
};

bool HasImageExtension(const fs::path& p) {
  const std::string ext = absl::AsciiStrToLower(p.extension().string());
  for (const char* e : {".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff"}) {
    if (ext == e) return true;
  }
  return false;
}

}  // namespace

absl::StatusOr<WireEncoding> ParseWireEncoding(const std::string& name) {
  const std::string n = absl::AsciiStrToLower(name);
  if (n == "png") return WireEncoding::kPng;
  if (n == "jpeg" || n == "jpg") return WireEncoding::kJpeg;
  if (n == "raw") return WireEncoding::kRaw;
  return absl::InvalidArgumentError(
      absl::StrCat("unknown image encoding \"", name, "\"; known: png jpeg raw"));
}

absl::StatusOr<std::string> ReadFileBytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open file ", path));
  std::ostringstream ss;
  ss << in.rdbuf();
  if (in.bad()) return absl::InvalidArgumentError(absl::StrCat("cannot read file ", path));
  return ss.str();
}

absl::StatusOr<std::unique_ptr<FrameSource>> OpenFrameSource(const std::string& spec,
                                                             const FrameSourceOptions& options) {
  if (spec == "synthetic" || absl::StartsWith(spec, "synthetic:")) {
    FrameSourceOptions o = options;
    if (spec != "synthetic" &&
        !absl::SimpleAtoi(spec.substr(std::string("synthetic:").size()), &o.synthetic_seed)) {
      return absl::InvalidArgumentError(
          absl::StrCat("frames: bad synthetic seed in \"", spec, "\" (want synthetic:N)"));
    }
    return std::unique_ptr<FrameSource>(new SyntheticSource(o));
  }
  std::error_code ec;
  const fs::path path(spec);
  if (!fs::exists(path, ec)) {
    return absl::NotFoundError(absl::StrCat("frames: no such file or directory: ", spec));
  }
  if (fs::is_directory(path, ec)) {
    std::vector<std::string> files;
    for (const fs::directory_entry& e : fs::directory_iterator(path, ec)) {
      if (e.is_regular_file(ec) && HasImageExtension(e.path())) files.push_back(e.path().string());
    }
    if (ec) {
      return absl::InvalidArgumentError(
          absl::StrCat("frames: cannot list directory ", spec, ": ", ec.message()));
    }
    if (files.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat("frames: directory ", spec, " holds no image files"));
    }
    std::sort(files.begin(), files.end());
    return std::unique_ptr<FrameSource>(new DirectorySource(spec, std::move(files)));
  }
  auto cap = std::make_unique<cv::VideoCapture>(spec);
  if (!cap->isOpened()) {
    return absl::InvalidArgumentError(
        absl::StrCat("frames: OpenCV cannot open ", spec, " as a video"));
  }
  return std::unique_ptr<FrameSource>(new VideoSource(spec, std::move(cap), options.encoding));
}

}  // namespace vla::clients
