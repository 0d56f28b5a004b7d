#include "engine/openvla/model.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <map>
#include <set>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/core/check.h"
#include "engine/core/status_macros.h"
#include "engine/openvla/preprocess.h"

namespace vla::openvla {
namespace {

// The graph-scope key of EncodeImages at batch B is kVisionGraphKey + B (the decode passes' keys
// are hashes of their structure).
constexpr uint64_t kVisionGraphKey = 0x5649'5349'4f4e'0000ull;

struct Linear {
  Tensor w, b;  // w [out, in]; b [1, out] or empty
};

struct VitBlock {
  Tensor norm1_w, norm1_b, norm2_w, norm2_b, ls1, ls2;
  Linear qkv, proj, fc1, fc2;
};

struct VitTower {
  checkpoint::VisionTowerConfig cfg;
  std::string dump_name;
  Tensor cls, reg, pos;  // [1, D], [R, D], [256, D]
  Linear patch;          // [D, 3*p*p]
  std::vector<VitBlock> blocks;  // up to and including the taken block
};

// Q, K and V projections are one [d + 2 kv, d] matrix and gate/up one [2 m, d] matrix (rows
// stacked at load), so each is one GEMM; the outputs are read through column slices.
struct LlamaLayer {
  Tensor in_norm, post_norm;
  Tensor wqkv, wo, gate_up, down;
};

// Range of a random weight of this name and fan-in: norms near 1, LayerScale near 0.1, biases
// and embeddings small, matrices uniform with variance 1/fan_in (activations stay O(1) through
// 32 layers, so benchmarks run on finite numbers).
void RandomRange(const std::string& name, int64_t fan_in, float* center, float* half_width) {
  auto ends_with = [&](std::string_view suffix) {
    return name.size() >= suffix.size() &&
           name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0;
  };
  *center = 0.0f;
  *half_width = 0.02f;
  if (name.find("norm") != std::string::npos && ends_with(".weight")) {
    *center = 1.0f;
    *half_width = 0.05f;
  } else if (ends_with("scale_factor")) {
    *center = 0.1f;
  } else if (ends_with(".weight") && name.find("embed_tokens") == std::string::npos) {
    *half_width = std::sqrt(3.0f / static_cast<float>(std::max<int64_t>(fan_in, 1)));
  }
}

// Loads tensors by name with shape checks. Without a checkpoint (CreateRandom) every tensor is
// generated on the backend from `seed` and the tensor's name.
class WeightLoader {
 public:
  WeightLoader(const checkpoint::Checkpoint* ckpt, Backend* backend,
               const checkpoint::OpenVlaConfig& cfg, uint64_t seed = 0)
      : ckpt_(ckpt), backend_(backend), seed_(seed) {
    for (const auto& s : checkpoint::RequiredTensors(cfg)) expected_[s.name] = s.shape;
  }

  absl::StatusOr<Tensor> Get(const std::string& name, int64_t rows, int64_t cols) {
    auto it = expected_.find(name);
    VLA_CHECK(it != expected_.end());
    if (ckpt_ == nullptr) {
      float center, half_width;
      RandomRange(name, cols, &center, &half_width);
      return backend_->RandomWeight(rows, cols, center, half_width,
                                    seed_ ^ std::hash<std::string>{}(name));
    }
    const checkpoint::TensorView* view = ckpt_->Find(name);
    if (view == nullptr) {
      return absl::NotFoundError(absl::StrCat("checkpoint lacks tensor \"", name, "\""));
    }
    if (view->shape != it->second) {
      return absl::InvalidArgumentError(
          absl::StrCat("tensor \"", name, "\" has shape [", absl::StrJoin(view->shape, ", "),
                       "], expected [", absl::StrJoin(it->second, ", "), "]"));
    }
    return backend_->UploadWeight(*view, rows, cols);
  }
  // Several [rows_i, cols] tensors stacked by rows into one weight, in the order given.
  absl::StatusOr<Tensor> GetStacked(const std::vector<std::pair<std::string, int64_t>>& parts,
                                    int64_t cols) {
    int64_t rows = 0;
    for (const auto& [name, part_rows] : parts) rows += part_rows;
    ASSIGN_OR_RETURN(Tensor out, backend_->Alloc(rows, cols));
    int64_t at = 0;
    for (const auto& [name, part_rows] : parts) {
      ASSIGN_OR_RETURN(Tensor part, Get(name, part_rows, cols));
      backend_->Copy(part, out.RowSlice(at, at + part_rows));
      at += part_rows;
    }
    RETURN_IF_ERROR(backend_->Synchronize());  // the parts are freed on return
    return out;
  }

  absl::StatusOr<Linear> GetLinear(const std::string& prefix, int64_t out, int64_t in, bool bias) {
    Linear linear;
    ASSIGN_OR_RETURN(linear.w, Get(prefix + ".weight", out, in));
    if (bias) {
      ASSIGN_OR_RETURN(linear.b, Get(prefix + ".bias", 1, out));
    }
    return linear;
  }

 private:
  const checkpoint::Checkpoint* ckpt_;
  Backend* backend_;
  uint64_t seed_;
  std::map<std::string, std::vector<int64_t>> expected_;
};

// Every tensor in the checkpoint must be required or known-unused; every required one present.
absl::Status CheckTensorTable(const checkpoint::OpenVlaConfig& cfg, const checkpoint::Checkpoint& ckpt) {
  std::map<std::string, std::vector<int64_t>> known;
  for (const auto& s : checkpoint::RequiredTensors(cfg)) known[s.name] = s.shape;
  std::set<std::string> unused;
  for (const auto& s : checkpoint::UnusedTensors(cfg)) {
    known[s.name] = s.shape;
    unused.insert(s.name);
  }
  for (const auto& [name, view] : ckpt.tensors()) {
    auto it = known.find(name);
    if (it == known.end()) {
      return absl::InvalidArgumentError(absl::StrCat("checkpoint has unexpected tensor \"", name,
                                                     "\" [", absl::StrJoin(view->shape, ", "), "]"));
    }
    if (view->shape != it->second) {
      return absl::InvalidArgumentError(absl::StrCat(
          "tensor \"", name, "\" has shape [", absl::StrJoin(view->shape, ", "), "], expected [",
          absl::StrJoin(it->second, ", "), "]"));
    }
  }
  for (const auto& [name, shape] : known) {
    if (!unused.count(name) && ckpt.Find(name) == nullptr) {
      return absl::NotFoundError(absl::StrCat("checkpoint lacks tensor \"", name, "\" [",
                                              absl::StrJoin(shape, ", "), "]"));
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<VitTower> LoadTower(WeightLoader& loader, const std::string& prefix,
                                   const checkpoint::VisionTowerConfig& config,
                                   std::string dump_name) {
  VitTower tower;
  tower.cfg = config;
  tower.dump_name = std::move(dump_name);
  const int64_t width = config.embed_dim;
  if (config.class_token) {
    ASSIGN_OR_RETURN(tower.cls, loader.Get(prefix + "cls_token", 1, width));
  }
  if (config.num_registers > 0) {
    ASSIGN_OR_RETURN(tower.reg, loader.Get(prefix + "reg_token", config.num_registers, width));
  }
  ASSIGN_OR_RETURN(tower.pos, loader.Get(prefix + "pos_embed", config.num_patches(), width));
  ASSIGN_OR_RETURN(tower.patch,
                   loader.GetLinear(prefix + "patch_embed.proj", width,
                                    3LL * config.patch_size * config.patch_size, true));
  for (int i = 0; i <= config.taken_block; ++i) {
    const std::string block_prefix = absl::StrCat(prefix, "blocks.", i, ".");
    auto name = [&](const char* suffix) { return block_prefix + suffix; };
    VitBlock block;
    ASSIGN_OR_RETURN(block.norm1_w, loader.Get(name("norm1.weight"), 1, width));
    ASSIGN_OR_RETURN(block.norm1_b, loader.Get(name("norm1.bias"), 1, width));
    ASSIGN_OR_RETURN(block.norm2_w, loader.Get(name("norm2.weight"), 1, width));
    ASSIGN_OR_RETURN(block.norm2_b, loader.Get(name("norm2.bias"), 1, width));
    ASSIGN_OR_RETURN(block.qkv, loader.GetLinear(name("attn.qkv"), 3 * width, width, true));
    ASSIGN_OR_RETURN(block.proj, loader.GetLinear(name("attn.proj"), width, width, true));
    ASSIGN_OR_RETURN(block.fc1, loader.GetLinear(name("mlp.fc1"), config.mlp_hidden, width, true));
    ASSIGN_OR_RETURN(block.fc2, loader.GetLinear(name("mlp.fc2"), width, config.mlp_hidden, true));
    if (config.layer_scale) {
      ASSIGN_OR_RETURN(block.ls1, loader.Get(name("ls1.scale_factor"), 1, width));
      ASSIGN_OR_RETURN(block.ls2, loader.Get(name("ls2.scale_factor"), 1, width));
    }
    tower.blocks.push_back(std::move(block));
  }
  return tower;
}

// Key mask of one layer for a session's queries over keys [0, num_keys): the visual tokens the
// plan drops at `layer` are hidden; empty (every key visible) when it drops none there. The
// prefill and the decode passes of a step share it, so a dropped token stays out of both.
std::vector<uint8_t> VisibleKeys(const ReusePlan* plan, int layer, int num_keys) {
  std::vector<uint8_t> visible;
  if (plan == nullptr || plan->empty()) return visible;
  for (int j = 0; j < kNumVisualTokens && j + 1 < num_keys; ++j) {
    if (plan->drop[j] && plan->stop_layer[j] <= layer) {
      if (visible.empty()) visible.assign(num_keys, 1);
      visible[j + 1] = 0;
    }
  }
  return visible;
}

}  // namespace

double PrefillFlops(const checkpoint::LlamaConfig& config, std::span<const int> rows_per_layer,
                    std::span<const double> attn_pairs_per_layer) {
  // The symbols of the formula in model.h: d, kv, m; n_l and a_l per layer.
  const double d = config.hidden_size, m = config.intermediate_size;
  const double kv = static_cast<double>(config.num_key_value_heads) * config.head_dim();
  double flops = 0;
  for (size_t layer = 0; layer < rows_per_layer.size(); ++layer) {
    const double n_l = rows_per_layer[layer];
    flops += 2 * n_l * d * (2 * d + 2 * kv) + 2 * n_l * 3 * d * m;
    if (layer < attn_pairs_per_layer.size()) flops += 2 * 2 * attn_pairs_per_layer[layer] * d;
  }
  return flops + 2 * d * config.vocab_size;
}

struct OpenVlaModel::Impl {
  checkpoint::OpenVlaConfig cfg;
  Backend* be = nullptr;
  DumpFn dump;
  VitTower dino, siglip;
  Linear fc1, fc2, fc3;
  Tensor embed;  // [vocab, d]
  std::vector<LlamaLayer> layers;
  Tensor final_norm;
  Tensor lm_head;  // [vocab, d]
  // Per batch size: the persistent pixel buffer the vision graph of that size reads (PixelInput).
  // Never freed: one per batch size served, 0.6 MB per image (≈ 0.3 GB if every size 1-32 runs);
  // one buffer regrown for the largest batch would move under the graphs recorded before it.
  std::map<int64_t, Tensor> pixel_inputs;

  void Dump(std::string_view name, const Tensor& t) {
    if (dump) dump(name, t);
  }

  absl::StatusOr<Tensor> Alloc(int64_t rows, int64_t cols) { return be->Alloc(rows, cols); }

  // One tower's input tokens [B * (prefix + 256), width]: per image its class and register
  // tokens, then its patches (the planes of this tower at `channel_offset` of the uploaded
  // pixels, [B * 6 * 224, 224]) projected and position-embedded.
  absl::StatusOr<Tensor> EmbedPatches(const VitTower& tower, const Tensor& pixels, int64_t batch,
                                      int channel_offset) {
    const auto& config = tower.cfg;
    const int64_t prefix = config.num_prefix_tokens();
    const int64_t tokens = config.num_patches() + prefix;
    ASSIGN_OR_RETURN(Tensor hidden, Alloc(batch * tokens, config.embed_dim));
    ASSIGN_OR_RETURN(Tensor patches,
                     Alloc(config.num_patches(), 3LL * config.patch_size * config.patch_size));
    for (int64_t b = 0; b < batch; ++b) {
      const int64_t first = (b * 6 + channel_offset) * kImageSize;
      const Tensor image = pixels.RowSlice(first, first + 3 * kImageSize);
      be->Patchify(image, kImageSize, kImageSize, config.patch_size, patches);
      Tensor item = hidden.RowSlice(b * tokens, (b + 1) * tokens);
      Tensor body = item.RowSlice(prefix, tokens);
      be->MatMul(patches, tower.patch.w, tower.patch.b, body);
      be->Add(body, tower.pos);
      if (config.class_token) be->Copy(tower.cls, item.RowSlice(0, 1));
      if (config.num_registers > 0) {
        be->Copy(tower.reg, item.RowSlice(config.class_token ? 1 : 0, prefix));
      }
    }
    Dump(absl::StrCat("vit.", tower.dump_name, ".embed"), hidden);
    return hidden;
  }

  // Runs one tower over B images: pixel planes for this tower → [B * 256, width] patch
  // features (the prefix tokens dropped after the last block).
  absl::StatusOr<Tensor> RunTower(const VitTower& tower, const Tensor& pixels, int64_t batch,
                                  int channel_offset) {
    const auto& config = tower.cfg;
    const int64_t num_patches = config.num_patches(), prefix = config.num_prefix_tokens();
    const int64_t tokens = num_patches + prefix, width = config.embed_dim;
    ASSIGN_OR_RETURN(Tensor hidden, EmbedPatches(tower, pixels, batch, channel_offset));
    ASSIGN_OR_RETURN(Tensor normed, Alloc(batch * tokens, width));
    ASSIGN_OR_RETURN(Tensor qkv, Alloc(batch * tokens, 3 * width));
    ASSIGN_OR_RETURN(Tensor attn, Alloc(batch * tokens, width));
    ASSIGN_OR_RETURN(Tensor projected, Alloc(batch * tokens, width));
    ASSIGN_OR_RETURN(Tensor mlp, Alloc(batch * tokens, config.mlp_hidden));
    std::vector<int32_t> positions(tokens);
    for (int64_t i = 0; i < tokens; ++i) positions[i] = static_cast<int32_t>(i);
    const AttentionShape shape{config.num_heads, config.num_heads, config.head_dim(),
                               1.0f / std::sqrt(static_cast<float>(config.head_dim())), false};
    for (size_t index = 0; index < tower.blocks.size(); ++index) {
      const VitBlock& block = tower.blocks[index];
      be->LayerNorm(hidden, block.norm1_w, block.norm1_b, config.norm_eps, normed);
      be->MatMul(normed, block.qkv.w, block.qkv.b, qkv);
      be->AttentionBatch(qkv.ColSlice(0, width), positions, qkv.ColSlice(width, 2 * width),
                         qkv.ColSlice(2 * width, 3 * width), {}, shape, batch, attn);
      be->MatMul(attn, block.proj.w, block.proj.b, projected);
      if (config.layer_scale) be->MulColumns(projected, block.ls1);
      be->Add(hidden, projected);
      be->LayerNorm(hidden, block.norm2_w, block.norm2_b, config.norm_eps, normed);
      be->MatMul(normed, block.fc1.w, block.fc1.b, mlp);
      be->Gelu(mlp);
      be->MatMul(mlp, block.fc2.w, block.fc2.b, projected);
      if (config.layer_scale) be->MulColumns(projected, block.ls2);
      be->Add(hidden, projected);
      Dump(absl::StrCat("vit.", tower.dump_name, ".block", index, ".out"), hidden);
    }
    ASSIGN_OR_RETURN(Tensor out, Alloc(batch * num_patches, width));
    for (int64_t b = 0; b < batch; ++b) {
      be->Copy(hidden.RowSlice(b * tokens + prefix, (b + 1) * tokens),
               out.RowSlice(b * num_patches, (b + 1) * num_patches));
    }
    return out;
  }

  absl::StatusOr<Tensor> EncodeImages(std::span<const std::vector<float>* const> pixels) {
    const int64_t batch = static_cast<int64_t>(pixels.size());
    for (const auto* planes : pixels) {
      if (planes == nullptr || planes->size() != 6ull * kImageSize * kImageSize) {
        return absl::InvalidArgumentError("pixel values must be [6, 224, 224]");
      }
    }
    ASSIGN_OR_RETURN(Tensor input, PixelInput(batch));
    for (int64_t b = 0; b < batch; ++b) {
      RETURN_IF_ERROR(
          be->Upload(*pixels[b], input.RowSlice(b * 6 * kImageSize, (b + 1) * 6 * kImageSize)));
    }
    // Both towers and the projector as one graph scope per batch size (their ops and shapes
    // depend on the batch only, the input is the persistent PixelInput): a CUDA backend
    // replays them as one graph instead of ~700 launches. Dumps read tensors back: no scope.
    if (!dump && be->BeginGraph(kVisionGraphKey + static_cast<uint64_t>(batch))) {
      absl::StatusOr<Tensor> out = EncodeUploaded(input, batch);
      const absl::Status end = be->EndGraph();
      if (end.ok()) return out;
      if (!absl::IsAborted(end)) return end;
      // ABORTED: nothing of the scope ran; run the towers as plain ops.
    }
    return EncodeUploaded(input, batch);
  }

  // The pixels' device buffer for `batch` images, [batch * 6 * 224, 224] (per image its six
  // planes: DINOv2's three, then SigLIP's), allocated once per batch size so that the vision
  // graph of that size always reads the same address.
  absl::StatusOr<Tensor> PixelInput(int64_t batch) {
    auto it = pixel_inputs.find(batch);
    if (it != pixel_inputs.end()) return it->second;
    ASSIGN_OR_RETURN(Tensor t, Alloc(batch * 6 * kImageSize, kImageSize));
    pixel_inputs.emplace(batch, t);
    return t;
  }

  // The towers and the projector over uploaded pixels → [B * 256, hidden].
  absl::StatusOr<Tensor> EncodeUploaded(const Tensor& pixels, int64_t batch) {
    const int64_t rows = batch * kNumVisualTokens;
    const int64_t dino_width = cfg.dino.embed_dim, siglip_width = cfg.siglip.embed_dim;
    ASSIGN_OR_RETURN(Tensor dino_features, RunTower(dino, pixels, batch, 0));
    ASSIGN_OR_RETURN(Tensor siglip_features, RunTower(siglip, pixels, batch, 3));
    Dump("vit.dino.out", dino_features);
    Dump("vit.siglip.out", siglip_features);
    ASSIGN_OR_RETURN(Tensor fused, Alloc(rows, dino_width + siglip_width));
    be->Copy(dino_features, fused.ColSlice(0, dino_width));
    be->Copy(siglip_features, fused.ColSlice(dino_width, dino_width + siglip_width));
    Dump("vit.fused", fused);
    ASSIGN_OR_RETURN(Tensor projected1, Alloc(rows, cfg.projector_hidden()));
    ASSIGN_OR_RETURN(Tensor projected2, Alloc(rows, cfg.text.hidden_size));
    ASSIGN_OR_RETURN(Tensor out, Alloc(rows, cfg.text.hidden_size));
    be->MatMul(fused, fc1.w, fc1.b, projected1);
    be->Gelu(projected1);
    be->MatMul(projected1, fc2.w, fc2.b, projected2);
    be->Gelu(projected2);
    be->MatMul(projected2, fc3.w, fc3.b, out);
    Dump("projector.out", out);
    return out;
  }

  // Per-row bookkeeping of the concatenated prefill batch.
  struct Row {
    int item;
    int32_t pos;
    int stop;   // first layer this row is not computed
    bool drop;  // at stop: drop (true) or reuse cached K/V (false)
  };

  // Device-side sums of one item's attention statistics over the layers of a prefill; read
  // back once, after the last layer (FinishStats), so capturing costs no per-layer sync.
  struct StatsAccumulators {
    Tensor mean;                 // [|W|, 256]: Σ over layers of the head-mean text→vision rows
    std::vector<Tensor> layers;  // per requested layer: head-mean text→vision [|W|, 256]
    Tensor entropy;              // [L, |W|]: entropy of each text row's head-mean distribution
  };

  // One prefill batch between its phases: every item's rows [BOS | 256 visual | text | draft],
  // item after item, and what the layers accumulate.
  struct PrefillBatch {
    std::vector<Row> rows;                 // the rows still computed, in item and position order
    std::vector<int> prompt_len;           // per item: PromptLength
    std::vector<int> total_len;            // per item: the prompt and its draft
    std::vector<int64_t> first_row;        // per item: its first row in the assembled input
    Tensor hidden;                         // [rows, hidden]: the residual stream of `rows`
    std::vector<StatsAccumulators> stats;  // per item (capture set)
    std::vector<std::vector<double>> attn_pairs;  // [item][layer] (query, visible key) pairs
  };

  // One layer's projections of every row of the batch, and the attention's shape.
  struct LayerProjections {
    Tensor query, key, value;        // column views of the fused QKV projection
    std::vector<int32_t> positions;  // per row
    AttentionShape shape;
  };

  // The plan an item's prefill reads: the in-step pruning's (updated as it runs) or `plan`.
  static const ReusePlan* PlanOf(const PrefillItem& item) {
    return item.pruning != nullptr ? item.pruning->plan : item.plan;
  }

  static absl::Status ValidatePlan(const ReusePlan* plan) {
    if (plan != nullptr && !plan->empty()) {
      if (plan->stop_layer.size() != kNumVisualTokens || plan->drop.size() != kNumVisualTokens) {
        return absl::InvalidArgumentError("reuse plan must cover exactly 256 visual tokens");
      }
      for (int stop : plan->stop_layer) {
        if (stop < 0) return absl::InvalidArgumentError("reuse plan has a negative layer");
      }
    }
    return absl::OkStatus();
  }

  absl::Status ValidateTokens(const PrefillItem& item) const {
    const auto& text = cfg.text;
    if (item.text_ids.size() < 2 || item.text_ids[0] != text.bos_token_id) {
      return absl::InvalidArgumentError("prompt ids must start with BOS and hold text after it");
    }
    for (int id : item.text_ids) {
      if (id < 0 || id >= text.vocab_size) {
        return absl::InvalidArgumentError(absl::StrCat("token id ", id, " outside the vocabulary"));
      }
    }
    for (int id : item.draft) {
      if (id < 0 || id >= text.vocab_size) {
        return absl::InvalidArgumentError(
            absl::StrCat("draft token id ", id, " outside the vocabulary"));
      }
    }
    return absl::OkStatus();
  }

  absl::Status ValidateLayers(const PrefillItem& item) const {
    const int num_layers = cfg.text.num_hidden_layers;
    if (item.pruning != nullptr) {
      const InStepPruning& pruning = *item.pruning;
      if (pruning.plan == nullptr || !pruning.on_decision) {
        return absl::InvalidArgumentError(
            "in-step pruning needs a plan and an on_decision callback");
      }
      for (int layer : pruning.decision_layers) {
        if (layer < 0 || layer >= num_layers) {
          return absl::InvalidArgumentError(absl::StrCat("pruning decision at layer ", layer,
                                                         " outside the model's ", num_layers));
        }
      }
      if (!pruning.on_inputs) RETURN_IF_ERROR(ValidateDecisionRows(item, pruning.decision_rows));
    }
    if (item.capture != nullptr) {
      for (int layer : item.capture->layers) {
        if (layer < 0 || layer >= num_layers) {
          return absl::InvalidArgumentError(absl::StrCat("attention capture of layer ", layer,
                                                         " outside the model's ", num_layers));
        }
      }
    }
    return absl::OkStatus();
  }

  absl::Status ValidateItem(const PrefillItem& item) const {
    const auto& text = cfg.text;
    if (item.kv == nullptr) return absl::InvalidArgumentError("prefill item without a KV cache");
    RETURN_IF_ERROR(ValidateTokens(item));
    if (item.kv->capacity() < PromptLength(static_cast<int>(item.text_ids.size())) +
                                  static_cast<int>(item.draft.size())) {
      return absl::InvalidArgumentError("KV cache shorter than the prompt and its draft");
    }
    if (item.kv->num_layers() != text.num_hidden_layers) {
      return absl::InvalidArgumentError("KV cache has the wrong layer count");
    }
    if (item.visual.rows() != kNumVisualTokens || item.visual.cols() != text.hidden_size) {
      return absl::InvalidArgumentError("visual embeddings must be [256, hidden]");
    }
    RETURN_IF_ERROR(ValidatePlan(PlanOf(item)));
    return ValidateLayers(item);
  }

  static absl::Status ValidateDecisionRows(const PrefillItem& item, std::span<const int> rows) {
    const int num_text = static_cast<int>(item.text_ids.size()) - 1;
    if (rows.empty()) return absl::InvalidArgumentError("in-step pruning without decision rows");
    for (int row : rows) {
      if (row < 0 || row >= num_text) {
        return absl::InvalidArgumentError(
            absl::StrCat("pruning decision row ", row, " outside the ", num_text, " text rows"));
      }
    }
    return absl::OkStatus();
  }

  // The prefill in phases: assemble the rows, embed them, run the input hooks, the layers, and
  // the logits of each item's last prompt row and its draft rows.
  absl::Status Prefill(std::span<PrefillItem> items) {
    for (const PrefillItem& item : items) RETURN_IF_ERROR(ValidateItem(item));
    PrefillBatch batch = AssembleRows(items);
    RETURN_IF_ERROR(Embed(items, batch));
    RETURN_IF_ERROR(PrepareOutputs(items, batch));
    RETURN_IF_ERROR(RunInputHooks(items, batch));
    const int num_layers = cfg.text.num_hidden_layers;
    for (int layer = 0; layer < num_layers; ++layer) {
      RETURN_IF_ERROR(PrefillLayer(layer, items, batch));
    }
    for (size_t i = 0; i < items.size(); ++i) {
      if (items[i].capture != nullptr) {
        RETURN_IF_ERROR(FinishStats(batch.stats[i], num_layers, items[i].stats));
      }
    }
    return PrefillLogits(items, batch);
  }

  // The row table of [BOS | 256 visual | text | draft] of every item, with each visual row's
  // stop layer and mode from the item's plan.
  static PrefillBatch AssembleRows(std::span<const PrefillItem> items) {
    PrefillBatch batch;
    for (size_t i = 0; i < items.size(); ++i) {
      const int prompt_len = PromptLength(static_cast<int>(items[i].text_ids.size()));
      const int total_len = prompt_len + static_cast<int>(items[i].draft.size());
      batch.prompt_len.push_back(prompt_len);
      batch.total_len.push_back(total_len);
      batch.first_row.push_back(static_cast<int64_t>(batch.rows.size()));
      const ReusePlan* plan = PlanOf(items[i]);
      const bool has_plan = plan != nullptr && !plan->empty();
      for (int pos = 0; pos < total_len; ++pos) {
        Row row{static_cast<int>(i), pos, kNeverStops, false};
        if (has_plan && pos >= 1 && pos <= kNumVisualTokens) {
          row.stop = plan->stop_layer[pos - 1];
          row.drop = plan->drop[pos - 1] != 0;
        }
        batch.rows.push_back(row);
      }
    }
    return batch;
  }

  // The input rows: BOS and text embeddings, the projector's visual rows, the draft's embeddings.
  absl::Status Embed(std::span<const PrefillItem> items, PrefillBatch& batch) {
    ASSIGN_OR_RETURN(batch.hidden,
                     Alloc(static_cast<int64_t>(batch.rows.size()), cfg.text.hidden_size));
    for (size_t i = 0; i < items.size(); ++i) {
      const PrefillItem& item = items[i];
      const int64_t first = batch.first_row[i];
      const int64_t text_begin = first + 1 + kNumVisualTokens,
                    prompt_end = first + batch.prompt_len[i];
      std::vector<int32_t> bos = {item.text_ids[0]};
      std::vector<int32_t> text(item.text_ids.begin() + 1, item.text_ids.end());
      be->EmbedRows(embed, bos, batch.hidden.RowSlice(first, first + 1));
      be->Copy(item.visual, batch.hidden.RowSlice(first + 1, text_begin));
      if (!text.empty()) be->EmbedRows(embed, text, batch.hidden.RowSlice(text_begin, prompt_end));
      if (!item.draft.empty()) {
        std::vector<int32_t> draft(item.draft.begin(), item.draft.end());
        be->EmbedRows(embed, draft, batch.hidden.RowSlice(prompt_end, first + batch.total_len[i]));
      }
    }
    Dump("llm.inputs_embeds", batch.hidden);
    return absl::OkStatus();
  }

  // Resets each item's outputs and allocates the accumulators of the statistics it captures.
  absl::Status PrepareOutputs(std::span<PrefillItem> items, PrefillBatch& batch) {
    const int num_layers = cfg.text.num_hidden_layers;
    batch.stats.assign(items.size(), {});
    batch.attn_pairs.assign(items.size(), std::vector<double>(num_layers, 0.0));
    for (size_t i = 0; i < items.size(); ++i) {
      PrefillItem& item = items[i];
      item.tokens_per_layer.assign(num_layers, 0);
      item.stats = AttentionStats{};
      if (item.capture == nullptr) continue;
      const int num_text = static_cast<int>(item.text_ids.size()) - 1;
      StatsAccumulators& acc = batch.stats[i];
      item.stats.num_text = num_text;
      item.stats.layers = item.capture->layers;
      if (item.capture->text_to_vision_mean) {
        ASSIGN_OR_RETURN(acc.mean, Alloc(num_text, kNumVisualTokens));
      }
      for (size_t j = 0; j < item.capture->layers.size(); ++j) {
        ASSIGN_OR_RETURN(Tensor layer_acc, Alloc(num_text, kNumVisualTokens));
        acc.layers.push_back(layer_acc);
      }
      if (item.capture->layer_entropy) {
        ASSIGN_OR_RETURN(acc.entropy, Alloc(num_layers, num_text));
      }
    }
    return absl::OkStatus();
  }

  // Before layer 0, for the items that want them: host copies of the visual [256 x hidden] and
  // text [|W| x hidden] input rows, handed to the in-step pruning's on_inputs (its result
  // replaces the decision rows) and kept in stats when capture->input_embeddings.
  absl::Status RunInputHooks(std::span<PrefillItem> items, const PrefillBatch& batch) {
    const int64_t hidden = cfg.text.hidden_size;
    for (size_t i = 0; i < items.size(); ++i) {
      PrefillItem& item = items[i];
      InStepPruning* pruning = item.pruning;
      const bool hook = pruning != nullptr && pruning->on_inputs;
      const bool keep = item.capture != nullptr && item.capture->input_embeddings;
      if (!hook && !keep) continue;
      const int num_text = static_cast<int>(item.text_ids.size()) - 1;
      const int64_t first = batch.first_row[i], text_begin = first + 1 + kNumVisualTokens;
      std::vector<float> visual(static_cast<size_t>(kNumVisualTokens) * hidden),
          text(static_cast<size_t>(num_text) * hidden);
      RETURN_IF_ERROR(be->Download(batch.hidden.RowSlice(first + 1, text_begin), visual));
      RETURN_IF_ERROR(
          be->Download(batch.hidden.RowSlice(text_begin, first + batch.prompt_len[i]), text));
      if (hook) {
        ASSIGN_OR_RETURN(pruning->decision_rows,
                         pruning->on_inputs(visual, text, num_text, static_cast<int>(hidden)));
        RETURN_IF_ERROR(ValidateDecisionRows(item, pruning->decision_rows));
      }
      if (keep) {
        item.stats.visual_embeds = std::move(visual);
        item.stats.text_embeds = std::move(text);
      }
    }
    return absl::OkStatus();
  }

  // Leaves out the rows that stop at `layer` (gathers the survivors).
  absl::Status DropStoppedRows(int layer, PrefillBatch& batch) {
    std::vector<int32_t> keep;
    for (size_t r = 0; r < batch.rows.size(); ++r) {
      if (batch.rows[r].stop > layer) keep.push_back(static_cast<int32_t>(r));
    }
    if (keep.size() == batch.rows.size()) return absl::OkStatus();
    ASSIGN_OR_RETURN(Tensor kept, Alloc(static_cast<int64_t>(keep.size()), cfg.text.hidden_size));
    be->GatherRows(batch.hidden, keep, kept);
    std::vector<Row> kept_rows;
    for (int32_t r : keep) kept_rows.push_back(batch.rows[r]);
    batch.rows = std::move(kept_rows);
    batch.hidden = kept;
    return absl::OkStatus();
  }

  // Decoder layer `layer` over the batch's rows: norm, fused QKV, RoPE, each item's attention
  // over its cache (AttendItem), the output projection and the MLP, both residual.
  absl::Status PrefillLayer(int layer, std::span<PrefillItem> items, PrefillBatch& batch) {
    const auto& text = cfg.text;
    const int64_t hidden = text.hidden_size;
    const int64_t kv_width = static_cast<int64_t>(text.num_key_value_heads) * text.head_dim();
    RETURN_IF_ERROR(DropStoppedRows(layer, batch));
    const int64_t num_rows = static_cast<int64_t>(batch.rows.size());
    LayerProjections proj;
    proj.positions.resize(num_rows);
    for (int64_t r = 0; r < num_rows; ++r) proj.positions[r] = batch.rows[r].pos;
    for (const Row& row : batch.rows) items[row.item].tokens_per_layer[layer]++;

    const LlamaLayer& weights = layers[layer];
    ASSIGN_OR_RETURN(Tensor normed, Alloc(num_rows, hidden));
    ASSIGN_OR_RETURN(Tensor qkv, Alloc(num_rows, hidden + 2 * kv_width));
    ASSIGN_OR_RETURN(Tensor attn, Alloc(num_rows, hidden));
    be->RmsNorm(batch.hidden, weights.in_norm, text.rms_norm_eps, normed);
    be->MatMul(normed, weights.wqkv, Tensor(), qkv);
    proj.query = qkv.ColSlice(0, hidden);
    proj.key = qkv.ColSlice(hidden, hidden + kv_width);
    proj.value = qkv.ColSlice(hidden + kv_width, hidden + 2 * kv_width);
    be->Rope(qkv.ColSlice(0, hidden + kv_width), proj.positions, text.head_dim(),
             text.rope_theta);  // Q and K heads
    proj.shape = AttentionShape{text.num_attention_heads, text.num_key_value_heads, text.head_dim(),
                                1.0f / std::sqrt(static_cast<float>(text.head_dim())), true};
    for (int64_t begin = 0; begin < num_rows;) {
      int64_t end = begin;
      while (end < num_rows && batch.rows[end].item == batch.rows[begin].item) ++end;
      RETURN_IF_ERROR(
          AttendItem(layer, items[batch.rows[begin].item], batch, proj, begin, end, attn));
      begin = end;
    }
    Dump(absl::StrCat("llm.l", layer, ".attn_out"), attn);
    be->MatMulAdd(attn, weights.wo, batch.hidden);
    be->RmsNorm(batch.hidden, weights.post_norm, text.rms_norm_eps, normed);
    const int64_t mlp_width = text.intermediate_size;
    ASSIGN_OR_RETURN(Tensor gate_up, Alloc(num_rows, 2 * mlp_width));
    ASSIGN_OR_RETURN(Tensor gated, Alloc(num_rows, mlp_width));
    be->MatMul(normed, weights.gate_up, Tensor(), gate_up);
    be->SiluMul(gate_up.ColSlice(0, mlp_width), gate_up.ColSlice(mlp_width, 2 * mlp_width), gated);
    be->MatMulAdd(gated, weights.down, batch.hidden);
    Dump(absl::StrCat("llm.l", layer, ".out"), batch.hidden);
    return absl::OkStatus();
  }

  // The rows [begin, end) of one item at `layer`: their fresh K/V into its cache at their
  // positions, attention over its keys (the prompt and draft range, masked by its plan), then
  // the statistics it captures and its in-step decision at this layer.
  absl::Status AttendItem(int layer, PrefillItem& item, PrefillBatch& batch,
                          const LayerProjections& proj, int64_t begin, int64_t end, Tensor& attn) {
    const int index = batch.rows[begin].item;
    const int num_keys = batch.total_len[index];
    std::span<const int32_t> positions(proj.positions.data() + begin, end - begin);
    Tensor k_cache = item.kv->k(layer).RowSlice(0, num_keys);
    Tensor v_cache = item.kv->v(layer).RowSlice(0, num_keys);
    be->ScatterRows(proj.key.RowSlice(begin, end), positions, k_cache);
    be->ScatterRows(proj.value.RowSlice(begin, end), positions, v_cache);
    const std::vector<uint8_t> visible = VisibleKeys(PlanOf(item), layer, num_keys);
    const Tensor query = proj.query.RowSlice(begin, end);
    be->Attention(query, positions, k_cache, v_cache, visible, proj.shape,
                  attn.RowSlice(begin, end));
    for (int32_t pos : positions) {
      double pairs = 0;
      for (int j = 0; j <= pos; ++j) pairs += visible.empty() || visible[j];
      batch.attn_pairs[index][layer] += pairs;
    }
    const bool decide =
        item.pruning != nullptr && std::count(item.pruning->decision_layers.begin(),
                                              item.pruning->decision_layers.end(), layer);
    if (item.capture == nullptr && !decide) return absl::OkStatus();
    // Statistics and decisions read the prompt's keys only: draft rows are no statistics.
    const int num_prompt = batch.prompt_len[index];
    const std::vector<uint8_t> prompt_visible =
        visible.empty() ? visible
                        : std::vector<uint8_t>(visible.begin(), visible.begin() + num_prompt);
    const Tensor prompt_keys = k_cache.RowSlice(0, num_prompt);
    if (item.capture != nullptr) {
      RETURN_IF_ERROR(CaptureStats(item, layer, query, positions, prompt_keys, prompt_visible,
                                   proj.shape, num_prompt, batch.stats[index]));
    }
    if (!decide) return absl::OkStatus();
    RETURN_IF_ERROR(
        Decide(item, layer, query, positions, prompt_keys, prompt_visible, proj.shape, num_prompt));
    // Re-read the plan: rows it now stops from layer + 1 leave at the next layer's gather.
    const ReusePlan& plan = *item.pruning->plan;
    if (plan.empty()) return absl::OkStatus();
    for (int64_t r = begin; r < end; ++r) {
      const int pos = batch.rows[r].pos;
      if (pos >= 1 && pos <= kNumVisualTokens) {
        batch.rows[r].stop = plan.stop_layer[pos - 1];
        batch.rows[r].drop = plan.drop[pos - 1] != 0;
      }
    }
    return absl::OkStatus();
  }

  // Logits of every item's last prompt row and of its draft rows (text and draft rows are
  // computed in every layer, so they are all still in `rows`, in position order): the next
  // token after the prompt and after each draft token, the last prompt row's logits, the FLOPs.
  absl::Status PrefillLogits(std::span<PrefillItem> items, const PrefillBatch& batch) {
    const int vocab = cfg.text.vocab_size;
    std::vector<int32_t> out_rows;
    std::vector<size_t> first_out(items.size());
    for (size_t i = 0; i < items.size(); ++i) {
      first_out[i] = out_rows.size();
      for (size_t r = 0; r < batch.rows.size(); ++r) {
        if (batch.rows[r].item == static_cast<int>(i) &&
            batch.rows[r].pos >= batch.prompt_len[i] - 1) {
          out_rows.push_back(static_cast<int32_t>(r));
        }
      }
      VLA_CHECK(out_rows.size() - first_out[i] == items[i].draft.size() + 1);
    }
    ASSIGN_OR_RETURN(Tensor logits, Logits(batch.hidden, out_rows));
    ASSIGN_OR_RETURN(std::vector<int32_t> next, be->ArgmaxRows(logits, /*round_bf16=*/false));
    std::vector<float> host(logits.numel());
    RETURN_IF_ERROR(be->Download(logits, host));
    for (size_t i = 0; i < items.size(); ++i) {
      PrefillItem& item = items[i];
      const size_t first = first_out[i];
      item.next_token = next[first];
      item.draft_next_tokens.assign(next.begin() + first + 1,
                                    next.begin() + first + 1 + item.draft.size());
      item.last_logits.assign(host.begin() + first * vocab, host.begin() + (first + 1) * vocab);
      item.flops = PrefillFlops(cfg.text, item.tokens_per_layer, batch.attn_pairs[i]);
    }
    return absl::OkStatus();
  }

  // The head-mean attention distribution [rows, n] of query rows `rows` of q (at positions
  // `pos`) over keys [0, n) of kc, masked as the layer's attention is.
  absl::StatusOr<Tensor> HeadMeanAttention(const Tensor& query, const std::vector<int32_t>& rows,
                                           const std::vector<int32_t>& positions,
                                           const Tensor& keys, const std::vector<uint8_t>& visible,
                                           const AttentionShape& shape, int num_keys) {
    const int64_t num_rows = static_cast<int64_t>(rows.size());
    ASSIGN_OR_RETURN(Tensor picked, Alloc(num_rows, query.cols()));
    be->GatherRows(query, rows, picked);
    ASSIGN_OR_RETURN(Tensor probs, Alloc(num_rows * shape.num_heads, num_keys));
    be->AttentionProbs(picked, positions, keys, visible, shape, probs);
    ASSIGN_OR_RETURN(Tensor mean, Alloc(num_rows, num_keys));
    be->HeadMean(probs, shape.num_heads, mean);
    return mean;
  }

  // Text query rows of one item at `layer`: head-mean probabilities over the prompt keys,
  // folded into the accumulators.
  absl::Status CaptureStats(PrefillItem& item, int layer, const Tensor& query,
                            std::span<const int32_t> positions, const Tensor& keys,
                            const std::vector<uint8_t>& visible, const AttentionShape& shape,
                            int num_keys, StatsAccumulators& acc) {
    const AttentionCapture& cap = *item.capture;
    const auto slot = std::find(cap.layers.begin(), cap.layers.end(), layer);
    const bool want_layer = slot != cap.layers.end();
    if (!cap.text_to_vision_mean && !want_layer && !cap.layer_entropy) return absl::OkStatus();
    const int text_start = 1 + kNumVisualTokens;
    std::vector<int32_t> text_rows, text_positions;
    for (size_t r = 0; r < positions.size(); ++r) {
      if (positions[r] >= text_start && positions[r] < num_keys) {  // text rows, not draft rows
        text_rows.push_back(static_cast<int32_t>(r));
        text_positions.push_back(positions[r]);
      }
    }
    const int num_text = static_cast<int>(text_rows.size());
    // Every text row is computed in every layer (plans touch visual tokens only).
    VLA_CHECK(num_text == item.stats.num_text);
    if (num_text == 0) return absl::OkStatus();
    ASSIGN_OR_RETURN(Tensor mean, HeadMeanAttention(query, text_rows, text_positions, keys, visible,
                                                    shape, num_keys));
    const Tensor to_vision = mean.ColSlice(1, 1 + kNumVisualTokens);
    if (cap.text_to_vision_mean) be->Add(acc.mean, to_vision);
    if (want_layer) be->Copy(to_vision, acc.layers[slot - cap.layers.begin()]);
    if (cap.layer_entropy) be->RowEntropy(mean, acc.entropy.RowSlice(layer, layer + 1));
    return absl::OkStatus();
  }

  // In-step pruning after `layer`: the head-mean attention of the item's decision rows over
  // the visual keys, handed to on_decision, whose plan update is checked to touch later layers
  // only.
  absl::Status Decide(PrefillItem& item, int layer, const Tensor& query,
                      std::span<const int32_t> positions, const Tensor& keys,
                      const std::vector<uint8_t>& visible, const AttentionShape& shape,
                      int num_keys) {
    InStepPruning& pruning = *item.pruning;
    const int text_start = 1 + kNumVisualTokens;
    std::vector<int32_t> rows, row_positions;
    for (int w : pruning.decision_rows) {
      const auto found = std::find(positions.begin(), positions.end(), text_start + w);
      VLA_CHECK(found != positions.end());  // text rows are computed in every layer
      rows.push_back(static_cast<int32_t>(found - positions.begin()));
      row_positions.push_back(text_start + w);
    }
    const int num_rows = static_cast<int>(rows.size());
    ASSIGN_OR_RETURN(Tensor mean,
                     HeadMeanAttention(query, rows, row_positions, keys, visible, shape, num_keys));
    ASSIGN_OR_RETURN(Tensor to_vision, Alloc(num_rows, kNumVisualTokens));
    be->Copy(mean.ColSlice(1, 1 + kNumVisualTokens), to_vision);
    std::vector<float> host(static_cast<size_t>(num_rows) * kNumVisualTokens);
    RETURN_IF_ERROR(be->Download(to_vision, host));
    ReusePlan& plan = *pruning.plan;
    const ReusePlan before = plan;
    RETURN_IF_ERROR(pruning.on_decision(layer, host, plan));
    RETURN_IF_ERROR(ValidatePlan(&plan));
    return CheckDecisionIsLater(layer, before, plan);
  }

  // A decision after `layer` may change tokens from layer + 1 on only, and never empty a plan.
  static absl::Status CheckDecisionIsLater(int layer, const ReusePlan& before,
                                           const ReusePlan& plan) {
    for (int j = 0; j < kNumVisualTokens && !plan.empty(); ++j) {
      const int old_stop = before.empty() ? kNeverStops : before.stop_layer[j];
      const bool old_drop = !before.empty() && before.drop[j];
      const bool changed = plan.stop_layer[j] != old_stop || (plan.drop[j] != 0) != old_drop;
      if (changed && (plan.stop_layer[j] <= layer || old_stop <= layer)) {
        return absl::InvalidArgumentError(absl::StrCat("in-step pruning at layer ", layer,
                                                       " changed visual token ", j,
                                                       " at a layer <= ", layer));
      }
    }
    if (plan.empty() && !before.empty()) {
      return absl::InvalidArgumentError("in-step pruning emptied the plan");
    }
    return absl::OkStatus();
  }

  absl::Status FinishStats(const StatsAccumulators& acc, int num_layers, AttentionStats& stats) {
    const int num_text = stats.num_text;
    if (!acc.mean.empty()) {
      stats.text_to_vision_mean.resize(acc.mean.numel());
      RETURN_IF_ERROR(be->Download(acc.mean, stats.text_to_vision_mean));
      for (float& a : stats.text_to_vision_mean) a /= static_cast<float>(num_layers);
    }
    stats.layer_text_to_vision.assign(acc.layers.size(), {});
    for (size_t j = 0; j < acc.layers.size(); ++j) {
      stats.layer_text_to_vision[j].resize(acc.layers[j].numel());
      RETURN_IF_ERROR(be->Download(acc.layers[j], stats.layer_text_to_vision[j]));
    }
    if (!acc.entropy.empty()) {
      std::vector<float> entropy(acc.entropy.numel());
      RETURN_IF_ERROR(be->Download(acc.entropy, entropy));
      stats.layer_entropy.assign(num_layers, 0.f);
      for (int layer = 0; layer < num_layers; ++layer) {
        double sum = 0;
        for (int w = 0; w < num_text; ++w)
          sum += entropy[static_cast<size_t>(layer) * num_text + w];
        stats.layer_entropy[layer] = num_text > 0 ? static_cast<float>(sum / num_text) : 0.f;
      }
    }
    return absl::OkStatus();
  }

  // Logits of rows `rows` of `hidden` (every row, in order: no gather). The final norm is fused
  // into the lm_head product unless a dump wants to see it.
  absl::StatusOr<Tensor> Logits(const Tensor& hidden, std::span<const int32_t> rows) {
    const auto& text = cfg.text;
    bool identity = static_cast<int64_t>(rows.size()) == hidden.rows();
    for (size_t r = 0; r < rows.size() && identity; ++r) {
      identity = rows[r] == static_cast<int32_t>(r);
    }
    Tensor picked = hidden;
    if (!identity) {
      ASSIGN_OR_RETURN(picked, Alloc(static_cast<int64_t>(rows.size()), text.hidden_size));
      be->GatherRows(hidden, rows, picked);
    }
    ASSIGN_OR_RETURN(Tensor logits, Alloc(picked.rows(), text.vocab_size));
    if (!dump) {
      be->RmsNormMatMul(picked, final_norm, text.rms_norm_eps, lm_head, logits);
      return logits;
    }
    ASSIGN_OR_RETURN(Tensor normed, Alloc(picked.rows(), text.hidden_size));
    be->RmsNorm(picked, final_norm, text.rms_norm_eps, normed);
    Dump("llm.final_norm", normed);
    be->MatMul(normed, lm_head, Tensor(), logits);
    return logits;
  }

  // One decode pass over every item's input tokens (one row each; an item with several tokens
  // is the multi-token verify pass, its rows causal among themselves through the cache).
  // The pass runs as a graph scope (Backend::BeginGraph) keyed by its structure — rows per item
  // and which rows see a key mask (and its length bucket) at which layer — so a CUDA backend
  // replays one captured graph for every pass of that structure; the positions, tokens, caches
  // and masks travel as host spans, which the contract lets change.
  absl::Status Decode(std::span<DecodeItem> items) {
    const auto& text = cfg.text;
    DecodeInputs in;
    for (size_t i = 0; i < items.size(); ++i) {
      const DecodeItem& item = items[i];
      const int num_inputs = item.num_inputs();
      if (item.kv == nullptr || item.position < 0 ||
          item.position + num_inputs > item.kv->capacity()) {
        return absl::InvalidArgumentError("decode position outside the KV cache");
      }
      for (int j = 0; j < num_inputs; ++j) {
        const int token = item.input(j);
        if (token < 0 || token >= text.vocab_size) {
          return absl::InvalidArgumentError(
              absl::StrCat("token id ", token, " outside the vocabulary"));
        }
        in.ids.push_back(token);
        in.pos.push_back(item.position + j);
        in.row_item.push_back(static_cast<int32_t>(i));
      }
    }
    // Per layer and item: the key mask over the item's last row's range (empty: all visible);
    // row r sees its prefix [0, pos[r]].
    in.visible.resize(text.num_hidden_layers);
    uint64_t key = 1469598103934665603ull;  // FNV-1a over the pass's structure
    auto mix = [&key](uint64_t value) { key = (key ^ value) * 1099511628211ull; };
    mix(in.ids.size());
    for (const DecodeItem& item : items) mix(static_cast<uint64_t>(item.num_inputs()));
    for (int layer = 0; layer < text.num_hidden_layers; ++layer) {
      in.visible[layer].resize(items.size());
      for (size_t i = 0; i < items.size(); ++i) {
        in.visible[layer][i] =
            VisibleKeys(items[i].plan, layer, items[i].position + items[i].num_inputs());
      }
      // Per row: whether it has a mask and its length's 64-byte bucket (the staging layout).
      for (size_t r = 0; r < in.pos.size(); ++r) {
        mix(in.visible[layer][in.row_item[r]].empty() ? 0 : 1 + (in.pos[r] + 1 + 63) / 64);
      }
    }
    if (!dump && be->BeginGraph(key)) {  // dumps read tensors back: no scope
      absl::StatusOr<Tensor> logits = DecodeLayers(items, in);
      const absl::Status end = be->EndGraph();
      if (end.ok()) {
        if (!logits.ok()) return logits.status();
        return FinishDecode(items, *logits);
      }
      if (!absl::IsAborted(end)) return end;
      // ABORTED: nothing of the scope ran; run the pass as plain ops.
    }
    ASSIGN_OR_RETURN(Tensor logits, DecodeLayers(items, in));
    return FinishDecode(items, logits);
  }

  // The host side of one decode pass (Decode builds it, DecodeLayers reads it).
  struct DecodeInputs {
    std::vector<int32_t> ids, pos, row_item;                // per row
    std::vector<std::vector<std::vector<uint8_t>>> visible;  // [layer][item] key mask
  };

  // The pass's ops: embedding, every layer (batched attention over each item's cache) and the
  // logits of every row. No read-back (it may run inside a graph scope).
  absl::StatusOr<Tensor> DecodeLayers(std::span<DecodeItem> items, const DecodeInputs& in) {
    const auto& text = cfg.text;
    const int64_t hidden_size = text.hidden_size;
    const int64_t kv_width = static_cast<int64_t>(text.num_key_value_heads) * text.head_dim();
    const int64_t num_rows = static_cast<int64_t>(in.ids.size());
    ASSIGN_OR_RETURN(Tensor hidden, Alloc(num_rows, hidden_size));
    be->EmbedRows(embed, in.ids, hidden);
    const int64_t mlp_width = text.intermediate_size;
    ASSIGN_OR_RETURN(Tensor qkv, Alloc(num_rows, hidden_size + 2 * kv_width));
    ASSIGN_OR_RETURN(Tensor attn, Alloc(num_rows, hidden_size));
    ASSIGN_OR_RETURN(Tensor mlp, Alloc(num_rows, mlp_width));
    const Tensor query = qkv.ColSlice(0, hidden_size),
                 key = qkv.ColSlice(hidden_size, hidden_size + kv_width),
                 value = qkv.ColSlice(hidden_size + kv_width, hidden_size + 2 * kv_width);
    // DecodeAttention rotates Q and K (RoPE) itself.
    const AttentionShape shape{text.num_attention_heads,
                               text.num_key_value_heads,
                               text.head_dim(),
                               1.0f / std::sqrt(static_cast<float>(text.head_dim())),
                               true,
                               text.rope_theta};
    std::vector<DecodeSession> sessions(num_rows);
    for (int layer = 0; layer < text.num_hidden_layers; ++layer) {
      const LlamaLayer& weights = layers[layer];
      be->RmsNormMatMul(hidden, weights.in_norm, text.rms_norm_eps, weights.wqkv, qkv);
      for (int64_t r = 0; r < num_rows; ++r) {
        const DecodeItem& item = items[in.row_item[r]];
        const std::vector<uint8_t>& visible = in.visible[layer][in.row_item[r]];
        sessions[r] = DecodeSession{item.kv->k(layer), item.kv->v(layer), in.pos[r],
                                    visible.empty()
                                        ? std::span<const uint8_t>()
                                        : std::span<const uint8_t>(visible.data(), in.pos[r] + 1)};
      }
      be->DecodeAttention(query, key, value, sessions, shape, attn);
      be->MatMulAdd(attn, weights.wo, hidden);
      be->RmsNormGateUp(hidden, weights.post_norm, text.rms_norm_eps, weights.gate_up, mlp);
      be->MatMulAdd(mlp, weights.down, hidden);
    }
    std::vector<int32_t> all(num_rows);
    for (int64_t r = 0; r < num_rows; ++r) all[r] = static_cast<int32_t>(r);
    return Logits(hidden, all);
  }

  // Reads the pass's results back: every row's argmax, and the logits items asked for.
  absl::Status FinishDecode(std::span<DecodeItem> items, const Tensor& logits) {
    const int vocab = cfg.text.vocab_size;
    ASSIGN_OR_RETURN(std::vector<int32_t> next, be->ArgmaxRows(logits, false));
    bool any_logits = false;
    for (const DecodeItem& item : items) any_logits |= item.want_logits;
    std::vector<float> host;
    if (any_logits) {
      host.resize(logits.numel());
      RETURN_IF_ERROR(be->Download(logits, host));
    }
    int64_t row = 0;
    for (DecodeItem& item : items) {
      const int num_inputs = item.num_inputs();
      item.next_tokens.assign(next.begin() + row, next.begin() + row + num_inputs);
      item.next_token = item.next_tokens.back();
      const int64_t last = row + num_inputs - 1;
      if (item.want_logits) {
        item.logits.assign(host.begin() + last * vocab, host.begin() + (last + 1) * vocab);
      }
      row += num_inputs;
    }
    return absl::OkStatus();
  }
};

OpenVlaModel::OpenVlaModel(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
OpenVlaModel::~OpenVlaModel() = default;
const checkpoint::OpenVlaConfig& OpenVlaModel::config() const { return impl_->cfg; }
Backend* OpenVlaModel::backend() const { return impl_->be; }
void OpenVlaModel::set_dump(DumpFn fn) { impl_->dump = std::move(fn); }

absl::StatusOr<std::unique_ptr<OpenVlaModel>> OpenVlaModel::Create(const std::string& dir,
                                                                   Backend* backend) {
  ASSIGN_OR_RETURN(checkpoint::OpenVlaConfig cfg, checkpoint::LoadOpenVlaConfig(dir));
  ASSIGN_OR_RETURN(auto ckpt, checkpoint::Checkpoint::OpenDir(dir));
  return Create(cfg, *ckpt, backend);
}

absl::StatusOr<std::unique_ptr<OpenVlaModel>> OpenVlaModel::Create(
    const checkpoint::OpenVlaConfig& cfg, const checkpoint::Checkpoint& ckpt, Backend* backend) {
  RETURN_IF_ERROR(CheckTensorTable(cfg, ckpt));
  return Load(cfg, &ckpt, backend, 0);
}

absl::StatusOr<std::unique_ptr<OpenVlaModel>> OpenVlaModel::CreateRandom(
    const checkpoint::OpenVlaConfig& cfg, Backend* backend, uint64_t seed) {
  return Load(cfg, nullptr, backend, seed);
}

absl::StatusOr<std::unique_ptr<OpenVlaModel>> OpenVlaModel::Load(
    const checkpoint::OpenVlaConfig& cfg, const checkpoint::Checkpoint* ckpt, Backend* backend,
    uint64_t seed) {
  if (cfg.dino.num_patches() != kNumVisualTokens || cfg.siglip.num_patches() != kNumVisualTokens) {
    return absl::InvalidArgumentError("both towers must produce 256 patches (224 px, patch 14)");
  }
  auto impl = std::make_unique<Impl>();
  impl->cfg = cfg;
  impl->be = backend;
  WeightLoader loader(ckpt, backend, cfg, seed);
  ASSIGN_OR_RETURN(impl->dino, LoadTower(loader, "vision_backbone.featurizer.", cfg.dino, "dino"));
  ASSIGN_OR_RETURN(impl->siglip,
                   LoadTower(loader, "vision_backbone.fused_featurizer.", cfg.siglip, "siglip"));
  const auto& text = cfg.text;
  const int64_t hidden = text.hidden_size;
  const int64_t kv_width = static_cast<int64_t>(text.num_key_value_heads) * text.head_dim();
  ASSIGN_OR_RETURN(
      impl->fc1, loader.GetLinear("projector.fc1", cfg.projector_hidden(), cfg.fused_dim(), true));
  ASSIGN_OR_RETURN(impl->fc2,
                   loader.GetLinear("projector.fc2", hidden, cfg.projector_hidden(), true));
  ASSIGN_OR_RETURN(impl->fc3, loader.GetLinear("projector.fc3", hidden, hidden, true));
  ASSIGN_OR_RETURN(impl->embed,
                   loader.Get("language_model.model.embed_tokens.weight", text.vocab_size, hidden));
  for (int layer = 0; layer < text.num_hidden_layers; ++layer) {
    const std::string prefix = absl::StrCat("language_model.model.layers.", layer, ".");
    auto name = [&](const char* suffix) { return prefix + suffix; };
    LlamaLayer weights;
    ASSIGN_OR_RETURN(weights.in_norm, loader.Get(name("input_layernorm.weight"), 1, hidden));
    ASSIGN_OR_RETURN(weights.post_norm,
                     loader.Get(name("post_attention_layernorm.weight"), 1, hidden));
    ASSIGN_OR_RETURN(weights.wqkv, loader.GetStacked({{name("self_attn.q_proj.weight"), hidden},
                                                      {name("self_attn.k_proj.weight"), kv_width},
                                                      {name("self_attn.v_proj.weight"), kv_width}},
                                                     hidden));
    ASSIGN_OR_RETURN(weights.wo, loader.Get(name("self_attn.o_proj.weight"), hidden, hidden));
    ASSIGN_OR_RETURN(weights.gate_up,
                     loader.GetStacked({{name("mlp.gate_proj.weight"), text.intermediate_size},
                                        {name("mlp.up_proj.weight"), text.intermediate_size}},
                                       hidden));
    ASSIGN_OR_RETURN(weights.down,
                     loader.Get(name("mlp.down_proj.weight"), hidden, text.intermediate_size));
    impl->layers.push_back(std::move(weights));
  }
  ASSIGN_OR_RETURN(impl->final_norm, loader.Get("language_model.model.norm.weight", 1, hidden));
  ASSIGN_OR_RETURN(impl->lm_head,
                   loader.Get("language_model.lm_head.weight", text.vocab_size, hidden));
  return std::unique_ptr<OpenVlaModel>(new OpenVlaModel(std::move(impl)));
}

absl::StatusOr<Tensor> OpenVlaModel::EncodeImages(
    std::span<const std::vector<float>* const> pixel_values) {
  return impl_->EncodeImages(pixel_values);
}
absl::Status OpenVlaModel::Prefill(std::span<PrefillItem> items) { return impl_->Prefill(items); }
absl::Status OpenVlaModel::Decode(std::span<DecodeItem> items) { return impl_->Decode(items); }

absl::Status OpenVlaModel::GreedyDecode(std::span<DecodeItem> items, int num_tokens,
                                        std::vector<std::vector<int>>* tokens) {
  tokens->assign(items.size(), {});
  for (size_t i = 0; i < items.size(); ++i) (*tokens)[i].push_back(items[i].token);
  for (int k = 1; k < num_tokens; ++k) {
    RETURN_IF_ERROR(impl_->Decode(items));
    for (size_t i = 0; i < items.size(); ++i) {
      (*tokens)[i].push_back(items[i].next_token);
      if (k + 1 < num_tokens) {
        items[i].token = items[i].next_token;
        items[i].position++;
      }
    }
  }
  return absl::OkStatus();
}

int AcceptDraft(std::span<const int> fed, std::span<const int> pred, int num_tokens,
                int relaxed_bins, std::vector<int>* known) {
  VLA_CHECK(fed.size() == pred.size() && !fed.empty());
  int from_guesses = 0;
  if (static_cast<int>(known->size()) >= num_tokens) return 0;
  known->push_back(pred[0]);
  for (size_t k = 1; k < fed.size() && static_cast<int>(known->size()) < num_tokens; ++k) {
    const int guess = fed[k], truth = known->back();
    if (guess != truth) {
      if (relaxed_bins < 0 || std::abs(guess - truth) > relaxed_bins) break;
      known->back() = guess;  // relaxed: keep the drafted neighbour; pred[k] is conditioned on it
    }
    known->push_back(pred[k]);
    ++from_guesses;
  }
  return from_guesses;
}

absl::Status OpenVlaModel::VerifyDecode(std::span<DecodeItem> items, int num_tokens,
                                        std::span<const DraftOptions> options,
                                        std::vector<std::vector<int>>* drafts,
                                        std::vector<std::vector<int>>* tokens,
                                        std::vector<int>* passes, std::vector<int>* accepted) {
  const size_t batch = items.size();
  if (options.size() != batch || drafts->size() != batch || tokens->size() != batch) {
    return absl::InvalidArgumentError("VerifyDecode: one option, draft and token list per item");
  }
  passes->assign(batch, 0);
  accepted->assign(batch, 0);
  std::vector<int> prompt_end(batch);
  for (size_t i = 0; i < batch; ++i) {
    if ((*tokens)[i].empty()) return absl::InvalidArgumentError("VerifyDecode: no known token");
    prompt_end[i] = items[i].position;
    std::vector<int>& draft = (*drafts)[i];
    if (static_cast<int>(draft.size()) != num_tokens) draft.assign(num_tokens, (*tokens)[i].back());
  }
  while (true) {
    std::vector<size_t> active;
    for (size_t i = 0; i < batch; ++i) {
      if (static_cast<int>((*tokens)[i].size()) < num_tokens) active.push_back(i);
    }
    if (active.empty()) return absl::OkStatus();
    std::vector<DecodeItem> pass(active.size());
    for (size_t a = 0; a < active.size(); ++a) {
      const size_t i = active[a];
      const std::vector<int>& known = (*tokens)[i];
      const int num_known = static_cast<int>(known.size());
      DecodeItem& item = pass[a];
      item.kv = items[i].kv;
      item.plan = items[i].plan;
      item.position = prompt_end[i] + num_known - 1;
      item.tokens = {known.back()};
      if (options[i].speculate) {
        for (int j = num_known; j + 1 < num_tokens; ++j) item.tokens.push_back((*drafts)[i][j]);
      }
    }
    RETURN_IF_ERROR(impl_->Decode(pass));
    for (size_t a = 0; a < active.size(); ++a) {
      const size_t i = active[a];
      std::vector<int>& known = (*tokens)[i];
      const int num_known = static_cast<int>(known.size());
      (*accepted)[i] += AcceptDraft(pass[a].tokens, pass[a].next_tokens, num_tokens,
                                    options[i].relaxed_bins, &known);
      (*passes)[i]++;
      // Jacobi: predictions past the accepted prefix are the next pass's guesses.
      for (size_t k = 0; k < pass[a].next_tokens.size(); ++k) {
        const int index = num_known + static_cast<int>(k);
        if (index >= static_cast<int>(known.size()) && index < num_tokens) {
          (*drafts)[i][index] = pass[a].next_tokens[k];
        }
      }
      items[i].next_token = known.back();
    }
  }
}

}  // namespace vla::openvla
