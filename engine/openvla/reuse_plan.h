// What the prefill recomputes: the engine side of a token-reuse policy (design.md §3).
#pragma once

#include <cstdint>
#include <limits>
#include <vector>

namespace vla::openvla {

inline constexpr int kNumVisualTokens = 256;
inline constexpr int kNeverStops = std::numeric_limits<int>::max();

// Per visual token i (prompt position i + 1): from layer `stop_layer[i]` on, the token is not
// computed (no Q/K/V projection, attention, MLP). From that layer its keys/values are either the
// previous step's cached entries (`drop[i] == 0`, KV reuse) or removed from every query's
// visible keys for this step (`drop[i] == 1`, token pruning). BOS and all text positions are
// always computed. An empty plan (no entries) is a full prefill.
struct ReusePlan {
  std::vector<int> stop_layer;  // size 0 or kNumVisualTokens; kNeverStops = computed everywhere
  std::vector<uint8_t> drop;    // size 0 or kNumVisualTokens

  bool empty() const { return stop_layer.empty(); }
  // Visual tokens not computed in the last layer (reused or dropped at some depth).
  int NumAffected() const {
    int n = 0;
    for (int s : stop_layer) n += s != kNeverStops;
    return n;
  }
};

// Which statistics the prefill captures for the next step's policy. The attention ones are
// computed for the text query rows only (positions after the image), never the full prompt map.
struct AttentionCapture {
  bool text_to_vision_mean = false;  // mean over all layers and heads, [|W| x 256]
  std::vector<int> layers;           // head-mean text→vision [|W| x 256] of these layers
  bool layer_entropy = false;        // per layer: mean over text rows of the entropy of the
                                     // head-averaged distribution over all visible keys
  bool last_row_layers = false;      // for `layers`: also the last text row's head-mean [256]
  bool input_embeddings = false;     // the item's input rows (AttentionStats::visual_embeds)
};

struct AttentionStats {
  int num_text = 0;                                // |W|
  std::vector<float> text_to_vision_mean;          // num_text x 256
  std::vector<int> layers;                         // as requested
  std::vector<std::vector<float>> layer_text_to_vision;  // per requested layer, num_text x 256
  std::vector<float> layer_entropy;                // num_layers (empty unless requested)
  // input_embeddings: host copies of the prefill's input rows, row-major: the projector's
  // visual rows [256 x hidden] and the text embeddings after BOS [|W| x hidden].
  std::vector<float> visual_embeds, text_embeds;
};

}  // namespace vla::openvla
