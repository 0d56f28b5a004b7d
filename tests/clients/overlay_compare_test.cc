// The client's overlay pictures (clients/overlay.h) and policy comparison figures
// (clients/policy_compare.h), without a server.
#include <gtest/gtest.h>

#include <opencv2/core.hpp>
#include <vector>

#include "clients/overlay.h"
#include "clients/policy_compare.h"
#include "clients/synthetic_episode.h"

namespace vla::clients {
namespace {

vla::v1::StepResponse Reply(std::vector<uint32_t> reused, std::vector<uint32_t> important,
                            std::vector<uint32_t> stat) {
  vla::v1::StepResponse r;
  r.set_timestep(3);
  for (uint32_t i : reused) r.add_reused_token_indices(i);
  for (uint32_t i : important) r.add_important_token_indices(i);
  for (uint32_t i : stat) r.add_static_token_indices(i);
  r.mutable_stats()->set_reused_tokens(static_cast<uint32_t>(reused.size()));
  r.mutable_stats()->set_recomputed_tokens(256 - static_cast<uint32_t>(reused.size()));
  return r;
}

TEST(OverlayTest, RolesTakeReusedThenImportantThenStatic) {
  // 5 is static and reused; 6 static and important; 7 static only; 300 is out of range.
  const auto roles = TokenRoles(Reply({5}, {6, 9}, {5, 6, 7, 300}));
  EXPECT_EQ(roles[5], TokenRole::kReused);
  EXPECT_EQ(roles[6], TokenRole::kImportant);
  EXPECT_EQ(roles[7], TokenRole::kStatic);
  EXPECT_EQ(roles[9], TokenRole::kImportant);
  EXPECT_EQ(roles[0], TokenRole::kRecomputed);
}

TEST(OverlayTest, PatchesAreTintedByRoleAndTheRestIsTheFrame) {
  const cv::Mat frame(224, 224, CV_8UC3, cv::Scalar(100, 100, 100));
  const cv::Mat out = RenderOverlay(frame, Reply({0}, {17}, {0, 17, 34}), 2);
  ASSERT_EQ(out.type(), CV_8UC3);
  EXPECT_EQ(out.cols, 448);
  EXPECT_GT(out.rows, 448);
  // Centres of patches 0 (row 0, col 0), 17 (row 1, col 1), 34 (row 2, col 2), 51 (plain).
  const auto centre = [&out](int k) {
    return out.at<cv::Vec3b>((k / 16) * 28 + 14, (k % 16) * 28 + 14);
  };
  const cv::Vec3b reused = centre(0), important = centre(17), stat = centre(34), plain = centre(51);
  EXPECT_EQ(plain, cv::Vec3b(100, 100, 100));
  EXPECT_GT(reused[1], reused[0] + 40) << "reused: green";
  EXPECT_GT(important[0], important[1] + 40) << "important: red";
  EXPECT_GT(stat[0], 120);
  EXPECT_GT(stat[1], 120);
  EXPECT_LT(stat[2], stat[0]) << "static: yellow";
}

TEST(OverlayTest, WireImagesDecodeAndOtherSizesAreResized) {
  const cv::Mat f = SyntheticFrame(2, 320, 240);
  vla::v1::Image png;
  png.set_encoded(EncodePng(f));
  const cv::Mat a = ImageToRgb(png);
  ASSERT_EQ(a.size(), f.size());
  EXPECT_EQ(cv::norm(a, f, cv::NORM_INF), 0);
  vla::v1::Image raw;
  raw.mutable_raw()->set_width(f.cols);
  raw.mutable_raw()->set_height(f.rows);
  raw.mutable_raw()->set_rgb(std::string(f.datastart, f.dataend));
  EXPECT_EQ(cv::norm(ImageToRgb(raw), f, cv::NORM_INF), 0);
  raw.mutable_raw()->set_width(1);
  EXPECT_TRUE(ImageToRgb(raw).empty());
  EXPECT_EQ(RenderOverlay(a, Reply({}, {}, {}), 1).cols, 224);
  EXPECT_EQ(OverlayFileName(7), "step_0007.png");
}

vla::v1::StepResponse Step(std::vector<int> tokens, uint32_t reused, double flops, double full,
                           double prefill_ms) {
  vla::v1::StepResponse r;
  for (int t : tokens) r.add_tokens(t);
  r.mutable_stats()->set_reused_tokens(reused);
  r.mutable_stats()->set_prefill_flops(static_cast<uint64_t>(flops));
  r.mutable_stats()->set_full_prefill_flops(static_cast<uint64_t>(full));
  (*r.mutable_stats()->mutable_durations_ms())["prefill"] = prefill_ms;
  return r;
}

TEST(ComparePoliciesTest, FiguresAgainstNoneInTheSameRun) {
  const std::vector<vla::v1::ReusePolicy> policies = {vla::v1::POLICY_NONE,
                                                      vla::v1::POLICY_INFOENTROPY};
  const std::vector<std::vector<vla::v1::StepResponse>> replies = {
      {Step({1, 2, 3, 4, 5, 6, 7}, 0, 100, 100, 10), Step({1, 2, 3, 4, 5, 6, 7}, 0, 100, 100, 10)},
      {Step({1, 2, 3, 4, 5, 6, 7}, 0, 100, 100, 10), Step({1, 2, 3, 4, 5, 6, 9}, 128, 60, 100, 5)}};
  absl::StatusOr<std::vector<PolicyFigures>> f = ComparePolicies(policies, replies);
  ASSERT_TRUE(f.ok()) << f.status();
  ASSERT_EQ(f->size(), 2u);
  EXPECT_DOUBLE_EQ((*f)[0].flops_saved, 0.0);
  EXPECT_DOUBLE_EQ((*f)[0].token_agreement, 1.0);
  const PolicyFigures& p = (*f)[1];
  EXPECT_EQ(p.steps, 2);
  EXPECT_DOUBLE_EQ(p.mean_reuse_ratio, 0.25);    // (0 + 0.5) / 2
  EXPECT_DOUBLE_EQ(p.flops_saved, 0.2);          // 1 - 160 / 200
  EXPECT_DOUBLE_EQ(p.prefill_time_saved, 0.25);  // 1 - 15 / 20
  EXPECT_DOUBLE_EQ(p.mean_prefill_ms, 7.5);
  EXPECT_DOUBLE_EQ(p.token_agreement, 13.0 / 14);  // one token of 14 differs
  EXPECT_DOUBLE_EQ(p.step_agreement, 0.5);
  const std::string md = FormatComparisonMarkdown(*f);
  EXPECT_NE(md.find("| infoentropy | 25.0 % | 20.0 % | 25.0 % | 7.5 | 92.9 %, 50 % |"),
            std::string::npos)
      << md;
}

TEST(ComparePoliciesTest, NoneMustComeFirstAndLengthsMatch) {
  EXPECT_FALSE(ComparePolicies({vla::v1::POLICY_INFOENTROPY}, {{}}).ok());
  EXPECT_FALSE(
      ComparePolicies({vla::v1::POLICY_NONE, vla::v1::POLICY_FASTV}, {{Step({1}, 0, 1, 1, 1)}, {}})
          .ok());
}

}  // namespace
}  // namespace vla::clients
