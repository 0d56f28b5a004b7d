#include "engine/openvla/model.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <set>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/core/check.h"
#include "engine/core/status_macros.h"
#include "engine/openvla/preprocess.h"

namespace vla::openvla {
namespace {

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
    const checkpoint::TensorView* t = ckpt_->Find(name);
    if (t == nullptr) return absl::NotFoundError(absl::StrCat("checkpoint lacks tensor \"", name, "\""));
    if (t->shape != it->second) {
      return absl::InvalidArgumentError(absl::StrCat("tensor \"", name, "\" has shape [",
                                                     absl::StrJoin(t->shape, ", "), "], expected [",
                                                     absl::StrJoin(it->second, ", "), "]"));
    }
    return backend_->UploadWeight(*t, rows, cols);
  }
  // Several [rows_i, cols] tensors stacked by rows into one weight, in the order given.
  absl::StatusOr<Tensor> GetStacked(const std::vector<std::pair<std::string, int64_t>>& parts,
                                    int64_t cols) {
    int64_t rows = 0;
    for (const auto& [name, r] : parts) rows += r;
    ASSIGN_OR_RETURN(Tensor out, backend_->Alloc(rows, cols));
    int64_t at = 0;
    for (const auto& [name, r] : parts) {
      ASSIGN_OR_RETURN(Tensor part, Get(name, r, cols));
      backend_->Copy(part, out.RowSlice(at, at + r));
      at += r;
    }
    RETURN_IF_ERROR(backend_->Synchronize());  // the parts are freed on return
    return out;
  }

  absl::StatusOr<Linear> GetLinear(const std::string& prefix, int64_t out, int64_t in, bool bias) {
    Linear l;
    ASSIGN_OR_RETURN(l.w, Get(prefix + ".weight", out, in));
    if (bias) {
      ASSIGN_OR_RETURN(l.b, Get(prefix + ".bias", 1, out));
    }
    return l;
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

absl::StatusOr<VitTower> LoadTower(WeightLoader& wl, const std::string& prefix,
                                   const checkpoint::VisionTowerConfig& c, std::string dump_name) {
  VitTower t;
  t.cfg = c;
  t.dump_name = std::move(dump_name);
  const int64_t d = c.embed_dim;
  if (c.class_token) {
    ASSIGN_OR_RETURN(t.cls, wl.Get(prefix + "cls_token", 1, d));
  }
  if (c.num_registers > 0) {
    ASSIGN_OR_RETURN(t.reg, wl.Get(prefix + "reg_token", c.num_registers, d));
  }
  ASSIGN_OR_RETURN(t.pos, wl.Get(prefix + "pos_embed", c.num_patches(), d));
  ASSIGN_OR_RETURN(t.patch, wl.GetLinear(prefix + "patch_embed.proj", d,
                                         3LL * c.patch_size * c.patch_size, true));
  for (int i = 0; i <= c.taken_block; ++i) {
    const std::string p = absl::StrCat(prefix, "blocks.", i, ".");
    VitBlock b;
    ASSIGN_OR_RETURN(b.norm1_w, wl.Get(p + "norm1.weight", 1, d));
    ASSIGN_OR_RETURN(b.norm1_b, wl.Get(p + "norm1.bias", 1, d));
    ASSIGN_OR_RETURN(b.norm2_w, wl.Get(p + "norm2.weight", 1, d));
    ASSIGN_OR_RETURN(b.norm2_b, wl.Get(p + "norm2.bias", 1, d));
    ASSIGN_OR_RETURN(b.qkv, wl.GetLinear(p + "attn.qkv", 3 * d, d, true));
    ASSIGN_OR_RETURN(b.proj, wl.GetLinear(p + "attn.proj", d, d, true));
    ASSIGN_OR_RETURN(b.fc1, wl.GetLinear(p + "mlp.fc1", c.mlp_hidden, d, true));
    ASSIGN_OR_RETURN(b.fc2, wl.GetLinear(p + "mlp.fc2", d, c.mlp_hidden, true));
    if (c.layer_scale) {
      ASSIGN_OR_RETURN(b.ls1, wl.Get(p + "ls1.scale_factor", 1, d));
      ASSIGN_OR_RETURN(b.ls2, wl.Get(p + "ls2.scale_factor", 1, d));
    }
    t.blocks.push_back(std::move(b));
  }
  return t;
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

double PrefillFlops(const checkpoint::LlamaConfig& c, std::span<const int> rows_per_layer,
                    std::span<const double> attn_pairs_per_layer) {
  const double d = c.hidden_size, m = c.intermediate_size;
  const double kv = static_cast<double>(c.num_key_value_heads) * c.head_dim();
  double f = 0;
  for (size_t l = 0; l < rows_per_layer.size(); ++l) {
    const double n = rows_per_layer[l];
    f += 2 * n * d * (2 * d + 2 * kv) + 2 * n * 3 * d * m;
    if (l < attn_pairs_per_layer.size()) f += 2 * 2 * attn_pairs_per_layer[l] * d;
  }
  return f + 2 * d * c.vocab_size;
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

  void Dump(std::string_view name, const Tensor& t) {
    if (dump) dump(name, t);
  }

  absl::StatusOr<Tensor> Alloc(int64_t r, int64_t c) { return be->Alloc(r, c); }

  // Runs one tower over B images: pixel planes for this tower → [B * 256, D] patch features.
  absl::StatusOr<Tensor> RunTower(const VitTower& t, std::span<const std::vector<float>* const> px,
                                  int channel_offset) {
    const auto& c = t.cfg;
    const int64_t B = static_cast<int64_t>(px.size());
    const int64_t P = c.num_patches(), pre = c.num_prefix_tokens(), T = P + pre, D = c.embed_dim;
    const int64_t plane = static_cast<int64_t>(kImageSize) * kImageSize;
    ASSIGN_OR_RETURN(Tensor x, Alloc(B * T, D));
    ASSIGN_OR_RETURN(Tensor img, Alloc(3 * kImageSize, kImageSize));
    ASSIGN_OR_RETURN(Tensor patches, Alloc(P, 3LL * c.patch_size * c.patch_size));
    for (int64_t b = 0; b < B; ++b) {
      RETURN_IF_ERROR(be->Upload(
          std::span<const float>(px[b]->data() + channel_offset * plane, 3 * plane), img));
      be->Patchify(img, kImageSize, kImageSize, c.patch_size, patches);
      Tensor xb = x.RowSlice(b * T, (b + 1) * T);
      Tensor body = xb.RowSlice(pre, T);
      be->MatMul(patches, t.patch.w, t.patch.b, body);
      be->Add(body, t.pos);
      if (c.class_token) be->Copy(t.cls, xb.RowSlice(0, 1));
      if (c.num_registers > 0) be->Copy(t.reg, xb.RowSlice(c.class_token ? 1 : 0, pre));
    }
    Dump(absl::StrCat("vit.", t.dump_name, ".embed"), x);
    ASSIGN_OR_RETURN(Tensor h, Alloc(B * T, D));
    ASSIGN_OR_RETURN(Tensor qkv, Alloc(B * T, 3 * D));
    ASSIGN_OR_RETURN(Tensor attn, Alloc(B * T, D));
    ASSIGN_OR_RETURN(Tensor o, Alloc(B * T, D));
    ASSIGN_OR_RETURN(Tensor mlp, Alloc(B * T, c.mlp_hidden));
    std::vector<int32_t> pos(T);
    for (int64_t i = 0; i < T; ++i) pos[i] = static_cast<int32_t>(i);
    AttentionShape as{c.num_heads, c.num_heads, c.head_dim(),
                      1.0f / std::sqrt(static_cast<float>(c.head_dim())), false};
    for (size_t bi = 0; bi < t.blocks.size(); ++bi) {
      const VitBlock& blk = t.blocks[bi];
      be->LayerNorm(x, blk.norm1_w, blk.norm1_b, c.norm_eps, h);
      be->MatMul(h, blk.qkv.w, blk.qkv.b, qkv);
      for (int64_t b = 0; b < B; ++b) {
        Tensor s = qkv.RowSlice(b * T, (b + 1) * T);
        be->Attention(s.ColSlice(0, D), pos, s.ColSlice(D, 2 * D), s.ColSlice(2 * D, 3 * D), {}, as,
                      attn.RowSlice(b * T, (b + 1) * T));
      }
      be->MatMul(attn, blk.proj.w, blk.proj.b, o);
      if (c.layer_scale) be->MulColumns(o, blk.ls1);
      be->Add(x, o);
      be->LayerNorm(x, blk.norm2_w, blk.norm2_b, c.norm_eps, h);
      be->MatMul(h, blk.fc1.w, blk.fc1.b, mlp);
      be->Gelu(mlp);
      be->MatMul(mlp, blk.fc2.w, blk.fc2.b, o);
      if (c.layer_scale) be->MulColumns(o, blk.ls2);
      be->Add(x, o);
      Dump(absl::StrCat("vit.", t.dump_name, ".block", bi, ".out"), x);
    }
    ASSIGN_OR_RETURN(Tensor out, Alloc(B * P, D));
    for (int64_t b = 0; b < B; ++b) {
      be->Copy(x.RowSlice(b * T + pre, (b + 1) * T), out.RowSlice(b * P, (b + 1) * P));
    }
    return out;
  }

  absl::StatusOr<Tensor> EncodeImages(std::span<const std::vector<float>* const> px) {
    const int64_t B = static_cast<int64_t>(px.size());
    for (const auto* p : px) {
      if (p == nullptr || p->size() != 6ull * kImageSize * kImageSize) {
        return absl::InvalidArgumentError("pixel values must be [6, 224, 224]");
      }
    }
    const int64_t P = kNumVisualTokens, Dd = cfg.dino.embed_dim, Ds = cfg.siglip.embed_dim;
    ASSIGN_OR_RETURN(Tensor fd, RunTower(dino, px, 0));
    ASSIGN_OR_RETURN(Tensor fs, RunTower(siglip, px, 3));
    Dump("vit.dino.out", fd);
    Dump("vit.siglip.out", fs);
    ASSIGN_OR_RETURN(Tensor fused, Alloc(B * P, Dd + Ds));
    be->Copy(fd, fused.ColSlice(0, Dd));
    be->Copy(fs, fused.ColSlice(Dd, Dd + Ds));
    Dump("vit.fused", fused);
    ASSIGN_OR_RETURN(Tensor h1, Alloc(B * P, cfg.projector_hidden()));
    ASSIGN_OR_RETURN(Tensor h2, Alloc(B * P, cfg.text.hidden_size));
    ASSIGN_OR_RETURN(Tensor out, Alloc(B * P, cfg.text.hidden_size));
    be->MatMul(fused, fc1.w, fc1.b, h1);
    be->Gelu(h1);
    be->MatMul(h1, fc2.w, fc2.b, h2);
    be->Gelu(h2);
    be->MatMul(h2, fc3.w, fc3.b, out);
    Dump("projector.out", out);
    return out;
  }

  // Per-row bookkeeping of the concatenated prefill batch.
  struct Row {
    int item;
    int32_t pos;
    int stop;     // first layer this row is not computed
    bool drop;    // at stop: drop (true) or reuse cached K/V (false)
  };

  // The plan an item's prefill reads: the in-step pruning's (updated as it runs) or `plan`.
  static const ReusePlan* PlanOf(const PrefillItem& it) {
    return it.pruning != nullptr ? it.pruning->plan : it.plan;
  }

  static absl::Status ValidatePlan(const ReusePlan* plan) {
    if (plan != nullptr && !plan->empty()) {
      if (plan->stop_layer.size() != kNumVisualTokens || plan->drop.size() != kNumVisualTokens) {
        return absl::InvalidArgumentError("reuse plan must cover exactly 256 visual tokens");
      }
      for (int s : plan->stop_layer) {
        if (s < 0) return absl::InvalidArgumentError("reuse plan has a negative layer");
      }
    }
    return absl::OkStatus();
  }

  absl::Status ValidateItem(const PrefillItem& it) {
    const auto& t = cfg.text;
    if (it.kv == nullptr) return absl::InvalidArgumentError("prefill item without a KV cache");
    if (it.text_ids.size() < 2 || it.text_ids[0] != t.bos_token_id) {
      return absl::InvalidArgumentError("prompt ids must start with BOS and hold text after it");
    }
    for (int id : it.text_ids) {
      if (id < 0 || id >= t.vocab_size) {
        return absl::InvalidArgumentError(absl::StrCat("token id ", id, " outside the vocabulary"));
      }
    }
    if (it.kv->capacity() <
        PromptLength(static_cast<int>(it.text_ids.size())) + static_cast<int>(it.draft.size())) {
      return absl::InvalidArgumentError("KV cache shorter than the prompt and its draft");
    }
    for (int id : it.draft) {
      if (id < 0 || id >= t.vocab_size) {
        return absl::InvalidArgumentError(absl::StrCat("draft token id ", id, " outside the vocabulary"));
      }
    }
    if (it.kv->num_layers() != t.num_hidden_layers) {
      return absl::InvalidArgumentError("KV cache has the wrong layer count");
    }
    if (it.visual.rows() != kNumVisualTokens || it.visual.cols() != t.hidden_size) {
      return absl::InvalidArgumentError("visual embeddings must be [256, hidden]");
    }
    RETURN_IF_ERROR(ValidatePlan(PlanOf(it)));
    if (it.pruning != nullptr) {
      const InStepPruning& pr = *it.pruning;
      if (pr.plan == nullptr || !pr.on_decision) {
        return absl::InvalidArgumentError(
            "in-step pruning needs a plan and an on_decision callback");
      }
      for (int l : pr.decision_layers) {
        if (l < 0 || l >= t.num_hidden_layers) {
          return absl::InvalidArgumentError(absl::StrCat(
              "pruning decision at layer ", l, " outside the model's ", t.num_hidden_layers));
        }
      }
      if (!pr.on_inputs) RETURN_IF_ERROR(ValidateDecisionRows(it, pr.decision_rows));
    }
    if (it.capture != nullptr) {
      for (int l : it.capture->layers) {
        if (l < 0 || l >= t.num_hidden_layers) {
          return absl::InvalidArgumentError(absl::StrCat("attention capture of layer ", l,
                                                         " outside the model's ", t.num_hidden_layers));
        }
      }
    }
    return absl::OkStatus();
  }

  static absl::Status ValidateDecisionRows(const PrefillItem& it, std::span<const int> rows) {
    const int nt = static_cast<int>(it.text_ids.size()) - 1;
    if (rows.empty()) return absl::InvalidArgumentError("in-step pruning without decision rows");
    for (int r : rows) {
      if (r < 0 || r >= nt) {
        return absl::InvalidArgumentError(
            absl::StrCat("pruning decision row ", r, " outside the ", nt, " text rows"));
      }
    }
    return absl::OkStatus();
  }

  absl::Status Prefill(std::span<PrefillItem> items) {
    const auto& t = cfg.text;
    const int64_t d = t.hidden_size, kvd = static_cast<int64_t>(t.num_key_value_heads) * t.head_dim();
    const int L = t.num_hidden_layers;
    for (const auto& it : items) RETURN_IF_ERROR(ValidateItem(it));

    // Assemble [BOS | 256 visual | text | draft] of every item and the row table.
    std::vector<Row> rows;
    std::vector<int> prompt_len(items.size()), total_len(items.size());
    for (size_t i = 0; i < items.size(); ++i) {
      const int n = PromptLength(static_cast<int>(items[i].text_ids.size()));
      prompt_len[i] = n;
      total_len[i] = n + static_cast<int>(items[i].draft.size());
      const ReusePlan* plan = PlanOf(items[i]);
      const bool has_plan = plan != nullptr && !plan->empty();
      for (int p = 0; p < total_len[i]; ++p) {
        Row r{static_cast<int>(i), p, kNeverStops, false};
        if (has_plan && p >= 1 && p <= kNumVisualTokens) {
          r.stop = plan->stop_layer[p - 1];
          r.drop = plan->drop[p - 1] != 0;
        }
        rows.push_back(r);
      }
    }
    ASSIGN_OR_RETURN(Tensor x, Alloc(static_cast<int64_t>(rows.size()), d));
    {
      int64_t off = 0;
      for (size_t i = 0; i < items.size(); ++i) {
        const auto& ids = items[i].text_ids;
        std::vector<int32_t> bos = {ids[0]};
        std::vector<int32_t> text(ids.begin() + 1, ids.end());
        be->EmbedRows(embed, bos, x.RowSlice(off, off + 1));
        be->Copy(items[i].visual, x.RowSlice(off + 1, off + 1 + kNumVisualTokens));
        if (!text.empty()) {
          be->EmbedRows(embed, text, x.RowSlice(off + 1 + kNumVisualTokens, off + prompt_len[i]));
        }
        if (!items[i].draft.empty()) {
          std::vector<int32_t> draft(items[i].draft.begin(), items[i].draft.end());
          be->EmbedRows(embed, draft, x.RowSlice(off + prompt_len[i], off + total_len[i]));
        }
        off += total_len[i];
      }
    }
    Dump("llm.inputs_embeds", x);
    {
      int64_t off = 0;
      for (size_t i = 0; i < items.size(); ++i) {
        InStepPruning* pr = items[i].pruning;
        if (pr != nullptr && pr->on_inputs) {
          const int nt = static_cast<int>(items[i].text_ids.size()) - 1;
          std::vector<float> vis(static_cast<size_t>(kNumVisualTokens) * d),
              text(static_cast<size_t>(nt) * d);
          RETURN_IF_ERROR(be->Download(x.RowSlice(off + 1, off + 1 + kNumVisualTokens), vis));
          RETURN_IF_ERROR(
              be->Download(x.RowSlice(off + 1 + kNumVisualTokens, off + prompt_len[i]), text));
          ASSIGN_OR_RETURN(pr->decision_rows, pr->on_inputs(vis, text, nt, static_cast<int>(d)));
          RETURN_IF_ERROR(ValidateDecisionRows(items[i], pr->decision_rows));
        }
        off += total_len[i];
      }
    }

    std::vector<StatsAccumulators> acc(items.size());
    for (size_t i = 0; i < items.size(); ++i) {
      PrefillItem& it = items[i];
      it.tokens_per_layer.assign(L, 0);
      it.stats = AttentionStats{};
      if (it.capture != nullptr) {
        const int nt = static_cast<int>(it.text_ids.size()) - 1;
        it.stats.num_text = nt;
        it.stats.layers = it.capture->layers;
        if (it.capture->text_to_vision_mean) {
          ASSIGN_OR_RETURN(acc[i].mean, Alloc(nt, kNumVisualTokens));
        }
        for (size_t j = 0; j < it.capture->layers.size(); ++j) {
          ASSIGN_OR_RETURN(Tensor a, Alloc(nt, kNumVisualTokens));
          acc[i].layers.push_back(a);
        }
        if (it.capture->layer_entropy) {
          ASSIGN_OR_RETURN(acc[i].entropy, Alloc(L, nt));
        }
      }
    }
    std::vector<std::vector<double>> attn_pairs(items.size(), std::vector<double>(L, 0.0));

    AttentionShape as{t.num_attention_heads, t.num_key_value_heads, t.head_dim(),
                      1.0f / std::sqrt(static_cast<float>(t.head_dim())), true};
    for (int l = 0; l < L; ++l) {
      // Drop rows that stop at this layer (gather the survivors).
      std::vector<int32_t> keep;
      for (size_t r = 0; r < rows.size(); ++r) {
        if (rows[r].stop > l) keep.push_back(static_cast<int32_t>(r));
      }
      if (keep.size() != rows.size()) {
        ASSIGN_OR_RETURN(Tensor nx, Alloc(static_cast<int64_t>(keep.size()), d));
        be->GatherRows(x, keep, nx);
        std::vector<Row> nrows;
        for (int32_t r : keep) nrows.push_back(rows[r]);
        rows = std::move(nrows);
        x = nx;
      }
      const int64_t M = static_cast<int64_t>(rows.size());
      std::vector<int32_t> pos(M);
      for (int64_t r = 0; r < M; ++r) pos[r] = rows[r].pos;
      for (const Row& r : rows) items[r.item].tokens_per_layer[l]++;

      const LlamaLayer& ly = layers[l];
      ASSIGN_OR_RETURN(Tensor h, Alloc(M, d));
      ASSIGN_OR_RETURN(Tensor qkv, Alloc(M, d + 2 * kvd));
      ASSIGN_OR_RETURN(Tensor attn, Alloc(M, d));
      be->RmsNorm(x, ly.in_norm, t.rms_norm_eps, h);
      be->MatMul(h, ly.wqkv, Tensor(), qkv);
      const Tensor q = qkv.ColSlice(0, d), k = qkv.ColSlice(d, d + kvd),
                   v = qkv.ColSlice(d + kvd, d + 2 * kvd);
      be->Rope(qkv.ColSlice(0, d + kvd), pos, t.head_dim(), t.rope_theta);  // Q and K heads

      // Per item: write fresh K/V at their positions, then attend over the whole prompt range.
      int64_t begin = 0;
      while (begin < M) {
        const int i = rows[begin].item;
        int64_t end = begin;
        while (end < M && rows[end].item == i) ++end;
        PrefillItem& it = items[i];
        const int n = total_len[i];
        std::span<const int32_t> ipos(pos.data() + begin, end - begin);
        Tensor kc = it.kv->k(l).RowSlice(0, n), vc = it.kv->v(l).RowSlice(0, n);
        be->ScatterRows(k.RowSlice(begin, end), ipos, kc);
        be->ScatterRows(v.RowSlice(begin, end), ipos, vc);
        const std::vector<uint8_t> visible = VisibleKeys(PlanOf(it), l, n);
        be->Attention(q.RowSlice(begin, end), ipos, kc, vc, visible, as, attn.RowSlice(begin, end));
        for (int64_t r = begin; r < end; ++r) {
          double vis = 0;
          for (int j = 0; j <= pos[r]; ++j) vis += visible.empty() || visible[j];
          attn_pairs[i][l] += vis;
        }
        if (it.capture != nullptr) {  // over the prompt only: draft rows are no statistics
          const int np = prompt_len[i];
          const std::vector<uint8_t> vis_prompt =
              visible.empty() ? visible : std::vector<uint8_t>(visible.begin(), visible.begin() + np);
          RETURN_IF_ERROR(CaptureStats(it, l, q.RowSlice(begin, end), ipos, kc.RowSlice(0, np),
                                       vis_prompt, as, np, acc[i]));
        }
        if (it.pruning != nullptr &&
            std::count(it.pruning->decision_layers.begin(), it.pruning->decision_layers.end(), l)) {
          const int np = prompt_len[i];  // the decision rows attend over the prompt only
          const std::vector<uint8_t> vis_prompt =
              visible.empty() ? visible
                              : std::vector<uint8_t>(visible.begin(), visible.begin() + np);
          RETURN_IF_ERROR(
              Decide(it, l, q.RowSlice(begin, end), ipos, kc.RowSlice(0, np), vis_prompt, as, np));
          // Re-read the plan: rows it now stops from l + 1 leave at the next layer's gather.
          const ReusePlan* plan = it.pruning->plan;
          if (!plan->empty()) {
            for (int64_t r = begin; r < end; ++r) {
              const int p = rows[r].pos;
              if (p >= 1 && p <= kNumVisualTokens) {
                rows[r].stop = plan->stop_layer[p - 1];
                rows[r].drop = plan->drop[p - 1] != 0;
              }
            }
          }
        }
        begin = end;
      }
      Dump(absl::StrCat("llm.l", l, ".attn_out"), attn);
      be->MatMulAdd(attn, ly.wo, x);
      be->RmsNorm(x, ly.post_norm, t.rms_norm_eps, h);
      const int64_t m = t.intermediate_size;
      ASSIGN_OR_RETURN(Tensor gu, Alloc(M, 2 * m));
      ASSIGN_OR_RETURN(Tensor g, Alloc(M, m));
      be->MatMul(h, ly.gate_up, Tensor(), gu);
      be->SiluMul(gu.ColSlice(0, m), gu.ColSlice(m, 2 * m), g);
      be->MatMulAdd(g, ly.down, x);
      Dump(absl::StrCat("llm.l", l, ".out"), x);
    }
    for (size_t i = 0; i < items.size(); ++i) {
      if (items[i].capture != nullptr) RETURN_IF_ERROR(FinishStats(acc[i], L, items[i].stats));
    }

    // Logits of every item's last prompt row and of its draft rows (text and draft rows are
    // computed in every layer, so they are all still in `rows`, in position order).
    std::vector<int32_t> out_rows;
    std::vector<size_t> first_out(items.size());
    for (size_t i = 0; i < items.size(); ++i) {
      first_out[i] = out_rows.size();
      for (size_t r = 0; r < rows.size(); ++r) {
        if (rows[r].item == static_cast<int>(i) && rows[r].pos >= prompt_len[i] - 1) {
          out_rows.push_back(static_cast<int32_t>(r));
        }
      }
      VLA_CHECK(out_rows.size() - first_out[i] == items[i].draft.size() + 1);
    }
    ASSIGN_OR_RETURN(Tensor logits, Logits(x, out_rows));
    ASSIGN_OR_RETURN(std::vector<int32_t> next, be->ArgmaxRows(logits, /*round_bf16=*/false));
    std::vector<float> host(logits.numel());
    RETURN_IF_ERROR(be->Download(logits, host));
    for (size_t i = 0; i < items.size(); ++i) {
      const size_t f = first_out[i];
      items[i].next_token = next[f];
      items[i].draft_next_tokens.assign(next.begin() + f + 1,
                                        next.begin() + f + 1 + items[i].draft.size());
      items[i].last_logits.assign(host.begin() + f * t.vocab_size, host.begin() + (f + 1) * t.vocab_size);
      items[i].flops = PrefillFlops(t, items[i].tokens_per_layer, attn_pairs[i]);
    }
    return absl::OkStatus();
  }

  // The head-mean attention distribution [rows, n] of query rows `rows` of q (at positions
  // `pos`) over keys [0, n) of kc, masked as the layer's attention is.
  absl::StatusOr<Tensor> HeadMeanAttention(const Tensor& q, const std::vector<int32_t>& rows,
                                           const std::vector<int32_t>& pos, const Tensor& kc,
                                           const std::vector<uint8_t>& visible,
                                           const AttentionShape& as, int n) {
    const int64_t nr = static_cast<int64_t>(rows.size());
    ASSIGN_OR_RETURN(Tensor qr, Alloc(nr, q.cols()));
    be->GatherRows(q, rows, qr);
    ASSIGN_OR_RETURN(Tensor probs, Alloc(nr * as.num_heads, n));
    be->AttentionProbs(qr, pos, kc, visible, as, probs);
    ASSIGN_OR_RETURN(Tensor mean, Alloc(nr, n));
    be->HeadMean(probs, as.num_heads, mean);
    return mean;
  }

  // Device-side sums of one item's attention statistics over the layers of a prefill; read
  // back once, after the last layer (FinishStats), so capturing costs no per-layer sync.
  struct StatsAccumulators {
    Tensor mean;                 // [|W|, 256]: Σ over layers of the head-mean text→vision rows
    std::vector<Tensor> layers;  // per requested layer: head-mean text→vision [|W|, 256]
    Tensor entropy;              // [L, |W|]: entropy of each text row's head-mean distribution
  };

  // Text query rows of one item at layer l: head-mean probabilities over the prompt keys,
  // folded into the accumulators.
  absl::Status CaptureStats(PrefillItem& it, int l, const Tensor& q, std::span<const int32_t> ipos,
                            const Tensor& kc, const std::vector<uint8_t>& visible,
                            const AttentionShape& as, int n, StatsAccumulators& acc) {
    const AttentionCapture& cap = *it.capture;
    const auto slot = std::find(cap.layers.begin(), cap.layers.end(), l);
    const bool want_layer = slot != cap.layers.end();
    if (!cap.text_to_vision_mean && !want_layer && !cap.layer_entropy) return absl::OkStatus();
    const int text_start = 1 + kNumVisualTokens;
    std::vector<int32_t> trow_idx, tpos;
    for (size_t r = 0; r < ipos.size(); ++r) {
      if (ipos[r] >= text_start && ipos[r] < n) {  // text rows, not draft rows
        trow_idx.push_back(static_cast<int32_t>(r));
        tpos.push_back(ipos[r]);
      }
    }
    const int nt = static_cast<int>(trow_idx.size());
    // Every text row is computed in every layer (plans touch visual tokens only).
    VLA_CHECK(nt == it.stats.num_text);
    if (nt == 0) return absl::OkStatus();
    ASSIGN_OR_RETURN(Tensor mean, HeadMeanAttention(q, trow_idx, tpos, kc, visible, as, n));
    const Tensor to_vision = mean.ColSlice(1, 1 + kNumVisualTokens);
    if (cap.text_to_vision_mean) be->Add(acc.mean, to_vision);
    if (want_layer) be->Copy(to_vision, acc.layers[slot - cap.layers.begin()]);
    if (cap.layer_entropy) be->RowEntropy(mean, acc.entropy.RowSlice(l, l + 1));
    return absl::OkStatus();
  }

  // In-step pruning after layer l: the head-mean attention of the item's decision rows over the
  // visual keys, handed to on_decision, whose plan update is checked to touch layers > l only.
  absl::Status Decide(PrefillItem& it, int l, const Tensor& q, std::span<const int32_t> ipos,
                      const Tensor& kc, const std::vector<uint8_t>& visible,
                      const AttentionShape& as, int n) {
    InStepPruning& pr = *it.pruning;
    const int text_start = 1 + kNumVisualTokens;
    std::vector<int32_t> row_idx, rpos;
    for (int w : pr.decision_rows) {
      const auto found = std::find(ipos.begin(), ipos.end(), text_start + w);
      VLA_CHECK(found != ipos.end());  // text rows are computed in every layer
      row_idx.push_back(static_cast<int32_t>(found - ipos.begin()));
      rpos.push_back(text_start + w);
    }
    const int nr = static_cast<int>(row_idx.size());
    ASSIGN_OR_RETURN(Tensor mean, HeadMeanAttention(q, row_idx, rpos, kc, visible, as, n));
    ASSIGN_OR_RETURN(Tensor to_vision, Alloc(nr, kNumVisualTokens));
    be->Copy(mean.ColSlice(1, 1 + kNumVisualTokens), to_vision);
    std::vector<float> host(static_cast<size_t>(nr) * kNumVisualTokens);
    RETURN_IF_ERROR(be->Download(to_vision, host));
    ReusePlan& plan = *pr.plan;
    const ReusePlan before = plan;
    RETURN_IF_ERROR(pr.on_decision(l, host, plan));
    RETURN_IF_ERROR(ValidatePlan(&plan));
    for (int j = 0; j < kNumVisualTokens && !plan.empty(); ++j) {
      const int old_stop = before.empty() ? kNeverStops : before.stop_layer[j];
      const bool old_drop = !before.empty() && before.drop[j];
      const bool changed = plan.stop_layer[j] != old_stop || (plan.drop[j] != 0) != old_drop;
      if (changed && (plan.stop_layer[j] <= l || old_stop <= l)) {
        return absl::InvalidArgumentError(absl::StrCat(
            "in-step pruning at layer ", l, " changed visual token ", j, " at a layer <= ", l));
      }
    }
    if (plan.empty() && !before.empty()) {
      return absl::InvalidArgumentError("in-step pruning emptied the plan");
    }
    return absl::OkStatus();
  }

  absl::Status FinishStats(const StatsAccumulators& acc, int num_layers, AttentionStats& stats) {
    const int nt = stats.num_text;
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
      std::vector<float> e(acc.entropy.numel());
      RETURN_IF_ERROR(be->Download(acc.entropy, e));
      stats.layer_entropy.assign(num_layers, 0.f);
      for (int l = 0; l < num_layers; ++l) {
        double sum = 0;
        for (int w = 0; w < nt; ++w) sum += e[static_cast<size_t>(l) * nt + w];
        stats.layer_entropy[l] = nt > 0 ? static_cast<float>(sum / nt) : 0.f;
      }
    }
    return absl::OkStatus();
  }

  // Logits of rows `rows` of x (every row, in order: no gather). The final norm is fused into
  // the lm_head product unless a dump wants to see it.
  absl::StatusOr<Tensor> Logits(const Tensor& x, std::span<const int32_t> rows) {
    const auto& t = cfg.text;
    bool identity = static_cast<int64_t>(rows.size()) == x.rows();
    for (size_t r = 0; r < rows.size() && identity; ++r)
      identity = rows[r] == static_cast<int32_t>(r);
    Tensor sel = x;
    if (!identity) {
      ASSIGN_OR_RETURN(sel, Alloc(static_cast<int64_t>(rows.size()), t.hidden_size));
      be->GatherRows(x, rows, sel);
    }
    ASSIGN_OR_RETURN(Tensor logits, Alloc(sel.rows(), t.vocab_size));
    if (!dump) {
      be->RmsNormMatMul(sel, final_norm, t.rms_norm_eps, lm_head, logits);
      return logits;
    }
    ASSIGN_OR_RETURN(Tensor normed, Alloc(sel.rows(), t.hidden_size));
    be->RmsNorm(sel, final_norm, t.rms_norm_eps, normed);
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
    const auto& t = cfg.text;
    DecodeInputs in;
    for (size_t i = 0; i < items.size(); ++i) {
      const auto& it = items[i];
      const int n = it.num_inputs();
      if (it.kv == nullptr || it.position < 0 || it.position + n > it.kv->capacity()) {
        return absl::InvalidArgumentError("decode position outside the KV cache");
      }
      for (int j = 0; j < n; ++j) {
        const int token = it.input(j);
        if (token < 0 || token >= t.vocab_size) {
          return absl::InvalidArgumentError(absl::StrCat("token id ", token, " outside the vocabulary"));
        }
        in.ids.push_back(token);
        in.pos.push_back(it.position + j);
        in.row_item.push_back(static_cast<int32_t>(i));
      }
    }
    // Per layer and item: the key mask over the item's last row's range (empty: all visible);
    // row r sees its prefix [0, pos[r]].
    in.visible.resize(t.num_hidden_layers);
    uint64_t key = 1469598103934665603ull;  // FNV-1a over the pass's structure
    auto mix = [&key](uint64_t v) { key = (key ^ v) * 1099511628211ull; };
    mix(in.ids.size());
    for (const auto& it : items) mix(static_cast<uint64_t>(it.num_inputs()));
    for (int l = 0; l < t.num_hidden_layers; ++l) {
      in.visible[l].resize(items.size());
      for (size_t i = 0; i < items.size(); ++i) {
        in.visible[l][i] = VisibleKeys(items[i].plan, l, items[i].position + items[i].num_inputs());
      }
      // Per row: whether it has a mask and its length's 64-byte bucket (the staging layout).
      for (size_t r = 0; r < in.pos.size(); ++r) {
        mix(in.visible[l][in.row_item[r]].empty() ? 0 : 1 + (in.pos[r] + 1 + 63) / 64);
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
    const auto& t = cfg.text;
    const int64_t d = t.hidden_size, kvd = static_cast<int64_t>(t.num_key_value_heads) * t.head_dim();
    const int64_t R = static_cast<int64_t>(in.ids.size());
    ASSIGN_OR_RETURN(Tensor x, Alloc(R, d));
    be->EmbedRows(embed, in.ids, x);
    const int64_t m = t.intermediate_size;
    ASSIGN_OR_RETURN(Tensor qkv, Alloc(R, d + 2 * kvd));
    ASSIGN_OR_RETURN(Tensor attn, Alloc(R, d));
    ASSIGN_OR_RETURN(Tensor mlp, Alloc(R, m));
    const Tensor q = qkv.ColSlice(0, d), k = qkv.ColSlice(d, d + kvd),
                 v = qkv.ColSlice(d + kvd, d + 2 * kvd);
    // DecodeAttention rotates Q and K (RoPE) itself.
    AttentionShape as{t.num_attention_heads,
                      t.num_key_value_heads,
                      t.head_dim(),
                      1.0f / std::sqrt(static_cast<float>(t.head_dim())),
                      true,
                      t.rope_theta};
    std::vector<DecodeSession> sessions(R);
    for (int l = 0; l < t.num_hidden_layers; ++l) {
      const LlamaLayer& ly = layers[l];
      be->RmsNormMatMul(x, ly.in_norm, t.rms_norm_eps, ly.wqkv, qkv);
      for (int64_t r = 0; r < R; ++r) {
        const DecodeItem& it = items[in.row_item[r]];
        const std::vector<uint8_t>& vis = in.visible[l][in.row_item[r]];
        sessions[r] = DecodeSession{
            it.kv->k(l), it.kv->v(l), in.pos[r],
            vis.empty() ? std::span<const uint8_t>() : std::span<const uint8_t>(vis.data(), in.pos[r] + 1)};
      }
      be->DecodeAttention(q, k, v, sessions, as, attn);
      be->MatMulAdd(attn, ly.wo, x);
      be->RmsNormGateUp(x, ly.post_norm, t.rms_norm_eps, ly.gate_up, mlp);
      be->MatMulAdd(mlp, ly.down, x);
    }
    std::vector<int32_t> all(R);
    for (int64_t r = 0; r < R; ++r) all[r] = static_cast<int32_t>(r);
    return Logits(x, all);
  }

  // Reads the pass's results back: every row's argmax, and the logits items asked for.
  absl::Status FinishDecode(std::span<DecodeItem> items, const Tensor& logits) {
    const auto& t = cfg.text;
    ASSIGN_OR_RETURN(std::vector<int32_t> next, be->ArgmaxRows(logits, false));
    bool any_logits = false;
    for (const auto& it : items) any_logits |= it.want_logits;
    std::vector<float> host;
    if (any_logits) {
      host.resize(logits.numel());
      RETURN_IF_ERROR(be->Download(logits, host));
    }
    int64_t r = 0;
    for (auto& it : items) {
      const int n = it.num_inputs();
      it.next_tokens.assign(next.begin() + r, next.begin() + r + n);
      it.next_token = it.next_tokens.back();
      const int64_t last = r + n - 1;
      if (it.want_logits) {
        it.logits.assign(host.begin() + last * t.vocab_size, host.begin() + (last + 1) * t.vocab_size);
      }
      r += n;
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
  WeightLoader wl(ckpt, backend, cfg, seed);
  ASSIGN_OR_RETURN(impl->dino, LoadTower(wl, "vision_backbone.featurizer.", cfg.dino, "dino"));
  ASSIGN_OR_RETURN(impl->siglip, LoadTower(wl, "vision_backbone.fused_featurizer.", cfg.siglip, "siglip"));
  const auto& t = cfg.text;
  const int64_t d = t.hidden_size, kvd = static_cast<int64_t>(t.num_key_value_heads) * t.head_dim();
  ASSIGN_OR_RETURN(impl->fc1, wl.GetLinear("projector.fc1", cfg.projector_hidden(), cfg.fused_dim(), true));
  ASSIGN_OR_RETURN(impl->fc2, wl.GetLinear("projector.fc2", d, cfg.projector_hidden(), true));
  ASSIGN_OR_RETURN(impl->fc3, wl.GetLinear("projector.fc3", d, d, true));
  ASSIGN_OR_RETURN(impl->embed, wl.Get("language_model.model.embed_tokens.weight", t.vocab_size, d));
  for (int l = 0; l < t.num_hidden_layers; ++l) {
    const std::string p = absl::StrCat("language_model.model.layers.", l, ".");
    LlamaLayer ly;
    ASSIGN_OR_RETURN(ly.in_norm, wl.Get(p + "input_layernorm.weight", 1, d));
    ASSIGN_OR_RETURN(ly.post_norm, wl.Get(p + "post_attention_layernorm.weight", 1, d));
    ASSIGN_OR_RETURN(ly.wqkv, wl.GetStacked({{p + "self_attn.q_proj.weight", d},
                                             {p + "self_attn.k_proj.weight", kvd},
                                             {p + "self_attn.v_proj.weight", kvd}},
                                            d));
    ASSIGN_OR_RETURN(ly.wo, wl.Get(p + "self_attn.o_proj.weight", d, d));
    ASSIGN_OR_RETURN(ly.gate_up, wl.GetStacked({{p + "mlp.gate_proj.weight", t.intermediate_size},
                                                {p + "mlp.up_proj.weight", t.intermediate_size}},
                                               d));
    ASSIGN_OR_RETURN(ly.down, wl.Get(p + "mlp.down_proj.weight", d, t.intermediate_size));
    impl->layers.push_back(std::move(ly));
  }
  ASSIGN_OR_RETURN(impl->final_norm, wl.Get("language_model.model.norm.weight", 1, d));
  ASSIGN_OR_RETURN(impl->lm_head, wl.Get("language_model.lm_head.weight", t.vocab_size, d));
  return std::unique_ptr<OpenVlaModel>(new OpenVlaModel(std::move(impl)));
}

absl::StatusOr<Tensor> OpenVlaModel::EncodeImages(std::span<const std::vector<float>* const> px) {
  return impl_->EncodeImages(px);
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
  const size_t B = items.size();
  if (options.size() != B || drafts->size() != B || tokens->size() != B) {
    return absl::InvalidArgumentError("VerifyDecode: one option, draft and token list per item");
  }
  passes->assign(B, 0);
  accepted->assign(B, 0);
  std::vector<int> prompt_end(B);
  for (size_t i = 0; i < B; ++i) {
    if ((*tokens)[i].empty()) return absl::InvalidArgumentError("VerifyDecode: no known token");
    prompt_end[i] = items[i].position;
    auto& d = (*drafts)[i];
    if (static_cast<int>(d.size()) != num_tokens) d.assign(num_tokens, (*tokens)[i].back());
  }
  while (true) {
    std::vector<size_t> active;
    for (size_t i = 0; i < B; ++i) {
      if (static_cast<int>((*tokens)[i].size()) < num_tokens) active.push_back(i);
    }
    if (active.empty()) return absl::OkStatus();
    std::vector<DecodeItem> pass(active.size());
    for (size_t a = 0; a < active.size(); ++a) {
      const size_t i = active[a];
      const auto& known = (*tokens)[i];
      const int c = static_cast<int>(known.size());
      DecodeItem& it = pass[a];
      it.kv = items[i].kv;
      it.plan = items[i].plan;
      it.position = prompt_end[i] + c - 1;
      it.tokens = {known.back()};
      if (options[i].speculate) {
        for (int j = c; j + 1 < num_tokens; ++j) it.tokens.push_back((*drafts)[i][j]);
      }
    }
    RETURN_IF_ERROR(impl_->Decode(pass));
    for (size_t a = 0; a < active.size(); ++a) {
      const size_t i = active[a];
      auto& known = (*tokens)[i];
      const int c = static_cast<int>(known.size());
      (*accepted)[i] += AcceptDraft(pass[a].tokens, pass[a].next_tokens, num_tokens,
                                    options[i].relaxed_bins, &known);
      (*passes)[i]++;
      // Jacobi: predictions past the accepted prefix are the next pass's guesses.
      for (size_t k = 0; k < pass[a].next_tokens.size(); ++k) {
        const int idx = c + static_cast<int>(k);
        if (idx >= static_cast<int>(known.size()) && idx < num_tokens) {
          (*drafts)[i][idx] = pass[a].next_tokens[k];
        }
      }
      items[i].next_token = known.back();
    }
  }
}

}  // namespace vla::openvla
