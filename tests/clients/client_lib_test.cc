// Unit tests of the client library parts that need no server: policy names, reuse-parameter
// parsing, status mapping, JSON/table formatting and frame sources.
#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <optional>
#include <string>

#include "clients/frame_source.h"
#include "clients/output_format.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {
namespace {

using ::testing::HasSubstr;

class TempDir {
 public:
  TempDir() {
    std::string templ = ::testing::TempDir() + "/vla_client_lib_XXXXXX";
    path_ = mkdtemp(templ.data());
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  const std::string& path() const { return path_; }

 private:
  std::string path_;
};

void WriteFile(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary) << bytes;
}

TEST(PolicyNameTest, RoundTripsEveryPolicy) {
  for (int v = vla::v1::ReusePolicy_MIN; v <= vla::v1::ReusePolicy_MAX; ++v) {
    const auto policy = static_cast<vla::v1::ReusePolicy>(v);
    absl::StatusOr<vla::v1::ReusePolicy> parsed = ParsePolicyName(PolicyName(policy));
    ASSERT_TRUE(parsed.ok()) << PolicyName(policy);
    EXPECT_EQ(*parsed, policy);
  }
  EXPECT_EQ(*ParsePolicyName("InfoEntropy"), vla::v1::POLICY_INFOENTROPY);
  EXPECT_EQ(*ParsePolicyName("vla-cache"), vla::v1::POLICY_VLA_CACHE);
  EXPECT_EQ(*ParsePolicyName(""), vla::v1::POLICY_UNSPECIFIED);
  EXPECT_EQ(PolicyName(vla::v1::POLICY_STATIC_COMBINED), "static_combined");
  const absl::StatusOr<vla::v1::ReusePolicy> bad = ParsePolicyName("turbo");
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(bad.status().message()), HasSubstr("sparsevlm"));
}

TEST(ParseReuseParamsTest, SetsOnlyTheGivenFields) {
  absl::StatusOr<vla::v1::ReuseParams> p = ParseReuseParams(
      "k1=40, k2=60,schedule_steps=10,similarity_threshold=0.996,max_static_tokens=130,"
      "fastv_layer=2,fastv_ratio=0.5");
  ASSERT_TRUE(p.ok()) << p.status();
  EXPECT_EQ(p->k1(), 40u);
  EXPECT_EQ(p->k2(), 60u);
  EXPECT_EQ(p->schedule_steps(), 10u);
  EXPECT_DOUBLE_EQ(p->similarity_threshold(), 0.996);
  EXPECT_EQ(p->max_static_tokens(), 130u);
  EXPECT_EQ(p->fastv_layer(), 2u);
  EXPECT_DOUBLE_EQ(p->fastv_ratio(), 0.5);
  EXPECT_FALSE(p->has_vla_cache_top_k());
  EXPECT_FALSE(p->has_static_alpha());
  // An explicit zero is "set", unlike an absent field.
  absl::StatusOr<vla::v1::ReuseParams> zero = ParseReuseParams("k1=0");
  ASSERT_TRUE(zero.ok());
  EXPECT_TRUE(zero->has_k1());
  EXPECT_EQ(ParseReuseParams("")->ByteSizeLong(), 0u);
}

TEST(ParseReuseParamsTest, RejectsBadInput) {
  for (const char* text : {"k1", "k1=-3", "k1=abc", "nope=1", "fastv_ratio=x", "=4"}) {
    const absl::StatusOr<vla::v1::ReuseParams> p = ParseReuseParams(text);
    EXPECT_EQ(p.status().code(), absl::StatusCode::kInvalidArgument) << text;
  }
}

TEST(StatusTest, GrpcCodesMapOneToOne) {
  const absl::Status s =
      FromGrpcStatus(grpc::Status(grpc::StatusCode::FAILED_PRECONDITION, "timestep 4, want 2"));
  EXPECT_EQ(s.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(s.message(), "timestep 4, want 2");
  EXPECT_EQ(FormatStatus(s), "FAILED_PRECONDITION: timestep 4, want 2");
  EXPECT_TRUE(FromGrpcStatus(grpc::Status::OK).ok());
  EXPECT_EQ(FromGrpcStatus(grpc::Status(grpc::StatusCode::NOT_FOUND, "")).code(),
            absl::StatusCode::kNotFound);
  EXPECT_EQ(FromGrpcStatus(grpc::Status(grpc::StatusCode::UNAVAILABLE, "")).code(),
            absl::StatusCode::kUnavailable);
}

vla::v1::StepResponse SampleStep() {
  vla::v1::StepResponse r;
  r.set_timestep(3);
  for (int i = 0; i < 7; ++i) {
    r.add_action(0.25f * i - 0.5f);
    r.add_tokens(31800 + i);
  }
  vla::v1::StepStats* s = r.mutable_stats();
  s->set_reused_tokens(100);
  s->set_recomputed_tokens(156);
  s->set_important_tokens(90);
  s->set_static_tokens(130);
  s->set_reuse_ratio(100 / 256.0);
  s->set_prefill_flops(3'100'000'000'000ULL);
  s->set_full_prefill_flops(4'300'000'000'000ULL);
  (*s->mutable_durations_ms())["prefill"] = 12.5;
  (*s->mutable_durations_ms())["total"] = 30.25;
  r.add_reused_token_indices(5);
  r.add_reused_token_indices(9);
  r.add_important_token_indices(1);
  return r;
}

TEST(OutputFormatTest, StepJsonHasTheDocumentedKeys) {
  const nlohmann::json j = StepToJson(SampleStep());
  EXPECT_EQ(j["timestep"].get<int>(), 3);
  ASSERT_EQ(j["action"].size(), 7u);
  EXPECT_DOUBLE_EQ(j["action"][0].get<double>(), -0.5);
  EXPECT_DOUBLE_EQ(j["action"][6].get<double>(), 1.0);
  EXPECT_EQ(j["tokens"][6].get<int>(), 31806);
  EXPECT_EQ(j["reused"].get<int>(), 100);
  EXPECT_EQ(j["recomputed"].get<int>(), 156);
  EXPECT_EQ(j["important"].get<int>(), 90);
  EXPECT_EQ(j["static"].get<int>(), 130);
  EXPECT_EQ(j["prefill_flops"].get<uint64_t>(), 3'100'000'000'000ULL);
  EXPECT_EQ(j["full_prefill_flops"].get<uint64_t>(), 4'300'000'000'000ULL);
  EXPECT_DOUBLE_EQ(j["durations_ms"]["prefill"].get<double>(), 12.5);
  EXPECT_DOUBLE_EQ(j["durations_ms"]["total"].get<double>(), 30.25);
  EXPECT_EQ(j["reused_indices"], nlohmann::json({5, 9}));
  EXPECT_EQ(j["important_indices"], nlohmann::json({1}));
}

TEST(OutputFormatTest, JsonLineIsOneParseableLine) {
  const std::string line = JsonLine(StepToJson(SampleStep()));
  EXPECT_EQ(line.find('\n'), std::string::npos);
  const nlohmann::json back = nlohmann::json::parse(line, nullptr, false);
  ASSERT_FALSE(back.is_discarded());
  EXPECT_EQ(back, StepToJson(SampleStep()));
}

TEST(OutputFormatTest, NonFiniteActionsPrintAsNull) {
  vla::v1::StepResponse r = SampleStep();
  r.set_action(2, std::numeric_limits<float>::quiet_NaN());
  r.set_action(3, std::numeric_limits<float>::infinity());
  const nlohmann::json back = nlohmann::json::parse(JsonLine(StepToJson(r)));
  EXPECT_TRUE(back["action"][2].is_null());
  EXPECT_TRUE(back["action"][3].is_null());
  EXPECT_TRUE(back["action"][4].is_number());
}

TEST(OutputFormatTest, InvalidUtf8DoesNotThrow) {
  vla::v1::GetModelInfoResponse info;
  info.set_model_name("bad\xff name");
  EXPECT_THAT(JsonLine(ModelInfoToJson(info)), HasSubstr("name"));
}

TEST(OutputFormatTest, TableRowShowsCountsAndAction) {
  const std::string row = StepTableRow(SampleStep());
  EXPECT_THAT(row, HasSubstr("100"));
  EXPECT_THAT(row, HasSubstr("156"));
  EXPECT_THAT(row, HasSubstr("3100.00"));
  EXPECT_THAT(row, HasSubstr("+1.0000"));
  EXPECT_THAT(StepTableHeader(), HasSubstr("reused"));
  vla::v1::EndEpisodeResponse summary;
  summary.set_steps(10);
  summary.set_mean_reuse_ratio(0.25);
  summary.set_total_prefill_flops(75);
  summary.set_total_full_prefill_flops(100);
  EXPECT_THAT(FormatEpisodeSummary(summary), HasSubstr("10 steps, mean reuse 25.0%"));
  EXPECT_THAT(FormatEpisodeSummary(summary), HasSubstr("saved 25.0%"));
}

TEST(FrameSourceTest, SyntheticFramesMatchTheGenerator) {
  absl::StatusOr<std::unique_ptr<FrameSource>> src = OpenFrameSource("synthetic:7");
  ASSERT_TRUE(src.ok()) << src.status();
  EXPECT_EQ((*src)->size(), -1);
  for (int t = 0; t < 3; ++t) {
    absl::StatusOr<std::optional<vla::v1::Image>> img = (*src)->Next();
    ASSERT_TRUE(img.ok() && img->has_value());
    ASSERT_TRUE((*img)->has_encoded());
    EXPECT_EQ((*img)->encoded(), EncodePng(SyntheticFrame(t, 224, 224, 7)));
  }
  EXPECT_FALSE(OpenFrameSource("synthetic:x").ok());
}

TEST(FrameSourceTest, RawEncodingCarriesThePixels) {
  FrameSourceOptions o;
  o.encoding = WireEncoding::kRaw;
  o.synthetic_width = 64;
  o.synthetic_height = 48;
  absl::StatusOr<std::unique_ptr<FrameSource>> src = OpenFrameSource("synthetic", o);
  ASSERT_TRUE(src.ok());
  absl::StatusOr<std::optional<vla::v1::Image>> img = (*src)->Next();
  ASSERT_TRUE(img.ok() && img->has_value());
  ASSERT_TRUE((*img)->has_raw());
  const vla::v1::RawImage& raw = (*img)->raw();
  EXPECT_EQ(raw.width(), 64);
  EXPECT_EQ(raw.height(), 48);
  const cv::Mat f = SyntheticFrame(0, 64, 48);
  ASSERT_EQ(raw.rgb().size(), 64u * 48u * 3u);
  EXPECT_EQ(raw.rgb(), std::string(reinterpret_cast<const char*>(f.data), f.total() * 3));
  EXPECT_FALSE(ParseWireEncoding("gif").ok());
  EXPECT_EQ(*ParseWireEncoding("JPEG"), WireEncoding::kJpeg);
}

TEST(FrameSourceTest, DirectoryIsReadInSortedOrderSkippingNonImages) {
  TempDir dir;
  const std::string b = EncodePng(SyntheticFrame(1));
  const std::string a = EncodePng(SyntheticFrame(0));
  WriteFile(dir.path() + "/frame_001.png", b);
  WriteFile(dir.path() + "/frame_000.PNG", a);
  WriteFile(dir.path() + "/README.txt", "hello");
  std::filesystem::create_directory(dir.path() + "/sub.png");
  absl::StatusOr<std::unique_ptr<FrameSource>> src = OpenFrameSource(dir.path());
  ASSERT_TRUE(src.ok()) << src.status();
  EXPECT_EQ((*src)->size(), 2);
  absl::StatusOr<std::optional<vla::v1::Image>> first = (*src)->Next();
  absl::StatusOr<std::optional<vla::v1::Image>> second = (*src)->Next();
  absl::StatusOr<std::optional<vla::v1::Image>> end = (*src)->Next();
  ASSERT_TRUE(first.ok() && first->has_value());
  ASSERT_TRUE(second.ok() && second->has_value());
  EXPECT_EQ((*first)->encoded(), a);
  EXPECT_EQ((*second)->encoded(), b);
  ASSERT_TRUE(end.ok());
  EXPECT_FALSE(end->has_value());
}

TEST(FrameSourceTest, MissingAndEmptyInputsAreErrors) {
  EXPECT_EQ(OpenFrameSource("/no/such/path").status().code(), absl::StatusCode::kNotFound);
  TempDir dir;
  EXPECT_EQ(OpenFrameSource(dir.path()).status().code(), absl::StatusCode::kInvalidArgument);
  WriteFile(dir.path() + "/x.mp4", "not a video");
  EXPECT_EQ(OpenFrameSource(dir.path() + "/x.mp4").status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(FrameSourceTest, VideoFramesAreDecoded) {
  TempDir dir;
  const std::string path = dir.path() + "/episode.avi";
  {
    cv::VideoWriter writer(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10,
                           cv::Size(224, 224));
    if (!writer.isOpened()) GTEST_SKIP() << "this OpenCV build cannot write MJPG/AVI";
    for (int t = 0; t < 4; ++t) {
      cv::Mat bgr;
      cv::cvtColor(SyntheticFrame(t), bgr, cv::COLOR_RGB2BGR);
      writer.write(bgr);
    }
  }
  absl::StatusOr<std::unique_ptr<FrameSource>> src = OpenFrameSource(path);
  ASSERT_TRUE(src.ok()) << src.status();
  int frames = 0;
  while (true) {
    absl::StatusOr<std::optional<vla::v1::Image>> img = (*src)->Next();
    ASSERT_TRUE(img.ok());
    if (!img->has_value()) break;
    const cv::Mat rgb = DecodeToRgb((*img)->encoded());
    ASSERT_EQ(rgb.cols, 224);
    // MJPG is lossy; the colour order must still be RGB.
    cv::Mat diff;
    cv::absdiff(rgb, SyntheticFrame(frames), diff);
    EXPECT_LT(cv::mean(diff)[0], 12.0) << frames;
    ++frames;
  }
  EXPECT_EQ(frames, 4);
}

}  // namespace
}  // namespace vla::clients
