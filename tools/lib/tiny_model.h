// The tiny random OpenVLA checkpoint (openvla-spec.md §11.2-§11.4): the openvla-7b tensor names
// and file layout at tiny widths, random BF16 weights from a seed. It is the embedded default
// model of the server and the model of the unit, server, e2e and CUDA model tests (the golden
// tests have their own checkpoint, made by tests/golden/make_golden.py).
//
// Dimensions (TinyOpenVlaConfig()):
//   DINO-like tower   embed 64, depth 4, 4 heads, MLP 256, cls + 4 registers, LayerScale,
//                     feature = output of block 2
//   SigLIP-like tower embed 96, depth 4, 4 heads, MLP 384, no prefix tokens, no LayerScale,
//                     feature = output of block 2; final norm and attn_pool present but unused
//   projector         160 → 640 → 128 → 128
//   Llama             hidden 128, 16 layers, 4 heads (head_dim 32), 4 KV heads, MLP 344,
//                     vocab 1088 = 1024 pieces + <PAD> (1024), padded to a multiple of 64
//
// Why 16 decoder layers: the reuse methods name layers of the 32-layer Llama-2-7B (pruning
// layers 2, 6, 9, 11; VLA-Cache's statistics layer 15; SparseVLM's 2, 6, 15) and smaller
// models clamp them onto their last layer (selection/layer_reuse.h MapLayer). 16 is the
// smallest depth on which all of them are distinct layers, so the layer-adaptive reuse ratios
// (reuse-methods.md B.5: min-max normalised over the layers) take more values than 0 and 1.
// It costs about 2.1 GFLOP per prefill (~0.1 s on the 2-core CI machine, CPU backend).
//
// Why the query/key scale (TinyAttentionSharpness): with every matrix at std 1/sqrt(fan_in),
// the attention logits q.k/sqrt(head_dim) have std ~1 in every layer and head, so every layer
// attends almost uniformly (row entropy within ~0.1 nat of log N for the ~285 prompt keys);
// per-layer entropies then differ only by noise and the attention rankings of the policies
// rank noise. Trained Llama-2 models look different: the first two layers attend broadly,
// from layer 2 on attention is sparse (the observation FastV's K = 2 rests on), and heads and
// layers differ widely in how focused they are. The tiny model imitates that shape, nothing
// more: the q_proj and k_proj rows of head h in layer l have std sqrt(tau(l, h))/sqrt(fan_in),
// so that head's logits have std ~tau(l, h), with
//   tau = 1 in layers 0 and 1 (broad), and
//   tau ~ Uniform[1.5, 4.0] per (layer, head) from layer 2 on, drawn from the seed.
// The upper end lies above sqrt(2 ln 285) ~ 3.4, the logit spread beyond which a softmax over
// ~285 Gaussian logits concentrates on a few keys; the lower end is still broad. The range
// comes from that argument, not from a search: besides tau = 1 only one neighbouring range,
// [2, 5], was tried, and on an 8-step synthetic episode it moved InfoEntropy's mean reuse by
// two points (24 % -> 26 %). No test depends on the exact values.
// Effect on the embedded model (seed 0, synthetic episode): head-mean row entropies of the
// text rows range from ~4.6 to ~5.5 nats across layers, instead of 5.45-5.55 with tau = 1.
#pragma once

#include <cstdint>
#include <string>
#include <string_view>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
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

// The shapes a config-only directory is written at: the tiny model's or openvla-7b's.
enum class ModelShapes { kTiny, kOpenVla7b };
// "tiny" or "openvla-7b"; InvalidArgument naming both otherwise.
absl::StatusOr<ModelShapes> ParseModelShapes(std::string_view name);

// The released openvla-7b configuration (openvla-spec.md §7.1-§7.3): DINOv2 ViT-L/14 with 4
// registers + SigLIP So400m/14 at 224 px, Llama-2-7B (hidden 4096, 32 layers, 32 heads and KV
// heads, MLP 11008, rms_norm_eps 1e-6), text vocab 32064 (32000 pieces + <PAD> 32000, padded to
// a multiple of 64), 256 action bins; norm_stats "bridge_orig" and "fractal20220817_data" (the
// tiny model's plausible statistics, not the released numbers).
checkpoint::OpenVlaConfig OpenVla7bConfig();

// Writes a model directory without weights, for vla-server --random_weights_seed (the weights
// are generated on the backend): `dir` (created if needed) gets exactly
//   config.json       at `shapes`; for kOpenVla7b the released file's keys with its minimal
//                     text_config (the towers implied by timm_model_ids), for kTiny
//                     WriteTinyModel's; "vla_generator" says {"tool", "shapes", "weights"}
//   tokenizer.model   TrainTinyTokenizer(), for kOpenVla7b padded to kLlama2TokenizerPieces
//                     (PaddedTinyTokenizer), so its pieces are the config's action vocabulary
// Weight files, their index and dataset_statistics.json of an earlier run in `dir` are removed
// (they would otherwise be read: statistics override norm_stats). config.json is written last.
absl::Status WriteConfigOnlyModel(const std::string& dir, ModelShapes shapes);

// The attention sharpness tau of head `head` in decoder layer `layer` of the model of `seed`
// (see above): 1 for layer < kTinyBroadLayers, else in [kTinySharpnessMin, kTinySharpnessMax).
// Deterministic (integer PRNG).
inline constexpr int kTinyBroadLayers = 2;
inline constexpr double kTinySharpnessMin = 1.5;
inline constexpr double kTinySharpnessMax = 4.0;
double TinyAttentionSharpness(uint64_t seed, int layer, int head);

}  // namespace vla::tools
