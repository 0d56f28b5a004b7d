// Tests of the synthetic episode generator (clients/synthetic_episode.h).
#include "clients/synthetic_episode.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <opencv2/core.hpp>
#include <set>
#include <thread>
#include <vector>

namespace vla::clients {
namespace {

bool SamePixels(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0;
}

// Fraction of the 16x16 grid of 14x14 patches of two 224x224 frames that are byte-identical.
double IdenticalPatchFraction(const cv::Mat& a, const cv::Mat& b) {
  int same = 0;
  for (int py = 0; py < 16; ++py) {
    for (int px = 0; px < 16; ++px) {
      const cv::Rect r(px * 14, py * 14, 14, 14);
      if (cv::norm(a(r), b(r), cv::NORM_INF) == 0) ++same;
    }
  }
  return same / 256.0;
}

TEST(SyntheticFrameTest, ShapeAndType) {
  const cv::Mat f = SyntheticFrame(0);
  EXPECT_EQ(f.type(), CV_8UC3);
  EXPECT_EQ(f.cols, 224);
  EXPECT_EQ(f.rows, 224);
  const cv::Mat g = SyntheticFrame(3, 320, 240, 7);
  EXPECT_EQ(g.cols, 320);
  EXPECT_EQ(g.rows, 240);
  EXPECT_EQ(SyntheticFrame(0, 1, 1).cols, 16) << "sizes are clamped to 16";
}

TEST(SyntheticFrameTest, SameArgumentsGiveTheSamePixels) {
  for (int step : {0, 1, 17, -5, 1000}) {
    for (uint64_t seed : {0ull, 1ull, 0xdeadbeefull}) {
      EXPECT_TRUE(
          SamePixels(SyntheticFrame(step, 224, 224, seed), SyntheticFrame(step, 224, 224, seed)))
          << step << " " << seed;
    }
  }
}

TEST(SyntheticFrameTest, DeterministicAcrossThreadsAndCallOrder) {
  std::vector<cv::Mat> reference;
  for (int t = 0; t < 8; ++t) reference.push_back(SyntheticFrame(t));
  std::vector<cv::Mat> threaded(8);
  std::vector<std::thread> threads;
  for (int t = 7; t >= 0; --t) {
    threads.emplace_back([t, &threaded] { threaded[t] = SyntheticFrame(t); });
  }
  for (std::thread& th : threads) th.join();
  for (int t = 0; t < 8; ++t) EXPECT_TRUE(SamePixels(reference[t], threaded[t])) << t;
}

TEST(SyntheticFrameTest, ChannelSumsLookLikeAScene) {
  const cv::Scalar sum = cv::sum(SyntheticFrame(0));
  const cv::Scalar sum5 = cv::sum(SyntheticFrame(5, 224, 224, 3));
  // Channel sums are sizeable and distinct: a real, colourful scene.
  EXPECT_GT(sum[0], 224 * 224 * 40.0);
  EXPECT_NE(sum[0], sum[1]);
  EXPECT_NE(sum[1], sum[2]);
  EXPECT_NE(sum, sum5);
}

TEST(SyntheticFrameTest, MostOfTheFrameIsStaticBetweenSteps) {
  for (int t = 0; t < 30; ++t) {
    const cv::Mat a = SyntheticFrame(t);
    const cv::Mat b = SyntheticFrame(t + 1);
    EXPECT_FALSE(SamePixels(a, b)) << "the gripper must move at step " << t;
    const double same = IdenticalPatchFraction(a, b);
    EXPECT_GE(same, 0.6) << "step " << t;
    EXPECT_LE(same, 0.98) << "step " << t;
  }
}

TEST(SyntheticFrameTest, SeedsChangeTheScene) {
  EXPECT_FALSE(SamePixels(SyntheticFrame(0, 224, 224, 0), SyntheticFrame(0, 224, 224, 1)));
}

TEST(SyntheticFrameTest, SceneIsColourful) {
  const cv::Mat f = SyntheticFrame(0);
  std::set<uint32_t> colours;
  for (int y = 0; y < f.rows; y += 2) {
    for (int x = 0; x < f.cols; x += 2) {
      const cv::Vec3b p = f.at<cv::Vec3b>(y, x);
      colours.insert((p[0] >> 4) << 8 | (p[1] >> 4) << 4 | (p[2] >> 4));
    }
  }
  EXPECT_GE(colours.size(), 12u);
  // The red cube is red in RGB order (not BGR): some pixel has R high and B low.
  bool red = false;
  for (int y = 0; y < f.rows && !red; ++y) {
    for (int x = 0; x < f.cols && !red; ++x) {
      const cv::Vec3b p = f.at<cv::Vec3b>(y, x);
      red = p[0] > 180 && p[1] < 70 && p[2] < 70;
    }
  }
  EXPECT_TRUE(red);
}

TEST(SyntheticGripperPoseTest, SmoothAndInsideTheFrame) {
  for (int t = -50; t < 300; ++t) {
    const GripperPose a = SyntheticGripperPose(t);
    const GripperPose b = SyntheticGripperPose(t + 1);
    EXPECT_GT(a.x, 0.0);
    EXPECT_LT(a.x, 1.0);
    EXPECT_GT(a.y, 0.0);
    EXPECT_LT(a.y, 1.0);
    EXPECT_GE(a.opening, 0.0);
    EXPECT_LE(a.opening, 1.0);
    EXPECT_LE(std::hypot(b.x - a.x, b.y - a.y), 0.02) << t;
  }
}

TEST(EncodeTest, PngRoundTripIsLossless) {
  const cv::Mat f = SyntheticFrame(4);
  const std::string png = EncodePng(f);
  ASSERT_GT(png.size(), 8u);
  EXPECT_EQ(png.substr(1, 3), "PNG");
  EXPECT_TRUE(SamePixels(DecodeToRgb(png), f));
  EXPECT_EQ(EncodePng(f), png) << "encoding is deterministic";
}

TEST(EncodeTest, JpegRoundTripIsClose) {
  const cv::Mat f = SyntheticFrame(4);
  const std::string jpg = EncodeJpeg(f, 95);
  ASSERT_GT(jpg.size(), 2u);
  EXPECT_EQ(static_cast<unsigned char>(jpg[0]), 0xff);
  EXPECT_EQ(static_cast<unsigned char>(jpg[1]), 0xd8);
  const cv::Mat back = DecodeToRgb(jpg);
  ASSERT_EQ(back.size(), f.size());
  cv::Mat diff;
  cv::absdiff(back, f, diff);
  EXPECT_LT(cv::mean(diff)[0], 4.0);
  // Colour order survives the round trip (a BGR swap would move the red channel a lot).
  EXPECT_NEAR(cv::mean(back)[0], cv::mean(f)[0], 2.0);
}

TEST(EncodeTest, BadInputGivesEmptyResults) {
  EXPECT_TRUE(EncodePng(cv::Mat()).empty());
  EXPECT_TRUE(EncodeJpeg(cv::Mat(4, 4, CV_32FC3)).empty());
  EXPECT_TRUE(DecodeToRgb("").empty());
  EXPECT_TRUE(DecodeToRgb("not an image").empty());
}

}  // namespace
}  // namespace vla::clients
