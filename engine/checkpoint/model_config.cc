#include "engine/checkpoint/model_config.h"

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <limits>
#include <type_traits>

#include "absl/strings/str_cat.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/core/status_macros.h"
#include "nlohmann/json.hpp"

namespace vla::checkpoint {
namespace {
using json = nlohmann::json;

absl::Status ConfigError(const std::string& what) {
  return absl::InvalidArgumentError(absl::StrCat("config.json: ", what));
}

// Upper bounds on the sizes a config may declare: far above any OpenVLA / Llama checkpoint
// (openvla-7b: 32 layers, width 4096, MLP 11008, vocab 32064), low enough that a corrupt value
// fails here instead of exhausting memory while the tensor table is built.
constexpr int kMaxLayers = 1024;
constexpr int kMaxWidth = 1 << 16;
constexpr int kMaxMlp = 1 << 20;
constexpr int kMaxVocab = 1 << 22;
constexpr int kMaxPositions = 1 << 20;

// obj[key] as T, `fallback` when absent or null. Numbers are range-checked for T (a JSON
// integer never wraps, a float key never overflows) and an integer key accepts only integral
// values.
template <typename T>
absl::StatusOr<T> Get(const json& obj, const char* key, T fallback) {
  if (!obj.contains(key) || obj[key].is_null()) return fallback;
  const json& v = obj[key];
  auto wrong = [key](const std::string& what) {
    return ConfigError(absl::StrCat("key \"", key, "\" ", what));
  };
  if constexpr (std::is_same_v<T, bool>) {
    if (!v.is_boolean()) return wrong("must be true or false");
    return v.get<bool>();
  } else if constexpr (std::is_integral_v<T>) {  // int: every integer key here
    using Limits = std::numeric_limits<T>;
    if (!v.is_number()) return wrong("must be an integer");
    if (v.is_number_unsigned()) {
      if (v.get<uint64_t>() > static_cast<uint64_t>(Limits::max())) return wrong("is out of range");
      return static_cast<T>(v.get<uint64_t>());
    }
    if (v.is_number_integer()) {
      const int64_t i = v.get<int64_t>();
      if (i < int64_t{Limits::min()} || i > int64_t{Limits::max()}) return wrong("is out of range");
      return static_cast<T>(i);
    }
    const double d = v.get<double>();  // a float: only an integral value in range
    if (std::floor(d) != d) return wrong("must be an integer");
    if (!(d >= double{Limits::min()} && d <= double{Limits::max()})) return wrong("is out of range");
    return static_cast<T>(d);
  } else if constexpr (std::is_floating_point_v<T>) {
    if (!v.is_number()) return wrong("must be a number");
    const double d = v.get<double>();
    if (!std::isfinite(d) || std::fabs(d) > static_cast<double>(std::numeric_limits<T>::max())) {
      return wrong("is out of range");
    }
    return static_cast<T>(d);
  } else {
    try {
      return v.get<T>();
    } catch (const json::exception& e) {
      return wrong(absl::StrCat("has the wrong type: ", e.what()));
    }
  }
}

absl::StatusOr<VisionTowerConfig> ParseTower(const json& j, const std::string& label) {
  if (!j.is_object()) return ConfigError(absl::StrCat(label, " is not an object"));
  VisionTowerConfig c;
  ASSIGN_OR_RETURN(c.embed_dim, Get<int>(j, "embed_dim", 0));
  ASSIGN_OR_RETURN(c.depth, Get<int>(j, "depth", 0));
  ASSIGN_OR_RETURN(c.num_heads, Get<int>(j, "num_heads", 0));
  ASSIGN_OR_RETURN(c.mlp_hidden, Get<int>(j, "mlp_hidden", 0));
  ASSIGN_OR_RETURN(c.class_token, Get<bool>(j, "class_token", false));
  ASSIGN_OR_RETURN(c.num_registers, Get<int>(j, "num_registers", 0));
  ASSIGN_OR_RETURN(c.layer_scale, Get<bool>(j, "layer_scale", false));
  ASSIGN_OR_RETURN(c.taken_block, Get<int>(j, "taken_block", c.depth - 2));
  if (c.embed_dim <= 0 || c.depth <= 0 || c.num_heads <= 0 || c.mlp_hidden <= 0 ||
      c.embed_dim % c.num_heads != 0 || c.num_registers < 0 || c.taken_block < 0 ||
      c.taken_block >= c.depth || c.embed_dim > kMaxWidth || c.depth > kMaxLayers ||
      c.mlp_hidden > kMaxMlp || c.num_registers > kMaxPositions) {
    return ConfigError(absl::StrCat(label, ": inconsistent tower dimensions"));
  }
  return c;
}

absl::StatusOr<std::vector<double>> DoubleList(const json& j, const std::string& label) {
  if (!j.is_array()) return ConfigError(absl::StrCat(label, " is not a list"));
  std::vector<double> out;
  for (const json& v : j) {
    if (!v.is_number()) return ConfigError(absl::StrCat(label, " holds a non-number"));
    out.push_back(v.get<double>());
  }
  return out;
}

absl::Status ParseNormStats(const json& stats, std::map<std::string, ActionStats>* out) {
  if (!stats.is_object()) return ConfigError("norm_stats is not an object");
  for (auto it = stats.begin(); it != stats.end(); ++it) {
    const std::string& key = it.key();
    const json& entry = it.value();
    if (!entry.is_object() || !entry.contains("action") || !entry["action"].is_object()) {
      return ConfigError(absl::StrCat("norm_stats[\"", key, "\"] has no \"action\" object"));
    }
    const json& a = entry["action"];
    if (!a.contains("q01") || !a.contains("q99")) {
      return ConfigError(absl::StrCat("norm_stats[\"", key, "\"].action needs q01 and q99"));
    }
    ActionStats s;
    ASSIGN_OR_RETURN(s.q01, DoubleList(a["q01"], key + ".q01"));
    ASSIGN_OR_RETURN(s.q99, DoubleList(a["q99"], key + ".q99"));
    if (s.q01.size() != s.q99.size() || s.q01.empty()) {
      return ConfigError(absl::StrCat("norm_stats[\"", key, "\"]: q01 and q99 differ in length"));
    }
    if (a.contains("mask")) {
      if (!a["mask"].is_array() || a["mask"].size() != s.q01.size()) {
        return ConfigError(absl::StrCat("norm_stats[\"", key, "\"]: mask length differs"));
      }
      for (const json& m : a["mask"]) {
        if (!m.is_boolean()) return ConfigError(absl::StrCat("norm_stats[\"", key, "\"]: mask not bool"));
        s.mask.push_back(m.get<bool>());
      }
    } else {
      s.mask.assign(s.q01.size(), true);
    }
    (*out)[key] = std::move(s);
  }
  return absl::OkStatus();
}

}  // namespace

VisionTowerConfig Dinov2Large224Reg4() {
  VisionTowerConfig c;
  c.embed_dim = 1024;
  c.depth = 24;
  c.num_heads = 16;
  c.mlp_hidden = 4096;
  c.class_token = true;
  c.num_registers = 4;
  c.layer_scale = true;
  c.taken_block = 22;
  return c;
}

VisionTowerConfig SiglipSo400m224() {
  VisionTowerConfig c;
  c.embed_dim = 1152;
  c.depth = 27;
  c.num_heads = 16;
  c.mlp_hidden = 4304;
  c.class_token = false;
  c.num_registers = 0;
  c.layer_scale = false;
  c.taken_block = 25;
  return c;
}

int OpenVlaConfig::action_dim() const {
  return norm_stats.empty() ? 7 : static_cast<int>(norm_stats.begin()->second.q01.size());
}

absl::StatusOr<OpenVlaConfig> ParseOpenVlaConfig(const std::string& config_json,
                                                 const std::string& dataset_statistics_json) {
  json j = json::parse(config_json, nullptr, false);
  if (j.is_discarded() || !j.is_object()) return ConfigError("not a JSON object");
  OpenVlaConfig c;
  ASSIGN_OR_RETURN(std::string model_type, Get<std::string>(j, "model_type", ""));
  if (model_type != "openvla") {
    return ConfigError(absl::StrCat("model_type is \"", model_type, "\", expected \"openvla\""));
  }
  ASSIGN_OR_RETURN(bool fused, Get<bool>(j, "use_fused_vision_backbone", true));
  if (!fused) return ConfigError("use_fused_vision_backbone=false (single tower) is not supported");
  ASSIGN_OR_RETURN(std::string strategy, Get<std::string>(j, "image_resize_strategy", "resize-naive"));
  if (strategy != "resize-naive") {
    return ConfigError(absl::StrCat("image_resize_strategy \"", strategy, "\" is not supported"));
  }
  if (j.contains("vla_vision_configs")) {
    const json& v = j["vla_vision_configs"];
    if (!v.is_array() || v.size() != 2) return ConfigError("vla_vision_configs must list 2 towers");
    ASSIGN_OR_RETURN(c.dino, ParseTower(v[0], "vla_vision_configs[0]"));
    ASSIGN_OR_RETURN(c.siglip, ParseTower(v[1], "vla_vision_configs[1]"));
  } else {
    std::vector<std::string> ids;
    if (j.contains("timm_model_ids")) {
      ASSIGN_OR_RETURN(ids, Get<std::vector<std::string>>(j, "timm_model_ids", {}));
    }
    if (ids.size() != 2 || ids[0] != "vit_large_patch14_reg4_dinov2.lvd142m" ||
        ids[1] != "vit_so400m_patch14_siglip_224") {
      return ConfigError(
          "timm_model_ids must be [vit_large_patch14_reg4_dinov2.lvd142m, "
          "vit_so400m_patch14_siglip_224] (or give vla_vision_configs)");
    }
    c.dino = Dinov2Large224Reg4();
    c.siglip = SiglipSo400m224();
  }
  ASSIGN_OR_RETURN(c.pad_to_multiple_of, Get<int>(j, "pad_to_multiple_of", 64));
  ASSIGN_OR_RETURN(c.n_action_bins, Get<int>(j, "n_action_bins", 256));
  const json text = j.contains("text_config") ? j["text_config"] : json::object();
  if (!text.is_object()) return ConfigError("text_config is not an object");
  LlamaConfig& t = c.text;
  ASSIGN_OR_RETURN(t.hidden_size, Get<int>(text, "hidden_size", 4096));
  ASSIGN_OR_RETURN(t.intermediate_size, Get<int>(text, "intermediate_size", 11008));
  ASSIGN_OR_RETURN(t.num_hidden_layers, Get<int>(text, "num_hidden_layers", 32));
  ASSIGN_OR_RETURN(t.num_attention_heads, Get<int>(text, "num_attention_heads", 32));
  ASSIGN_OR_RETURN(t.num_key_value_heads, Get<int>(text, "num_key_value_heads", t.num_attention_heads));
  ASSIGN_OR_RETURN(t.rms_norm_eps, Get<float>(text, "rms_norm_eps", 1e-6f));
  ASSIGN_OR_RETURN(t.rope_theta, Get<float>(text, "rope_theta", 10000.0f));
  ASSIGN_OR_RETURN(t.max_position_embeddings, Get<int>(text, "max_position_embeddings", 2048));
  ASSIGN_OR_RETURN(t.vocab_size, Get<int>(text, "vocab_size", 32000));
  ASSIGN_OR_RETURN(t.tie_word_embeddings, Get<bool>(text, "tie_word_embeddings", false));
  ASSIGN_OR_RETURN(t.bos_token_id, Get<int>(text, "bos_token_id", 1));
  ASSIGN_OR_RETURN(t.eos_token_id, Get<int>(text, "eos_token_id", 2));
  ASSIGN_OR_RETURN(t.pad_token_id, Get<int>(text, "pad_token_id", 32000));
  if (text.contains("hidden_act") && text["hidden_act"] != "silu") {
    return ConfigError("text_config.hidden_act must be \"silu\"");
  }
  if (text.contains("rope_scaling") && !text["rope_scaling"].is_null()) {
    return ConfigError("text_config.rope_scaling is not supported");
  }
  if (t.hidden_size <= 0 || t.num_attention_heads <= 0 || t.hidden_size % t.num_attention_heads ||
      t.head_dim() % 2 || t.num_key_value_heads <= 0 ||
      t.num_attention_heads % t.num_key_value_heads || t.num_hidden_layers <= 0 ||
      t.intermediate_size <= 0 || c.pad_to_multiple_of < 0 ||
      t.vocab_size <= c.pad_to_multiple_of || t.hidden_size > kMaxWidth ||
      t.num_hidden_layers > kMaxLayers || t.intermediate_size > kMaxMlp ||
      t.vocab_size > kMaxVocab || t.max_position_embeddings <= 0 ||
      t.max_position_embeddings > kMaxPositions) {
    return ConfigError("text_config has inconsistent dimensions");
  }
  if (c.n_action_bins < 2 || c.n_action_bins > c.action_vocab_size()) {
    return ConfigError(absl::StrCat("n_action_bins ", c.n_action_bins, " is not in [2, ",
                                    c.action_vocab_size(), "]"));
  }
  if (!(t.rms_norm_eps > 0) || !(t.rope_theta > 0)) {
    return ConfigError("text_config: rms_norm_eps and rope_theta must be positive");
  }
  if (t.tie_word_embeddings) return ConfigError("tied word embeddings are not supported");
  if (j.contains("norm_stats") && !j["norm_stats"].is_null()) {
    RETURN_IF_ERROR(ParseNormStats(j["norm_stats"], &c.norm_stats));
  }
  if (!dataset_statistics_json.empty()) {
    json ds = json::parse(dataset_statistics_json, nullptr, false);
    if (ds.is_discarded()) return ConfigError("dataset_statistics.json is not JSON");
    RETURN_IF_ERROR(ParseNormStats(ds, &c.norm_stats));
  }
  if (c.norm_stats.empty()) return ConfigError("no norm_stats and no dataset_statistics.json");
  const size_t dim = c.norm_stats.begin()->second.q01.size();
  for (const auto& [k, s] : c.norm_stats) {
    if (s.q01.size() != dim) return ConfigError(absl::StrCat("norm_stats[\"", k, "\"] action dim differs"));
  }
  return c;
}

absl::StatusOr<OpenVlaConfig> LoadOpenVlaConfig(const std::string& dir) {
  namespace fs = std::filesystem;
  ASSIGN_OR_RETURN(std::string config_text, ReadFile((fs::path(dir) / "config.json").string()));
  std::string stats_text;
  const fs::path stats = fs::path(dir) / "dataset_statistics.json";
  std::error_code ec;  // a path that cannot be checked counts as absent
  if (fs::exists(stats, ec)) {
    ASSIGN_OR_RETURN(stats_text, ReadFile(stats.string()));
  }
  return ParseOpenVlaConfig(config_text, stats_text);
}

}  // namespace vla::checkpoint
