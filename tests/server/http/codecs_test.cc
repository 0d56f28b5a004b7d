// The two numpy wire codecs of server/http against bytes the real Python packages wrote
// (json-numpy 2.1.1's dumps, openpi-client 0.1.2's msgpack_numpy.packb; the pinned versions of
// tests/transports/requirements.txt), and what the server writes back read the way those
// packages read it.
#include <gtest/gtest.h>

#include <cstring>
#include <string>

#include "absl/strings/escaping.h"
#include "absl/strings/match.h"
#include "nlohmann/json.hpp"
#include "server/http/json_numpy.h"
#include "server/http/msgpack_numpy.h"
#include "server/http/nd_array.h"

namespace vla::server::http {
namespace {

using nlohmann::json;

std::string Hex(const char* hex) { return absl::HexStringToBytes(hex); }

// json_numpy.dumps(np.arange(12, dtype=np.uint8).reshape(2, 2, 3))
constexpr char kJsonU8[] =
    R"({"__numpy__": "AAECAwQFBgcICQoL", "dtype": "|u1", "shape": [2, 2, 3]})";
// json_numpy.dumps(np.array([0.5, -1.25], dtype=np.float64))
constexpr char kJsonF8[] =
    R"({"__numpy__": "AAAAAAAA4D8AAAAAAAD0vw==", "dtype": "<f8", "shape": [2]})";
// msgpack_numpy.packb({"prompt": "hi", "observation/image": np.arange(12, np.uint8).reshape(2, 2,
// 3)})
constexpr char kMsgpackObs[] =
    "82a670726f6d7074a26869b16f62736572766174696f6e2f696d61676584c40b5f5f6e6461727261795f5fc3c404"
    "64617461c40c000102030405060708090a0bc4056474797065a37c7531c405736861706593020203";

TEST(JsonNumpyTest, DecodesWhatJsonNumpyWrote) {
  absl::StatusOr<NdArray> a = DecodeJsonNumpy(json::parse(kJsonU8), "image");
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->dtype, "|u1");
  EXPECT_EQ(a->shape, (std::vector<int64_t>{2, 2, 3}));
  ASSERT_EQ(a->data.size(), 12u);
  for (int i = 0; i < 12; ++i) EXPECT_EQ(static_cast<unsigned char>(a->data[i]), i);
  absl::StatusOr<openvla::RgbImage> im = RgbImageFromArray(*a, ImageLimits{}, "image");
  ASSERT_TRUE(im.ok()) << im.status();
  EXPECT_EQ(im->width, 2);
  EXPECT_EQ(im->height, 2);
  EXPECT_EQ(im->pixels[3], 3);  // row 0, column 1, red
}

TEST(JsonNumpyTest, EncodesAsJsonNumpyDoes) {
  const json encoded = EncodeJsonNumpy(Float64Array({0.5, -1.25}, {2}));
  EXPECT_EQ(encoded, json::parse(kJsonF8));  // same keys, same base64, same dtype and shape
  absl::StatusOr<NdArray> back = DecodeJsonNumpy(encoded, "x");
  ASSERT_TRUE(back.ok()) << back.status();
  double v[2];
  std::memcpy(v, back->data.data(), sizeof(v));
  EXPECT_EQ(v[0], 0.5);
  EXPECT_EQ(v[1], -1.25);
}

TEST(JsonNumpyTest, RefusesMalformedArraysNamingTheField) {
  const std::vector<std::pair<std::string, std::string>> cases = {
      {R"({"dtype": "|u1", "shape": [1]})", "expected a json-numpy array"},
      {R"({"__numpy__": 3, "dtype": "|u1", "shape": [1]})", "not a base64 string"},
      {R"({"__numpy__": "!!!!", "dtype": "|u1", "shape": [1]})", "not valid base64"},
      {R"({"__numpy__": "AA==", "shape": [1]})", "\"dtype\" is missing"},
      {R"({"__numpy__": "AA==", "dtype": "|u1"})", "\"shape\" is missing"},
      {R"({"__numpy__": "AA==", "dtype": "|u1", "shape": [-1]})", "non-negative integers"},
      {R"({"__numpy__": "AA==", "dtype": "|u1", "shape": [1.5]})", "non-negative integers"},
      {R"({"__numpy__": "AAAA", "dtype": "|u1", "shape": [2]})", "3 data bytes do not match"},
      {R"({"__numpy__": "AA==", "dtype": "|O", "shape": [1]})", "not a plain numeric dtype"},
      {R"({"__numpy__": "AA==", "dtype": "<u3", "shape": [1]})", "not a plain numeric dtype"},
      // A shape whose product overflows 64 bits.
      {R"({"__numpy__": "AA==", "dtype": "|u1", "shape": [4294967296, 4294967296, 4294967296]})",
       "do not match"},
  };
  for (const auto& [text, why] : cases) {
    absl::StatusOr<NdArray> a = DecodeJsonNumpy(json::parse(text), "image");
    ASSERT_FALSE(a.ok()) << text;
    EXPECT_EQ(a.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StartsWith(a.status().message(), "image: ")) << a.status();
    EXPECT_TRUE(absl::StrContains(a.status().message(), why)) << text << " -> " << a.status();
  }
}

TEST(NdArrayTest, AnImageIsAUint8HxWx3ArrayWithinTheLimits) {
  const auto refused = [](NdArray a, const ImageLimits& limits = {}) {
    absl::StatusOr<openvla::RgbImage> im = RgbImageFromArray(a, limits, "observation/image");
    EXPECT_FALSE(im.ok());
    return std::string(im.status().message());
  };
  EXPECT_TRUE(absl::StrContains(refused({"<f4", {1, 1, 3}, std::string(12, '\0')}), "not uint8"));
  EXPECT_TRUE(absl::StrContains(refused({"|u1", {2, 2}, std::string(4, '\0')}), "not [H, W, 3]"));
  EXPECT_TRUE(
      absl::StrContains(refused({"|u1", {2, 2, 4}, std::string(16, '\0')}), "not [H, W, 3]"));
  EXPECT_TRUE(absl::StrContains(refused({"|u1", {0, 0, 3}, ""}), "has no pixels"));
  EXPECT_TRUE(absl::StrContains(refused({"|u1", {2, 2, 3}, std::string(11, '\0')}), "11 bytes"));
  ImageLimits small;
  small.max_side = 4;
  EXPECT_TRUE(absl::StrContains(refused({"|u1", {5, 1, 3}, std::string(15, '\0')}, small),
                                "exceeds the server limit"));
  EXPECT_TRUE(absl::StartsWith(refused({"|u1", {0, 0, 3}, ""}), "observation/image: "));
  for (const char* dtype : {"|u1", "u1", "<u1", ">u1", "=u1"}) {
    EXPECT_TRUE(RgbImageFromArray({dtype, {1, 1, 3}, "abc"}, ImageLimits{}, "image").ok()) << dtype;
  }
}

TEST(MsgpackNumpyTest, DecodesWhatOpenpiClientPacked) {
  absl::StatusOr<msgpack::object_handle> h = UnpackFrame(Hex(kMsgpackObs));
  ASSERT_TRUE(h.ok()) << h.status();
  const msgpack::object& obs = h->get();
  ASSERT_EQ(obs.type, msgpack::type::MAP);
  const msgpack::object* prompt = FindKey(obs, "prompt");
  ASSERT_NE(prompt, nullptr);
  EXPECT_EQ(AsBytes(*prompt), "hi");
  const msgpack::object* image = FindKey(obs, "observation/image");
  ASSERT_NE(image, nullptr);
  ASSERT_TRUE(IsMsgpackNdArray(*image));
  absl::StatusOr<NdArray> a = DecodeMsgpackNdArray(*image, "observation/image");
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->dtype, "|u1");
  EXPECT_EQ(a->shape, (std::vector<int64_t>{2, 2, 3}));
  EXPECT_EQ(a->data, Hex("000102030405060708090a0b"));
}

TEST(MsgpackNumpyTest, PacksArraysAsOpenpiClientDoes) {
  // What msgpack_numpy.packb(np.array([[1.5, -2]], dtype=np.float32)) writes, byte for byte.
  msgpack::sbuffer buf;
  Packer pk(&buf);
  PackNdArray(pk, Float32Array({1.5f, -2.0f}, {1, 2}));
  const std::string packed(buf.data(), buf.size());
  EXPECT_EQ(absl::BytesToHexString(packed),
            "84c40b5f5f6e6461727261795f5fc3c40464617461c4080000c03f000000c0c4056474797065a33c6634"
            "c40573686170659201"
            "02");
  absl::StatusOr<msgpack::object_handle> h = UnpackFrame(packed);
  ASSERT_TRUE(h.ok()) << h.status();
  absl::StatusOr<NdArray> back = DecodeMsgpackNdArray(h->get(), "actions");
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->dtype, "<f4");
  EXPECT_EQ(back->shape, (std::vector<int64_t>{1, 2}));
}

TEST(MsgpackNumpyTest, RefusesFramesThatAreNotOneBoundedObject) {
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"", "not msgpack"},                                   // nothing
      {Hex("c1"), "not msgpack"},                            // the one byte msgpack never uses
      {Hex("82a1"), "not msgpack"},                          // truncated
      {Hex("8001"), "1 bytes follow"},                       // {} then 1
      {Hex("d40100"), "not msgpack"},                        // an ext type
      {std::string(40, '\x91') + Hex("c0"), "not msgpack"},  // 40 nested arrays > depth 32
  };
  for (const auto& [bytes, why] : cases) {
    absl::StatusOr<msgpack::object_handle> h = UnpackFrame(bytes);
    ASSERT_FALSE(h.ok()) << absl::BytesToHexString(bytes);
    EXPECT_TRUE(absl::StartsWith(h.status().message(), "frame: ")) << h.status();
    EXPECT_TRUE(absl::StrContains(h.status().message(), why)) << h.status();
  }
  MsgpackLimits few;
  few.max_map_entries = 2;
  EXPECT_FALSE(UnpackFrame(Hex("83010102020303"), few).ok());  // {1: 1, 2: 2, 3: 3}
  EXPECT_TRUE(UnpackFrame(Hex("8201010202"), few).ok());       // {1: 1, 2: 2}
}

TEST(MsgpackNumpyTest, RefusesMalformedArrays) {
  const auto decode = [](const std::string& hex) {
    absl::StatusOr<msgpack::object_handle> h = UnpackFrame(Hex(hex.c_str()));
    EXPECT_TRUE(h.ok()) << h.status();
    return DecodeMsgpackNdArray(h->get(), "image").status();
  };
  // {b"__ndarray__": True, b"data": "abc" (a str, not bytes), b"dtype": "|u1", b"shape": [3]}
  EXPECT_TRUE(absl::StrContains(
      decode(
          "84c40b5f5f6e6461727261795f5fc3c40464617461a3616263c4056474797065a37c7531c4057368617065"
          "9103")
          .message(),
      "\"data\" is missing or not bytes"));
  // The same with b"data": b"abc" and b"shape": [4].
  EXPECT_TRUE(absl::StrContains(
      decode(
          "84c40b5f5f6e6461727261795f5fc3c40464617461c403616263c4056474797065a37c7531c4057368617065"
          "9104")
          .message(),
      "3 data bytes do not match shape [4]"));
  // b"shape": [-1]
  EXPECT_TRUE(absl::StrContains(
      decode(
          "84c40b5f5f6e6461727261795f5fc3c40464617461c403616263c4056474797065a37c7531c4057368617065"
          "91ff")
          .message(),
      "non-negative integers"));
}

}  // namespace
}  // namespace vla::server::http
