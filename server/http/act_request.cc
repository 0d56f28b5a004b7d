#include "server/http/act_request.h"

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "nlohmann/json.hpp"
#include "server/http/json_numpy.h"

namespace vla::server::http {
namespace {
using nlohmann::json;

// `text` as JSON, or INVALID_ARGUMENT naming `field`. Nesting deeper than kMaxJsonDepth is
// refused (the parser itself has no depth limit).
absl::StatusOr<json> ParseJson(absl::string_view text, absl::string_view field) {
  bool too_deep = false;
  json::parser_callback_t cb = [&too_deep](int depth, json::parse_event_t, json&) {
    too_deep = too_deep || depth > kMaxJsonDepth;
    return !too_deep;
  };
  try {
    json v = json::parse(text.begin(), text.end(), cb);
    if (too_deep)
      return FieldError(field, absl::StrCat("nested deeper than ", kMaxJsonDepth, " levels"));
    return v;
  } catch (const json::exception& e) {
    return FieldError(field, absl::StrCat("not valid JSON (", e.what(), ")"));
  }
}

// The optional string `key` of `body` ("" when absent or null).
absl::StatusOr<std::string> OptionalString(const json& body, const char* key) {
  if (!body.contains(key) || body[key].is_null()) return std::string();
  if (!body[key].is_string()) return FieldError(key, "expected a string");
  return body[key].get<std::string>();
}

}  // namespace

absl::StatusOr<ActRequest> ParseActRequest(absl::string_view text, const ImageLimits& limits) {
  absl::StatusOr<json> body = ParseJson(text, "body");
  if (!body.ok()) return body.status();
  if (!body->is_object()) {
    return FieldError("body", "expected a JSON object {\"image\": ..., \"instruction\": ...}");
  }
  ActRequest out;
  if (body->contains("encoded")) {
    if (body->size() != 1) return FieldError("encoded", "must be the only field of the body");
    if (!(*body)["encoded"].is_string())
      return FieldError("encoded", "expected a string holding JSON");
    body = ParseJson((*body)["encoded"].get_ref<const std::string&>(), "encoded");
    if (!body.ok()) return body.status();
    if (!body->is_object())
      return FieldError("encoded", "expected a JSON object inside the string");
    out.double_encoded = true;
  }
  if (!body->contains("image"))
    return FieldError("image", "missing (a json-numpy uint8 [H, W, 3] array)");
  absl::StatusOr<NdArray> array = DecodeJsonNumpy((*body)["image"], "image");
  if (!array.ok()) return array.status();
  absl::StatusOr<openvla::RgbImage> image = RgbImageFromArray(*array, limits, "image");
  if (!image.ok()) return image.status();
  out.image = *std::move(image);
  if (!body->contains("instruction")) return FieldError("instruction", "missing");
  if (!(*body)["instruction"].is_string()) return FieldError("instruction", "expected a string");
  out.instruction = (*body)["instruction"].get<std::string>();
  absl::StatusOr<std::string> key = OptionalString(*body, "unnorm_key");
  if (!key.ok()) return key.status();
  out.unnorm_key = *std::move(key);
  absl::StatusOr<std::string> session = OptionalString(*body, "session_id");
  if (!session.ok()) return session.status();
  if (body->contains("session_id") && !(*body)["session_id"].is_null() && session->empty()) {
    return FieldError("session_id", "empty (leave it out for a stateless request)");
  }
  if (session->size() > kMaxClientSessionIdBytes) {
    return FieldError("session_id",
                      absl::StrCat("longer than ", kMaxClientSessionIdBytes, " bytes"));
  }
  out.session_id = *std::move(session);
  return out;
}

std::string ActResponseBody(const std::array<float, 7>& action, bool double_encoded) {
  const std::vector<double> values(action.begin(), action.end());
  const std::string encoded = EncodeJsonNumpy(Float64Array(values, {7})).dump();
  return double_encoded ? json(encoded).dump() : encoded;
}

std::vector<std::pair<std::string, std::string>> ActResponseHeaders(const StepReply& r) {
  std::vector<std::pair<std::string, std::string>> h = {
      {"X-Vla-Tokens", absl::StrJoin(r.tokens, ",")},
      {"X-Vla-Timestep", absl::StrCat(r.timestep)},
      {"X-Vla-Reused-Tokens", absl::StrCat(r.reused)},
  };
  if (!r.session_id.empty()) h.emplace_back("X-Vla-Session-Id", r.session_id);
  std::vector<std::string> timing;
  for (const auto& [stage, ms] : r.durations_ms) timing.push_back(absl::StrCat(stage, ";dur=", ms));
  h.emplace_back("Server-Timing", absl::StrJoin(timing, ", "));
  return h;
}

std::string ErrorBody(const absl::Status& status) {
  const std::string message(status.message());
  json body = {{"error", message}, {"code", absl::StatusCodeToString(status.code())}};
  const size_t colon = message.find(": ");
  if (colon != std::string::npos && colon > 0) {
    const std::string field = message.substr(0, colon);
    const bool word = std::all_of(field.begin(), field.end(), [](char c) {
      return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '/' ||
             c == '.' || c == '-';
    });
    if (word) body["field"] = field;
  }
  return body.dump(-1, ' ', false, json::error_handler_t::replace);
}

int HttpStatusOf(absl::StatusCode code) {
  using C = absl::StatusCode;
  static constexpr std::pair<C, int> kStatus[] = {
      {C::kOk, 200},
      {C::kInvalidArgument, 400},
      {C::kFailedPrecondition, 400},
      {C::kOutOfRange, 400},
      {C::kUnauthenticated, 401},
      {C::kPermissionDenied, 403},
      {C::kNotFound, 404},
      {C::kAlreadyExists, 409},
      {C::kAborted, 409},
      {C::kResourceExhausted, 429},
      {C::kCancelled, 499},
      {C::kUnimplemented, 501},
      {C::kUnavailable, 503},
      {C::kDeadlineExceeded, 504},
  };
  for (const auto& [c, status] : kStatus) {
    if (c == code) return status;
  }
  return 500;  // kUnknown, kInternal, kDataLoss
}

}  // namespace vla::server::http
