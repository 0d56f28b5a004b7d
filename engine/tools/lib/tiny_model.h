// The tiny random OpenVLA checkpoint (openvla-spec.md §11.2-§11.4): the openvla-7b tensor names
// and file layout at tiny widths, random BF16 weights from a seed. It is the embedded default
// model of the server and the input of the golden tests.
//
// Dimensions (TinyOpenVlaConfig()):
//   DINO-like tower   embed 64, depth 4, 4 heads, MLP 256, cls + 4 registers, LayerScale,
//                     feature = output of block 2
//   SigLIP-like tower embed 96, depth 4, 4 heads, MLP 384, no prefix tokens, no LayerScale,
//                     feature = output of block 2; final norm and attn_pool present but unused
//   projector         160 → 640 → 128 → 128
//   Llama             hidden 128, 2 layers, 4 heads (head_dim 32), 4 KV heads, MLP 344,
//                     vocab 1088 = 1024 pieces + <PAD> (1024), padded to a multiple of 64
#pragma once

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "engine/checkpoint/model_config.h"

namespace vla::tools {

// The tiny model's configuration as the checkpoint loader should read it back from config.json
// (norm_stats hold the action q01/q99/mask of every dataset key written).
checkpoint::OpenVlaConfig TinyOpenVlaConfig();

// Writes a complete Hugging Face style OpenVLA checkpoint directory `dir` (created if needed):
//   config.json                 openvla-7b keys + a full text_config + norm_stats
//                               ("bridge_orig", "fractal20220817_data") + "vla_vision_configs"
//                               + "vla_generator" {"tool", "seed"}
//   dataset_statistics.json     one more key ("libero_spatial_no_noops")
//   tokenizer.model             TrainTinyTokenizer()
//   model.safetensors           when shards == 1, else
//   model-0000i-of-0000K.safetensors + model.safetensors.index.json (weight_map, total_size)
//   generation_config.json, tokenizer_config.json, special_tokens_map.json, added_tokens.json
//                               (informational)
// The tensors are exactly RequiredTensors() + UnusedTensors() of TinyOpenVlaConfig(), all BF16,
// every one randomised (§11.4). Output bytes depend only on (seed, shards): identical on every
// platform and compiler (integer PRNG, no libm transcendental calls). Stale weight files and
// index of an earlier run in `dir` are removed; config.json is written last, so its presence
// means the directory is complete. `shards` must be in [1, number of tensors].
absl::Status WriteTinyModel(const std::string& dir, uint64_t seed, int shards);

double TinyAttentionSharpness(uint64_t seed, int layer, int head);

}  // namespace vla::tools
