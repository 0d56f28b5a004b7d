#include "engine/openvla/pipeline.h"

#include <algorithm>
#include <chrono>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/core/status_macros.h"
#include "engine/openvla/action_decoder.h"

namespace vla::openvla {
namespace {

double MsSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

Pipeline::~Pipeline() = default;

int64_t AutoKvBudget(int64_t available) {
  const int64_t reserve = std::max(kAutoKvReserveBytes, available / 10);
  return available > reserve ? available - reserve : 0;
}

namespace {

// The checks of a model directory that need no weights: the tokenizer's pieces are the action
// vocabulary and the statistics have OpenVLA's 7 action dimensions (INVALID_ARGUMENT otherwise).
absl::Status CheckTokenizerAndActions(const checkpoint::OpenVlaConfig& cfg,
                                      const tokenizer::Tokenizer& tok) {
  if (tok.vocab_size() != cfg.action_vocab_size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "tokenizer has ", tok.vocab_size(), " pieces but the config's action vocabulary (",
        "text vocab - pad_to_multiple_of) is ", cfg.action_vocab_size()));
  }
  if (cfg.action_dim() != kActionTokens) {
    return absl::InvalidArgumentError(
        absl::StrCat("statistics have ", cfg.action_dim(), " action dimensions; OpenVLA decodes 7"));
  }
  return absl::OkStatus();
}

// The weights `options` ask for on `backend`: the safetensors of model_dir, or generated from
// random_weights_seed when it is set.
absl::StatusOr<std::unique_ptr<OpenVlaModel>> LoadWeights(const PipelineOptions& options,
                                                          const checkpoint::OpenVlaConfig& cfg,
                                                          Backend* backend) {
  if (options.random_weights_seed.has_value()) {
    return OpenVlaModel::CreateRandom(cfg, backend, *options.random_weights_seed);
  }
  ASSIGN_OR_RETURN(std::unique_ptr<checkpoint::Checkpoint> ckpt,
                   checkpoint::Checkpoint::OpenDir(options.model_dir));
  return OpenVlaModel::Create(cfg, *ckpt, backend);
}

// ModelInfo::weights for `options`.
std::string WeightsDescription(const PipelineOptions& options) {
  if (!options.random_weights_seed.has_value()) return "checkpoint";
  return absl::StrCat("random (seed ", *options.random_weights_seed, ")");
}

}  // namespace

// The cheap checks (budget, config, tokenizer, statistics) come before the weights, which take
// minutes at the 7B shapes.
absl::StatusOr<std::unique_ptr<Pipeline>> Pipeline::Create(const PipelineOptions& options,
                                                           std::unique_ptr<Backend> backend) {
  if (backend == nullptr) return absl::InvalidArgumentError("no backend");
  if (options.kv_budget_bytes < 0) {
    return absl::InvalidArgumentError(absl::StrCat("KV cache budget ", options.kv_budget_bytes,
                                                   " bytes: must be >= 0 (0 = auto)"));
  }
  ASSIGN_OR_RETURN(const checkpoint::OpenVlaConfig cfg,
                   checkpoint::LoadOpenVlaConfig(options.model_dir));
  std::unique_ptr<Pipeline> p(new Pipeline());
  const std::string tok = (std::filesystem::path(options.model_dir) / "tokenizer.model").string();
  ASSIGN_OR_RETURN(p->tokenizer_, tokenizer::Tokenizer::FromFile(tok));
  RETURN_IF_ERROR(CheckTokenizerAndActions(cfg, *p->tokenizer_));
  p->backend_ = std::move(backend);
  ASSIGN_OR_RETURN(p->model_, LoadWeights(options, cfg, p->backend_.get()));
  int64_t budget = options.kv_budget_bytes;
  if (budget == 0) {  // auto, now that the weights are resident
    RETURN_IF_ERROR(p->backend_->Synchronize());
    absl::StatusOr<int64_t> available = p->backend_->AvailableMemoryBytes();
    if (!available.ok()) {
      return absl::Status(available.status().code(),
                          absl::StrCat("KV cache budget auto: ", available.status().message(),
                                       "; give the budget in bytes"));
    }
    budget = AutoKvBudget(*available);
    if (budget == 0) {
      return absl::ResourceExhaustedError(absl::StrCat(
          "KV cache budget auto: ", *available, " bytes available on ", p->backend_->name(),
          " after the weights, less than the ", kAutoKvReserveBytes, "-byte reserve"));
    }
  }
  p->pool_ = kv_cache::KvPool::Create(p->backend_.get(), budget);
  ModelInfo& info = p->info_;
  info.model_dir = options.model_dir;
  info.device = p->backend_->name();
  info.weights = WeightsDescription(options);
  info.dino_dim = cfg.dino.embed_dim;
  info.siglip_dim = cfg.siglip.embed_dim;
  info.llm_hidden = cfg.text.hidden_size;
  info.llm_layers = cfg.text.num_hidden_layers;
  info.llm_heads = cfg.text.num_attention_heads;
  info.vocab = cfg.text.vocab_size;
  info.action_dim = cfg.action_dim();
  for (const auto& [k, v] : cfg.norm_stats) info.unnorm_keys.push_back(k);
  return p;
}

absl::StatusOr<std::unique_ptr<Session>> Pipeline::NewSession(std::string_view instruction,
                                                              std::string_view unnorm_key) {
  ASSIGN_OR_RETURN(std::vector<int> ids, tokenizer_->OpenVlaPromptIds(instruction));
  return NewSessionFromIds(std::move(ids), unnorm_key);
}

absl::StatusOr<std::unique_ptr<Session>> Pipeline::NewSessionFromIds(std::vector<int> ids,
                                                                     std::string_view unnorm_key) {
  const auto& cfg = model_->config();
  std::string key(unnorm_key);
  if (key.empty()) {
    if (cfg.norm_stats.size() != 1) {
      return absl::InvalidArgumentError(absl::StrCat(
          "unnorm_key is required: the model holds statistics for ", cfg.norm_stats.size(),
          " datasets (", absl::StrJoin(info_.unnorm_keys, ", "), ")"));
    }
    key = cfg.norm_stats.begin()->first;
  } else if (!cfg.norm_stats.count(key)) {
    return absl::InvalidArgumentError(absl::StrCat("unknown unnorm_key \"", key, "\"; known: ",
                                                   absl::StrJoin(info_.unnorm_keys, ", ")));
  }
  const int n = OpenVlaModel::PromptLength(static_cast<int>(ids.size()));
  if (n + kActionTokens > cfg.text.max_position_embeddings) {
    return absl::InvalidArgumentError(absl::StrCat("instruction too long: the prompt needs ", n,
                                                   " positions"));
  }
  auto s = std::make_unique<Session>();
  s->prompt_ids = std::move(ids);
  s->unnorm_key = key;
  s->prompt_length = n;
  const int kvd = cfg.text.num_key_value_heads * cfg.text.head_dim();
  ASSIGN_OR_RETURN(s->kv, pool_->Acquire(cfg.text.num_hidden_layers, n + kActionTokens, kvd));
  return s;
}

double Pipeline::FullPrefillFlops(int n) const {
  const int L = model_->config().text.num_hidden_layers;
  std::vector<int> rows(L, n);
  std::vector<double> pairs(L, static_cast<double>(n) * (n + 1) / 2);
  return PrefillFlops(model_->config().text, rows, pairs);
}

namespace {

// The prefill items of a batch: each session's cache, visual rows, prompt, plan, capture and
// pruning hook; verifying in the prefill, its previous tokens (the last one predicts nothing)
// as the draft.
std::vector<PrefillItem> PrefillItems(std::span<const StepInput> inputs, const Tensor& visual) {
  constexpr int kDraftInPrefill = kActionTokens - 1;
  std::vector<PrefillItem> items(inputs.size());
  for (size_t i = 0; i < inputs.size(); ++i) {
    const Session& session = *inputs[i].session;
    PrefillItem& item = items[i];
    item.kv = session.kv.get();
    item.visual = visual.RowSlice(i * kNumVisualTokens, (i + 1) * kNumVisualTokens);
    item.text_ids = session.prompt_ids;
    item.plan = inputs[i].plan;
    item.capture = inputs[i].capture;
    item.pruning = inputs[i].pruning;
    if (session.decode_mode == DecodeMode::kVerifyInPrefill &&
        static_cast<int>(session.previous_tokens.size()) == kActionTokens) {
      item.draft = std::span<const int>(session.previous_tokens.data(), kDraftInPrefill);
    }
  }
  return items;
}

// The decode passes after the prefill: each item's tokens so far (the prefill's next token,
// and the draft tokens the prefill accepted) and how the rest are decoded.
struct DecodeBatch {
  std::vector<DecodeItem> items;
  std::vector<DraftOptions> options;
  std::vector<std::vector<int>> drafts, tokens;
  std::vector<int> prefill_accepted;
};

DecodeBatch DecodeItems(std::span<const StepInput> inputs, std::span<const PrefillItem> pre) {
  const size_t batch = inputs.size();
  DecodeBatch dec;
  dec.items.resize(batch);
  dec.options.resize(batch);
  dec.drafts.resize(batch);
  dec.tokens.resize(batch);
  dec.prefill_accepted.assign(batch, 0);
  for (size_t i = 0; i < batch; ++i) {
    const Session& session = *inputs[i].session;
    dec.items[i].kv = pre[i].kv;
    dec.items[i].plan = inputs[i].pruning != nullptr ? inputs[i].pruning->plan : inputs[i].plan;
    dec.items[i].position = session.prompt_length;
    DraftOptions& options = dec.options[i];
    options.speculate = session.decode_mode != DecodeMode::kGreedy;
    options.relaxed_bins = session.decode_mode == DecodeMode::kRelaxed ? session.relaxed_bins : -1;
    if (options.speculate && static_cast<int>(session.previous_tokens.size()) == kActionTokens) {
      dec.drafts[i] = session.previous_tokens;
    }
    if (!pre[i].draft.empty()) {
      std::vector<int> fed = {session.prompt_ids.back()}, pred = {pre[i].next_token};
      fed.insert(fed.end(), pre[i].draft.begin(), pre[i].draft.end());
      pred.insert(pred.end(), pre[i].draft_next_tokens.begin(), pre[i].draft_next_tokens.end());
      dec.prefill_accepted[i] = AcceptDraft(fed, pred, kActionTokens, -1, &dec.tokens[i]);
    } else {
      dec.tokens[i] = {pre[i].next_token};
    }
  }
  return dec;
}

}  // namespace

absl::Status Pipeline::Step(std::span<const StepInput> inputs, std::span<StepResult> results,
                            bool keep_logits) {
  if (inputs.size() != results.size() || inputs.empty()) {
    return absl::InvalidArgumentError("Step needs one result per input");
  }
  StepTimings tm;
  auto t0 = std::chrono::steady_clock::now();
  std::vector<std::vector<float>> pixels(inputs.size());
  std::vector<const std::vector<float>*> px(inputs.size());
  for (size_t i = 0; i < inputs.size(); ++i) {
    if (inputs[i].session == nullptr || inputs[i].rgb224 == nullptr) {
      return absl::InvalidArgumentError("step input without session or image");
    }
    ASSIGN_OR_RETURN(pixels[i], NormalizeForTowers(*inputs[i].rgb224));
    px[i] = &pixels[i];
  }
  tm.preprocess_ms = MsSince(t0);

  t0 = std::chrono::steady_clock::now();
  ASSIGN_OR_RETURN(Tensor visual, model_->EncodeImages(px));
  RETURN_IF_ERROR(backend_->Synchronize());
  tm.vision_ms = MsSince(t0);

  t0 = std::chrono::steady_clock::now();
  std::vector<PrefillItem> pre = PrefillItems(inputs, visual);
  RETURN_IF_ERROR(model_->Prefill(pre));
  RETURN_IF_ERROR(backend_->Synchronize());
  tm.prefill_ms = MsSince(t0);

  t0 = std::chrono::steady_clock::now();
  DecodeBatch dec = DecodeItems(inputs, pre);
  std::vector<int> passes, accepted;
  RETURN_IF_ERROR(model_->VerifyDecode(dec.items, kActionTokens, dec.options, &dec.drafts,
                                       &dec.tokens, &passes, &accepted));
  RETURN_IF_ERROR(backend_->Synchronize());
  tm.decode_ms = MsSince(t0);

  for (size_t i = 0; i < inputs.size(); ++i) {
    StepResult& r = results[i];
    const std::vector<int>& tokens = dec.tokens[i];
    ASSIGN_OR_RETURN(DecodedAction act,
                     DecodeActionTokens(tokens, model_->config(), inputs[i].session->unnorm_key));
    std::copy(tokens.begin(), tokens.end(), r.tokens.begin());
    std::copy(act.normalized.begin(), act.normalized.end(), r.action_normalized.begin());
    std::copy(act.action.begin(), act.action.end(), r.action.begin());
    if (keep_logits) r.prefill_logits = std::move(pre[i].last_logits);
    r.stats = std::move(pre[i].stats);
    r.tokens_per_layer = std::move(pre[i].tokens_per_layer);
    r.prefill_flops = pre[i].flops;
    r.full_prefill_flops = FullPrefillFlops(inputs[i].session->prompt_length);
    r.decode_passes = passes[i];
    r.draft_accepted = accepted[i] + dec.prefill_accepted[i];
    inputs[i].session->previous_tokens = tokens;
    r.timings = tm;
  }
  return absl::OkStatus();
}

}  // namespace vla::openvla
