// The policy kinds. What each one is (name, wire name, family, statistics, plan) is one row of
// the table in policy.cc; policy.h says how to read it.
#pragma once

#include <array>
#include <cstdint>
#include <initializer_list>

namespace vla::selection {

enum class PolicyKind {
  kNone,              // full prefill every step
  kInfoEntropy,       // VLA-InfoEntropy (Part A), eq. 7 schedule
  kVisualEntropy,     // Table 2 ablation: visual entropy only (100, 0)
  kAttentionEntropy,  // Table 2 ablation: attention information only (0, 100)
  kStaticCombined,    // Table 2 ablation: fixed alpha = 0.5, (50, 50)
  kVlaCache,          // VLA-Cache (Part B)
  kFastV,             // FastV (C.1), in-step pruning
  kSparseVlm,         // SparseVLM v1.5 without recycling (C.2), in-step pruning
};

inline constexpr std::array<PolicyKind, 8> kAllPolicyKinds = {
    PolicyKind::kNone,           PolicyKind::kInfoEntropy,
    PolicyKind::kVisualEntropy,  PolicyKind::kAttentionEntropy,
    PolicyKind::kStaticCombined, PolicyKind::kVlaCache,
    PolicyKind::kFastV,          PolicyKind::kSparseVlm};

// A set of policy kinds (the readers of a knob).
class PolicySet {
 public:
  constexpr PolicySet(std::initializer_list<PolicyKind> kinds) {
    for (PolicyKind k : kinds) bits_ |= Bit(k);
  }
  constexpr bool contains(PolicyKind k) const { return (bits_ & Bit(k)) != 0; }

 private:
  static constexpr uint32_t Bit(PolicyKind k) { return uint32_t{1} << static_cast<int>(k); }
  uint32_t bits_ = 0;
};

// The policies that reuse cached K/V across steps.
inline constexpr PolicySet kReusePolicies = {PolicyKind::kInfoEntropy, PolicyKind::kVisualEntropy,
                                             PolicyKind::kAttentionEntropy,
                                             PolicyKind::kStaticCombined, PolicyKind::kVlaCache};

}  // namespace vla::selection
