// libFuzzer target: bytes as a serialized PolicyService request, through everything a request
// meets on the server before the engine thread: the gRPC deserialization the server uses
// (vla/v1/request_parsing.h), the UTF-8 check, and the service's conversions (ToEpisodeConfig;
// ToFrame: header checks, OpenCV decode or raw RGB, the 224x224 resize). No model runs.
//
// Input: byte 0 picks the request type (mod 4: Step, Predict, StartEpisode, StreamEpisode), the
// rest is the serialized message. Besides sanitizer reports, the target aborts when the lenient
// parse disagrees with protobuf's own parser: it must accept exactly what protobuf accepts, plus
// messages whose only fault is a string that is not UTF-8.
#include <google/protobuf/stubs/logging.h>
#include <google/protobuf/util/field_comparator.h>
#include <google/protobuf/util/message_differencer.h>
#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "server/policy_service.h"
#include "vla/v1/policy.grpc.pb.h"

namespace {
namespace pb = vla::v1;

void Check(bool condition, const char* what) {
  if (!condition) {
    std::fprintf(stderr, "request_fuzzer: %s\n", what);
    std::abort();
  }
}

// Field-by-field equality where a NaN equals a NaN (a double field may carry one: the service
// refuses it, but both parsers must keep it); MessageDifferencer::Equals says NaN != NaN.
bool SameMessage(const google::protobuf::Message& a, const google::protobuf::Message& b) {
  google::protobuf::util::DefaultFieldComparator comparator;
  comparator.set_treat_nan_as_equal(true);
  google::protobuf::util::MessageDifferencer differencer;
  differencer.set_field_comparator(&comparator);
  return differencer.Compare(a, b);
}

// Parses `wire` the way the server does, checking the lenient parse against protobuf's own
// parser. Returns whether the server would hand the request to the service.
template <typename T>
bool ParseLikeTheServer(const std::string& wire, T* msg) {
  T strict, lenient;
  const bool strict_ok = strict.ParseFromString(wire);
  const bool lenient_ok = pb::ParseKeepingInvalidUtf8(wire, &lenient);
  if (strict_ok) {
    Check(lenient_ok, "the lenient parse refused a message protobuf parses");
    Check(SameMessage(strict, lenient), "the lenient parse differs from protobuf's");
    Check(pb::InvalidUtf8FieldPath(strict).empty(),
          "InvalidUtf8FieldPath refuses a string protobuf accepts");
  } else if (lenient_ok) {
    Check(!pb::InvalidUtf8FieldPath(lenient).empty(),
          "the lenient parse accepted a message protobuf refuses, without invalid UTF-8");
  }
  grpc::Slice slice(wire.data(), wire.size());
  grpc::ByteBuffer buffer(&slice, 1);
  const bool accepted = grpc::SerializationTraits<T>::Deserialize(&buffer, msg).ok();
  Check(accepted == (strict_ok || lenient_ok), "the server's deserialization disagrees");
  return accepted;
}

const vla::server::PolicyServiceImpl& Service() {
  // ToFrame reads only the image limits (the server's defaults); no worker is needed.
  static const auto* service =
      new vla::server::PolicyServiceImpl(vla::server::ServiceOptions{}, nullptr, nullptr);
  return *service;
}

void Frame(const pb::Image& image) {
  double decode_ms = 0;
  absl::StatusOr<vla::openvla::RgbImage> frame = Service().ToFrame(image, &decode_ms);
  if (frame.ok()) {
    Check(frame->width == vla::openvla::kImageSize && frame->height == vla::openvla::kImageSize &&
              frame->pixels.size() == static_cast<size_t>(frame->width) * frame->height * 3,
          "ToFrame returned a frame that is not 224x224 RGB");
  } else {
    Check(frame.status().code() == absl::StatusCode::kInvalidArgument,
          "ToFrame failed with a code other than INVALID_ARGUMENT");
  }
}

void Start(const pb::StartEpisodeRequest& req) {
  absl::StatusOr<vla::server::EpisodeConfig> config =
      vla::server::ToEpisodeConfig(req, vla::selection::PolicyKind::kInfoEntropy);
  if (!config.ok()) {
    Check(config.status().code() == absl::StatusCode::kInvalidArgument,
          "ToEpisodeConfig failed with a code other than INVALID_ARGUMENT");
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  google::protobuf::SetLogHandler(nullptr);  // the UTF-8 parse errors protobuf logs
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  const std::string wire(reinterpret_cast<const char*>(data) + 1, size - 1);
  switch (data[0] % 4) {
    case 0: {
      pb::StepRequest req;
      if (ParseLikeTheServer(wire, &req) && vla::server::CheckUtf8(req).ok()) Frame(req.image());
      break;
    }
    case 1: {
      pb::PredictRequest req;
      if (ParseLikeTheServer(wire, &req) && vla::server::CheckUtf8(req).ok()) Frame(req.image());
      break;
    }
    case 2: {
      pb::StartEpisodeRequest req;
      if (ParseLikeTheServer(wire, &req) && vla::server::CheckUtf8(req).ok()) Start(req);
      break;
    }
    case 3: {
      pb::StreamEpisodeRequest req;
      if (!ParseLikeTheServer(wire, &req) || !vla::server::CheckUtf8(req).ok()) break;
      if (req.has_start()) Start(req.start());
      if (req.has_step()) Frame(req.step().image());
      break;
    }
  }
  return 0;
}
