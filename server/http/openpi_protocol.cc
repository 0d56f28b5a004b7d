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

// Writes a msgpack map with str keys into its own buffer: the top-level map's entries, and
// nested maps (Map) whose entries follow. The entry counts given must match what is written.
class MapWriter {
 public:
  explicit MapWriter(uint32_t entries) : pk_(&buf_) { pk_.pack_map(entries); }
  // The packer, after `key`: the caller writes the value.
  Packer& Key(absl::string_view key) {
    PackStr(pk_, key);
    return pk_;
  }
  MapWriter& Int(absl::string_view key, int64_t v) {
    Key(key).pack_int64(v);
    return *this;
  }
  MapWriter& Float(absl::string_view key, double v) {
    Key(key);
    PackFloat64(buf_, v);
    return *this;
  }
  MapWriter& Str(absl::string_view key, absl::string_view v) {
    PackStr(Key(key), v);
    return *this;
  }
  MapWriter& Strs(absl::string_view key, const std::vector<std::string>& v) {
    Key(key).pack_array(static_cast<uint32_t>(v.size()));
    for (const std::string& s : v) PackStr(pk_, s);
    return *this;
  }
  // Starts the map value of `key`; its `entries` entries are the next ones written.
  MapWriter& Map(absl::string_view key, uint32_t entries) {
    Key(key).pack_map(entries);
    return *this;
  }
  std::string Done() const { return std::string(buf_.data(), buf_.size()); }

 private:
  msgpack::sbuffer buf_;
  Packer pk_;
};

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
  MapWriter w(9);
  w.Str("model", m.model).Str("server_version", m.server_version);
  w.Int("action_dim", m.action_dim).Int("action_horizon", 1).Int("image_size", m.image_size);
  w.Strs("unnorm_keys", m.unnorm_keys).Str("default_policy", m.default_policy);
  w.Strs("image_keys", m.image_keys).Int("session_ttl_seconds", m.session_ttl_seconds);
  return w.Done();
}

std::string PackStepReply(const StepReply& r) {
  MapWriter w(6);
  PackNdArray(w.Key("actions"),
              Float32Array(std::vector<float>(r.action.begin(), r.action.end()), {1, 7}));
  Packer& tokens = w.Key("tokens");
  tokens.pack_array(static_cast<uint32_t>(r.tokens.size()));
  for (int t : r.tokens) tokens.pack_int(t);
  w.Int("timestep", r.timestep).Str("session_id", r.session_id);
  w.Map("reuse", 9)
      .Int("reused_tokens", r.reused)
      .Int("recomputed_tokens", r.recomputed)
      .Float("reuse_ratio", r.reused / 256.0)
      .Int("important_tokens", r.important)
      .Int("static_tokens", r.static_count)
      .Float("prefill_flops", r.prefill_flops)
      .Float("full_prefill_flops", r.full_prefill_flops)
      .Int("decode_passes", r.decode_passes)
      .Int("draft_tokens_accepted", r.draft_accepted);
  const auto total = r.durations_ms.find("total");
  w.Map("server_timing", static_cast<uint32_t>(r.durations_ms.size() + 1));
  w.Float("infer_ms", total == r.durations_ms.end() ? 0.0 : total->second);
  for (const auto& [stage, ms] : r.durations_ms) w.Float(absl::StrCat(stage, "_ms"), ms);
  return w.Done();
}

std::string PackResetReply(const std::string& ended_session_id) {
  MapWriter w(2);
  w.Key("reset").pack_true();
  w.Str("ended_session_id", ended_session_id);
  return w.Done();
}

}  // namespace vla::server::http
