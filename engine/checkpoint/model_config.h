// The OpenVLA model configuration read from a Hugging Face `config.json` (openvla-spec.md §7.3).
#pragma once

#include <array>
#include <map>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace vla::checkpoint {

// One timm VisionTransformer tower, as much of it as the OpenVLA forward uses.
struct VisionTowerConfig {
  int embed_dim = 0;
  int depth = 0;          // blocks present in the checkpoint
  int num_heads = 0;
  int mlp_hidden = 0;
  bool class_token = false;
  int num_registers = 0;
  bool layer_scale = false;
  int taken_block = 0;    // output of this block (0-based) is the feature; later blocks unused
  int patch_size = 14;
  int image_size = 224;
  float norm_eps = 1e-6f;

  int num_prefix_tokens() const { return (class_token ? 1 : 0) + num_registers; }
  int num_patches() const { return (image_size / patch_size) * (image_size / patch_size); }
  int head_dim() const { return embed_dim / num_heads; }
};

// Llama text model (LlamaConfig defaults fill every absent key, §7.3 "Loader consequence").
struct LlamaConfig {
  int hidden_size = 4096;
  int intermediate_size = 11008;
  int num_hidden_layers = 32;
  int num_attention_heads = 32;
  int num_key_value_heads = 32;
  float rms_norm_eps = 1e-6f;
  float rope_theta = 10000.0f;
  int max_position_embeddings = 2048;
  int vocab_size = 32000;
  bool tie_word_embeddings = false;
  int bos_token_id = 1;
  int eos_token_id = 2;
  int pad_token_id = 32000;

  int head_dim() const { return hidden_size / num_attention_heads; }
};

// Action statistics of one dataset (`norm_stats[key]["action"]`).
struct ActionStats {
  std::vector<double> q01, q99;
  std::vector<bool> mask;  // true: un-normalise this dimension; all-true when absent
};

struct OpenVlaConfig {
  VisionTowerConfig dino;    // `featurizer`, channels 0-2
  VisionTowerConfig siglip;  // `fused_featurizer`, channels 3-5
  LlamaConfig text;
  int pad_to_multiple_of = 64;
  int n_action_bins = 256;
  std::map<std::string, ActionStats> norm_stats;

  int fused_dim() const { return dino.embed_dim + siglip.embed_dim; }
  int projector_hidden() const { return 4 * fused_dim(); }
  // Vocabulary size used by the action decoder: text vocab minus the padding (32000 for 7B).
  int action_vocab_size() const { return text.vocab_size - pad_to_multiple_of; }
  int action_dim() const;  // from the statistics (7 for every openvla-7b dataset)
};

// The real openvla-7b towers, implied by `timm_model_ids` when `vla_vision_configs` is absent.
VisionTowerConfig Dinov2Large224Reg4();
VisionTowerConfig SiglipSo400m224();

// Parses config.json text. `dataset_statistics_json` (may be empty) overrides/extends norm_stats.
absl::StatusOr<OpenVlaConfig> ParseOpenVlaConfig(const std::string& config_json,
                                                 const std::string& dataset_statistics_json);

// Reads `dir/config.json` and, when present, `dir/dataset_statistics.json`.
absl::StatusOr<OpenVlaConfig> LoadOpenVlaConfig(const std::string& dir);

}  // namespace vla::checkpoint
