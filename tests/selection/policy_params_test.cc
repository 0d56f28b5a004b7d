// Policy names, parameter defaults and validation, and the statistics each policy asks for.
#include <set>
#include <string>
#include <string_view>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "selection/policy.h"

namespace vla::selection {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;
using ::testing::IsEmpty;

TEST(PolicyNameTest, RoundTripsEveryKind) {
  const std::vector<std::string> names = {
      "none",      "infoentropy", "visual_entropy", "attention_entropy", "static_combined",
      "vla_cache", "fastv",       "sparsevlm"};
  ASSERT_EQ(names.size(), kAllPolicyKinds.size());
  for (std::size_t i = 0; i < names.size(); ++i) {
    EXPECT_EQ(PolicyName(kAllPolicyKinds[i]), names[i]);
    absl::StatusOr<PolicyKind> k = ParsePolicyKind(names[i]);
    ASSERT_TRUE(k.ok()) << k.status();
    EXPECT_EQ(*k, kAllPolicyKinds[i]);
  }
}

TEST(PolicyNameTest, UnknownNameListsTheAcceptedOnes) {
  absl::Status s = ParsePolicyKind("InfoEntropy").status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()), HasSubstr("\"InfoEntropy\""));
  EXPECT_THAT(std::string(s.message()), HasSubstr("none, infoentropy, visual_entropy"));
  EXPECT_FALSE(ParsePolicyKind("").ok());
}

TEST(PolicyParamsTest, DefaultsAreThePapers) {
  const PolicyParams p;
  EXPECT_EQ(p.k1, 40);
  EXPECT_EQ(p.k2, 60);
  EXPECT_EQ(p.schedule_steps, 100);
  EXPECT_FLOAT_EQ(p.similarity_threshold, 0.996f);
  EXPECT_EQ(p.max_static_tokens, 130);
  EXPECT_EQ(p.visual_entropy_split, (KSplit{100, 0}));
  EXPECT_EQ(p.attention_entropy_split, (KSplit{0, 100}));
  EXPECT_EQ(p.static_combined_split, (KSplit{50, 50}));
  EXPECT_EQ(p.vla_cache_top_k, 120);
  EXPECT_EQ(p.vla_cache_attention_layer, 15);
  EXPECT_THAT(p.pruning_layers, ElementsAre(2, 6, 9, 11));
  EXPECT_DOUBLE_EQ(p.vla_cache_growth_factor, 0.55);
  EXPECT_TRUE(p.layer_adaptive);
  EXPECT_EQ(p.fastv_layer, 2);
  EXPECT_DOUBLE_EQ(p.fastv_ratio, 0.5);
  EXPECT_THAT(p.sparsevlm_layers, ElementsAre(2, 6, 15));
  EXPECT_THAT(p.sparsevlm_keep, ElementsAre(133, 89, 49));  // round(256/576 * {300,200,110})
  for (PolicyKind k : kAllPolicyKinds) {
    EXPECT_TRUE(ValidatePolicyParams(k, p).ok()) << PolicyName(k);
  }
}

// Expects ValidatePolicyParams(kind, p) to fail with a message containing `needle`.
void ExpectInvalid(PolicyKind kind, const PolicyParams& p, const std::string& needle) {
  absl::Status s = ValidatePolicyParams(kind, p);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << PolicyName(kind) << ": " << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr(needle)) << PolicyName(kind);
}

TEST(ValidatePolicyParamsTest, NamesTheBadField) {
  PolicyParams p;
  p.k1 = -1;
  ExpectInvalid(PolicyKind::kInfoEntropy, p, "k1 = -1 is outside [0, 256]");
  EXPECT_TRUE(ValidatePolicyParams(PolicyKind::kFastV, p).ok());  // FastV does not read k1
  p = {};
  p.schedule_steps = 0;
  ExpectInvalid(PolicyKind::kInfoEntropy, p, "schedule_steps = 0");
  EXPECT_TRUE(ValidatePolicyParams(PolicyKind::kNone, p).ok());
  p = {};
  p.similarity_threshold = NAN;
  ExpectInvalid(PolicyKind::kVlaCache, p, "similarity_threshold");
  p = {};
  p.max_static_tokens = 300;
  ExpectInvalid(PolicyKind::kStaticCombined, p, "max_static_tokens = 300");
  p = {};
  p.pruning_layers = {6, 2};
  ExpectInvalid(PolicyKind::kVlaCache, p,
                "pruning_layers = {6, 2} must be non-negative and "
                "strictly increasing");
  p.layer_adaptive = false;  // pruning layers unused then
  EXPECT_TRUE(ValidatePolicyParams(PolicyKind::kVlaCache, p).ok());
  p.reuse_start_layer = -1;
  ExpectInvalid(PolicyKind::kInfoEntropy, p, "reuse_start_layer = -1");
  p = {};
  p.vla_cache_growth_factor = 1.5;
  ExpectInvalid(PolicyKind::kAttentionEntropy, p, "vla_cache_growth_factor = 1.5");
  p = {};
  p.visual_entropy_split = {300, 0};
  ExpectInvalid(PolicyKind::kVisualEntropy, p, "visual_entropy_split.k_vis = 300");
  p = {};
  p.static_combined_split = {50, -1};
  ExpectInvalid(PolicyKind::kStaticCombined, p, "static_combined_split.k_attn = -1");
  p = {};
  p.vla_cache_top_k = -1;
  ExpectInvalid(PolicyKind::kVlaCache, p, "vla_cache_top_k = -1");
  p = {};
  p.fastv_layer = 0;
  ExpectInvalid(PolicyKind::kFastV, p, "fastv_layer = 0");
  p = {};
  p.fastv_ratio = 1.5;
  ExpectInvalid(PolicyKind::kFastV, p, "fastv_ratio = 1.5");
  p = {};
  p.sparsevlm_keep = {100, 50};
  ExpectInvalid(PolicyKind::kSparseVlm, p,
                "sparsevlm_keep has 2 entries but sparsevlm_layers has 3");
  p = {};
  p.sparsevlm_keep = {300, 89, 49};
  ExpectInvalid(PolicyKind::kSparseVlm, p, "sparsevlm_keep[] = 300");
  p = {};
  p.sparsevlm_layers = {};
  p.sparsevlm_keep = {};
  ExpectInvalid(PolicyKind::kSparseVlm, p, "sparsevlm_layers is empty");
}

TEST(ValidatePolicyParamsTest, MakeTokenPlanRejectsBadParamsAndInputs) {
  PolicyParams p;
  p.schedule_steps = -4;
  StepInputs in;
  in.num_layers = 32;
  EXPECT_EQ(MakeTokenPlan(PolicyKind::kInfoEntropy, p, in).status().code(),
            absl::StatusCode::kInvalidArgument);
  in.num_layers = 0;
  EXPECT_EQ(MakeTokenPlan(PolicyKind::kNone, PolicyParams{}, in).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(RequiredStatisticsTest, PerPolicy) {
  PolicyParams p;
  StatisticsRequest r = RequiredStatistics(PolicyKind::kNone, p, 32);
  EXPECT_FALSE(r.mean_text_to_vision || r.layer_entropies || r.input_embeddings);
  EXPECT_THAT(r.layers, IsEmpty());

  r = RequiredStatistics(PolicyKind::kInfoEntropy, p, 32);
  EXPECT_TRUE(r.mean_text_to_vision);
  EXPECT_TRUE(r.layer_entropies);
  EXPECT_THAT(r.layers, IsEmpty());
  r = RequiredStatistics(PolicyKind::kVisualEntropy, p, 32);  // (100, 0) reads no attention
  EXPECT_FALSE(r.mean_text_to_vision);
  EXPECT_TRUE(r.layer_entropies);
  EXPECT_TRUE(RequiredStatistics(PolicyKind::kAttentionEntropy, p, 32).mean_text_to_vision);
  EXPECT_TRUE(RequiredStatistics(PolicyKind::kStaticCombined, p, 32).mean_text_to_vision);

  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kVlaCache, p, 32), ElementsAre(15));
  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kVlaCache, p, 2), ElementsAre(1));
  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kFastV, p, 32), IsEmpty());  // in-step
  EXPECT_TRUE(RequiredStatistics(PolicyKind::kSparseVlm, p, 32).input_embeddings);

  p.layer_adaptive = false;
  EXPECT_FALSE(RequiredStatistics(PolicyKind::kInfoEntropy, p, 32).layer_entropies);
  EXPECT_FALSE(RequiredStatistics(PolicyKind::kVlaCache, p, 32).layer_entropies);

  p.prune_attention = PruneAttention::kPreviousStep;
  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kFastV, p, 32), ElementsAre(1));
  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kSparseVlm, p, 32), ElementsAre(2, 6, 15));
  EXPECT_THAT(RequiredAttentionLayers(PolicyKind::kSparseVlm, p, 4), ElementsAre(2));
}

TEST(PolicyTableTest, OneRowPerKindWithDistinctNames) {
  std::set<std::string_view> names, wire_names;
  for (PolicyKind k : kAllPolicyKinds) {
    const PolicyRow& row = Policy(k);
    EXPECT_EQ(row.kind, k);
    EXPECT_TRUE(names.insert(row.name).second) << row.name;
    EXPECT_TRUE(wire_names.insert(row.wire_name).second) << row.wire_name;
    EXPECT_EQ(row.wire_name.substr(0, 7), "POLICY_") << row.wire_name;
    absl::StatusOr<PolicyKind> back = PolicyKindFromWireName(row.wire_name);
    ASSERT_TRUE(back.ok()) << back.status();
    EXPECT_EQ(*back, k);
    EXPECT_EQ(IsReusePolicy(k), row.family == PolicyFamily::kReuse) << row.name;
    EXPECT_EQ(IsReusePolicy(k), kReusePolicies.contains(k)) << row.name;
  }
  EXPECT_EQ(PolicyKindFromWireName("POLICY_UNSPECIFIED").status().code(),
            absl::StatusCode::kNotFound);
  EXPECT_EQ(Policy(PolicyKind::kFastV).family, PolicyFamily::kPrune);
  EXPECT_EQ(Policy(PolicyKind::kNone).family, PolicyFamily::kFull);
}

TEST(PolicyKnobTest, EveryKnobIsFoundByNameAndItsDefaultIsInRange) {
  const PolicyParams defaults;
  std::set<std::string_view> names;
  for (const PolicyKnob& knob : PolicyKnobs()) {
    EXPECT_TRUE(names.insert(knob.name).second) << knob.name;
    EXPECT_EQ(FindPolicyKnob(knob.name), &knob);
    EXPECT_LE(knob.min, knob.max) << knob.name;
    EXPECT_TRUE(knob.CheckRange(knob.get(defaults)).ok()) << knob.name;
  }
  EXPECT_EQ(FindPolicyKnob("T"), nullptr);
  EXPECT_EQ(FindPolicyKnob("max_reuse_age"), nullptr);  // the episode's, not a policy's
}

TEST(PolicyKnobTest, MemberKnobsReadAndWriteTheirMember) {
  PolicyParams p;
  FindPolicyKnob("schedule_steps")->set(p, 10);
  EXPECT_EQ(p.schedule_steps, 10);
  FindPolicyKnob("similarity_threshold")->set(p, 0.99);
  EXPECT_FLOAT_EQ(p.similarity_threshold, 0.99f);
  FindPolicyKnob("fastv_ratio")->set(p, 0.25);
  EXPECT_DOUBLE_EQ(FindPolicyKnob("fastv_ratio")->get(p), 0.25);
  EXPECT_FALSE(FindPolicyKnob("reuse_start_layer")->on_wire);
}

TEST(PolicyKnobTest, DerivedKnobsSetTheFieldsBehindThem) {
  PolicyParams p;
  const PolicyKnob* alpha = FindPolicyKnob("static_alpha");
  EXPECT_DOUBLE_EQ(alpha->get(p), 0.5);
  alpha->set(p, 0.25);  // the split's total (100) kept
  EXPECT_EQ(p.static_combined_split, (KSplit{25, 75}));
  const PolicyKnob* keep = FindPolicyKnob("sparsevlm_keep_tokens");
  EXPECT_DOUBLE_EQ(keep->get(p), 49);
  keep->set(p, 98);  // the schedule scaled by 2, each stage clamped to [1, 256]
  EXPECT_THAT(p.sparsevlm_keep, ElementsAre(256, 178, 98));
  const PolicyKnob* previous = FindPolicyKnob("prune_previous_step");
  previous->set(p, 1);
  EXPECT_EQ(p.prune_attention, PruneAttention::kPreviousStep);
  EXPECT_DOUBLE_EQ(previous->get(p), 1);
}

TEST(PolicyKnobTest, ValidationUsesTheKnobsRange) {
  PolicyParams p;
  p.similarity_threshold = 0;  // the range is (0, 1]: [1e-9, 1]
  ExpectInvalid(PolicyKind::kVlaCache, p, "similarity_threshold = 0 is outside [1e-09, 1]");
  EXPECT_TRUE(ValidatePolicyParams(PolicyKind::kFastV, p).ok());  // FastV does not read it
  p = {};
  p.layer_adaptive = false;
  p.vla_cache_growth_factor = 2;  // read only by the layer-adaptive rule
  EXPECT_TRUE(ValidatePolicyParams(PolicyKind::kInfoEntropy, p).ok());
  p.layer_adaptive = true;
  ExpectInvalid(PolicyKind::kInfoEntropy, p, "vla_cache_growth_factor = 2");
}

}  // namespace
}  // namespace vla::selection
