// The synthetic episode's frame (clients/synthetic_episode.h: static scene, moving gripper) as
// the engine's RgbImage, for the tests that drive the pipeline or the engine worker.
#pragma once

#include <opencv2/core.hpp>

#include "clients/synthetic_episode.h"
#include "engine/openvla/preprocess.h"

namespace vla::test {

// Frame `step` of the synthetic episode, `side` x `side` RGB.
inline openvla::RgbImage SyntheticRgbFrame(int step, int side = 224) {
  const cv::Mat m = clients::SyntheticFrame(step, side, side);
  openvla::RgbImage im;
  im.width = m.cols;
  im.height = m.rows;
  im.pixels.assign(m.data, m.data + m.total() * 3);
  return im;
}

}  // namespace vla::test
