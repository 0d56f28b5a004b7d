#include "tools/lib/tiny_model.h"

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <nlohmann/json.hpp>
#include <regex>
#include <string_view>
#include <system_error>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "engine/checkpoint/safetensors_writer.h"
#include "engine/checkpoint/tensor_table.h"
#include "engine/core/status_macros.h"
#include "tools/lib/tiny_tokenizer.h"

namespace vla::tools {
namespace {

namespace fs = std::filesystem;
using checkpoint::TensorSpec;
using nlohmann::ordered_json;

// ---------------------------------------------------------------------------------------------
// Portable randomness: splitmix64 and an integer-only approximate normal.

class SplitMix64 {
 public:
  explicit SplitMix64(uint64_t seed) : state_(seed) {}
  uint64_t Next() {
    uint64_t z = (state_ += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
  }

  // Irwin-Hall: (sum of 12 uniforms) − 6, mean 0, variance 1, support [−6, 6]. The sum is taken
  // over 32-bit integers and converted once, so the value is exact and platform independent
  // (Box-Muller would need log/cos, which libms do not round identically).
  double Normal() {
    uint64_t sum = 0;
    for (int i = 0; i < 6; ++i) {
      const uint64_t r = Next();
      sum += (r & 0xffffffffull) + (r >> 32);
    }
    return (static_cast<double>(sum) - 6.0 * 4294967296.0) / 4294967296.0;
  }

 private:
  uint64_t state_;
};

uint64_t Fnv1a64(std::string_view s) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (unsigned char c : s) {
    h ^= c;
    h *= 0x100000001b3ull;
  }
  return h;
}

// ---------------------------------------------------------------------------------------------
// Initialisation (§11.4): nothing at its "identity" default, activations O(1).

struct Init {
  double mean;
  double std;
};

Init InitFor(const TensorSpec& t) {
  const std::string& n = t.name;
  const auto ends = [&n](std::string_view suffix) {
    return absl::EndsWith(n, absl::string_view(suffix.data(), suffix.size()));
  };
  if (ends("scale_factor")) return {1.0, 0.1};  // LayerScale: around 1, visibly not 1
  const bool is_norm = ends("norm.weight") || ends("norm1.weight") || ends("norm2.weight") ||
                       ends("layernorm.weight");
  if (is_norm) return {1.0, 0.1};
  if (ends("norm.bias") || ends("norm1.bias") || ends("norm2.bias")) return {0.0, 0.05};
  if (ends("cls_token") || ends("reg_token") || ends("latent")) return {0.0, 1.0};
  if (ends("pos_embed")) return {0.0, 0.5};
  if (ends("embed_tokens.weight")) return {0.0, 1.0};
  if (ends(".bias")) return {0.0, 0.02};
  // Linear / conv weights [out, in, ...]: std 1/sqrt(fan_in).
  int64_t fan_in = 1;
  for (size_t i = 1; i < t.shape.size(); ++i) fan_in *= t.shape[i];
  return {0.0, 1.0 / std::sqrt(static_cast<double>(fan_in))};
}

// The decoder layer of a q_proj / k_proj weight name ("language_model.model.layers.7.self_attn.
// q_proj.weight" -> 7), or -1 for every other tensor.
int QueryKeyLayer(const std::string& name) {
  static const std::regex kQk(
      R"(language_model\.model\.layers\.([0-9]+)\.self_attn\.[qk]_proj\.weight)");
  std::smatch m;
  if (!std::regex_match(name, m, kQk)) return -1;
  return std::stoi(m[1].str());
}

std::vector<float> RandomValues(const TensorSpec& t, uint64_t seed) {
  int64_t numel = 1;
  for (int64_t d : t.shape) numel *= d;
  // One independent stream per tensor, so a tensor's values depend only on (seed, name).
  SplitMix64 rng(SplitMix64(seed ^ Fnv1a64(t.name)).Next());
  const Init init = InitFor(t);
  // Query/key rows of head h in decoder layer l get std sqrt(tau(l, h)) / sqrt(fan_in), so that
  // the attention logits q.k / sqrt(head_dim) have std ~ tau (see the header). sqrt is
  // correctly rounded (IEEE 754), so the bytes stay platform independent.
  const int qk_layer = QueryKeyLayer(t.name);
  const int64_t cols = t.shape.size() == 2 ? t.shape[1] : numel;
  const int64_t head_dim = TinyOpenVlaConfig().text.head_dim();
  std::vector<float> v(static_cast<size_t>(numel));
  double sd = init.std;
  for (int64_t i = 0; i < numel; ++i) {
    if (qk_layer >= 0 && i % cols == 0) {
      const int head = static_cast<int>(i / cols / head_dim);
      sd = init.std * std::sqrt(TinyAttentionSharpness(seed, qk_layer, head));
    }
    v[static_cast<size_t>(i)] = static_cast<float>(init.mean + sd * rng.Normal());
  }
  return v;
}

// ---------------------------------------------------------------------------------------------
// Dataset statistics (synthetic, plausible; fixed, not seeded).

struct DatasetStats {
  const char* key;
  std::vector<double> q01, q99, mean, std, min, max;
  int64_t num_transitions, num_trajectories;
};

const std::vector<DatasetStats>& ConfigStats() {
  static const auto* stats = new std::vector<DatasetStats>{
      {"bridge_orig",
       {-0.0290, -0.0417, -0.0262, -0.0808, -0.0927, -0.2063, 0.0},
       {0.0286, 0.0408, 0.0402, 0.0816, 0.0781, 0.2031, 1.0},
       {0.0002, 0.0001, -0.0001, -0.0002, -0.0003, 0.0003, 0.5764},
       {0.0098, 0.0136, 0.0127, 0.0283, 0.0305, 0.0766, 0.4973},
       {-0.4007, -0.3986, -0.4213, -0.8112, -1.5412, -1.5758, 0.0},
       {0.4154, 0.4096, 0.4041, 0.7883, 1.5728, 1.5540, 1.0},
       100000,
       2000},
      {"fractal20220817_data",
       {-0.2240, -0.1481, -0.2312, -0.3519, -0.4194, -0.4366, 0.0},
       {0.1767, 0.1443, 0.2186, 0.4697, 0.2911, 0.3808, 1.0},
       {0.0069, 0.0064, -0.0124, 0.0437, -0.0053, 0.0009, 0.5359},
       {0.0695, 0.0597, 0.0736, 0.1563, 0.1318, 0.1464, 0.4972},
       {-2.0204, -5.4979, -2.0316, -2.1342, -2.1341, -2.2141, 0.0},
       {2.9984, 22.0918, 2.7503, 2.1342, 2.1337, 2.1405, 1.0},
       150000,
       3000},
  };
  return *stats;
}

const DatasetStats& ExtraStats() {  // dataset_statistics.json
  static const auto* stats =
      new DatasetStats{"libero_spatial_no_noops",
                       {-0.7454, -0.6664, -0.9375, -0.1011, -0.1520, -0.1734, 0.0},
                       {0.9375, 0.8750, 0.9375, 0.1842, 0.1596, 0.2218, 1.0},
                       {0.1531, 0.1370, -0.1554, -0.0052, -0.0112, -0.0202, 0.4290},
                       {0.4127, 0.3489, 0.5001, 0.0403, 0.0633, 0.0758, 0.4951},
                       {-0.9375, -0.9375, -0.9375, -0.1875, -0.3675, -0.3600, 0.0},
                       {0.9375, 0.9375, 0.9375, 0.1971, 0.3354, 0.3750, 1.0},
                       50000,
                       400};
  return *stats;
}

ordered_json StatsJson(const DatasetStats& s) {
  const std::vector<bool> mask = {true, true, true, true, true, true, false};
  const std::vector<double> zeros(7, 0.0);
  ordered_json action = {{"mean", s.mean}, {"std", s.std}, {"max", s.max}, {"min", s.min},
                         {"q01", s.q01},   {"q99", s.q99}, {"mask", mask}};
  ordered_json proprio = {{"mean", zeros}, {"std", zeros}, {"max", zeros},
                          {"min", zeros},  {"q01", zeros}, {"q99", zeros}};
  return {{"action", action},
          {"proprio", proprio},
          {"num_transitions", s.num_transitions},
          {"num_trajectories", s.num_trajectories}};
}

// ---------------------------------------------------------------------------------------------
// JSON files.

ordered_json VisionJson(const checkpoint::VisionTowerConfig& c) {
  return {{"embed_dim", c.embed_dim},     {"depth", c.depth},
          {"num_heads", c.num_heads},     {"mlp_hidden", c.mlp_hidden},
          {"class_token", c.class_token}, {"num_registers", c.num_registers},
          {"layer_scale", c.layer_scale}, {"taken_block", c.taken_block}};
}

// The top-level keys of openvla-7b's config.json (openvla-spec.md §7.3) for `c`, with `text` as
// the text_config and the statistics of ConfigStats() as norm_stats.
ordered_json TopLevelJson(const checkpoint::OpenVlaConfig& c, ordered_json text) {
  ordered_json norm_stats = ordered_json::object();
  for (const DatasetStats& s : ConfigStats()) norm_stats[s.key] = StatsJson(s);
  return {
      {"model_type", "openvla"},
      {"architectures", {"OpenVLAForActionPrediction"}},
      {"auto_map",
       {{"AutoConfig", "configuration_prismatic.OpenVLAConfig"},
        {"AutoModelForVision2Seq", "modeling_prismatic.OpenVLAForActionPrediction"}}},
      {"vision_backbone_id", "dinosiglip-vit-so-224px"},
      {"llm_backbone_id", "llama2-7b-pure"},
      {"hf_llm_id", "meta-llama/Llama-2-7b-hf"},
      {"arch_specifier", "no-align+fused-gelu-mlp"},
      {"use_fused_vision_backbone", true},
      {"timm_model_ids",
       {"vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"}},
      {"timm_override_act_layers", {nullptr, nullptr}},
      {"image_sizes", {c.dino.image_size, c.siglip.image_size}},
      {"image_resize_strategy", "resize-naive"},
      {"llm_max_length", 2048},
      {"pad_token_id", c.text.pad_token_id},
      {"pad_to_multiple_of", c.pad_to_multiple_of},
      {"n_action_bins", c.n_action_bins},
      {"output_projector_states", false},
      {"torch_dtype", "bfloat16"},
      {"text_config", std::move(text)},
      {"norm_stats", norm_stats},
  };
}

// The tiny model's config.json: every text_config key spelled out and the towers in
// vla_vision_configs (the loader cannot infer head counts from the weights), then `generator`.
ordered_json ConfigJson(const checkpoint::OpenVlaConfig& c, ordered_json generator) {
  const checkpoint::LlamaConfig& t = c.text;
  ordered_json text = {{"model_type", "llama"},
                       {"hidden_size", t.hidden_size},
                       {"intermediate_size", t.intermediate_size},
                       {"num_hidden_layers", t.num_hidden_layers},
                       {"num_attention_heads", t.num_attention_heads},
                       {"num_key_value_heads", t.num_key_value_heads},
                       {"rms_norm_eps", 1e-6},
                       {"rope_theta", 10000.0},
                       {"max_position_embeddings", t.max_position_embeddings},
                       {"vocab_size", t.vocab_size},
                       {"hidden_act", "silu"},
                       {"attention_bias", false},
                       {"tie_word_embeddings", false},
                       {"bos_token_id", t.bos_token_id},
                       {"eos_token_id", t.eos_token_id},
                       {"pad_token_id", t.pad_token_id},
                       {"torch_dtype", "bfloat16"}};
  ordered_json j = TopLevelJson(c, std::move(text));
  j["vla_vision_configs"] = {VisionJson(c.dino), VisionJson(c.siglip)};
  j["vla_generator"] = std::move(generator);
  return j;
}

// openvla-7b's config.json as released: the minimal text_config that transformers saved (the
// LlamaConfig defaults are Llama-2-7B's), the towers implied by timm_model_ids; then `generator`.
ordered_json OpenVla7bConfigJson(ordered_json generator) {
  const checkpoint::OpenVlaConfig c = OpenVla7bConfig();
  ordered_json text = {{"model_type", "llama"},
                       {"pad_token_id", c.text.pad_token_id},
                       {"torch_dtype", "bfloat16"},
                       {"vocab_size", c.text.vocab_size}};
  ordered_json j = TopLevelJson(c, std::move(text));
  j["vla_generator"] = std::move(generator);
  return j;
}

absl::Status WriteJson(const fs::path& path, const ordered_json& j) {
  return checkpoint::WriteFileAtomically(path.string(), j.dump(2) + "\n");
}

absl::Status WriteTokenizerSideFiles(const fs::path& dir, const checkpoint::LlamaConfig& t) {
  const std::string pad = "<PAD>";
  const auto token = [](const std::string& content) {
    return ordered_json{{"content", content}, {"lstrip", false},      {"normalized", false},
                        {"rstrip", false},    {"single_word", false}, {"special", true}};
  };
  ordered_json decoder = {{"0", token("<unk>")}, {"1", token("<s>")}, {"2", token("</s>")}};
  decoder[std::to_string(t.pad_token_id)] = token(pad);
  RETURN_IF_ERROR(
      WriteJson(dir / "tokenizer_config.json", {{"add_bos_token", true},
                                                {"add_eos_token", false},
                                                {"added_tokens_decoder", decoder},
                                                {"bos_token", "<s>"},
                                                {"clean_up_tokenization_spaces", false},
                                                {"eos_token", "</s>"},
                                                {"legacy", true},
                                                {"model_max_length", 2048},
                                                {"pad_token", pad},
                                                {"padding_side", "right"},
                                                {"sp_model_kwargs", ordered_json::object()},
                                                {"tokenizer_class", "LlamaTokenizer"},
                                                {"unk_token", "<unk>"},
                                                {"use_default_system_prompt", false}}));
  RETURN_IF_ERROR(WriteJson(
      dir / "special_tokens_map.json",
      {{"bos_token", "<s>"}, {"eos_token", "</s>"}, {"pad_token", pad}, {"unk_token", "<unk>"}}));
  RETURN_IF_ERROR(WriteJson(dir / "added_tokens.json", {{pad, t.pad_token_id}}));
  return WriteJson(dir / "generation_config.json", {{"_from_model_config", true},
                                                    {"bos_token_id", t.bos_token_id},
                                                    {"eos_token_id", t.eos_token_id},
                                                    {"pad_token_id", t.pad_token_id},
                                                    {"transformers_version", "4.40.1"}});
}

// Removes weight files an earlier run may have left (another shard count).
absl::Status RemoveStaleWeights(const fs::path& dir) {
  static const std::regex kWeightFile(
      R"(model(-[0-9]{5}-of-[0-9]{5})?\.safetensors(\.index\.json)?(\.tmp)?)");
  std::error_code ec;
  std::vector<fs::path> stale;
  for (const fs::directory_entry& e : fs::directory_iterator(dir, ec)) {
    if (std::regex_match(e.path().filename().string(), kWeightFile)) stale.push_back(e.path());
  }
  if (ec)
    return absl::InternalError(absl::StrCat("cannot list ", dir.string(), ": ", ec.message()));
  for (const fs::path& p : stale) {
    if (!fs::remove(p, ec) && ec) {
      return absl::InternalError(absl::StrCat("cannot remove ", p.string(), ": ", ec.message()));
    }
  }
  return absl::OkStatus();
}

// Creates `out` if needed and clears what would make it look complete or mixed: config.json (it
// marks a complete directory, so an interrupted run leaves none) and stale weight files.
absl::Status PrepareModelDir(const fs::path& out) {
  std::error_code ec;
  fs::create_directories(out, ec);
  if (ec) {
    return absl::InternalError(absl::StrCat("cannot create ", out.string(), ": ", ec.message()));
  }
  fs::remove(out / "config.json", ec);
  return RemoveStaleWeights(out);
}

absl::Status WriteWeights(const fs::path& dir, const std::vector<TensorSpec>& specs, uint64_t seed,
                          int shards) {
  const int n = static_cast<int>(specs.size());
  std::vector<uint64_t> bytes(n);
  uint64_t total = 0;
  for (int i = 0; i < n; ++i) {
    uint64_t numel = 1;
    for (int64_t d : specs[i].shape) numel *= static_cast<uint64_t>(d);
    bytes[i] = 2 * numel;
    total += bytes[i];
  }
  // Contiguous runs of the table order, split near multiples of total/shards; every shard gets
  // at least one tensor.
  std::vector<int> shard_of(n);
  int s = 0;
  uint64_t done = 0;
  int in_shard = 0;
  for (int i = 0; i < n; ++i) {
    const bool past_target = (done + bytes[i] / 2) * shards > total * (s + 1);
    const bool must_move = n - i <= shards - 1 - s;
    if (s < shards - 1 && in_shard > 0 && (past_target || must_move)) {
      ++s;
      in_shard = 0;
    }
    shard_of[i] = s;
    ++in_shard;
    done += bytes[i];
  }

  const auto file_name = [shards](int k) {
    return shards == 1 ? std::string("model.safetensors")
                       : absl::StrFormat("model-%05d-of-%05d.safetensors", k + 1, shards);
  };
  ordered_json weight_map = ordered_json::object();
  std::map<std::string, std::string> sorted_map;
  for (int k = 0; k < shards; ++k) {
    checkpoint::SafetensorsWriter writer(checkpoint::TensorOrder::kSortedByName);
    writer.SetMetadata("format", "pt");
    for (int i = 0; i < n; ++i) {
      if (shard_of[i] != k) continue;
      RETURN_IF_ERROR(writer.AddBf16(specs[i].name, specs[i].shape, RandomValues(specs[i], seed)));
      sorted_map[specs[i].name] = file_name(k);
    }
    RETURN_IF_ERROR(writer.WriteFile((dir / file_name(k)).string()));
  }
  if (shards == 1) return absl::OkStatus();
  for (const auto& [name, file] : sorted_map) weight_map[name] = file;
  return WriteJson(dir / "model.safetensors.index.json",
                   {{"metadata", {{"total_size", total}}}, {"weight_map", weight_map}});
}

}  // namespace

double TinyAttentionSharpness(uint64_t seed, int layer, int head) {
  if (layer < kTinyBroadLayers) return 1.0;
  // One value per (seed, layer, head), independent of every tensor's stream; the uniform is an
  // exact 53-bit fraction, so the result is the same on every platform.
  SplitMix64 rng(SplitMix64(seed ^ Fnv1a64("attention_sharpness")).Next() ^
                 (static_cast<uint64_t>(layer) << 32) ^ static_cast<uint64_t>(head));
  const double u = static_cast<double>(rng.Next() >> 11) * 0x1.0p-53;
  return kTinySharpnessMin + (kTinySharpnessMax - kTinySharpnessMin) * u;
}

checkpoint::OpenVlaConfig TinyOpenVlaConfig() {
  checkpoint::OpenVlaConfig c;
  c.dino.embed_dim = 64;
  c.dino.depth = 4;
  c.dino.num_heads = 4;
  c.dino.mlp_hidden = 256;
  c.dino.class_token = true;
  c.dino.num_registers = 4;
  c.dino.layer_scale = true;
  c.dino.taken_block = 2;

  c.siglip.embed_dim = 96;
  c.siglip.depth = 4;
  c.siglip.num_heads = 4;
  c.siglip.mlp_hidden = 384;
  c.siglip.class_token = false;
  c.siglip.num_registers = 0;
  c.siglip.layer_scale = false;
  c.siglip.taken_block = 2;

  checkpoint::LlamaConfig& t = c.text;
  t.hidden_size = 128;
  t.intermediate_size = 344;
  t.num_hidden_layers = 16;
  t.num_attention_heads = 4;
  t.num_key_value_heads = 4;
  t.rms_norm_eps = 1e-6f;
  t.rope_theta = 10000.0f;
  t.max_position_embeddings = 2048;
  t.pad_token_id = kTinyTokenizerPieces;  // <PAD>, like Llama-2's 32000
  c.pad_to_multiple_of = 64;
  t.vocab_size = (kTinyTokenizerPieces + 1 + c.pad_to_multiple_of - 1) / c.pad_to_multiple_of *
                 c.pad_to_multiple_of;
  t.tie_word_embeddings = false;
  t.bos_token_id = 1;
  t.eos_token_id = 2;
  c.n_action_bins = 256;

  std::vector<const DatasetStats*> all;
  for (const DatasetStats& s : ConfigStats()) all.push_back(&s);
  all.push_back(&ExtraStats());
  for (const DatasetStats* s : all) {
    checkpoint::ActionStats& a = c.norm_stats[s->key];
    a.q01 = s->q01;
    a.q99 = s->q99;
    a.mask = {true, true, true, true, true, true, false};
  }
  return c;
}

absl::Status WriteTinyModel(const std::string& dir, uint64_t seed, int shards) {
  const checkpoint::OpenVlaConfig config = TinyOpenVlaConfig();
  std::vector<TensorSpec> specs = checkpoint::RequiredTensors(config);
  for (TensorSpec& t : checkpoint::UnusedTensors(config)) specs.push_back(std::move(t));
  if (dir.empty()) return absl::InvalidArgumentError("tiny model: empty output directory");
  if (shards < 1 || shards > static_cast<int>(specs.size()) || shards > 99999) {
    return absl::InvalidArgumentError(
        absl::StrCat("tiny model: shards must be in [1, ", specs.size(), "], got ", shards));
  }
  const fs::path out(dir);
  RETURN_IF_ERROR(PrepareModelDir(out));

  ASSIGN_OR_RETURN(const std::string tokenizer, TrainTinyTokenizer());
  RETURN_IF_ERROR(checkpoint::WriteFileAtomically((out / "tokenizer.model").string(), tokenizer));
  RETURN_IF_ERROR(WriteWeights(out, specs, seed, shards));
  RETURN_IF_ERROR(
      WriteJson(out / "dataset_statistics.json", {{ExtraStats().key, StatsJson(ExtraStats())}}));
  RETURN_IF_ERROR(WriteTokenizerSideFiles(out, config.text));
  return WriteJson(out / "config.json",
                   ConfigJson(config, {{"tool", "vla-make-tiny-model"}, {"seed", seed}}));
}

absl::StatusOr<ModelShapes> ParseModelShapes(std::string_view name) {
  if (name == "tiny") return ModelShapes::kTiny;
  if (name == "openvla-7b") return ModelShapes::kOpenVla7b;
  return absl::InvalidArgumentError(
      absl::StrCat("unknown shapes \"", std::string(name), "\" (expected tiny or openvla-7b)"));
}

checkpoint::OpenVlaConfig OpenVla7bConfig() {
  checkpoint::OpenVlaConfig c;
  c.dino = checkpoint::Dinov2Large224Reg4();
  c.siglip = checkpoint::SiglipSo400m224();
  c.text = checkpoint::LlamaConfig();  // Llama-2-7B
  c.pad_to_multiple_of = 64;
  c.text.pad_token_id = kLlama2TokenizerPieces;
  c.text.vocab_size = kLlama2TokenizerPieces + c.pad_to_multiple_of;  // 32064
  c.n_action_bins = 256;
  for (const DatasetStats& s : ConfigStats()) {
    checkpoint::ActionStats& a = c.norm_stats[s.key];
    a.q01 = s.q01;
    a.q99 = s.q99;
    a.mask = {true, true, true, true, true, true, false};
  }
  return c;
}

absl::Status WriteConfigOnlyModel(const std::string& dir, ModelShapes shapes) {
  if (dir.empty()) return absl::InvalidArgumentError("config-only model: empty output directory");
  const fs::path out(dir);
  RETURN_IF_ERROR(PrepareModelDir(out));
  std::error_code ec;
  if (!fs::remove(out / "dataset_statistics.json", ec) && ec) {
    return absl::InternalError(
        absl::StrCat("cannot remove ", dir, "/dataset_statistics.json: ", ec.message()));
  }
  const bool is_7b = shapes == ModelShapes::kOpenVla7b;
  ASSIGN_OR_RETURN(const std::string tokenizer,
                   is_7b ? PaddedTinyTokenizer(kLlama2TokenizerPieces) : TrainTinyTokenizer());
  RETURN_IF_ERROR(checkpoint::WriteFileAtomically((out / "tokenizer.model").string(), tokenizer));
  const ordered_json generator = {{"tool", "vla-make-tiny-model"},
                                  {"shapes", is_7b ? "openvla-7b" : "tiny"},
                                  {"weights", "none: vla-server --random_weights_seed"}};
  return WriteJson(out / "config.json", is_7b ? OpenVla7bConfigJson(generator)
                                              : ConfigJson(TinyOpenVlaConfig(), generator));
}

}  // namespace vla::tools
