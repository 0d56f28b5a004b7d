#include "selection/schedule.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <numeric>

#include "selection/token_plan.h"

namespace vla::selection {
namespace {

// floor(a / b) and ceil(a / b) for b > 0 and any sign of a.
long long FloorDiv(long long a, long long b) { return a / b - ((a % b != 0) && (a < 0)); }
long long CeilDiv(long long a, long long b) { return a / b + ((a % b != 0) && (a > 0)); }

template <typename T>
std::vector<int> TopKImpl(std::span<const T> scores, int k) {
  const int n = static_cast<int>(scores.size());
  k = std::clamp(k, 0, n);
  std::vector<int> idx(n);
  std::iota(idx.begin(), idx.end(), 0);
  // Strict weak order: numbers descending, NaN after every number; stability breaks ties.
  auto before = [&](int a, int b) {
    const bool na = std::isnan(scores[a]), nb = std::isnan(scores[b]);
    if (na || nb) return !na && nb;
    return scores[a] > scores[b];
  };
  std::stable_sort(idx.begin(), idx.end(), before);
  idx.resize(k);
  return idx;
}

}  // namespace

KSplit Schedule(int t, int k1, int k2, int T) {
  if (T <= 0) return {k1, k2};
  const long long tc = std::clamp(t, 0, T);
  const long long num = static_cast<long long>(k2 - k1) * tc;
  return {static_cast<int>(k2 - CeilDiv(num, T)), static_cast<int>(k1 + FloorDiv(num, T))};
}

std::vector<int> TopK(std::span<const float> scores, int k) { return TopKImpl(scores, k); }
std::vector<int> TopK(std::span<const double> scores, int k) { return TopKImpl(scores, k); }

std::vector<int> ImportantSet(std::span<const float> visual_entropy,
                              std::span<const double> attention_information, KSplit split) {
  std::array<bool, kNumVisualTokens> in{};
  for (int i : TopK(visual_entropy, split.k_vis)) in[i] = true;
  for (int i : TopK(attention_information, split.k_attn)) in[i] = true;
  std::vector<int> out;
  for (int i = 0; i < kNumVisualTokens; ++i) {
    if (in[i]) out.push_back(i);
  }
  return out;
}

std::vector<int> SetMinus(std::span<const int> from, std::span<const int> remove) {
  std::array<bool, kNumVisualTokens> removed{};
  for (int i : remove) removed[i] = true;
  std::vector<int> out;
  for (int i : from) {
    if (!removed[i]) out.push_back(i);
  }
  return out;
}

}  // namespace vla::selection
