// Eq. 7 schedule, TopK, eq. 8 important set and the reuse-set difference.
#include "selection/schedule.h"

#include <cmath>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAre;
using ::testing::IsEmpty;

TEST(ScheduleTest, PaperTableA6) {
  // k1 = 40, k2 = 60, T = 100.
  EXPECT_EQ(Schedule(0, 40, 60, 100), (KSplit{60, 40}));
  EXPECT_EQ(Schedule(1, 40, 60, 100), (KSplit{59, 40}));
  EXPECT_EQ(Schedule(5, 40, 60, 100), (KSplit{59, 41}));
  EXPECT_EQ(Schedule(25, 40, 60, 100), (KSplit{55, 45}));
  EXPECT_EQ(Schedule(50, 40, 60, 100), (KSplit{50, 50}));  // T/2
  EXPECT_EQ(Schedule(75, 40, 60, 100), (KSplit{45, 55}));
  EXPECT_EQ(Schedule(99, 40, 60, 100), (KSplit{40, 59}));
  EXPECT_EQ(Schedule(100, 40, 60, 100), (KSplit{40, 60}));  // T
  EXPECT_EQ(Schedule(500, 40, 60, 100), (KSplit{40, 60}));  // alpha clipped to 1
  EXPECT_EQ(Schedule(-3, 40, 60, 100), (KSplit{60, 40}));   // alpha clipped to 0
}

TEST(ScheduleTest, BudgetIsK1PlusK2OnMultiplesOfFiveElseOneLess) {
  for (int t = 0; t <= 150; ++t) {
    const KSplit s = Schedule(t, 40, 60, 100);
    EXPECT_EQ(s.k_vis + s.k_attn, (t % 5 == 0 || t >= 100) ? 100 : 99) << "t = " << t;
  }
}

TEST(ScheduleTest, MatchesFloatingFormWhenK2BelowK1) {
  // floor(k2 - (k2-k1) a) and floor(k1 + (k2-k1) a) with k1 = 60, k2 = 40, a = 0.01:
  // floor(40.2) = 40 and floor(59.8) = 59.
  EXPECT_EQ(Schedule(1, 60, 40, 100), (KSplit{40, 59}));
  EXPECT_EQ(Schedule(100, 60, 40, 100), (KSplit{60, 40}));
}

TEST(TopKTest, StableTiesToLowerIndex) {
  const std::vector<float> s = {1.0f, 3.0f, 3.0f, 2.0f, 3.0f};
  EXPECT_THAT(TopK(s, 3), ElementsAre(1, 2, 4));
  EXPECT_THAT(TopK(s, 4), ElementsAre(1, 2, 4, 3));
  EXPECT_THAT(TopK(s, 0), IsEmpty());
  EXPECT_THAT(TopK(s, -2), IsEmpty());
  EXPECT_THAT(TopK(s, 99), ElementsAre(1, 2, 4, 3, 0));
  const std::vector<float> zeros(6, 0.0f);
  EXPECT_THAT(TopK(zeros, 3), ElementsAre(0, 1, 2));
}

TEST(TopKTest, NanRanksLastAndDoubleOverloadAgrees) {
  const std::vector<double> s = {NAN, 0.5, -1.0, NAN, 0.5};
  EXPECT_THAT(TopK(s, 5), ElementsAre(1, 4, 2, 0, 3));
}

TEST(ImportantSetTest, UnionWithoutBackfill) {
  std::vector<float> vis(256, 0.0f);
  std::vector<double> info(256, 0.0);
  vis[10] = 0.9f;
  vis[20] = 0.8f;
  vis[30] = 0.7f;
  info[20] = 1e-7;  // overlaps with the visual top-2
  info[40] = 2e-7;
  // Top_2(vis) = {10, 20}, Top_2(info) = {40, 20}: union of 3, not back-filled to 4.
  EXPECT_THAT(ImportantSet(vis, info, {2, 2}), ElementsAre(10, 20, 40));
  EXPECT_THAT(ImportantSet(vis, info, {0, 0}), IsEmpty());
  // Ties among the zeros go to the lowest indices.
  EXPECT_THAT(ImportantSet(vis, info, {4, 0}), ElementsAre(0, 10, 20, 30));
}

TEST(SetMinusTest, KeepsOrderOfFirstOperand) {
  const std::vector<int> from = {9, 3, 7, 1, 5};
  const std::vector<int> remove = {7, 2, 9};
  EXPECT_THAT(SetMinus(from, remove), ElementsAre(3, 1, 5));
  EXPECT_THAT(SetMinus(from, {}), ElementsAre(9, 3, 7, 1, 5));
}

}  // namespace
}  // namespace vla::selection
