// The OpenVLA forward written once against the Backend: both vision towers, the projector and
// the Llama decoder with a per-session KV cache. Every call takes a batch (B >= 1) and runs the
// same code for B = 1 (design.md §3).
//
// Thread: a model is used by one thread at a time (the engine thread).
#pragma once

#include <functional>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/backend.h"
#include "engine/checkpoint/model_config.h"
#include "engine/checkpoint/safetensors.h"
#include "engine/kv_cache/kv_cache.h"
#include "engine/openvla/reuse_plan.h"

namespace vla::openvla {

// Receives named intermediates (`vit.dino.block2.out`, `llm.l0.attn_out`, ...) when set; for
// bisecting a mismatch against the reference. The tensor is only valid during the call.
using DumpFn = std::function<void(std::string_view name, const Tensor& t)>;

// In-step token pruning (FastV C.1, SparseVLM C.2): the prefill asks for the drop decisions
// while it runs, from the attention of the step being computed, and updates `plan` in place.
struct InStepPruning {
  // The item's plan (required): read as PrefillItem::plan is, updated by on_decision. Pass the
  // same plan to the step's decode passes so the tokens dropped here stay hidden there.
  ReusePlan* plan = nullptr;
  std::vector<int> decision_layers;  // after each of these layers on_decision is called
  // Text rows (0-based: LLM position 257 + row) whose attention on_decision receives, in order.
  std::vector<int> decision_rows;
  // Optional, called once the inputs are assembled (before layer 0) with the host rows of the
  // visual embeddings [256 x hidden] and the text embeddings [|W| x hidden], row-major; its
  // result replaces decision_rows (SparseVLM's raters).
  std::function<absl::StatusOr<std::vector<int>>(std::span<const float> visual,
                                                 std::span<const float> text, int num_text,
                                                 int hidden)>
      on_inputs;
  // Called after decoder layer `layer` of decision_layers with the head-mean attention
  // probabilities [decision_rows.size() x 256] (row-major) of the decision rows over the visual
  // keys (softmax over every key the row sees at that layer: causal, dropped keys excluded).
  // May only change what happens from layer + 1 on (stop_layer > layer for every token it
  // changes); the prefill leaves out the tokens it drops from their stop layer.
  std::function<absl::Status(int layer, std::span<const float> attention, ReusePlan& plan)>
      on_decision;
};

struct PrefillItem {
  kv_cache::KvCache* kv = nullptr;
  Tensor visual;                  // [256, hidden] projector output of this session's image
  std::span<const int> text_ids;  // prompt ids, BOS first (the image goes after BOS)
  const ReusePlan* plan = nullptr;          // null or empty: full prefill
  InStepPruning* pruning = nullptr;         // set: pruning->plan replaces `plan`
  const AttentionCapture* capture = nullptr;  // null: no statistics
  // Draft tokens fed right after the prompt (positions PromptLength, PromptLength + 1, ...;
  // causal, always computed): multi-token verification riding along in the prefill.
  std::span<const int> draft;

  // Outputs.
  std::vector<float> last_logits;  // [vocab] at the last prompt position
  int next_token = -1;             // argmax of last_logits (lowest id on ties)
  std::vector<int> draft_next_tokens;  // argmax after each draft token
  AttentionStats stats;
  std::vector<int> tokens_per_layer;  // prompt rows computed in each layer
  double flops = 0;                   // FLOPs of this prefill as computed (see PrefillFlops)
};

struct DecodeItem {
  kv_cache::KvCache* kv = nullptr;
  int token = 0;     // input token (when `tokens` is empty)
  int position = 0;  // absolute position of the (first) input token (prompt length + k)
  // Several input tokens fed in one pass at positions position, position + 1, ... (causal among
  // themselves): the multi-token verify pass. Empty: the single `token`.
  std::vector<int> tokens;
  bool want_logits = false;
  // The step's plan: visual tokens it dropped stay hidden from this pass's queries at the
  // layers they were dropped from (null: every key visible).
  const ReusePlan* plan = nullptr;
  // Outputs.
  int next_token = -1;           // argmax after the last input token (lowest id on ties)
  std::vector<int> next_tokens;  // argmax after each input token, in order
  std::vector<float> logits;     // after the last input token, when want_logits

  int num_inputs() const { return tokens.empty() ? 1 : static_cast<int>(tokens.size()); }
  int input(int j) const { return tokens.empty() ? token : tokens[j]; }
};

// Analytic FLOPs of one prefill (multiply-add = 2 FLOPs): per layer l with n_l computed rows,
// a_l (query, visible key) pairs, d hidden, kv the K/V width, m the MLP width:
//   2·n_l·d·(2d + 2kv) [q,k,v,o] + 2·n_l·3·d·m [gate, up, down] + 2·2·a_l·d [QKᵀ and PV],
// plus the final norm-free lm_head of the last row: 2·d·vocab.
double PrefillFlops(const checkpoint::LlamaConfig& c, std::span<const int> rows_per_layer,
                    std::span<const double> attn_pairs_per_layer);

// Per item of VerifyDecode: how drafted tokens are used.
struct DraftOptions {
  bool speculate = false;  // false: one token per pass (plain greedy decoding)
  // < 0: exact acceptance (lossless). d >= 0: a drafted token within ±d ids of the argmax is
  // kept as drafted (Spec-VLA's relaxed acceptance over neighbouring action bins; lossy).
  int relaxed_bins = -1;
};

// Accepts drafted tokens: `fed` were one pass's inputs (fed[0] known, fed[k >= 1] the guess for
// the token after `known`'s k-th new entry), `pred[k]` the argmax after fed[0..k]. Appends
// pred[0], then pred[k] for every k whose guess fed[k] equals (or, relaxed, is close to) the
// token accepted just before it, until `known` holds `num_tokens`. Returns how many tokens came
// from accepted guesses.
int AcceptDraft(std::span<const int> fed, std::span<const int> pred, int num_tokens,
                int relaxed_bins, std::vector<int>* known);

class OpenVlaModel {
 public:
  // Loads config.json and the safetensors of `dir` onto `backend`. The tensor table is strict:
  // missing, mis-shaped or unknown tensors are errors naming the tensor.
  static absl::StatusOr<std::unique_ptr<OpenVlaModel>> Create(const std::string& dir,
                                                              Backend* backend);
  static absl::StatusOr<std::unique_ptr<OpenVlaModel>> Create(
      const checkpoint::OpenVlaConfig& config, const checkpoint::Checkpoint& ckpt,
      Backend* backend);
  // Every weight generated on the backend (Backend::RandomWeight, keyed by `seed` and the tensor
  // name) with the shapes `config` implies: full-size benchmarks without a checkpoint on disk.
  static absl::StatusOr<std::unique_ptr<OpenVlaModel>> CreateRandom(
      const checkpoint::OpenVlaConfig& config, Backend* backend, uint64_t seed);
  ~OpenVlaModel();

  const checkpoint::OpenVlaConfig& config() const;
  Backend* backend() const;
  void set_dump(DumpFn fn);

  // pixel_values: B images, each [6 * 224 * 224] plane-major (NormalizeForTowers).
  // Returns the projector output [B * 256, hidden]; image b owns rows [256 b, 256 b + 256).
  absl::StatusOr<Tensor> EncodeImages(std::span<const std::vector<float>* const> pixel_values);

  // Prompt length of a prefill: 1 (BOS) + 256 + text ids after BOS.
  static int PromptLength(int num_text_ids) { return num_text_ids + kNumVisualTokens; }

  // One prefill for every item (caches must hold PromptLength positions plus the decode room).
  absl::Status Prefill(std::span<PrefillItem> items);
  // One decode pass for every item.
  absl::Status Decode(std::span<DecodeItem> items);
  // Greedy generation after a prefill: item i enters with `token` = the prefill's next token and
  // `position` = its prompt length (kv, plan set); runs num_tokens - 1 batched decode passes and
  // writes num_tokens ids (the entering token first) to tokens[i]. Items are left at the last pass.
  absl::Status GreedyDecode(std::span<DecodeItem> items, int num_tokens,
                            std::vector<std::vector<int>>* tokens);
  // Greedy decoding that checks a draft, several tokens per pass (Jacobi iteration over the
  // multi-token decode pass). Item i enters with kv/plan set, `position` = the position where
  // (*tokens)[i][0] is input (its prompt length) and (*tokens)[i] holding the c >= 1 tokens
  // already known (the prefill's next token, plus any draft accepted in the prefill).
  // (*drafts)[i] holds num_tokens guesses (entries past the known ones are fed, then replaced by
  // each pass's predictions). Each pass feeds every unfinished item's last known token and its
  // guesses for the rest. On return every (*tokens)[i] has num_tokens entries; (*passes)[i]
  // counts the decode passes item i took part in and (*accepted)[i] the tokens that came from
  // accepted guesses. With exact acceptance the tokens are greedy decoding's.
  absl::Status VerifyDecode(std::span<DecodeItem> items, int num_tokens,
                            std::span<const DraftOptions> options,
                            std::vector<std::vector<int>>* drafts,
                            std::vector<std::vector<int>>* tokens, std::vector<int>* passes,
                            std::vector<int>* accepted);

 private:
  struct Impl;
  static absl::StatusOr<std::unique_ptr<OpenVlaModel>> Load(const checkpoint::OpenVlaConfig& config,
                                                           const checkpoint::Checkpoint* ckpt,
                                                           Backend* backend, uint64_t seed);
  explicit OpenVlaModel(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace vla::openvla
