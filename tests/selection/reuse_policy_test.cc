// Reuse policies end to end: InfoEntropy and its ablations (eq. 8) and VLA-Cache (B.3-B.5).
#include <set>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "selection/policy.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAreArray;
using ::testing::HasSubstr;

void SetPixel(std::vector<std::uint8_t>& f, int k, int py, int px, std::uint8_t v) {
  const int y = (k / 16) * 14 + py, x = (k % 16) * 14 + px;
  std::uint8_t* p = &f[(static_cast<std::size_t>(y) * 224 + x) * 3];
  p[0] = p[1] = p[2] = v;
}

// Grey 90 everywhere; patches 200..219 have their right half at 200 (entropy 1/8), every other
// patch has entropy 0.
std::vector<std::uint8_t> SceneFrame() {
  std::vector<std::uint8_t> f(kFrameBytes, 90);
  for (int k = 200; k < 220; ++k) {
    for (int py = 0; py < 14; ++py) {
      for (int px = 7; px < 14; ++px) SetPixel(f, k, py, px, 200);
    }
  }
  return f;
}

// |W| = 2: row 0 all zero, row 1 = 0.5 on tokens 100..139. Information I > 0 exactly there; 0
// (uniform q) elsewhere.
std::vector<float> SceneAttention() {
  std::vector<float> a(2 * 256, 0.0f);
  for (int i = 100; i < 140; ++i) a[256 + i] = 0.5f;
  return a;
}

std::vector<int> Range(int lo, int hi) {  // [lo, hi)
  std::vector<int> v;
  for (int i = lo; i < hi; ++i) v.push_back(i);
  return v;
}

// Reuse set computed independently: static set 0..129 (identical frames) minus `important`.
std::vector<int> StaticMinus(const std::set<int>& important) {
  std::vector<int> v;
  for (int i = 0; i < 130; ++i) {
    if (!important.count(i)) v.push_back(i);
  }
  return v;
}

std::set<int> Union(std::initializer_list<std::vector<int>> parts) {
  std::set<int> s;
  for (const auto& p : parts) s.insert(p.begin(), p.end());
  return s;
}

class ReusePolicyTest : public ::testing::Test {
 protected:
  ReusePolicyTest() : frame_(SceneFrame()), attention_(SceneAttention()) {
    params_.layer_adaptive = false;  // every reuse token from reuse_start_layer = 2
    in_.t = 1;
    in_.prev_rgb = frame_;
    in_.cur_rgb = frame_;
    in_.num_layers = 32;
    in_.num_text = 2;
    in_.mean_text_to_vision = attention_;
  }

  // Runs `kind` and checks: static set 0..129, reuse set == expected (ascending), every reuse
  // token skipped from layer `layer` with kReuse, every other token computed in all layers.
  TokenPlan ExpectReuse(PolicyKind kind, const std::vector<int>& expected, int layer = 2) {
    absl::StatusOr<TokenPlan> plan = MakeTokenPlan(kind, params_, in_);
    EXPECT_TRUE(plan.ok()) << plan.status();
    if (!plan.ok()) return {};
    EXPECT_THAT(plan->diagnostics.static_set, ElementsAreArray(Range(0, 130)));
    EXPECT_THAT(plan->diagnostics.reuse_set, ElementsAreArray(expected));
    const std::set<int> reuse(expected.begin(), expected.end());
    for (int i = 0; i < 256; ++i) {
      if (reuse.count(i)) {
        EXPECT_EQ(plan->skip_from[i], layer) << "token " << i;
        EXPECT_EQ(plan->mode[i], SkipMode::kReuse) << "token " << i;
      } else {
        EXPECT_EQ(plan->skip_from[i], kNever) << "token " << i;
      }
    }
    EXPECT_TRUE(plan->stages.empty());
    return *plan;
  }

  std::vector<std::uint8_t> frame_;
  std::vector<float> attention_;
  PolicyParams params_;
  StepInputs in_;
};

TEST_F(ReusePolicyTest, FirstStepAndMissingPreviousFrameGiveFullPlans) {
  for (PolicyKind k : kAllPolicyKinds) {
    if (!IsReusePolicy(k)) continue;
    in_.t = 0;
    absl::StatusOr<TokenPlan> plan = MakeTokenPlan(k, params_, in_);
    ASSERT_TRUE(plan.ok()) << PolicyName(k) << ": " << plan.status();
    EXPECT_TRUE(plan->IsFull()) << PolicyName(k);
    in_.t = 3;
    in_.prev_rgb = {};
    plan = MakeTokenPlan(k, params_, in_);
    ASSERT_TRUE(plan.ok()) << PolicyName(k);
    EXPECT_TRUE(plan->IsFull()) << PolicyName(k);
    in_.prev_rgb = frame_;
  }
  absl::StatusOr<TokenPlan> none = MakeTokenPlan(PolicyKind::kNone, params_, in_);
  ASSERT_TRUE(none.ok());
  EXPECT_TRUE(none->IsFull());
}

TEST_F(ReusePolicyTest, InfoEntropyAtStepOne) {
  // Schedule(1) = (59, 40). Top-59 entropy: the 20 textured patches, then ties 0..38.
  // Top-40 information: 100..139. Reuse = 0..129 minus that = 39..99 (61 tokens).
  const std::set<int> important = Union({Range(200, 220), Range(0, 39), Range(100, 140)});
  const std::vector<int> expected = StaticMinus(important);
  ASSERT_EQ(expected, Range(39, 100));
  TokenPlan plan = ExpectReuse(PolicyKind::kInfoEntropy, expected);
  EXPECT_EQ(plan.diagnostics.k_vis, 59);
  EXPECT_EQ(plan.diagnostics.k_attn, 40);
  EXPECT_THAT(plan.diagnostics.important_set,
              ElementsAreArray(std::vector<int>(important.begin(), important.end())));
}

TEST_F(ReusePolicyTest, InfoEntropyAfterTheScheduleEnds) {
  // t >= T: (40, 60). Entropy top-40 = 200..219 + 0..19; information top-60 = 100..139 +
  // 0..19. Reuse = 20..99.
  in_.t = 250;
  ExpectReuse(PolicyKind::kInfoEntropy,
              StaticMinus(Union({Range(200, 220), Range(0, 20), Range(100, 140)})));
}

TEST_F(ReusePolicyTest, AblationsUseTheirFixedSplits) {
  // visual only (100, 0): 200..219 + 0..79 important -> reuse 80..129; needs no attention.
  in_.mean_text_to_vision = {};
  ExpectReuse(PolicyKind::kVisualEntropy, Range(80, 130));
  in_.mean_text_to_vision = attention_;
  // attention only (0, 100): 100..139 + 0..59 -> reuse 60..99.
  ExpectReuse(PolicyKind::kAttentionEntropy, Range(60, 100));
  // static combination (50, 50): 200..219 + 0..29 and 100..139 + 0..9 -> reuse 30..99.
  ExpectReuse(PolicyKind::kStaticCombined, Range(30, 100));
}

TEST_F(ReusePolicyTest, ReuseStartLayerIsMappedOnSmallModels) {
  params_.reuse_start_layer = 0;  // eq. 1 read literally
  ExpectReuse(PolicyKind::kInfoEntropy, Range(39, 100), 0);
  params_.reuse_start_layer = 2;
  in_.num_layers = 2;  // layer 2 -> min(2, 1) = 1
  ExpectReuse(PolicyKind::kInfoEntropy, Range(39, 100), 1);
}

TEST_F(ReusePolicyTest, LayerAdaptiveOnFourLayers) {
  // E = (3, 1, 2, 0.5) -> r = (0, 0.44, 0.4, 0.73); pruning layers {2,6,9,11} -> {2,3,3,3}.
  // Reuse list 39..99 (n = 61): layer 2 gets floor(0.4 * 61) = 24 -> 39..62, layer 3
  // floor(0.73 * 61) = 44 -> 63..82, 83..99 are computed everywhere.
  params_.layer_adaptive = true;
  in_.num_layers = 4;
  const std::vector<double> e = {3.0, 1.0, 2.0, 0.5};
  in_.layer_entropies = e;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kInfoEntropy, params_, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  for (int i = 0; i < 256; ++i) {
    const int expected = (i >= 39 && i < 63) ? 2 : (i >= 63 && i < 83) ? 3 : kNever;
    EXPECT_EQ(plan->skip_from[i], expected) << "token " << i;
  }
  EXPECT_EQ(plan->NumSkippedAt(2, SkipMode::kReuse), 24);
  EXPECT_EQ(plan->NumSkippedAt(3, SkipMode::kReuse), 44);

  in_.layer_entropies = {};
  absl::Status s = MakeTokenPlan(PolicyKind::kInfoEntropy, params_, in_).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()), HasSubstr("layer_entropies"));
}

TEST_F(ReusePolicyTest, ChangedPatchIsNotStatic) {
  std::vector<std::uint8_t> cur = frame_;
  for (int py = 0; py < 7; ++py) {
    for (int px = 0; px < 14; ++px) SetPixel(cur, 60, py, px, 0);  // cosine 1/sqrt(2)
  }
  in_.cur_rgb = cur;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kInfoEntropy, params_, in_);
  ASSERT_TRUE(plan.ok());
  std::vector<int> expected_static = Range(0, 131);
  expected_static.erase(expected_static.begin() + 60);
  EXPECT_THAT(plan->diagnostics.static_set, ElementsAreArray(expected_static));
  EXPECT_EQ(plan->skip_from[60], kNever);
}

TEST_F(ReusePolicyTest, MissingAttentionIsAnError) {
  in_.mean_text_to_vision = {};
  absl::Status s = MakeTokenPlan(PolicyKind::kInfoEntropy, params_, in_).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()), HasSubstr("mean_text_to_vision"));
  in_.mean_text_to_vision = attention_;
  in_.num_text = 3;  // size mismatch
  EXPECT_FALSE(MakeTokenPlan(PolicyKind::kAttentionEntropy, params_, in_).ok());
  in_.num_text = 2;
  in_.cur_rgb = std::span<const std::uint8_t>(frame_).first(1000);
  EXPECT_FALSE(MakeTokenPlan(PolicyKind::kInfoEntropy, params_, in_).ok());
}

// VLA-Cache: prev grey 90; cur = prev with patches 130..255 half black (not static) and one
// black pixel in patch 125 (cosine sqrt(585/588) = 0.99745, static but last). Layer-15
// relevance is highest on 0..119 -> top-120 = 0..119 -> reuse = 120..129.
class VlaCacheTest : public ::testing::Test {
 protected:
  VlaCacheTest() : prev_(kFrameBytes, 90), cur_(prev_), layer15_(3 * 256) {
    for (int k = 130; k < 256; ++k) {
      for (int py = 0; py < 7; ++py) {
        for (int px = 0; px < 14; ++px) SetPixel(cur_, k, py, px, 0);
      }
    }
    SetPixel(cur_, 125, 3, 3, 0);
    // Tokens 0..119 score 0.5 + a permutation of 0..119 / 1000 (so TopK's rank order is not
    // the index order), the others below 0.03; row 1 is twice row 0 and row 2 zero.
    for (int i = 0; i < 256; ++i) {
      const float v = i < 120 ? 0.5f + static_cast<float>((i * 37) % 120) / 1000
                              : static_cast<float>(255 - i) / 10000;
      layer15_[i] = v;
      layer15_[256 + i] = 2 * v;
    }
    // E[l] = l: r = 1 - l/31 falls with depth, so no damping; r[2] = 29/31 -> floor(9.35) = 9
    // tokens from layer 2; r[6], r[9], r[11] give fewer, so nothing more (running max).
    for (int l = 0; l < 32; ++l) entropies_.push_back(l);
    in_.t = 7;
    in_.prev_rgb = prev_;
    in_.cur_rgb = cur_;
    in_.num_layers = 32;
    in_.num_text = 3;
    in_.layer_text_to_vision = {{15, layer15_}};
    in_.layer_entropies = entropies_;
  }

  std::vector<std::uint8_t> prev_, cur_;
  std::vector<float> layer15_;
  std::vector<double> entropies_;
  StepInputs in_;
  PolicyParams params_;
};

TEST_F(VlaCacheTest, StaticMinusTop120WithLayerAdaptivePrefix) {
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kVlaCache, params_, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  std::vector<int> expected_static = Range(0, 130);
  expected_static.erase(expected_static.begin() + 125);
  expected_static.push_back(125);
  EXPECT_THAT(plan->diagnostics.static_set, ElementsAreArray(expected_static));
  EXPECT_THAT(plan->diagnostics.important_set, ElementsAreArray(Range(0, 120)));
  EXPECT_THAT(plan->diagnostics.reuse_set, ElementsAreArray(Range(120, 130)));
  for (int i = 0; i < 256; ++i) {
    EXPECT_EQ(plan->skip_from[i], (i >= 120 && i < 129) ? 2 : kNever) << "token " << i;
  }
}

TEST_F(VlaCacheTest, SimilarityOrderDeviationPicksTheLeastStaticLast) {
  params_.reuse_order = ReuseOrder::kSimilarityDescending;
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kVlaCache, params_, in_);
  ASSERT_TRUE(plan.ok());
  EXPECT_THAT(plan->diagnostics.reuse_set,
              ElementsAreArray({120, 121, 122, 123, 124, 126, 127, 128, 129, 125}));
  EXPECT_EQ(plan->skip_from[129], 2);
  EXPECT_EQ(plan->skip_from[125], kNever);
}

TEST_F(VlaCacheTest, RelevanceLayerIsMappedAndRequired) {
  in_.num_layers = 2;
  in_.layer_entropies = std::span<const double>(entropies_).first(2);
  absl::Status s = MakeTokenPlan(PolicyKind::kVlaCache, params_, in_).status();
  EXPECT_THAT(std::string(s.message()), HasSubstr("attention of layer 1"));
  in_.layer_text_to_vision = {{1, layer15_}};
  absl::StatusOr<TokenPlan> plan = MakeTokenPlan(PolicyKind::kVlaCache, params_, in_);
  ASSERT_TRUE(plan.ok()) << plan.status();
  // E = (0, 1) -> r = (1, 0); pruning layers all map to 1: max(1, floor(0)) = 1 token.
  EXPECT_EQ(plan->NumSkipped(), 1);
  EXPECT_EQ(plan->skip_from[120], 1);
}

}  // namespace
}  // namespace vla::selection
