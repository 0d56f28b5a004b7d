// max |a - b| / max |b| (max |a - b| where b is all zero), the tests' relative difference of two
// logit or activation vectors; sizes must agree (a gtest failure otherwise).
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace vla::test {

inline double RelDiff(const std::vector<float>& a, const std::vector<float>& b) {
  EXPECT_EQ(a.size(), b.size());
  double num = 0, den = 0;
  for (size_t i = 0; i < std::min(a.size(), b.size()); ++i) {
    num = std::max(num, static_cast<double>(std::fabs(a[i] - b[i])));
    den = std::max(den, static_cast<double>(std::fabs(b[i])));
  }
  return den == 0 ? num : num / den;
}

}  // namespace vla::test
