#include "clients/synthetic_episode.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

namespace vla::clients {
namespace {

constexpr double kPi = 3.14159265358979323846;
// Sub-pixel precision of every drawn coordinate (OpenCV "shift"): 1/16 pixel, so the gripper
// moves smoothly instead of jumping by whole pixels.
constexpr int kShift = 4;
constexpr double kScale = 1 << kShift;
// Trajectory periods in steps.
constexpr double kPeriodX = 120.0;
constexpr double kPeriodY = 60.0;
constexpr double kPeriodGrip = 48.0;

// SplitMix64: a stateless hash, so every random-looking choice is a pure function of the
// seed and a salt.
uint64_t Mix(uint64_t x) {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

// A value in [0, 1) derived from (seed, salt).
double Unit(uint64_t seed, uint64_t salt) {
  return static_cast<double>(Mix(seed * 0x100000001b3ULL + Mix(salt)) >> 11) * 0x1.0p-53;
}

// Maps fractions of the frame to a fixed-point point for drawing with kShift.
class Canvas {
 public:
  Canvas(int width, int height) : w_(width), h_(height) {}
  cv::Point P(double fx, double fy) const {
    return cv::Point(static_cast<int>(std::lround(fx * w_ * kScale)),
                     static_cast<int>(std::lround(fy * h_ * kScale)));
  }
  cv::Size S(double fx, double fy) const {
    return cv::Size(std::max(1, static_cast<int>(std::lround(fx * w_ * kScale))),
                    std::max(1, static_cast<int>(std::lround(fy * h_ * kScale))));
  }
  // A line thickness in whole pixels (OpenCV thickness is not shifted).
  int T(double fraction_of_width) const {
    return std::max(1, static_cast<int>(std::lround(fraction_of_width * w_)));
  }

 private:
  int w_;
  int h_;
};

void FillRect(cv::Mat& img, const Canvas& c, double x0, double y0, double x1, double y1,
              const cv::Scalar& colour) {
  std::vector<cv::Point> pts = {c.P(x0, y0), c.P(x1, y0), c.P(x1, y1), c.P(x0, y1)};
  cv::fillConvexPoly(img, pts, colour, cv::LINE_AA, kShift);
}

void FillEllipse(cv::Mat& img, const Canvas& c, double cx, double cy, double rx, double ry,
                 const cv::Scalar& colour) {
  cv::ellipse(img, c.P(cx, cy), c.S(rx, ry), 0.0, 0.0, 360.0, colour, cv::FILLED, cv::LINE_AA,
              kShift);
}

// The static part of the scene: wall, table, objects. Depends only on the seed and size.
void DrawStaticScene(cv::Mat& img, const Canvas& c, uint64_t seed) {
  const int w = img.cols;
  const int h = img.rows;
  // Wall: a vertical gradient, blue-grey.
  for (int y = 0; y < h; ++y) {
    const double f = static_cast<double>(y) / h;
    img.row(y).setTo(cv::Scalar(170 - 40 * f, 180 - 40 * f, 195 - 35 * f));
  }
  // Table top: a trapezoid in perspective, wood brown, with a few darker grain lines.
  const double table_top = 0.42;
  std::vector<cv::Point> table = {c.P(0.06, table_top), c.P(0.94, table_top), c.P(1.02, 1.02),
                                  c.P(-0.02, 1.02)};
  cv::fillConvexPoly(img, table, cv::Scalar(156, 112, 72), cv::LINE_AA, kShift);
  for (int i = 0; i < 7; ++i) {
    const double v = table_top + 0.03 + (0.55 * (i + Unit(seed, 100 + i))) / 7.0;
    const double inset = 0.06 * (1.0 - (v - table_top) / (1.0 - table_top));
    const double shade = 18 + 14 * Unit(seed, 200 + i);
    cv::line(
        img, c.P(inset + 0.02, v), c.P(1.0 - inset - 0.02, v + 0.01 * (Unit(seed, 300 + i) - 0.5)),
        cv::Scalar(156 - shade, 112 - shade, 72 - shade * 0.6), c.T(0.006), cv::LINE_AA, kShift);
  }
  // Front edge of the table.
  FillRect(img, c, -0.02, 0.93, 1.02, 1.02, cv::Scalar(110, 76, 48));

  // Objects: four slots across the table, jittered by the seed; drawn back to front.
  const double jx[4] = {Unit(seed, 1), Unit(seed, 2), Unit(seed, 3), Unit(seed, 4)};
  const double jy[4] = {Unit(seed, 5), Unit(seed, 6), Unit(seed, 7), Unit(seed, 8)};
  // Red cube.
  {
    const double x = 0.16 + 0.06 * jx[0];
    const double y = 0.62 + 0.08 * jy[0];
    FillRect(img, c, x, y, x + 0.11, y + 0.11, cv::Scalar(200, 40, 38));
    FillRect(img, c, x, y - 0.03, x + 0.11, y, cv::Scalar(230, 80, 70));  // top face
  }
  // Green cylinder (a can).
  {
    const double x = 0.40 + 0.06 * jx[1];
    const double y = 0.52 + 0.06 * jy[1];
    FillRect(img, c, x - 0.045, y, x + 0.045, y + 0.16, cv::Scalar(40, 150, 60));
    FillEllipse(img, c, x, y + 0.16, 0.045, 0.018, cv::Scalar(40, 150, 60));
    FillEllipse(img, c, x, y, 0.045, 0.018, cv::Scalar(90, 200, 110));
  }
  // Blue bowl.
  {
    const double x = 0.66 + 0.06 * jx[2];
    const double y = 0.74 + 0.06 * jy[2];
    FillEllipse(img, c, x, y, 0.10, 0.045, cv::Scalar(40, 70, 190));
    FillEllipse(img, c, x, y - 0.008, 0.08, 0.03, cv::Scalar(20, 40, 120));
  }
  // Yellow block, small.
  {
    const double x = 0.80 + 0.05 * jx[3];
    const double y = 0.50 + 0.05 * jy[3];
    FillRect(img, c, x, y, x + 0.07, y + 0.06, cv::Scalar(225, 200, 40));
  }
  // A white plate near the front.
  FillEllipse(img, c, 0.50 + 0.04 * (jx[0] - 0.5), 0.86, 0.09, 0.03, cv::Scalar(235, 235, 230));
  (void)w;
}

void DrawGripper(cv::Mat& img, const Canvas& c, const GripperPose& g) {
  // Shadow on the table straight below the gripper.
  FillEllipse(img, c, g.x, std::min(0.90, g.y + 0.22), 0.07, 0.02, cv::Scalar(95, 68, 44));
  const cv::Scalar metal(88, 92, 100);
  const cv::Scalar dark(48, 50, 56);
  const cv::Scalar pad(200, 120, 30);
  // Arm from the top of the frame down to the wrist.
  FillRect(img, c, g.x - 0.025, -0.02, g.x + 0.025, g.y - 0.06, metal);
  // Wrist and palm.
  FillRect(img, c, g.x - 0.04, g.y - 0.07, g.x + 0.04, g.y - 0.04, dark);
  const double half = 0.03 + 0.045 * g.opening;
  FillRect(img, c, g.x - half - 0.015, g.y - 0.045, g.x + half + 0.015, g.y - 0.02, metal);
  // Fingers with orange pads.
  for (const double side : {-1.0, 1.0}) {
    const double fx = g.x + side * half;
    FillRect(img, c, fx - 0.012, g.y - 0.025, fx + 0.012, g.y + 0.07, dark);
    FillRect(img, c, fx - 0.012, g.y + 0.045, fx + 0.012, g.y + 0.07, pad);
  }
}

cv::Mat ToBgr(const cv::Mat& rgb) {
  cv::Mat bgr;
  if (rgb.type() == CV_8UC3) {
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  } else {
    bgr = rgb;
  }
  return bgr;
}

bool Encodable(const cv::Mat& img) {
  return !img.empty() && (img.type() == CV_8UC3 || img.type() == CV_8UC1);
}

}  // namespace

GripperPose SyntheticGripperPose(int step, uint64_t seed) {
  const double phase_x = 2 * kPi * Unit(seed, 11);
  const double phase_y = 2 * kPi * Unit(seed, 12);
  const double phase_g = 2 * kPi * Unit(seed, 13);
  const double t = static_cast<double>(step);
  GripperPose g;
  g.x = 0.5 + 0.28 * std::sin(2 * kPi * t / kPeriodX + phase_x);
  g.y = 0.40 + 0.10 * std::sin(2 * kPi * t / kPeriodY + phase_y);
  g.opening = 0.5 + 0.5 * std::sin(2 * kPi * t / kPeriodGrip + phase_g);
  return g;
}

cv::Mat SyntheticFrame(int step, int width, int height, uint64_t seed) {
  width = std::max(width, 16);
  height = std::max(height, 16);
  cv::Mat img(height, width, CV_8UC3);
  const Canvas canvas(width, height);
  DrawStaticScene(img, canvas, seed);
  DrawGripper(img, canvas, SyntheticGripperPose(step, seed));
  return img;
}

std::string EncodePng(const cv::Mat& rgb) {
  if (!Encodable(rgb)) return "";
  std::vector<uchar> buf;
  // Compression level 3: fast; the output is still lossless.
  if (!cv::imencode(".png", ToBgr(rgb), buf, {cv::IMWRITE_PNG_COMPRESSION, 3})) return "";
  return std::string(buf.begin(), buf.end());
}

std::string EncodeJpeg(const cv::Mat& rgb, int quality) {
  if (!Encodable(rgb)) return "";
  std::vector<uchar> buf;
  quality = std::clamp(quality, 1, 100);
  if (!cv::imencode(".jpg", ToBgr(rgb), buf, {cv::IMWRITE_JPEG_QUALITY, quality})) return "";
  return std::string(buf.begin(), buf.end());
}

cv::Mat DecodeToRgb(const std::string& bytes) {
  if (bytes.empty()) return cv::Mat();
  const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1, const_cast<char*>(bytes.data()));
  cv::Mat bgr = cv::imdecode(buf, cv::IMREAD_COLOR);
  if (bgr.empty()) return cv::Mat();
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}

}  // namespace vla::clients
