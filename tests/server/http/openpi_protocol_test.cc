// openpi's WebSocket frames (server/http/openpi_protocol.h): observations as openpi-client
// 0.1.2's msgpack_numpy.packb wrote them, the validation of every field, and the reply and
// metadata frames read back as that client reads them (msgpack maps, msgpack-numpy arrays).
#include "server/http/openpi_protocol.h"

#include <gtest/gtest.h>

#include <cstring>

#include "absl/strings/escaping.h"
#include "absl/strings/match.h"

namespace vla::server::http {
namespace {

std::string Hex(const char* hex) { return absl::HexStringToBytes(hex); }

// packb({"observation/image": uint8 2x3 image (red), "observation/state": float32 [0.5, 1],
//        "prompt": "pick", "session_id": None})
constexpr char kObsArray[] =
    "84b16f62736572766174696f6e2f696d61676584c40b5f5f6e6461727261795f5fc3c40464617461c412ff0000ff"
    "0000ff0000ff0000ff0000ff0000c4056474797065a37c7531c405736861706593020303b16f6273657276617469"
    "6f6e2f737461746584c40b5f5f6e6461727261795f5fc3c40464617461c4080000003f0000803fc405647479706"
    "5a33c6634c40573686170659102a670726f6d7074a47069636baa73657373696f6e5f6964c0";
// packb({"image": <an 8x8 PNG file>, "prompt": "stack the cups", "endpoint": "infer",
//        "session_id": "ep-1", "unnorm_key": "bridge_orig"})
constexpr char kObsPng[] =
    "85a5696d616765c45389504e470d0a1a0a0000000d49484452000000080000000808020000004b6d29dc0000001a"
    "49444154789c633cc1c5c5000316dfbec1d94c0c38c0e09400003f76031081970af70000000049454e44ae42608"
    "2a670726f6d7074ae737461636b207468652063757073a8656e64706f696e74a5696e666572aa73657373696f6e"
    "5f6964a465702d31aa756e6e6f726d5f6b6579ab6272696467655f6f726967";
// packb({"endpoint": "reset", "session_id": "ep-2"})
constexpr char kReset[] = "82a8656e64706f696e74a57265736574aa73657373696f6e5f6964a465702d32";

TEST(ParseObservationTest, ReadsAnArrayImageAndIgnoresOtherKeys) {
  absl::StatusOr<Observation> obs = ParseObservation(Hex(kObsArray), ObservationOptions{});
  ASSERT_TRUE(obs.ok()) << obs.status();
  EXPECT_EQ(obs->endpoint, Endpoint::kInfer);
  EXPECT_EQ(obs->prompt, "pick");
  EXPECT_EQ(obs->session_id, "");  // nil
  EXPECT_EQ(obs->unnorm_key, "");
  EXPECT_EQ(obs->image.width, 3);
  EXPECT_EQ(obs->image.height, 2);
  EXPECT_EQ(obs->image.pixels[0], 255);
  EXPECT_EQ(obs->image.pixels[1], 0);
}

TEST(ParseObservationTest, ReadsEncodedBytesAndTheRoboArenaFields) {
  absl::StatusOr<Observation> obs = ParseObservation(Hex(kObsPng), ObservationOptions{});
  ASSERT_TRUE(obs.ok()) << obs.status();
  EXPECT_EQ(obs->prompt, "stack the cups");
  EXPECT_EQ(obs->session_id, "ep-1");
  EXPECT_EQ(obs->unnorm_key, "bridge_orig");
  EXPECT_EQ(obs->image.width, 8);
  EXPECT_EQ(obs->image.pixels[0], 200);  // left half red: the PNG decoded as RGB
  absl::StatusOr<Observation> reset = ParseObservation(Hex(kReset), ObservationOptions{});
  ASSERT_TRUE(reset.ok()) << reset.status();
  EXPECT_EQ(reset->endpoint, Endpoint::kReset);
  EXPECT_EQ(reset->session_id, "ep-2");
}

TEST(ParseObservationTest, TheImageKeysAreLookedUpInOrder) {
  ObservationOptions options;
  options.image_keys = {"wrist", "observation/image"};
  ASSERT_TRUE(ParseObservation(Hex(kObsArray), options).ok());
  options.image_keys = {"wrist"};
  absl::StatusOr<Observation> obs = ParseObservation(Hex(kObsArray), options);
  ASSERT_FALSE(obs.ok());
  EXPECT_EQ(obs.status().message(),
            "wrist: missing: the observation holds none of the image keys wrist");
}

// {"prompt": <value>, "image": <image>} with `prompt` and `image` already packed.
std::string Frame(const std::string& prompt, const std::string& image,
                  const std::string& extra_key = "", const std::string& extra = "") {
  std::string out = extra_key.empty() ? Hex("82") : Hex("83");
  out += Hex("a670726f6d7074") + prompt + Hex("a5696d616765") + image;
  if (!extra_key.empty()) out += extra_key + extra;
  return out;
}

TEST(ParseObservationTest, RefusesBadFieldsNamingThem) {
  // A 1x1 uint8 image as msgpack-numpy.
  const std::string image =
      Hex("84c40b5f5f6e6461727261795f5fc3c40464617461c403010203c4056474797065a37c7531c4057368617"
          "065930101"
          "03");
  const std::string pick = Hex("a47069636b");
  ASSERT_TRUE(ParseObservation(Frame(pick, image), ObservationOptions{}).ok());
  const std::vector<std::pair<std::string, std::string>> cases = {
      {Hex("93010203"), "frame: expected a msgpack map (the observation dict), got array"},
      {"not msgpack at all", "frame: not msgpack"},
      {Frame(Hex("a2fffe"), image), "prompt: not valid UTF-8"},
      {Frame(Hex("07"), image), "prompt: expected a str, got int"},
      {Hex("81a5696d616765") + image, "prompt: missing"},
      {Frame(pick, Hex("c403010203")), "image: encoded bytes are neither PNG nor JPEG"},
      {Frame(pick, Hex("a3616263")),
       "image: expected a uint8 [H, W, 3] array or JPEG/PNG bytes, got str"},
      {Frame(pick, image, Hex("a8656e64706f696e74"), Hex("a473746570")),
       "endpoint: \"step\" is neither"},
      {Frame(pick, image, Hex("aa756e6e6f726d5f6b6579"), Hex("c3")), "unnorm_key: expected a str"},
  };
  for (const auto& [bytes, message] : cases) {
    absl::StatusOr<Observation> obs = ParseObservation(bytes, ObservationOptions{});
    ASSERT_FALSE(obs.ok()) << message;
    EXPECT_EQ(obs.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StartsWith(obs.status().message(), message)) << obs.status();
  }
}

TEST(ParseObservationTest, ImagesOfAnyShapeOtherThanUint8HxWx3AreRefused) {
  const std::string pick = Hex("a47069636b");
  // dtype "<f4", shape [1, 1, 3], 12 bytes.
  const std::string f4 = Hex(
      "84c40b5f5f6e6461727261795f5fc3c40464617461c40c000000000000000000000000c4056474797065a33c6634"
      "c40573686170659301"
      "0103");
  // dtype "|u1", shape [0, 0, 3], no bytes.
  const std::string empty =
      Hex("84c40b5f5f6e6461727261795f5fc3c40464617461c400c4056474797065a37c7531c40573686170659300"
          "0003");
  EXPECT_TRUE(absl::StrContains(ParseObservation(Frame(pick, f4), {}).status().message(),
                                "image: dtype \"<f4\" is not uint8"));
  EXPECT_TRUE(absl::StrContains(ParseObservation(Frame(pick, empty), {}).status().message(),
                                "image: shape [0, 0, 3] has no pixels"));
}

TEST(PackStepReplyTest, TheReplyIsWhatOpenpiClientUnpacks) {
  StepReply r;
  r.session_id = "0123456789abcdef0123456789abcdef";
  r.timestep = 3;
  r.action = {0.1f, -0.2f, 0.3f, 0, 0, 0, 1};
  r.tokens = {31000, 31001, 31002, 31003, 31004, 31005, 31006};
  r.reused = 64;
  r.recomputed = 192;
  r.durations_ms = {{"total", 12.5}, {"vision", 3.0}};
  const std::string packed = PackStepReply(r);
  absl::StatusOr<msgpack::object_handle> h = UnpackFrame(packed);
  ASSERT_TRUE(h.ok()) << h.status();
  const msgpack::object& m = h->get();
  const msgpack::object* actions = FindKey(m, "actions");
  ASSERT_NE(actions, nullptr);
  absl::StatusOr<NdArray> a = DecodeMsgpackNdArray(*actions, "actions");
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->dtype, "<f4");
  EXPECT_EQ(a->shape, (std::vector<int64_t>{1, 7}));
  float v[7];
  std::memcpy(v, a->data.data(), sizeof(v));
  EXPECT_EQ(v[1], -0.2f);
  EXPECT_EQ(v[6], 1.0f);
  const msgpack::object* tokens = FindKey(m, "tokens");
  ASSERT_NE(tokens, nullptr);
  ASSERT_EQ(tokens->via.array.size, 7u);
  EXPECT_EQ(tokens->via.array.ptr[6].via.u64, 31006u);
  EXPECT_EQ(FindKey(m, "timestep")->via.u64, 3u);
  EXPECT_EQ(AsBytes(*FindKey(m, "session_id")), r.session_id);
  const msgpack::object* reuse = FindKey(m, "reuse");
  EXPECT_EQ(FindKey(*reuse, "reused_tokens")->via.u64, 64u);
  EXPECT_EQ(FindKey(*reuse, "reuse_ratio")->via.f64, 0.25);
  const msgpack::object* timing = FindKey(m, "server_timing");
  EXPECT_EQ(FindKey(*timing, "infer_ms")->via.f64, 12.5);
  EXPECT_EQ(FindKey(*timing, "vision_ms")->type, msgpack::type::FLOAT64);  // not int 3
  EXPECT_EQ(FindKey(*timing, "vision_ms")->via.f64, 3.0);
}

TEST(PackMetadataTest, NamesTheModelAndTheProtocolsChoices) {
  ServerMetadata md;
  md.model = "openvla-tiny";
  md.server_version = "0.1.0";
  md.unnorm_keys = {"bridge_orig", "fractal"};
  md.default_policy = "infoentropy";
  md.image_keys = kDefaultImageKeys;
  md.session_ttl_seconds = 600;
  absl::StatusOr<msgpack::object_handle> h = UnpackFrame(PackMetadata(md));
  ASSERT_TRUE(h.ok()) << h.status();
  const msgpack::object& m = h->get();
  EXPECT_EQ(AsBytes(*FindKey(m, "model")), "openvla-tiny");
  EXPECT_EQ(FindKey(m, "action_dim")->via.u64, 7u);
  EXPECT_EQ(FindKey(m, "image_size")->via.u64, 224u);
  EXPECT_EQ(FindKey(m, "unnorm_keys")->via.array.size, 2u);
  EXPECT_EQ(AsBytes(*FindKey(m, "default_policy")), "infoentropy");
  EXPECT_EQ(FindKey(m, "image_keys")->via.array.size, 3u);
  EXPECT_EQ(FindKey(m, "session_ttl_seconds")->via.u64, 600u);
}

}  // namespace
}  // namespace vla::server::http
