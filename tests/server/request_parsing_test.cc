// The server's request parsing (proto/vla/v1/request_parsing.h): invalid UTF-8 in a string
// field survives the parse and is found by InvalidUtf8FieldPath; everything else parses exactly as
// protobuf parses it. Protobuf's own strict parser is the reference for what is UTF-8.
#include "vla/v1/request_parsing.h"

#include <google/protobuf/util/message_differencer.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "server/policy_service.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla::v1 {
namespace {

using google::protobuf::util::MessageDifferencer;

struct Utf8Case {
  std::string bytes;
  bool valid;
};

std::vector<Utf8Case> Utf8Cases() {
  return {
      {"", true},
      {"plain ascii", true},
      {"caf\xc3\xa9", true},                // U+00E9
      {"\xe2\x82\xac", true},               // U+20AC
      {"\xed\x9f\xbf", true},               // U+D7FF, just below the surrogates
      {"\xee\x80\x80", true},               // U+E000, just above them
      {"\xf0\x9d\x84\x9e", true},           // U+1D11E
      {"\xf4\x8f\xbf\xbf", true},           // U+10FFFF, the last code point
      {std::string("nul\0inside", 10), true},
      {"\x80", false},                      // a lone continuation byte
      {"\xc0\xaf", false},                  // overlong "/"
      {"\xc1\xbf", false},                  // overlong
      {"\xe0\x80\xaf", false},              // overlong, 3 bytes
      {"\xf0\x82\x82\xac", false},          // overlong, 4 bytes
      {"\xed\xa0\x80", false},              // U+D800, a surrogate
      {"\xed\xbf\xbf", false},              // U+DFFF
      {"\xf4\x90\x80\x80", false},          // U+110000
      {"\xf5\x80\x80\x80", false},
      {"\xe2\x82", false},                  // truncated
      {"ok \xff", false},
      {"\xc3\x28", false},                  // a lead byte without its continuation
  };
}

TEST(RequestParsingTest, IsValidUtf8AgreesWithProtobufsOwnCheck) {
  for (const Utf8Case& c : Utf8Cases()) {
    EXPECT_EQ(IsValidUtf8(c.bytes), c.valid) << testing::PrintToString(c.bytes);
    StepRequest req;
    req.set_session_id(c.bytes);
    StepRequest parsed;
    EXPECT_EQ(parsed.ParseFromString(req.SerializeAsString()), c.valid)
        << "protobuf disagrees on " << testing::PrintToString(c.bytes);
  }
}

TEST(RequestParsingTest, InvalidUtf8SurvivesTheParseAndIsFoundByPath) {
  StreamEpisodeRequest original;
  StartEpisodeRequest* start = original.mutable_start();
  start->set_instruction("pick \xc0\xaf up");
  start->set_unnorm_key("bridge_orig");
  start->mutable_params()->set_k1(3);
  start->set_relaxed_bins(2);
  const std::string wire = original.SerializeAsString();

  StreamEpisodeRequest strict;
  ASSERT_FALSE(strict.ParseFromString(wire)) << "protobuf no longer rejects invalid UTF-8";
  StreamEpisodeRequest lenient;
  ASSERT_TRUE(ParseKeepingInvalidUtf8(wire, &lenient));
  EXPECT_TRUE(MessageDifferencer::Equals(original, lenient)) << lenient.DebugString();
  EXPECT_EQ(InvalidUtf8FieldPath(lenient), "start.instruction");

  lenient.mutable_start()->set_instruction("fine");
  EXPECT_EQ(InvalidUtf8FieldPath(lenient), "");
  lenient.mutable_step()->set_session_id("\xff");  // the oneof now holds `step`
  EXPECT_EQ(InvalidUtf8FieldPath(lenient), "step.session_id");
}

TEST(RequestParsingTest, RepeatedStringsAreCheckedElementByElement) {
  GetModelInfoResponse original;
  original.add_unnorm_keys("bridge_orig");
  original.add_unnorm_keys("bad \xed\xa0\x80");
  original.set_model_name("tiny");
  GetModelInfoResponse lenient;
  ASSERT_TRUE(ParseKeepingInvalidUtf8(original.SerializeAsString(), &lenient));
  EXPECT_TRUE(MessageDifferencer::Equals(original, lenient)) << lenient.DebugString();
  EXPECT_EQ(InvalidUtf8FieldPath(lenient), "unnorm_keys");
}

TEST(RequestParsingTest, MalformedWireStillFails) {
  StepRequest req;
  req.set_session_id("\xff\xfe");
  req.set_timestep(7);
  const std::string wire = req.SerializeAsString();
  StepRequest out;
  EXPECT_FALSE(ParseKeepingInvalidUtf8(wire.substr(0, wire.size() - 1), &out)) << "truncated";
  EXPECT_FALSE(ParseKeepingInvalidUtf8(std::string("\x0a\x05\xff", 3), &out))
      << "a length past the end";
  EXPECT_FALSE(ParseKeepingInvalidUtf8(std::string("\x00\x01", 2), &out)) << "field number 0";
  EXPECT_FALSE(ParseKeepingInvalidUtf8(std::string("\x10\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01", 12), &out))
      << "an overlong varint";
}

// Lengths are read as protobuf reads them: at most 5 bytes, below 2 GB. A 6-byte length of 0
// (found by tests/fuzz/request_fuzzer) and a 5-byte one whose last byte is 8 or more are refused
// by both parsers; a 5-byte zero-padded length is accepted by both.
TEST(RequestParsingTest, LengthsAreReadAsProtobufReadsThem) {
  const std::vector<std::pair<std::string, const char*>> cases = {
      {std::string("\x0a\x80\x80\x80\x80\x80\x00", 7), "6-byte length"},
      {std::string("\x0a\x80\x80\x80\x80\x08", 6), "5th length byte 8"},
      {std::string("\x0a\x80\x80\x80\x80\x00", 6), "5-byte zero length"},
      {std::string("\x0a\x83\x80\x00xyz", 6), "3-byte length 3"},
  };
  for (const auto& [wire, what] : cases) {
    StepRequest strict, lenient;
    EXPECT_EQ(ParseKeepingInvalidUtf8(wire, &lenient), strict.ParseFromString(wire)) << what;
  }
}

TEST(RequestParsingTest, TheServersDeserializationKeepsTheBytesAndServiceRefusesThem) {
  StepRequest req;
  req.set_session_id(std::string("\xff\xfe", 2));
  req.set_timestep(4);
  req.mutable_image()->set_encoded("not an image");
  const std::string wire = req.SerializeAsString();
  grpc::Slice slice(wire.data(), wire.size());
  grpc::ByteBuffer buffer(&slice, 1);
  StepRequest parsed;
  ASSERT_TRUE(grpc::SerializationTraits<StepRequest>::Deserialize(&buffer, &parsed).ok());
  EXPECT_EQ(parsed.session_id(), std::string("\xff\xfe", 2));
  EXPECT_EQ(parsed.timestep(), 4u);
  EXPECT_EQ(parsed.image().encoded(), "not an image");

  const absl::Status s = server::CheckUtf8(parsed);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(s.message(), "session_id: not valid UTF-8 (every string field must be UTF-8)");
  parsed.set_session_id("0123");
  EXPECT_TRUE(server::CheckUtf8(parsed).ok());

  const std::string garbage("\x1a\x7f", 2);  // image: a length past the end
  grpc::Slice bad_slice(garbage.data(), garbage.size());
  grpc::ByteBuffer bad(&bad_slice, 1);
  EXPECT_FALSE(grpc::SerializationTraits<StepRequest>::Deserialize(&bad, &parsed).ok());
}

}  // namespace
}  // namespace vla::v1
