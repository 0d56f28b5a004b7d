// openpi's WebSocket policy protocol (the openpi-client package's WebsocketClientPolicy), as
// this server speaks it:
//   - on connect the server sends one binary frame: the metadata map (PackMetadata);
//   - each binary frame from the client is a msgpack-numpy observation map (ParseObservation);
//     the reply is one binary frame (PackStepReply; PackResetReply for endpoint "reset");
//   - an error is a text frame with the message, then close code 1011 (the connection's
//     episode ends).
// RoboArena's variant adds "session_id" and "endpoint": "infer" | "reset" to the observation.
#pragma once

#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/openvla/preprocess.h"
#include "server/episode_names.h"
#include "server/http/msgpack_numpy.h"
#include "server/image_decoder.h"

namespace vla::server::http {

// The keys that may hold the camera image, in the order they are looked up.
inline const std::vector<std::string> kDefaultImageKeys = {"observation/image", "image",
                                                           "observation/exterior_image_1_left"};

struct ObservationOptions {
  std::vector<std::string> image_keys = kDefaultImageKeys;
  ImageLimits image_limits;
  MsgpackLimits msgpack_limits;
};

enum class Endpoint { kInfer, kReset };

struct Observation {
  Endpoint endpoint = Endpoint::kInfer;
  std::string prompt;
  std::string unnorm_key;   // "" (absent or nil): the model's only key
  std::string session_id;   // "" (absent or nil): the connection's current episode
  openvla::RgbImage image;  // kInfer: at the size sent
};

// The observation of one binary frame: a msgpack map with str (or bin) keys,
//   "<image key>": uint8 [H, W, 3] msgpack-numpy array, or the bytes of a JPEG/PNG file;
//   "prompt": str (required for "infer");
//   "unnorm_key", "session_id": str or nil (optional);
//   "endpoint": "infer" (the default) or "reset" (no image or prompt needed);
// every other key is ignored. The image is the first of options.image_keys present. Else
// INVALID_ARGUMENT "FIELD: ..." (strings must be UTF-8).
absl::StatusOr<Observation> ParseObservation(absl::string_view frame,
                                             const ObservationOptions& options);

// What the server says about itself on connect (WebsocketClientPolicy.get_server_metadata()).
struct ServerMetadata {
  std::string model;
  std::string server_version;
  int action_dim = 7;
  int image_size = 224;
  std::vector<std::string> unnorm_keys;
  std::string default_policy;
  std::vector<std::string> image_keys;
  int64_t session_ttl_seconds = 0;
};
std::string PackMetadata(const ServerMetadata& m);

// The reply to an "infer" observation: {"actions": float32 [1, 7], "tokens": [7 ints],
// "timestep", "session_id", "reuse": {reused_tokens, recomputed_tokens, reuse_ratio,
// important_tokens, static_tokens, prefill_flops, full_prefill_flops, decode_passes,
// draft_tokens_accepted}, "server_timing": {"infer_ms": the server's total, "<stage>_ms": ...}}.
std::string PackStepReply(const StepReply& r);
// The reply to "reset": {"reset": true, "ended_session_id": the episode that ended ("" if none)}.
std::string PackResetReply(const std::string& ended_session_id);

}  // namespace vla::server::http
