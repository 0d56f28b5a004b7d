// VLA-Cache's layer machinery (B.5) and the layer mapping for small models.
#include "selection/layer_reuse.h"

#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace vla::selection {
namespace {

using ::testing::DoubleNear;
using ::testing::ElementsAre;

TEST(MapLayerTest, IdentityOn32LayersClampedOnSmallModels) {
  EXPECT_EQ(MapLayer(15, 32), 15);
  EXPECT_EQ(MapLayer(2, 32), 2);
  EXPECT_EQ(MapLayer(2, 4), 2);
  EXPECT_EQ(MapLayer(6, 4), 3);
  EXPECT_EQ(MapLayer(15, 2), 1);
  EXPECT_EQ(MapLayer(0, 2), 0);
}

TEST(LayerReuseRatiosTest, HandComputedWithDamping) {
  // E = (3, 1, 2, 0.5): min 0.5, range 2.5 -> N = (1, 0.2, 0.6, 0) -> r = (0, 0.8, 0.4, 1).
  // Damping 0.55: r1 = 0 + 0.55 * 0.8 = 0.44; r2 = 0.4 < 0.44 kept; r3 = 0.4 + 0.55 * 0.6 = 0.73.
  const std::vector<double> e = {3.0, 1.0, 2.0, 0.5};
  EXPECT_THAT(LayerReuseRatios(e, 0.55),
              ElementsAre(DoubleNear(0.0, 1e-9), DoubleNear(0.44, 1e-9), DoubleNear(0.4, 1e-9),
                          DoubleNear(0.73, 1e-9)));
  // growth 1: no damping; growth 0: increases are flattened.
  EXPECT_THAT(LayerReuseRatios(e, 1.0), ElementsAre(DoubleNear(0.0, 1e-9), DoubleNear(0.8, 1e-9),
                                                    DoubleNear(0.4, 1e-9), DoubleNear(1.0, 1e-9)));
  EXPECT_THAT(LayerReuseRatios(e, 0.0), ElementsAre(DoubleNear(0.0, 1e-9), DoubleNear(0.0, 1e-9),
                                                    DoubleNear(0.0, 1e-9), DoubleNear(0.0, 1e-9)));
  EXPECT_TRUE(LayerReuseRatios({}, 0.55).empty());
}

TEST(LayerReuseRatiosTest, EqualEntropiesGiveFullReuse) {
  // max - min = 0: N = 0 / 1e-10 = 0, r = 1 everywhere.
  EXPECT_THAT(LayerReuseRatios(std::vector<double>{2.0, 2.0, 2.0}, 0.55),
              ElementsAre(1.0, 1.0, 1.0));
}

// The reuse list 100, 101, ..., 100 + n - 1.
std::vector<int> List(int n) {
  std::vector<int> v(n);
  for (int i = 0; i < n; ++i) v[i] = 100 + i;
  return v;
}

TEST(AssignLayerAdaptiveReuseTest, RunningMaxPrefix) {
  // r = (0, 0.44, 0.4, 0.73); pruning layers {2,6,9,11} mapped on 4 layers -> {2,3,3,3}.
  // n = 37: layer 2 k = floor(0.4 * 37) = 14; layer 3 k = floor(0.73 * 37) = 27.
  const std::vector<double> r = {0.0, 0.44, 0.4, 0.73};
  const std::vector<int> layers = {2, 3, 3, 3};
  TokenPlan plan;
  AssignLayerAdaptiveReuse(List(37), r, layers, plan);
  for (int i = 0; i < 37; ++i) {
    const int expected = i < 14 ? 2 : (i < 27 ? 3 : kNever);
    EXPECT_EQ(plan.skip_from[100 + i], expected) << "list entry " << i;
    if (expected != kNever) EXPECT_EQ(plan.mode[100 + i], SkipMode::kReuse);
  }
  EXPECT_EQ(plan.NumSkipped(), 27);
  EXPECT_EQ(plan.skip_from[0], kNever);
}

TEST(AssignLayerAdaptiveReuseTest, AtLeastOneAndNeverShrinks) {
  // Layer 1 r = 0 -> max(1, 0) = 1 token; layer 2 r = 0.5 -> 5 of 10; layer 3 r = 0.2 -> 2 < 5:
  // nothing changes (the count is a running maximum).
  const std::vector<double> r = {1.0, 0.0, 0.5, 0.2};
  const std::vector<int> layers = {1, 2, 3};
  TokenPlan plan;
  AssignLayerAdaptiveReuse(List(10), r, layers, plan);
  EXPECT_EQ(plan.skip_from[100], 1);
  for (int i = 1; i < 5; ++i) EXPECT_EQ(plan.skip_from[100 + i], 2);
  for (int i = 5; i < 10; ++i) EXPECT_EQ(plan.skip_from[100 + i], kNever);
  TokenPlan empty;
  AssignLayerAdaptiveReuse({}, r, layers, empty);
  EXPECT_TRUE(empty.IsFull());
}

}  // namespace
}  // namespace vla::selection
