#include "engine/checkpoint/tensor_table.h"

#include "absl/strings/str_cat.h"

namespace vla::checkpoint {
namespace {

void AddBlock(const std::string& p, const VisionTowerConfig& c, std::vector<TensorSpec>* out) {
  const int64_t d = c.embed_dim, h = c.mlp_hidden;
  out->push_back({p + "norm1.weight", {d}});
  out->push_back({p + "norm1.bias", {d}});
  out->push_back({p + "attn.qkv.weight", {3 * d, d}});
  out->push_back({p + "attn.qkv.bias", {3 * d}});
  out->push_back({p + "attn.proj.weight", {d, d}});
  out->push_back({p + "attn.proj.bias", {d}});
  if (c.layer_scale) out->push_back({p + "ls1.scale_factor", {d}});
  out->push_back({p + "norm2.weight", {d}});
  out->push_back({p + "norm2.bias", {d}});
  out->push_back({p + "mlp.fc1.weight", {h, d}});
  out->push_back({p + "mlp.fc1.bias", {h}});
  out->push_back({p + "mlp.fc2.weight", {d, h}});
  out->push_back({p + "mlp.fc2.bias", {d}});
  if (c.layer_scale) out->push_back({p + "ls2.scale_factor", {d}});
}

void AddTower(const std::string& prefix, const VisionTowerConfig& c, std::vector<TensorSpec>* out) {
  const int64_t d = c.embed_dim;
  if (c.class_token) out->push_back({prefix + "cls_token", {1, 1, d}});
  if (c.num_registers > 0) out->push_back({prefix + "reg_token", {1, c.num_registers, d}});
  out->push_back({prefix + "pos_embed", {1, c.num_patches(), d}});
  out->push_back({prefix + "patch_embed.proj.weight", {d, 3, c.patch_size, c.patch_size}});
  out->push_back({prefix + "patch_embed.proj.bias", {d}});
  for (int i = 0; i <= c.taken_block; ++i) AddBlock(absl::StrCat(prefix, "blocks.", i, "."), c, out);
}

}  // namespace

std::vector<TensorSpec> RequiredTensors(const OpenVlaConfig& config) {
  std::vector<TensorSpec> out;
  AddTower("vision_backbone.featurizer.", config.dino, &out);
  AddTower("vision_backbone.fused_featurizer.", config.siglip, &out);
  const int64_t f = config.fused_dim(), ph = config.projector_hidden();
  const int64_t d = config.text.hidden_size, m = config.text.intermediate_size;
  const int64_t v = config.text.vocab_size;
  const int64_t kv = static_cast<int64_t>(config.text.num_key_value_heads) * config.text.head_dim();
  out.push_back({"projector.fc1.weight", {ph, f}});
  out.push_back({"projector.fc1.bias", {ph}});
  out.push_back({"projector.fc2.weight", {d, ph}});
  out.push_back({"projector.fc2.bias", {d}});
  out.push_back({"projector.fc3.weight", {d, d}});
  out.push_back({"projector.fc3.bias", {d}});
  out.push_back({"language_model.model.embed_tokens.weight", {v, d}});
  for (int l = 0; l < config.text.num_hidden_layers; ++l) {
    const std::string p = absl::StrCat("language_model.model.layers.", l, ".");
    out.push_back({p + "input_layernorm.weight", {d}});
    out.push_back({p + "self_attn.q_proj.weight", {d, d}});
    out.push_back({p + "self_attn.k_proj.weight", {kv, d}});
    out.push_back({p + "self_attn.v_proj.weight", {kv, d}});
    out.push_back({p + "self_attn.o_proj.weight", {d, d}});
    out.push_back({p + "post_attention_layernorm.weight", {d}});
    out.push_back({p + "mlp.gate_proj.weight", {m, d}});
    out.push_back({p + "mlp.up_proj.weight", {m, d}});
    out.push_back({p + "mlp.down_proj.weight", {d, m}});
  }
  out.push_back({"language_model.model.norm.weight", {d}});
  out.push_back({"language_model.lm_head.weight", {v, d}});
  return out;
}

std::vector<TensorSpec> UnusedTensors(const OpenVlaConfig& config) {
  std::vector<TensorSpec> out;
  const struct {
    const char* prefix;
    const VisionTowerConfig* c;
    bool attn_pool;
  } towers[] = {{"vision_backbone.featurizer.", &config.dino, false},
                {"vision_backbone.fused_featurizer.", &config.siglip, true}};
  for (const auto& t : towers) {
    const std::string prefix = t.prefix;
    for (int i = t.c->taken_block + 1; i < t.c->depth; ++i) {
      AddBlock(absl::StrCat(prefix, "blocks.", i, "."), *t.c, &out);
    }
    const int64_t d = t.c->embed_dim, h = t.c->mlp_hidden;
    out.push_back({prefix + "norm.weight", {d}});
    out.push_back({prefix + "norm.bias", {d}});
    if (t.attn_pool) {
      // timm AttentionPoolLatent (global_pool='map'), mlp_ratio as the blocks.
      const std::string p = prefix + "attn_pool.";
      out.push_back({p + "latent", {1, 1, d}});
      out.push_back({p + "q.weight", {d, d}});
      out.push_back({p + "q.bias", {d}});
      out.push_back({p + "kv.weight", {2 * d, d}});
      out.push_back({p + "kv.bias", {2 * d}});
      out.push_back({p + "proj.weight", {d, d}});
      out.push_back({p + "proj.bias", {d}});
      out.push_back({p + "norm.weight", {d}});
      out.push_back({p + "norm.bias", {d}});
      out.push_back({p + "mlp.fc1.weight", {h, d}});
      out.push_back({p + "mlp.fc1.bias", {h}});
      out.push_back({p + "mlp.fc2.weight", {d, h}});
      out.push_back({p + "mlp.fc2.bias", {d}});
    }
  }
  return out;
}

}  // namespace vla::checkpoint
