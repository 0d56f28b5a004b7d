// Geometry constants shared by the selection module and the TokenPlan, the one output type
// every policy produces.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <vector>

namespace vla::selection {

// OpenVLA's processed frame: 224x224 RGB uint8, HWC row-major. It is cut into a 16x16 grid of
// 14x14 patches; patch k = 16 * row + col is visual token k and sits at LLM position k + 1
// (position 0 is BOS, positions 257..N-1 are the prompt text).
inline constexpr int kImageSide = 224;
inline constexpr int kPatchSide = 14;
inline constexpr int kGridSide = kImageSide / kPatchSide;       // 16
inline constexpr int kNumVisualTokens = kGridSide * kGridSide;  // 256
inline constexpr int kPatchPixels = kPatchSide * kPatchSide;    // 196
inline constexpr std::size_t kFrameBytes = std::size_t{kImageSide} * kImageSide * 3;
inline constexpr std::size_t kGreyBytes = std::size_t{kImageSide} * kImageSide;
// LLM position of visual token 0.
inline constexpr int kFirstVisualPosition = 1;
// LLM position of the first text token.
inline constexpr int kFirstTextPosition = kFirstVisualPosition + kNumVisualTokens;  // 257

// "This token is computed in every layer".
inline constexpr int kNever = std::numeric_limits<int>::max();

// What happens to a visual token from its skip layer on.
enum class SkipMode : std::uint8_t {
  // Not computed (no Q/K/V projection, attention, O-projection, MLP or norms); the K/V the
  // session cache holds for it at those layers (the previous step's, or older) stay in place
  // and every query of this step, prefill and decode, attends to them (VLA-Cache, eq. 1).
  kReuse,
  // Not computed and removed from the key set of every query at those layers, in the prefill
  // and in the 6 decode passes of this step (FastV, SparseVLM). The cache entries at those
  // layers are left unspecified and must not be read by a later step.
  kDrop,
};

// One pruning decision that the engine has to take during the current prefill (FastV and
// SparseVLM read the attention of the step being computed). After computing decoder layer
// `decision_layer`, the engine passes the head-mean attention probabilities of the plan's
// decision rows to ApplyInStepDecision (pruning.h), which marks every visual token that is not
// among the top `keep` still-computed tokens as kDrop from `drop_layer` = decision_layer + 1.
struct PruneStage {
  int decision_layer = 0;
  int drop_layer = 0;
  int keep = 0;
  bool applied = false;
  bool operator==(const PruneStage&) const = default;
};

// Diagnostics for stats and overlay pictures. Indices are visual token indices 0..255.
struct PlanDiagnostics {
  std::vector<int> static_set;     // descending similarity (ties: lower index)
  std::vector<int> important_set;  // ascending index; eq. 8 union, or VLA-Cache's top-120
  std::vector<int> reuse_set;      // static \ important, in the order reuse layers were handed out
  int k_vis = 0;                   // eq. 7 split actually used (0 for non-InfoEntropy policies)
  int k_attn = 0;
};

// The per-step plan for the 256 visual tokens. BOS and text positions are always computed.
// An empty plan (every skip_from == kNever, no stages) is a full prefill.
struct TokenPlan {
  TokenPlan() {
    skip_from.fill(kNever);
    mode.fill(SkipMode::kReuse);
  }

  // skip_from[i]: first decoder layer that does NOT compute visual token i (LLM position i+1);
  // layers [0, skip_from[i]) compute it. kNever: computed in every layer.
  std::array<int, kNumVisualTokens> skip_from;
  // mode[i]: meaningful only when skip_from[i] != kNever.
  std::array<SkipMode, kNumVisualTokens> mode;

  // In-step pruning still to be applied by the engine during the prefill, in layer order.
  std::vector<PruneStage> stages;
  // Text rows (0-based within the |W| text positions, i.e. LLM position 257 + row) whose
  // attention the stages read, in the row order ApplyInStepDecision expects.
  std::vector<int> decision_rows;
  // SparseVLM in-step: decision_rows are the raters of this step's input embeddings, still to
  // be set by ApplyInStepRaters (pruning.h) before the first stage is applied.
  bool raters_pending = false;

  PlanDiagnostics diagnostics;

  // True when nothing is skipped and no stage is pending (unapplied).
  bool IsFull() const;
  // Number of visual tokens with skip_from != kNever.
  int NumSkipped() const;
  // Number of visual tokens not computed at `layer` with the given mode.
  int NumSkippedAt(int layer, SkipMode m) const;
  // Marks token i as skipped from `layer` on with mode m (keeps an earlier skip layer).
  void Skip(int token, int layer, SkipMode m);
};

}  // namespace vla::selection
