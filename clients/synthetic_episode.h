// A deterministic synthetic robot episode: an OpenCV-drawn table scene with a few coloured
// objects and a gripper moving along a smooth trajectory. Consecutive frames differ only
// around the gripper (and its shadow), so most of the frame is static from step to step —
// the situation token reuse exploits.
//
// Depends only on OpenCV and the standard library so that tests, the client and benchmarks
// can all share it.
#ifndef VLA_CLIENTS_SYNTHETIC_EPISODE_H_
#define VLA_CLIENTS_SYNTHETIC_EPISODE_H_

#include <cstdint>
#include <opencv2/core.hpp>
#include <string>

namespace vla::clients {

// The gripper's centre at `step`, in fractions of the frame width and height (both in
// (0, 1)). A smooth closed curve: the centre moves by at most ~2 % of the frame per step.
struct GripperPose {
  double x;        // Centre, fraction of the width.
  double y;        // Centre, fraction of the height.
  double opening;  // Finger opening in [0, 1].
};
GripperPose SyntheticGripperPose(int step, uint64_t seed = 0);

// Returns frame `step` of the synthetic episode `seed` as an RGB (not BGR) CV_8UC3 image of
// width x height (both must be >= 16; smaller values are clamped to 16). Pure function: the
// same arguments always give the same pixels, on any thread, with no shared RNG state.
// Negative steps are allowed (the trajectory is periodic).
cv::Mat SyntheticFrame(int step, int width = 224, int height = 224, uint64_t seed = 0);

// Encodes an RGB CV_8UC3 (or grey CV_8UC1) image as a PNG / JPEG file. Returns an empty string
// if `rgb` is empty, of another type, or the encoder fails.
std::string EncodePng(const cv::Mat& rgb);
std::string EncodeJpeg(const cv::Mat& rgb, int quality = 90);

// Decodes a PNG / JPEG file into an RGB CV_8UC3 image; an empty Mat on failure.
cv::Mat DecodeToRgb(const std::string& bytes);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_SYNTHETIC_EPISODE_H_
