// The whole OpenVLA policy step on one backend: prompt → vision → projector → prefill (with a
// ReusePlan) → 7 greedy tokens → un-normalised action. Sessions own their KV cache.
//
// Thread: a Pipeline and its sessions are used by one thread at a time (the engine thread).
#pragma once

#include <array>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/backend.h"
#include "engine/kv_cache/kv_cache.h"
#include "engine/openvla/model.h"
#include "engine/openvla/preprocess.h"
#include "engine/tokenizer/tokenizer.h"

namespace vla::openvla {

inline constexpr int kActionTokens = 7;

struct PipelineOptions {
  std::string model_dir;
  // Unset: the weights are the safetensors of model_dir (OpenVlaModel::Create). Set: no weight
  // file is read; every weight is generated on the backend from this seed
  // (OpenVlaModel::CreateRandom) at the shapes of model_dir/config.json, so model_dir needs only
  // config.json and tokenizer.model. For benchmarks on machines the checkpoint cannot reach: the
  // actions are meaningless. Every other check (tokenizer vocabulary, action dimensions, KV
  // budget) is the same either way.
  std::optional<uint64_t> random_weights_seed;
  // Byte budget of all sessions' KV caches. 0 = auto: what the backend can still allocate once
  // the weights are loaded (Backend::AvailableMemoryBytes) less a reserve for activations and
  // workspaces, kAutoKvReserveBytes or a tenth of it, whichever is more.
  int64_t kv_budget_bytes = 8LL << 30;
};
inline constexpr int64_t kAutoKvReserveBytes = 4LL << 30;
// The auto budget for `available` bytes; 0 when nothing is left.
int64_t AutoKvBudget(int64_t available);

struct ModelInfo {
  std::string model_dir;
  std::string device;
  std::string weights;  // "checkpoint", or "random (seed N)" (PipelineOptions::random_weights_seed)
  int dino_dim = 0, siglip_dim = 0, llm_hidden = 0, llm_layers = 0, llm_heads = 0, vocab = 0;
  int action_dim = 0;
  std::vector<std::string> unnorm_keys;
};

// How a session's 7 action tokens are decoded.
enum class DecodeMode {
  kGreedy,           // 6 decode passes of one token
  kVerify,           // lossless: the previous step's tokens as a draft, verified in decode passes
  kVerifyInPrefill,  // lossless: the draft rides along in the prefill (6 more rows), then as kVerify
  kRelaxed,          // lossy: as kVerify, accepting drafted tokens within ±relaxed_bins
};

// Per-episode state kept by the engine: the prompt, its statistics key and the KV cache.
struct Session {
  std::vector<int> prompt_ids;  // BOS first
  std::string unnorm_key;
  std::unique_ptr<kv_cache::KvCache> kv;
  int prompt_length = 0;        // BOS + 256 + text
  DecodeMode decode_mode = DecodeMode::kGreedy;
  int relaxed_bins = 9;              // kRelaxed's tolerance (Spec-VLA's default)
  std::vector<int> previous_tokens;  // the last step's 7 tokens: the next step's draft
};

struct StepInput {
  Session* session = nullptr;
  const RgbImage* rgb224 = nullptr;         // the frame after resizing (224x224)
  const ReusePlan* plan = nullptr;          // null/empty: full recompute
  const AttentionCapture* capture = nullptr;
  // Set: FastV / SparseVLM decide inside the prefill; pruning->plan replaces `plan` in the
  // prefill and the decode passes, and holds the drops taken when Step returns.
  InStepPruning* pruning = nullptr;
};

struct StepTimings {
  double preprocess_ms = 0, vision_ms = 0, prefill_ms = 0, decode_ms = 0;
};

struct StepResult {
  std::array<double, kActionTokens> action{};
  std::array<double, kActionTokens> action_normalized{};
  std::array<int, kActionTokens> tokens{};
  std::vector<float> prefill_logits;  // kept only when requested (tests)
  AttentionStats stats;
  std::vector<int> tokens_per_layer;
  double prefill_flops = 0;
  double full_prefill_flops = 0;
  int decode_passes = 0;   // decode passes this step ran (6 for greedy decoding)
  int draft_accepted = 0;  // tokens that came from accepted draft guesses
  StepTimings timings;  // of the whole batch the step ran in
};

class Pipeline {
 public:
  static absl::StatusOr<std::unique_ptr<Pipeline>> Create(const PipelineOptions& options,
                                                          std::unique_ptr<Backend> backend);
  ~Pipeline();

  const ModelInfo& info() const { return info_; }
  OpenVlaModel& model() { return *model_; }
  const tokenizer::Tokenizer& tokenizer() const { return *tokenizer_; }
  const kv_cache::KvPool& kv_pool() const { return *pool_; }
  // The budget in use (PipelineOptions::kv_budget_bytes, or what auto chose).
  int64_t kv_budget_bytes() const { return pool_->budget_bytes(); }

  // Validates the instruction and unnorm key (INVALID_ARGUMENT naming the problem) and takes a
  // KV cache from the pool (RESOURCE_EXHAUSTED when the budget is spent).
  absl::StatusOr<std::unique_ptr<Session>> NewSession(std::string_view instruction,
                                                      std::string_view unnorm_key);
  // Session with explicit prompt ids (BOS first); tests and benchmarks.
  absl::StatusOr<std::unique_ptr<Session>> NewSessionFromIds(std::vector<int> prompt_ids,
                                                              std::string_view unnorm_key);

  // Runs one step for every input as one batch. `keep_logits` keeps the prefill logits.
  absl::Status Step(std::span<const StepInput> inputs, std::span<StepResult> results,
                    bool keep_logits = false);

  // FLOPs of a full-recompute prefill of a prompt of `prompt_length` positions.
  double FullPrefillFlops(int prompt_length) const;

 private:
  Pipeline() = default;
  std::unique_ptr<Backend> backend_;
  std::unique_ptr<OpenVlaModel> model_;
  std::unique_ptr<tokenizer::Tokenizer> tokenizer_;
  std::shared_ptr<kv_cache::KvPool> pool_;
  ModelInfo info_;
};

}  // namespace vla::openvla
