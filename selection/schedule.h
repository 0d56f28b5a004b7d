// Budget schedule, top-k and the set algebra of VLA-InfoEntropy (eqs. 7-8).
#pragma once

#include <span>
#include <vector>

namespace vla::selection {

struct KSplit {
  int k_vis = 0;   // tokens chosen by visual entropy
  int k_attn = 0;  // tokens chosen by attention information
  bool operator==(const KSplit&) const = default;
};

// Eq. 7 in integer form (A.9 item 7): t_c = clamp(t, 0, T),
// k_attn = k1 + floor((k2 - k1) t_c / T), k_vis = k2 - ceil((k2 - k1) t_c / T).
// Equal to floor(k2 - (k2-k1) alpha), floor(k1 + (k2-k1) alpha) with alpha = min(max(t/T,0),1).
// Precondition: T >= 1 (ValidatePolicyParams checks it); T <= 0 is treated as alpha = 1.
KSplit Schedule(int t, int k1, int k2, int T);

// Indices of the k largest scores, in rank order: stable descending sort, ties to the lower
// index; NaN ranks below every number. k is clamped to [0, scores.size()].
std::vector<int> TopK(std::span<const float> scores, int k);
std::vector<int> TopK(std::span<const double> scores, int k);

// Eq. 8: Top_{k_vis}(visual entropy) U Top_{k_attn}(attention information), ascending index.
// No back-filling when the two overlap (A.9 item 11).
std::vector<int> ImportantSet(std::span<const float> visual_entropy,
                              std::span<const double> attention_information, KSplit split);

// Elements of `from` (kept in their order) that are not in `remove`. Indices in [0, 256).
std::vector<int> SetMinus(std::span<const int> from, std::span<const int> remove);

}  // namespace vla::selection
