// OpenVLA's REST /act bodies (server/http/act_request.h): the request exactly as deploy.py's
// docstring sends it (requests.post(json=...) after json_numpy.patch()) and its "encoded"
// variant, every validation error naming its field, and the reply deploy.py's clients read.
#include "server/http/act_request.h"

#include <gtest/gtest.h>

#include <cstring>
#include <map>

#include "absl/strings/match.h"
#include "nlohmann/json.hpp"
#include "server/http/json_numpy.h"

namespace vla::server::http {
namespace {

using nlohmann::json;

// json-numpy of np.arange(6, dtype=np.uint8).reshape(1, 2, 3), as json_numpy.dumps writes it.
const json kImage = json::parse(R"({"__numpy__": "AAECAwQF", "dtype": "|u1", "shape": [1, 2, 3]})");

TEST(ParseActRequestTest, TakesDeployPysBody) {
  const json body = {{"image", kImage}, {"instruction", "do something"}};
  absl::StatusOr<ActRequest> r = ParseActRequest(body.dump(), ImageLimits{});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->instruction, "do something");
  EXPECT_EQ(r->unnorm_key, "");
  EXPECT_EQ(r->session_id, "");
  EXPECT_FALSE(r->double_encoded);
  EXPECT_EQ(r->image.width, 2);
  EXPECT_EQ(r->image.height, 1);
  EXPECT_EQ(r->image.pixels, (std::vector<uint8_t>{0, 1, 2, 3, 4, 5}));
}

TEST(ParseActRequestTest, TakesTheOptionalFieldsAndTheEncodedForm) {
  const json inner = {{"image", kImage},
                      {"instruction", "open the drawer"},
                      {"unnorm_key", "bridge_orig"},
                      {"session_id", "robot-7"},
                      {"extra", 1}};
  absl::StatusOr<ActRequest> r = ParseActRequest(json{{"encoded", inner.dump()}}.dump(), {});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_TRUE(r->double_encoded);
  EXPECT_EQ(r->unnorm_key, "bridge_orig");
  EXPECT_EQ(r->session_id, "robot-7");
  const json nulls = {
      {"image", kImage}, {"instruction", "x"}, {"unnorm_key", nullptr}, {"session_id", nullptr}};
  r = ParseActRequest(nulls.dump(), {});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->unnorm_key, "");
  EXPECT_EQ(r->session_id, "");
}

TEST(ParseActRequestTest, RefusesBadBodiesNamingTheField) {
  const std::string deep = std::string(20, '[') + std::string(20, ']');
  const json zero = json::parse(R"({"__numpy__": "", "dtype": "|u1", "shape": [0, 0, 3]})");
  const json floats = json::parse(R"({"__numpy__": "AADAPw==", "dtype": "<f4", "shape": [1]})");
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"", "body: not valid JSON"},
      {"not json", "body: not valid JSON"},
      {"{\"instruction\": \"\xff\xfe\"}", "body: not valid JSON"},  // invalid UTF-8
      {R"({"instruction": "\udc80"})", "body: not valid JSON"},     // a lone surrogate
      {deep, "body: nested deeper than 16 levels"},
      {"[1, 2]", "body: expected a JSON object"},
      {json{{"instruction", "x"}}.dump(), "image: missing"},
      {json{{"image", kImage}}.dump(), "instruction: missing"},
      {json{{"image", kImage}, {"instruction", 5}}.dump(), "instruction: expected a string"},
      {json{{"image", "AAEC"}, {"instruction", "x"}}.dump(), "image: expected a json-numpy array"},
      {json{{"image", zero}, {"instruction", "x"}}.dump(), "image: shape [0, 0, 3] has no pixels"},
      {json{{"image", floats}, {"instruction", "x"}}.dump(), "image: dtype \"<f4\" is not uint8"},
      {json{{"image", kImage}, {"instruction", "x"}, {"unnorm_key", 3}}.dump(),
       "unnorm_key: expected a string"},
      {json{{"image", kImage}, {"instruction", "x"}, {"session_id", ""}}.dump(),
       "session_id: empty"},
      {json{{"image", kImage}, {"instruction", "x"}, {"session_id", std::string(300, 'a')}}.dump(),
       "session_id: longer than 256 bytes"},
      {json{{"encoded", "{}"}, {"instruction", "x"}}.dump(), "encoded: must be the only field"},
      {json{{"encoded", 1}}.dump(), "encoded: expected a string"},
      {json{{"encoded", "nope"}}.dump(), "encoded: not valid JSON"},
  };
  for (const auto& [body, message] : cases) {
    absl::StatusOr<ActRequest> r = ParseActRequest(body, ImageLimits{});
    ASSERT_FALSE(r.ok()) << message;
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StartsWith(r.status().message(), message)) << r.status();
  }
  ImageLimits tiny;
  tiny.max_side = 1;
  absl::StatusOr<ActRequest> big =
      ParseActRequest(json{{"image", kImage}, {"instruction", "x"}}.dump(), tiny);
  ASSERT_FALSE(big.ok());
  EXPECT_TRUE(absl::StartsWith(big.status().message(), "image: 2x1 exceeds the server limit"))
      << big.status();
}

TEST(ActResponseTest, TheBodyIsTheJsonNumpyFloat64Action) {
  const std::array<float, 7> action = {0.5f, -0.25f, 0, 0, 0, 0, 1};
  const json body = json::parse(ActResponseBody(action, false));
  absl::StatusOr<NdArray> a = DecodeJsonNumpy(body, "reply");
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->dtype, "<f8");
  EXPECT_EQ(a->shape, std::vector<int64_t>{7});
  double v[7];
  std::memcpy(v, a->data.data(), sizeof(v));
  EXPECT_EQ(v[0], 0.5);
  EXPECT_EQ(v[1], -0.25);
  EXPECT_EQ(v[6], 1.0);
  // Double-encoded: a JSON string holding the same object.
  const json outer = json::parse(ActResponseBody(action, true));
  ASSERT_TRUE(outer.is_string());
  EXPECT_EQ(json::parse(outer.get<std::string>()), body);
}

TEST(ActResponseTest, HeadersCarryTheTokensAndTimings) {
  StepReply r;
  r.tokens = {1, 2, 3, 4, 5, 6, 7};
  r.timestep = 4;
  r.reused = 100;
  r.session_id = "abc";
  r.durations_ms = {{"prefill", 2.5}, {"total", 9}};
  std::map<std::string, std::string> h;
  for (const auto& [k, v] : ActResponseHeaders(r)) h[k] = v;
  EXPECT_EQ(h["X-Vla-Tokens"], "1,2,3,4,5,6,7");
  EXPECT_EQ(h["X-Vla-Timestep"], "4");
  EXPECT_EQ(h["X-Vla-Reused-Tokens"], "100");
  EXPECT_EQ(h["X-Vla-Session-Id"], "abc");
  EXPECT_EQ(h["Server-Timing"], "prefill;dur=2.5, total;dur=9");
}

TEST(ErrorBodyTest, NamesTheCodeAndTheField) {
  EXPECT_EQ(json::parse(ErrorBody(absl::InvalidArgumentError("image: shape [2] is not [H, W, 3]"))),
            (json{{"error", "image: shape [2] is not [H, W, 3]"},
                  {"code", "INVALID_ARGUMENT"},
                  {"field", "image"}}));
  const json no_field = json::parse(ErrorBody(absl::NotFoundError("unknown session 12: gone")));
  EXPECT_FALSE(no_field.contains("field"));
  EXPECT_EQ(no_field["code"], "NOT_FOUND");
  // Invalid UTF-8 in a message does not break the body.
  const json replaced = json::parse(ErrorBody(absl::InvalidArgumentError("prompt: \xff")));
  EXPECT_EQ(replaced["field"], "prompt");
}

TEST(HttpStatusOfTest, MapsEveryCanonicalCode) {
  using C = absl::StatusCode;
  const std::map<C, int> want = {
      {C::kOk, 200},
      {C::kCancelled, 499},
      {C::kUnknown, 500},
      {C::kInvalidArgument, 400},
      {C::kDeadlineExceeded, 504},
      {C::kNotFound, 404},
      {C::kAlreadyExists, 409},
      {C::kPermissionDenied, 403},
      {C::kResourceExhausted, 429},
      {C::kFailedPrecondition, 400},
      {C::kAborted, 409},
      {C::kOutOfRange, 400},
      {C::kUnimplemented, 501},
      {C::kInternal, 500},
      {C::kUnavailable, 503},
      {C::kDataLoss, 500},
      {C::kUnauthenticated, 401},
  };
  for (const auto& [code, status] : want) {
    EXPECT_EQ(HttpStatusOf(code), status) << absl::StatusCodeToString(code);
  }
}

}  // namespace
}  // namespace vla::server::http
