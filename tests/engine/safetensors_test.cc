// The safetensors reader (engine/checkpoint/safetensors.h): strict header parsing of hand-built
// buffers, float conversion, gzip reading and sharded checkpoint directories.
#include "engine/checkpoint/safetensors.h"

#include <zlib.h>

#include <cmath>
#include <cstdint>
#include <set>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::checkpoint {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

// [u64 LE header length][header][data], no padding (the reader must not require it).
std::string Build(const std::string& header, const std::string& data) {
  std::string out(8, '\0');
  const uint64_t n = header.size();
  for (int i = 0; i < 8; ++i) out[i] = static_cast<char>((n >> (8 * i)) & 0xff);
  return out + header + data;
}

template <typename T>
std::string Bytes(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

// Expects INVALID_ARGUMENT whose message contains `needle`.
void ExpectInvalid(const std::string& bytes, const std::string& needle) {
  auto f = SafetensorsFile::FromBuffer(bytes, "buf.safetensors");
  ASSERT_FALSE(f.ok()) << "accepted a malformed buffer; expected error with: " << needle;
  EXPECT_EQ(f.status().code(), absl::StatusCode::kInvalidArgument) << f.status();
  EXPECT_NE(std::string(f.status().message()).find(needle), std::string::npos)
      << "message \"" << f.status().message() << "\" lacks \"" << needle << "\"";
  EXPECT_NE(std::string(f.status().message()).find("buf.safetensors"), std::string::npos)
      << f.status();
}

TEST(SafetensorsTest, ParsesHandBuiltBuffer) {
  // a: F32 [2,2] at [0,16); b: BF16 [3] at [16,22); metadata.
  const std::string data = Bytes(std::vector<float>{1.f, 2.f, 3.f, 4.f}) +
                           Bytes(std::vector<uint16_t>{0x3F80, 0xC000, 0x0000});
  const std::string header =
      R"({"__metadata__":{"format":"pt"},"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]},)"
      R"("b":{"dtype":"BF16","shape":[3],"data_offsets":[16,22]}})";
  auto f = SafetensorsFile::FromBuffer(Build(header, data), "hand");
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ((*f)->tensors().size(), 2u);
  ASSERT_EQ((*f)->metadata().count("format"), 1u);
  EXPECT_EQ((*f)->metadata().at("format"), "pt");
  const TensorView* a = (*f)->Find("a");
  ASSERT_NE(a, nullptr);
  EXPECT_EQ(a->dtype, DType::kF32);
  EXPECT_EQ(a->shape, (std::vector<int64_t>{2, 2}));
  EXPECT_EQ(a->numel(), 4);
  EXPECT_EQ(a->nbytes, 16u);
  float va[4];
  std::memcpy(va, a->data, 16);
  EXPECT_EQ(va[0], 1.f);
  EXPECT_EQ(va[3], 4.f);
  const TensorView* b = (*f)->Find("b");
  ASSERT_NE(b, nullptr);
  EXPECT_EQ(b->dtype, DType::kBF16);
  EXPECT_EQ(b->nbytes, 6u);
  auto fb = ToFloat32(*b);
  ASSERT_TRUE(fb.ok());
  EXPECT_EQ(*fb, (std::vector<float>{1.0f, -2.0f, 0.0f}));
  EXPECT_EQ((*f)->Find("c"), nullptr);
  EXPECT_EQ((*f)->Find("__metadata__"), nullptr);
}

TEST(SafetensorsTest, EmptyHeaderObjectAndScalarAndZeroSizedTensor) {
  auto e = SafetensorsFile::FromBuffer(Build("{}", ""), "empty");
  ASSERT_TRUE(e.ok()) << e.status();
  EXPECT_TRUE((*e)->tensors().empty());
  const std::string header =
      R"({"s":{"dtype":"F32","shape":[],"data_offsets":[0,4]},"z":{"dtype":"F32","shape":[0,5],"data_offsets":[4,4]}})";
  auto f = SafetensorsFile::FromBuffer(Build(header, Bytes(std::vector<float>{7.f})), "scalar");
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ((*f)->Find("s")->numel(), 1);
  EXPECT_EQ((*f)->Find("z")->numel(), 0);
}

TEST(SafetensorsTest, RejectsFileShorterThanLengthPrefix) {
  ExpectInvalid("", "shorter than the 8-byte");
  ExpectInvalid(std::string(7, '\0'), "shorter than the 8-byte");
}

TEST(SafetensorsTest, RejectsHeaderLongerThanFile) {
  std::string b = Build("{}", "");
  b[0] = 100;  // claims 100 header bytes, file has 2
  ExpectInvalid(b, "exceeds file size");
  std::string huge(8, '\xff');  // 2^64-1
  ExpectInvalid(huge + "{}", "too large");
}

TEST(SafetensorsTest, RejectsNonJsonAndNonObjectHeaders) {
  ExpectInvalid(Build("{not json", ""), "not a JSON object");
  ExpectInvalid(Build("[1,2,3]", ""), "not a JSON object");
  ExpectInvalid(Build("42", ""), "not a JSON object");
}

TEST(SafetensorsTest, RejectsEntriesMissingFields) {
  const std::string data(4, '\0');
  ExpectInvalid(Build(R"({"t":{"shape":[1],"data_offsets":[0,4]}})", data),
                "tensor \"t\": entry needs dtype");
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","data_offsets":[0,4]}})", data), "tensor \"t\"");
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[1]}})", data), "data_offsets");
  ExpectInvalid(Build(R"({"t":[1,2]})", data), "tensor \"t\"");
}

TEST(SafetensorsTest, RejectsUnknownDtype) {
  ExpectInvalid(Build(R"({"t":{"dtype":"F8_E4M3","shape":[4],"data_offsets":[0,4]}})",
                      std::string(4, '\0')),
                "unsupported dtype \"F8_E4M3\"");
  ExpectInvalid(Build(R"({"t":{"dtype":7,"shape":[4],"data_offsets":[0,4]}})", std::string(4, '\0')),
                "dtype is not a string");
}

TEST(SafetensorsTest, RejectsOffsetsOutOfRange) {
  // 8 data bytes; the tensor claims [4, 12).
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
                      std::string(8, '\0')),
                "outside the data section of 8 bytes");
  // begin > end.
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[0],"data_offsets":[4,0]}})",
                      std::string(8, '\0')),
                "outside the data section");
  // Negative offset and wrong arity.
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[1],"data_offsets":[-4,0]}})",
                      std::string(8, '\0')),
                "data_offsets must be two non-negative integers");
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[1],"data_offsets":[0]}})",
                      std::string(8, '\0')),
                "data_offsets must be two non-negative integers");
}

TEST(SafetensorsTest, RejectsSpanNotMatchingShape) {
  // F16 [3] needs 6 bytes, span is 8.
  ExpectInvalid(Build(R"({"t":{"dtype":"F16","shape":[3],"data_offsets":[0,8]}})",
                      std::string(8, '\0')),
                "span 8 bytes but shape needs 6");
}

TEST(SafetensorsTest, RejectsOverlappingRanges) {
  ExpectInvalid(Build(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                      R"("b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
                      std::string(12, '\0')),
                "overlap");
  // Touching ranges are fine.
  auto ok = SafetensorsFile::FromBuffer(
      Build(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
            R"("b":{"dtype":"F32","shape":[1],"data_offsets":[8,12]}})",
            std::string(12, '\0')),
      "touch");
  EXPECT_TRUE(ok.ok()) << ok.status();
}

TEST(SafetensorsTest, RejectsNegativeOrNonIntegerDims) {
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}})",
                      std::string(4, '\0')),
                "negative dimension");
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":[1.5],"data_offsets":[0,4]}})",
                      std::string(4, '\0')),
                "negative dimension");
  ExpectInvalid(Build(R"({"t":{"dtype":"F32","shape":7,"data_offsets":[0,4]}})",
                      std::string(4, '\0')),
                "shape is not an array");
}

TEST(SafetensorsTest, RejectsBadMetadata) {
  ExpectInvalid(Build(R"({"__metadata__":{"k":1}})", ""), "__metadata__ values must be strings");
  ExpectInvalid(Build(R"({"__metadata__":[1]})", ""), "__metadata__ is not an object");
}

TensorView View(DType dt, const std::string& bytes, int64_t n) {
  TensorView t;
  t.name = "v";
  t.dtype = dt;
  t.shape = {n};
  t.data = reinterpret_cast<const uint8_t*>(bytes.data());
  t.nbytes = bytes.size();
  return t;
}

TEST(SafetensorsTest, ToFloat32Bf16) {
  // 0x3F80 = 1.0, 0xBF80 = -1.0, 0x4049 = 3.140625, 0x7F80 = +inf, 0x0001 = smallest subnormal 2^-133.
  const std::string b = Bytes(std::vector<uint16_t>{0x3F80, 0xBF80, 0x4049, 0x7F80, 0x0001});
  auto v = ToFloat32(View(DType::kBF16, b, 5));
  ASSERT_TRUE(v.ok());
  EXPECT_EQ((*v)[0], 1.0f);
  EXPECT_EQ((*v)[1], -1.0f);
  EXPECT_EQ((*v)[2], 3.140625f);
  EXPECT_TRUE(std::isinf((*v)[3]) && (*v)[3] > 0);
  EXPECT_EQ((*v)[4], std::ldexp(1.0f, -133));
}

TEST(SafetensorsTest, ToFloat32F16) {
  // 0x3C00 = 1, 0xC000 = -2, 0x3555 = 0.333251953125, 0x7BFF = 65504, 0x0001 = 2^-24, 0xFC00 = -inf.
  const std::string b = Bytes(std::vector<uint16_t>{0x3C00, 0xC000, 0x3555, 0x7BFF, 0x0001, 0xFC00});
  auto v = ToFloat32(View(DType::kF16, b, 6));
  ASSERT_TRUE(v.ok());
  EXPECT_EQ((*v)[0], 1.0f);
  EXPECT_EQ((*v)[1], -2.0f);
  EXPECT_EQ((*v)[2], 0.333251953125f);
  EXPECT_EQ((*v)[3], 65504.0f);
  EXPECT_EQ((*v)[4], std::ldexp(1.0f, -24));
  EXPECT_TRUE(std::isinf((*v)[5]) && (*v)[5] < 0);
}

TEST(SafetensorsTest, ToFloat32F32AndF64) {
  const std::string f = Bytes(std::vector<float>{0.1f, -7.5f, 1e30f});
  auto v = ToFloat32(View(DType::kF32, f, 3));
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(*v, (std::vector<float>{0.1f, -7.5f, 1e30f}));
  const std::string d = Bytes(std::vector<double>{0.5, -0.1, 1e300});
  auto w = ToFloat32(View(DType::kF64, d, 3));
  ASSERT_TRUE(w.ok());
  EXPECT_EQ((*w)[0], 0.5f);
  EXPECT_EQ((*w)[1], -0.1f);  // nearest float to the double -0.1
  EXPECT_TRUE(std::isinf((*w)[2]));
}

TEST(SafetensorsTest, ToFloat32RejectsIntegerDtype) {
  const std::string i = Bytes(std::vector<int32_t>{1, 2});
  auto v = ToFloat32(View(DType::kI32, i, 2));
  ASSERT_FALSE(v.ok());
  EXPECT_EQ(v.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(std::string(v.status().message()).find("I32"), std::string::npos) << v.status();
}

class SafetensorsDirTest : public ::testing::Test {
 protected:
  vla::testing::ScopedTempDir dir_{"safetensors_test"};
  const fs::path& root_ = dir_.path();
};

std::string Slurp(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}
void Spit(const fs::path& p, const std::string& s) {
  std::ofstream f(p, std::ios::binary | std::ios::trunc);
  f << s;
}

TEST_F(SafetensorsDirTest, ReadGzipFileRoundTrip) {
  std::string payload;
  for (int i = 0; i < 200000; ++i) payload.push_back(static_cast<char>((i * 131) ^ (i >> 7)));
  const std::string path = (root_ / "x.bin.gz").string();
  gzFile g = gzopen(path.c_str(), "wb");
  ASSERT_NE(g, nullptr);
  ASSERT_EQ(gzwrite(g, payload.data(), static_cast<unsigned>(payload.size())),
            static_cast<int>(payload.size()));
  ASSERT_EQ(gzclose(g), Z_OK);
  EXPECT_LT(fs::file_size(path), payload.size() + 100);
  auto r = ReadGzipFile(path);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(*r, payload);

  auto missing = ReadGzipFile((root_ / "nope.gz").string());
  EXPECT_FALSE(missing.ok());
}

TEST_F(SafetensorsDirTest, ReadGzipFileRejectsTruncatedStream) {
  const std::string path = (root_ / "t.gz").string();
  std::string payload(100000, 'a');
  for (size_t i = 0; i < payload.size(); ++i) payload[i] = static_cast<char>(i * 7919 % 251);
  gzFile g = gzopen(path.c_str(), "wb");
  ASSERT_NE(g, nullptr);
  gzwrite(g, payload.data(), static_cast<unsigned>(payload.size()));
  gzclose(g);
  std::string bytes = Slurp(path);
  Spit(path, bytes.substr(0, bytes.size() / 2));
  auto r = ReadGzipFile(path);
  EXPECT_FALSE(r.ok()) << "a truncated gzip read as " << (r.ok() ? r->size() : 0) << " bytes";
}

TEST_F(SafetensorsDirTest, OpenDirShardedMatchesSingleFile) {
  const fs::path one = root_ / "one", three = root_ / "three";
  ASSERT_TRUE(vla::tools::WriteTinyModel(one.string(), 5, 1).ok());
  ASSERT_TRUE(vla::tools::WriteTinyModel(three.string(), 5, 3).ok());
  ASSERT_TRUE(fs::exists(three / "model.safetensors.index.json"));
  auto a = Checkpoint::OpenDir(one.string());
  auto b = Checkpoint::OpenDir(three.string());
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  ASSERT_EQ((*a)->tensors().size(), (*b)->tensors().size());
  const json idx = json::parse(Slurp(three / "model.safetensors.index.json"));
  EXPECT_EQ(idx["weight_map"].size(), (*b)->tensors().size());
  std::set<std::string> shards;
  for (auto& [k, v] : idx["weight_map"].items()) shards.insert(v.get<std::string>());
  EXPECT_EQ(shards.size(), 3u);
  for (const auto& [name, va] : (*a)->tensors()) {
    const TensorView* vb = (*b)->Find(name);
    ASSERT_NE(vb, nullptr) << name;
    EXPECT_EQ(va->shape, vb->shape) << name;
    EXPECT_EQ(va->dtype, vb->dtype) << name;
    ASSERT_EQ(va->nbytes, vb->nbytes) << name;
    EXPECT_EQ(std::memcmp(va->data, vb->data, va->nbytes), 0) << name;
  }
  EXPECT_EQ((*b)->Find("no.such.tensor"), nullptr);
}

TEST_F(SafetensorsDirTest, OpenDirErrors) {
  const fs::path d = root_ / "m";
  ASSERT_TRUE(vla::tools::WriteTinyModel(d.string(), 1, 3).ok());
  const fs::path ip = d / "model.safetensors.index.json";
  const std::string orig = Slurp(ip);
  const json idx = json::parse(orig);
  const std::string first = idx["weight_map"].begin().key();
  const std::string first_shard = idx["weight_map"].begin().value();
  std::string other_shard;
  for (auto& [k, v] : idx["weight_map"].items()) {
    if (v != first_shard) other_shard = v.get<std::string>();
  }
  ASSERT_FALSE(other_shard.empty());

  {  // The index names a shard that does not exist.
    json j = idx;
    j["weight_map"]["extra.weight"] = "model-00009-of-00009.safetensors";
    Spit(ip, j.dump());
    auto c = Checkpoint::OpenDir(d.string());
    ASSERT_FALSE(c.ok());
    EXPECT_EQ(c.status().code(), absl::StatusCode::kNotFound) << c.status();
    EXPECT_NE(std::string(c.status().message()).find("model-00009-of-00009.safetensors"),
              std::string::npos)
        << c.status();
  }
  {  // The index places a tensor in a shard other than the one holding it.
    json j = idx;
    j["weight_map"][first] = other_shard;
    Spit(ip, j.dump());
    auto c = Checkpoint::OpenDir(d.string());
    ASSERT_FALSE(c.ok());
    EXPECT_EQ(c.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(std::string(c.status().message()).find("\"" + first + "\""), std::string::npos)
        << c.status();
    EXPECT_NE(std::string(c.status().message()).find("does not place it there"), std::string::npos)
        << c.status();
  }
  {  // The index lists a tensor no shard holds.
    json j = idx;
    j["weight_map"]["phantom.weight"] = first_shard;
    Spit(ip, j.dump());
    auto c = Checkpoint::OpenDir(d.string());
    ASSERT_FALSE(c.ok());
    EXPECT_NE(std::string(c.status().message()).find("phantom.weight"), std::string::npos)
        << c.status();
  }
  {  // Not an index.
    Spit(ip, "{\"metadata\":{}}");
    auto c = Checkpoint::OpenDir(d.string());
    ASSERT_FALSE(c.ok());
    EXPECT_NE(std::string(c.status().message()).find("weight_map"), std::string::npos) << c.status();
  }
  {  // Shard names with a path are refused.
    json j = idx;
    j["weight_map"][first] = "../" + first_shard;
    Spit(ip, j.dump());
    EXPECT_FALSE(Checkpoint::OpenDir(d.string()).ok());
  }
  Spit(ip, orig);
  EXPECT_TRUE(Checkpoint::OpenDir(d.string()).ok());
  // No weights at all.
  const fs::path empty = root_ / "empty";
  fs::create_directories(empty);
  auto c = Checkpoint::OpenDir(empty.string());
  ASSERT_FALSE(c.ok());
  EXPECT_EQ(c.status().code(), absl::StatusCode::kNotFound);
}

}  // namespace
}  // namespace vla::checkpoint
