#include "clients/farm_manifest.h"

#include <google/protobuf/util/json_util.h>

#include <cstdint>
#include <filesystem>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"

namespace vla::clients {
namespace {

using nlohmann::json;
namespace fs = std::filesystem;

constexpr size_t kMaxIdLength = 128;
const char* const kKnownKeys[] = {"id",          "frames",       "video",    "frame_dir",
                                  "instruction", "unnorm_key",   "policy",   "params",
                                  "decode_mode", "relaxed_bins", "max_steps"};

bool IsKnownKey(const std::string& key) {
  for (const char* k : kKnownKeys) {
    if (key == k) return true;
  }
  return false;
}

absl::Status IdError(const std::string& id) {
  return absl::InvalidArgumentError(
      absl::StrCat("\"id\": \"", id, "\" must be 1..", kMaxIdLength,
                   " characters of [A-Za-z0-9._-], not starting with '.'"));
}

absl::Status CheckId(const std::string& id) {
  if (id.empty() || id.size() > kMaxIdLength || id[0] == '.') return IdError(id);
  for (char c : id) {
    if (!absl::ascii_isalnum(static_cast<unsigned char>(c)) && c != '.' && c != '_' && c != '-') {
      return IdError(id);
    }
  }
  return absl::OkStatus();
}

// The string at `key`, "" when absent; an error when present with another type.
absl::StatusOr<std::string> OptionalString(const json& obj, const char* key) {
  const auto it = obj.find(key);
  if (it == obj.end()) return std::string();
  if (!it->is_string()) {
    return absl::InvalidArgumentError(absl::StrCat("\"", key, "\" must be a string"));
  }
  return it->get<std::string>();
}

// The integer at `key` in [min, max]; `fallback` when absent.
absl::StatusOr<int64_t> OptionalInt(const json& obj, const char* key, int64_t min, int64_t max,
                                    int64_t fallback) {
  const auto it = obj.find(key);
  if (it == obj.end()) return fallback;
  const bool integral = it->is_number_integer();
  int64_t v = 0;
  if (integral && it->is_number_unsigned()) {
    const uint64_t u = it->get<uint64_t>();
    v = u > static_cast<uint64_t>(max) ? max + 1 : static_cast<int64_t>(u);
  } else if (integral) {
    v = it->get<int64_t>();
  }
  if (!integral || v < min || v > max) {
    return absl::InvalidArgumentError(absl::StrCat("\"", key, "\" must be an integer in [", min,
                                                   ", ", max, "], not ", it->dump()));
  }
  return v;
}

// "params" as text for ParseReuseParams: a string as is, an object as "k=v,...".
absl::StatusOr<std::string> ParamsText(const json& obj) {
  const auto it = obj.find("params");
  if (it == obj.end()) return std::string();
  if (it->is_string()) return it->get<std::string>();
  if (!it->is_object()) {
    return absl::InvalidArgumentError(
        "\"params\" must be \"key=value,...\" or an object of numbers and booleans");
  }
  std::vector<std::string> items;
  for (const auto& [k, v] : it->items()) {
    if (!v.is_number() && !v.is_boolean()) {
      return absl::InvalidArgumentError(
          absl::StrCat("\"params\": \"", k, "\" must be a number or a boolean, not ", v.dump()));
    }
    items.push_back(absl::StrCat(k, "=", v.dump()));
  }
  return absl::StrJoin(items, ",");
}

std::string FramesKindName(FramesKind kind) {
  switch (kind) {
    case FramesKind::kVideo:
      return "video";
    case FramesKind::kDirectory:
      return "frame_dir";
    case FramesKind::kAny:
      break;
  }
  return "frames";
}

// The frames spec of `obj`: exactly one of frames / video / frame_dir.
absl::Status ParseFrames(const json& obj, const std::string& base_dir, FarmEpisode* ep) {
  int given = 0;
  for (FramesKind kind : {FramesKind::kAny, FramesKind::kVideo, FramesKind::kDirectory}) {
    const std::string key = FramesKindName(kind);
    if (!obj.contains(key)) continue;
    ++given;
    absl::StatusOr<std::string> value = OptionalString(obj, key.c_str());
    if (!value.ok()) return value.status();
    if (value->empty()) {
      return absl::InvalidArgumentError(absl::StrCat("\"", key, "\" must not be empty"));
    }
    ep->frames_kind = kind;
    ep->frames = *value;
  }
  if (given != 1) {
    return absl::InvalidArgumentError(
        "exactly one of \"frames\" (synthetic[:SEED], a video or a directory), \"video\" or "
        "\"frame_dir\" is required");
  }
  const bool synthetic = ep->frames_kind == FramesKind::kAny &&
                         (ep->frames == "synthetic" || absl::StartsWith(ep->frames, "synthetic:"));
  if (synthetic) {
    uint64_t seed;
    if (ep->frames != "synthetic" &&
        !absl::SimpleAtoi(ep->frames.substr(std::string("synthetic:").size()), &seed)) {
      return absl::InvalidArgumentError(
          absl::StrCat("\"frames\": bad synthetic seed in \"", ep->frames, "\" (synthetic:N)"));
    }
    return absl::OkStatus();
  }
  const fs::path path(ep->frames);
  if (path.is_relative() && !base_dir.empty()) {
    ep->frames = (fs::path(base_dir) / path).lexically_normal().string();
  }
  return absl::OkStatus();
}

// The normalised entry: what decides whether a finished episode is still the same episode.
json SpecJson(const FarmEpisode& ep) {
  std::string start;
  google::protobuf::util::JsonPrintOptions options;
  options.preserve_proto_field_names = true;
  (void)google::protobuf::util::MessageToJsonString(ep.start, &start, options);
  return {{"id", ep.id},
          {FramesKindName(ep.frames_kind), ep.frames},
          {"start", json::parse(start, nullptr, /*allow_exceptions=*/false)},
          {"max_steps", ep.max_steps}};
}

absl::StatusOr<FarmEpisode> ParseEpisode(const json& obj, const std::string& base_dir) {
  if (!obj.is_object()) {
    return absl::InvalidArgumentError(
        absl::StrCat("an episode must be a JSON object, not ", obj.type_name()));
  }
  for (const auto& [key, value] : obj.items()) {
    if (!IsKnownKey(key)) {
      return absl::InvalidArgumentError(
          absl::StrCat("unknown key \"", key, "\" (known: ", absl::StrJoin(kKnownKeys, " "), ")"));
    }
  }
  FarmEpisode ep;
  if (!obj.contains("id")) return absl::InvalidArgumentError("\"id\" is required");
  absl::StatusOr<std::string> id = OptionalString(obj, "id");
  if (!id.ok()) return id.status();
  if (absl::Status s = CheckId(*id); !s.ok()) return s;
  ep.id = *id;
  if (absl::Status s = ParseFrames(obj, base_dir, &ep); !s.ok()) return s;

  absl::StatusOr<std::string> instruction = OptionalString(obj, "instruction");
  if (!instruction.ok()) return instruction.status();
  if (instruction->empty()) {
    return absl::InvalidArgumentError("\"instruction\" is required and must not be empty");
  }
  ep.start.set_instruction(*instruction);
  absl::StatusOr<std::string> unnorm_key = OptionalString(obj, "unnorm_key");
  if (!unnorm_key.ok()) return unnorm_key.status();
  ep.start.set_unnorm_key(*unnorm_key);

  absl::StatusOr<std::string> policy_name = OptionalString(obj, "policy");
  if (!policy_name.ok()) return policy_name.status();
  absl::StatusOr<vla::v1::ReusePolicy> policy = ParsePolicyName(*policy_name);
  if (!policy.ok())
    return absl::InvalidArgumentError(absl::StrCat("\"policy\": ", policy.status().message()));
  ep.start.set_policy(*policy);

  absl::StatusOr<std::string> params_text = ParamsText(obj);
  if (!params_text.ok()) return params_text.status();
  absl::StatusOr<vla::v1::ReuseParams> params = ParseReuseParams(*params_text);
  if (!params.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("\"params\": ", params.status().message()));
  }
  *ep.start.mutable_params() = *params;

  absl::StatusOr<std::string> mode_name = OptionalString(obj, "decode_mode");
  if (!mode_name.ok()) return mode_name.status();
  if (!mode_name->empty()) {
    absl::StatusOr<vla::v1::DecodeMode> mode = ParseDecodeModeName(*mode_name);
    if (!mode.ok()) {
      return absl::InvalidArgumentError(absl::StrCat("\"decode_mode\": ", mode.status().message()));
    }
    ep.start.set_decode_mode(*mode);
  }
  absl::StatusOr<int64_t> bins = OptionalInt(obj, "relaxed_bins", 0, UINT32_MAX, 0);
  if (!bins.ok()) return bins.status();
  ep.start.set_relaxed_bins(static_cast<uint32_t>(*bins));
  absl::StatusOr<int64_t> max_steps = OptionalInt(obj, "max_steps", 1, 1000000, 0);
  if (!max_steps.ok()) return max_steps.status();
  ep.max_steps = static_cast<int>(*max_steps);
  ep.spec = SpecJson(ep);
  return ep;
}

// "[json.exception.parse_error.101] parse error at line 1, ..." -> "parse error at line 1, ...".
std::string ParseErrorText(const json::exception& e) {
  std::string what = e.what();
  const size_t close = what.find("] ");
  return close == std::string::npos ? what : what.substr(close + 2);
}

// Adds `where` (and the episode id, when known) to an episode's error.
absl::Status At(const std::string& where, const json& obj, const absl::Status& s) {
  std::string id;
  if (obj.is_object() && obj.contains("id") && obj["id"].is_string()) {
    id = absl::StrCat(" (episode \"", obj["id"].get<std::string>(), "\")");
  }
  return absl::InvalidArgumentError(absl::StrCat(where, id, ": ", s.message()));
}

}  // namespace

absl::StatusOr<FarmManifest> ParseFarmManifest(const std::string& text, const std::string& name,
                                               const std::string& base_dir) {
  FarmManifest manifest;
  manifest.path = name;
  std::set<std::string> ids;
  auto add = [&](const std::string& where, const json& obj, int line) -> absl::Status {
    absl::StatusOr<FarmEpisode> ep = ParseEpisode(obj, base_dir);
    if (!ep.ok()) return At(where, obj, ep.status());
    if (!ids.insert(ep->id).second) {
      return At(where, obj, absl::InvalidArgumentError("duplicate \"id\""));
    }
    ep->line = line;
    manifest.episodes.push_back(std::move(*ep));
    return absl::OkStatus();
  };

  const size_t first = text.find_first_not_of(" \t\r\n");
  if (first == std::string::npos) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": the manifest holds no episodes"));
  }
  json whole;
  bool whole_json = false;
  if (text[first] == '[') {
    try {
      whole = json::parse(text);
    } catch (const json::exception& e) {
      return absl::InvalidArgumentError(
          absl::StrCat(name, ": not valid JSON: ", ParseErrorText(e)));
    }
    whole_json = true;
  } else if (text[first] == '{') {
    // One object holding "episodes" is the JSON form; anything else is read as JSON lines.
    whole = json::parse(text, nullptr, /*allow_exceptions=*/false);
    whole_json = whole.is_object() && whole.contains("episodes");
  }
  if (whole_json) {
    const json& list = whole.is_array() ? whole : whole["episodes"];
    if (!list.is_array()) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": \"episodes\" must be an array"));
    }
    for (size_t i = 0; i < list.size(); ++i) {
      const int index = static_cast<int>(i) + 1;
      if (absl::Status s = add(absl::StrCat(name, ": episode ", index), list[i], index); !s.ok()) {
        return s;
      }
    }
  } else {
    int line_number = 0;
    for (absl::string_view raw : absl::StrSplit(text, '\n')) {
      ++line_number;
      const std::string line(absl::StripAsciiWhitespace(raw));
      if (line.empty() || line[0] == '#') continue;
      const std::string where = absl::StrCat(name, ":", line_number);
      json obj;
      try {
        obj = json::parse(line);
      } catch (const json::exception& e) {
        return absl::InvalidArgumentError(
            absl::StrCat(where, ": not valid JSON: ", ParseErrorText(e)));
      }
      if (absl::Status s = add(where, obj, line_number); !s.ok()) return s;
    }
  }
  if (manifest.episodes.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": the manifest holds no episodes"));
  }
  return manifest;
}

absl::StatusOr<FarmManifest> LoadFarmManifest(const std::string& path) {
  absl::StatusOr<std::string> text = ReadFileBytes(path);
  if (!text.ok()) return text.status();
  const std::string dir = fs::path(path).parent_path().string();
  return ParseFarmManifest(*text, path, dir.empty() ? "." : dir);
}

}  // namespace vla::clients
