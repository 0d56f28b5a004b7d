#include "server/image_decoder.h"

#include <cstring>
#include <exception>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"

namespace vla::server {
namespace {

uint32_t Be32(const unsigned char* p) {
  return (uint32_t{p[0]} << 24) | (uint32_t{p[1]} << 16) | (uint32_t{p[2]} << 8) | p[3];
}

absl::Status Bad(std::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat("image: ", std::string(what)));
}

absl::StatusOr<ImageHeader> ReadPng(std::string_view b) {
  // 8-byte signature, then the IHDR chunk: length(4)=13, "IHDR", width(4), height(4), ...
  if (b.size() < 8 + 8 + 13) return Bad("PNG is truncated before the end of IHDR");
  const auto* p = reinterpret_cast<const unsigned char*>(b.data());
  if (Be32(p + 8) != 13 || std::memcmp(p + 12, "IHDR", 4) != 0) {
    return Bad("PNG does not start with an IHDR chunk");
  }
  const uint32_t w = Be32(p + 16), h = Be32(p + 20);
  if (w == 0 || h == 0 || w > 0x7fffffffu || h > 0x7fffffffu) return Bad("PNG has an invalid size");
  return ImageHeader{ImageFormat::kPng, static_cast<int>(w), static_cast<int>(h)};
}

absl::StatusOr<ImageHeader> ReadJpeg(std::string_view b) {
  const auto* p = reinterpret_cast<const unsigned char*>(b.data());
  size_t i = 2;  // after SOI
  while (i + 4 <= b.size()) {
    if (p[i] != 0xFF) return Bad("JPEG marker expected");
    while (i < b.size() && p[i] == 0xFF) ++i;  // fill bytes
    if (i >= b.size()) break;
    const unsigned char m = p[i++];
    if (m == 0xD8 || m == 0x01 || (m >= 0xD0 && m <= 0xD7)) continue;  // no length
    if (m == 0xD9 || m == 0xDA) return Bad("JPEG has no frame header before the scan");
    if (i + 2 > b.size()) break;
    const size_t len = (size_t{p[i]} << 8) | p[i + 1];
    if (len < 2) return Bad("JPEG segment length is invalid");
    const bool sof = m >= 0xC0 && m <= 0xCF && m != 0xC4 && m != 0xC8 && m != 0xCC;
    if (sof) {
      if (i + 7 > b.size() || len < 7) break;
      const int h = (p[i + 3] << 8) | p[i + 4], w = (p[i + 5] << 8) | p[i + 6];
      if (w == 0 || h == 0) return Bad("JPEG has a zero dimension");
      return ImageHeader{ImageFormat::kJpeg, w, h};
    }
    i += len;
  }
  return Bad("JPEG is truncated before its frame header");
}

absl::Status CheckLimits(int w, int h, const ImageLimits& limits) {
  if (w > limits.max_side || h > limits.max_side ||
      static_cast<int64_t>(w) * h > limits.max_pixels) {
    return Bad(absl::StrCat(w, "x", h, " exceeds the server limit of ", limits.max_side,
                            " per side and ", limits.max_pixels, " pixels"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<ImageHeader> ReadImageHeader(std::string_view b) {
  static constexpr unsigned char kPngSig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  if (b.size() >= 8 && std::memcmp(b.data(), kPngSig, 8) == 0) return ReadPng(b);
  if (b.size() >= 3 && static_cast<unsigned char>(b[0]) == 0xFF &&
      static_cast<unsigned char>(b[1]) == 0xD8 && static_cast<unsigned char>(b[2]) == 0xFF) {
    return ReadJpeg(b);
  }
  if (b.empty()) return Bad("encoded image is empty");
  return Bad("encoded bytes are neither PNG nor JPEG (unknown magic bytes)");
}

absl::StatusOr<openvla::RgbImage> DecodeImage(std::string_view bytes, const ImageLimits& limits) {
  absl::StatusOr<ImageHeader> header = ReadImageHeader(bytes);
  if (!header.ok()) return header.status();
  if (absl::Status s = CheckLimits(header->width, header->height, limits); !s.ok()) return s;
  cv::Mat bgr;
  try {
    const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1,
                      const_cast<char*>(bytes.data()));
    bgr = cv::imdecode(buf, cv::IMREAD_COLOR);
  } catch (const std::exception& e) {
    return Bad(absl::StrCat("cannot be decoded: ", e.what()));
  }
  if (bgr.empty()) return Bad("cannot be decoded (corrupt or truncated data)");
  if (bgr.cols != header->width || bgr.rows != header->height) {
    return Bad("decoded size differs from the header");
  }
  openvla::RgbImage out;
  out.width = bgr.cols;
  out.height = bgr.rows;
  out.pixels.resize(static_cast<size_t>(out.width) * out.height * 3);
  cv::Mat rgb(out.height, out.width, CV_8UC3, out.pixels.data());
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return out;
}

absl::StatusOr<openvla::RgbImage> RawImage(std::string_view rgb, int width, int height,
                                           const ImageLimits& limits) {
  if (width <= 0 || height <= 0) return Bad("raw width and height must be positive");
  if (absl::Status s = CheckLimits(width, height, limits); !s.ok()) return s;
  if (rgb.size() != static_cast<size_t>(width) * height * 3) {
    return Bad(absl::StrCat("raw buffer has ", rgb.size(), " bytes, ", width, "x", height,
                            " RGB needs ", static_cast<size_t>(width) * height * 3));
  }
  openvla::RgbImage out;
  out.width = width;
  out.height = height;
  out.pixels.assign(rgb.begin(), rgb.end());
  return out;
}

}  // namespace vla::server
