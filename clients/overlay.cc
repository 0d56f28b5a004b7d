#include "clients/overlay.h"

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "clients/synthetic_episode.h"

namespace vla::clients {
namespace {

constexpr int kSide = 224;
constexpr int kPatch = 14;
constexpr int kGrid = 16;
constexpr double kTintAlpha = 0.45;
constexpr int kLegendHeight = 44;

constexpr TokenRole kLegendOrder[] = {TokenRole::kReused, TokenRole::kImportant, TokenRole::kStatic,
                                      TokenRole::kRecomputed};

}  // namespace

cv::Scalar RoleColour(TokenRole role) {
  switch (role) {
    case TokenRole::kReused:
      return cv::Scalar(40, 200, 90);  // green: not recomputed
    case TokenRole::kImportant:
      return cv::Scalar(230, 50, 50);  // red: protected
    case TokenRole::kStatic:
      return cv::Scalar(240, 200, 40);  // yellow: static but computed
    case TokenRole::kRecomputed:
      return cv::Scalar(150, 150, 150);  // grey (legend only; not tinted)
  }
  return cv::Scalar(0, 0, 0);
}

const char* RoleName(TokenRole role) {
  switch (role) {
    case TokenRole::kReused:
      return "reused/dropped";
    case TokenRole::kImportant:
      return "important";
    case TokenRole::kStatic:
      return "static";
    case TokenRole::kRecomputed:
      return "recomputed";
  }
  return "?";
}

std::array<TokenRole, 256> TokenRoles(const vla::v1::StepResponse& step) {
  std::array<TokenRole, 256> roles;
  roles.fill(TokenRole::kRecomputed);
  // Later lists take precedence.
  for (uint32_t i : step.static_token_indices()) {
    if (i < 256) roles[i] = TokenRole::kStatic;
  }
  for (uint32_t i : step.important_token_indices()) {
    if (i < 256) roles[i] = TokenRole::kImportant;
  }
  for (uint32_t i : step.reused_token_indices()) {
    if (i < 256) roles[i] = TokenRole::kReused;
  }
  return roles;
}

cv::Mat ImageToRgb(const vla::v1::Image& image) {
  switch (image.data_case()) {
    case vla::v1::Image::kEncoded:
      return DecodeToRgb(image.encoded());
    case vla::v1::Image::kRaw: {
      const vla::v1::RawImage& raw = image.raw();
      if (raw.width() <= 0 || raw.height() <= 0 ||
          raw.rgb().size() != static_cast<size_t>(raw.width()) * raw.height() * 3) {
        return cv::Mat();
      }
      cv::Mat m(raw.height(), raw.width(), CV_8UC3);
      std::copy(raw.rgb().begin(), raw.rgb().end(), m.data);
      return m;
    }
    case vla::v1::Image::DATA_NOT_SET:
      break;
  }
  return cv::Mat();
}

cv::Mat RenderOverlay(const cv::Mat& rgb, const vla::v1::StepResponse& step, int scale) {
  scale = std::clamp(scale, 1, 8);
  cv::Mat frame;
  if (rgb.empty() || rgb.type() != CV_8UC3) return frame;
  if (rgb.cols == kSide && rgb.rows == kSide) {
    frame = rgb.clone();
  } else {
    cv::resize(rgb, frame, cv::Size(kSide, kSide), 0, 0, cv::INTER_CUBIC);
  }
  const std::array<TokenRole, 256> roles = TokenRoles(step);
  for (int k = 0; k < 256; ++k) {
    if (roles[k] == TokenRole::kRecomputed) continue;
    const cv::Rect r((k % kGrid) * kPatch, (k / kGrid) * kPatch, kPatch, kPatch);
    cv::Mat patch = frame(r);
    const cv::Mat tint(patch.size(), patch.type(), RoleColour(roles[k]));
    cv::addWeighted(patch, 1.0 - kTintAlpha, tint, kTintAlpha, 0.0, patch);
  }
  const int side = kSide * scale;
  cv::Mat out(side + kLegendHeight, side, CV_8UC3, cv::Scalar(255, 255, 255));
  cv::Mat image = out(cv::Rect(0, 0, side, side));
  cv::resize(frame, image, cv::Size(side, side), 0, 0, cv::INTER_NEAREST);
  const cv::Scalar grid(30, 30, 30);
  for (int g = 0; g <= kGrid; ++g) {
    const int p = std::min(g * kPatch * scale, side - 1);
    cv::line(image, cv::Point(p, 0), cv::Point(p, side - 1), grid, 1);
    cv::line(image, cv::Point(0, p), cv::Point(side - 1, p), grid, 1);
  }
  // Legend: "t=3", then a swatch and "name count" per role, wrapped to a second row if needed.
  int count[4] = {0, 0, 0, 0};
  for (TokenRole r : roles) ++count[static_cast<int>(r)];
  const double font = 0.4;
  const cv::Scalar black(0, 0, 0);
  int baseline = 0;
  const std::string t = absl::StrCat("t=", step.timestep());
  cv::putText(out, t, cv::Point(6, side + 16), cv::FONT_HERSHEY_SIMPLEX, font, black, 1,
              cv::LINE_AA);
  int lx = 6 + cv::getTextSize(t, cv::FONT_HERSHEY_SIMPLEX, font, 1, &baseline).width + 12;
  int ly = side + 6;
  for (TokenRole r : kLegendOrder) {
    const int sw = 10;
    const std::string label = absl::StrCat(RoleName(r), " ", count[static_cast<int>(r)]);
    const int w =
        sw + 3 + cv::getTextSize(label, cv::FONT_HERSHEY_SIMPLEX, font, 1, &baseline).width;
    if (lx + w > side - 4 && lx > 6) {
      lx = 6;
      ly += 18;
    }
    cv::rectangle(out, cv::Rect(lx, ly, sw, sw), RoleColour(r), cv::FILLED);
    cv::putText(out, label, cv::Point(lx + sw + 3, ly + sw), cv::FONT_HERSHEY_SIMPLEX, font, black,
                1, cv::LINE_AA);
    lx += w + 12;
  }
  return out;
}

std::string OverlayFileName(uint32_t timestep) {
  return absl::StrFormat("step_%04u.png", timestep);
}

absl::Status WriteOverlay(const std::string& dir, const vla::v1::Image& frame,
                          const vla::v1::StepResponse& step) {
  const std::string path = (std::filesystem::path(dir) / OverlayFileName(step.timestep())).string();
  const cv::Mat rgb = ImageToRgb(frame);
  if (rgb.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("overlay ", path, ": frame cannot be decoded"));
  }
  const std::string png = EncodePng(RenderOverlay(rgb, step));
  if (png.empty())
    return absl::InternalError(absl::StrCat("overlay ", path, ": PNG encoding failed"));
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(png.data(), static_cast<std::streamsize>(png.size()));
  f.close();
  if (!f) return absl::InternalError(absl::StrCat("overlay ", path, ": cannot write the file"));
  return absl::OkStatus();
}

}  // namespace vla::clients
