#include "server/http/openpi_protocol.h"

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "vla/v1/request_parsing.h"

namespace vla::server::http {
namespace {

// The UTF-8 str at `key` ("" when absent or nil); `required`: absent is an error.
absl::StatusOr<std::string> StringField(const msgpack::object& obs, const char* key,
                                        bool required) {
  const msgpack::object* v = FindKey(obs, key);
  if (v == nullptr || v->type == msgpack::type::NIL) {
    if (required) return FieldError(key, "missing (a str)");
    return std::string();
  }
  if (v->type != msgpack::type::STR)
    return FieldError(key, absl::StrCat("expected a str, got ", TypeName(*v)));
  std::string s(v->via.str.ptr, v->via.str.size);
  if (!vla::v1::IsValidUtf8(s)) return FieldError(key, "not valid UTF-8");
  return s;
}

absl::StatusOr<openvla::RgbImage> ImageField(const msgpack::object& v, const std::string& key,
                                             const ImageLimits& limits) {
  if (IsMsgpackNdArray(v)) {
    absl::StatusOr<NdArray> array = DecodeMsgpackNdArray(v, key);
    if (!array.ok()) return array.status();
    return RgbImageFromArray(*array, limits, key);
  }
  if (v.type == msgpack::type::BIN) {
    absl::StatusOr<openvla::RgbImage> image =
        DecodeImage(std::string_view(v.via.bin.ptr, v.via.bin.size), limits);
    if (!image.ok()) return ImageErrorAt(image.status(), key);
    return image;
  }
  return FieldError(
      key, absl::StrCat("expected a uint8 [H, W, 3] array or JPEG/PNG bytes, got ", TypeName(v)));
}

}  // namespace

absl::StatusOr<Observation> ParseObservation(absl::string_view frame,
                                             const ObservationOptions& options) {
  absl::StatusOr<msgpack::object_handle> handle = UnpackFrame(frame, options.msgpack_limits);
  if (!handle.ok()) return handle.status();
  const msgpack::object& obs = handle->get();
  if (obs.type != msgpack::type::MAP) {
    return FieldError("frame", absl::StrCat("expected a msgpack map (the observation dict), got ",
                                            TypeName(obs)));
  }
  Observation out;
  absl::StatusOr<std::string> endpoint = StringField(obs, "endpoint", false);
  if (!endpoint.ok()) return endpoint.status();
  if (*endpoint == "reset") {
    out.endpoint = Endpoint::kReset;
  } else if (!endpoint->empty() && *endpoint != "infer") {
    return FieldError("endpoint",
                      absl::StrCat("\"", *endpoint, "\" is neither \"infer\" nor \"reset\""));
  }
  absl::StatusOr<std::string> session = StringField(obs, "session_id", false);
  if (!session.ok()) return session.status();
  out.session_id = *std::move(session);
  if (out.endpoint == Endpoint::kReset) return out;

  absl::StatusOr<std::string> prompt = StringField(obs, "prompt", true);
  if (!prompt.ok()) return prompt.status();
  out.prompt = *std::move(prompt);
  absl::StatusOr<std::string> key = StringField(obs, "unnorm_key", false);
  if (!key.ok()) return key.status();
  out.unnorm_key = *std::move(key);
  for (const std::string& image_key : options.image_keys) {
    const msgpack::object* v = FindKey(obs, image_key);
    if (v == nullptr) continue;
    absl::StatusOr<openvla::RgbImage> image = ImageField(*v, image_key, options.image_limits);
    if (!image.ok()) return image.status();
    out.image = *std::move(image);
    return out;
  }
  return FieldError(options.image_keys.empty() ? "image" : options.image_keys.front(),
                    absl::StrCat("missing: the observation holds none of the image keys ",
                                 absl::StrJoin(options.image_keys, ", ")));
}

std::string PackMetadata(const ServerMetadata& m) {
  msgpack::sbuffer buf;
  Packer pk(&buf);
  pk.pack_map(9);
  PackStr(pk, "model");
  PackStr(pk, m.model);
  PackStr(pk, "server_version");
  PackStr(pk, m.server_version);
  PackStr(pk, "action_dim");
  pk.pack_int(m.action_dim);
  PackStr(pk, "action_horizon");
  pk.pack_int(1);
  PackStr(pk, "image_size");
  pk.pack_int(m.image_size);
  PackStr(pk, "unnorm_keys");
  pk.pack_array(static_cast<uint32_t>(m.unnorm_keys.size()));
  for (const std::string& k : m.unnorm_keys) PackStr(pk, k);
  PackStr(pk, "default_policy");
  PackStr(pk, m.default_policy);
  PackStr(pk, "image_keys");
  pk.pack_array(static_cast<uint32_t>(m.image_keys.size()));
  for (const std::string& k : m.image_keys) PackStr(pk, k);
  PackStr(pk, "session_ttl_seconds");
  pk.pack_int64(m.session_ttl_seconds);
  return std::string(buf.data(), buf.size());
}

std::string PackStepReply(const StepReply& r) {
  msgpack::sbuffer buf;
  Packer pk(&buf);
  pk.pack_map(6);
  PackStr(pk, "actions");
  PackNdArray(pk, Float32Array(std::vector<float>(r.action.begin(), r.action.end()), {1, 7}));
  PackStr(pk, "tokens");
  pk.pack_array(static_cast<uint32_t>(r.tokens.size()));
  for (int t : r.tokens) pk.pack_int(t);
  PackStr(pk, "timestep");
  pk.pack_int(r.timestep);
  PackStr(pk, "session_id");
  PackStr(pk, r.session_id);
  PackStr(pk, "reuse");
  pk.pack_map(9);
  PackStr(pk, "reused_tokens");
  pk.pack_int(r.reused);
  PackStr(pk, "recomputed_tokens");
  pk.pack_int(r.recomputed);
  PackStr(pk, "reuse_ratio");
  PackFloat64(buf, r.reused / 256.0);
  PackStr(pk, "important_tokens");
  pk.pack_int(r.important);
  PackStr(pk, "static_tokens");
  pk.pack_int(r.static_count);
  PackStr(pk, "prefill_flops");
  PackFloat64(buf, r.prefill_flops);
  PackStr(pk, "full_prefill_flops");
  PackFloat64(buf, r.full_prefill_flops);
  PackStr(pk, "decode_passes");
  pk.pack_int(r.decode_passes);
  PackStr(pk, "draft_tokens_accepted");
  pk.pack_int(r.draft_accepted);
  PackStr(pk, "server_timing");
  const auto total = r.durations_ms.find("total");
  pk.pack_map(static_cast<uint32_t>(r.durations_ms.size() + 1));
  PackStr(pk, "infer_ms");
  PackFloat64(buf, total == r.durations_ms.end() ? 0.0 : total->second);
  for (const auto& [stage, ms] : r.durations_ms) {
    PackStr(pk, absl::StrCat(stage, "_ms"));
    PackFloat64(buf, ms);
  }
  return std::string(buf.data(), buf.size());
}

std::string PackResetReply(const std::string& ended_session_id) {
  msgpack::sbuffer buf;
  Packer pk(&buf);
  pk.pack_map(2);
  PackStr(pk, "reset");
  pk.pack_true();
  PackStr(pk, "ended_session_id");
  PackStr(pk, ended_session_id);
  return std::string(buf.data(), buf.size());
}

}  // namespace vla::server::http
