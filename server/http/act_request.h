// OpenVLA's REST protocol (vla-scripts/deploy.py): POST /act with a JSON body whose arrays are
// json-numpy encoded,
//
//   {"image": <uint8 [H, W, 3]>, "instruction": "pick up the cup", "unnorm_key": "bridge_orig"}
//
// ("unnorm_key" optional), or {"encoded": "<that JSON as a string>"} for clients without
// json-numpy; the reply is the 7-float action, json-numpy encoded (a JSON string holding that
// encoding when the request was double-encoded). Ours adds an optional "session_id": that
// client-chosen episode's next step (server/http/act_sessions.h). Other fields are ignored, as
// deploy.py ignores them. Unlike deploy.py, which answers the string "error" with status 200, a
// bad request is a real HTTP status with a JSON body (ErrorBody).
#pragma once

#include <array>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/openvla/preprocess.h"
#include "server/episode_names.h"
#include "server/image_decoder.h"

namespace vla::server::http {

struct ActRequest {
  openvla::RgbImage image;  // at the size sent
  std::string instruction;
  std::string unnorm_key;       // "" (absent or null): the model's only key
  std::string session_id;       // "" (absent or null): a stateless Predict
  bool double_encoded = false;  // {"encoded": ...}: the reply is a JSON string too
};

// Longest accepted "session_id", in bytes.
inline constexpr size_t kMaxClientSessionIdBytes = 256;
// Deepest JSON nesting accepted in a body (a json-numpy image needs 3).
inline constexpr int kMaxJsonDepth = 16;

// The request `body` holds, or INVALID_ARGUMENT "FIELD: ..." naming the field that is wrong
// ("body" when it is not a JSON object at all).
absl::StatusOr<ActRequest> ParseActRequest(absl::string_view body, const ImageLimits& limits);

// The reply body to `action`: deploy.py's JSONResponse of a float64 [7] array.
std::string ActResponseBody(const std::array<float, 7>& action, bool double_encoded);
// What the body cannot carry (a deploy.py client reads only the action): the step's tokens,
// timestep, reuse and timing as response headers (X-Vla-Tokens: "1,2,...", X-Vla-Timestep,
// X-Vla-Reused-Tokens, X-Vla-Session-Id when the step ran in an episode, Server-Timing).
std::vector<std::pair<std::string, std::string>> ActResponseHeaders(const StepReply& reply);

// {"error": MESSAGE, "code": "INVALID_ARGUMENT", "field": FIELD}; "field" is the message's
// leading "FIELD: " when it has one. Invalid UTF-8 in the message becomes U+FFFD.
std::string ErrorBody(const absl::Status& status);
// The HTTP status of an error code (Google's mapping of canonical codes to HTTP: 400, 401, 403,
// 404, 409, 429, 499, 500, 501, 503, 504).
int HttpStatusOf(absl::StatusCode code);

}  // namespace vla::server::http
