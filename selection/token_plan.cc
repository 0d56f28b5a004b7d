#include "selection/token_plan.h"

#include <algorithm>

namespace vla::selection {

bool TokenPlan::IsFull() const {
  return NumSkipped() == 0 &&
         std::none_of(stages.begin(), stages.end(), [](const PruneStage& s) { return !s.applied; });
}

int TokenPlan::NumSkipped() const {
  return static_cast<int>(
      std::count_if(skip_from.begin(), skip_from.end(), [](int l) { return l != kNever; }));
}

int TokenPlan::NumSkippedAt(int layer, SkipMode m) const {
  int n = 0;
  for (int i = 0; i < kNumVisualTokens; ++i) {
    if (skip_from[i] <= layer && mode[i] == m) ++n;
  }
  return n;
}

void TokenPlan::Skip(int token, int layer, SkipMode m) {
  if (layer >= skip_from[token]) return;
  skip_from[token] = layer;
  mode[token] = m;
}

}  // namespace vla::selection
