// The wire's ReuseParams, ReusePolicy and DecodeMode against the tables they are converted by
// (selection::PolicyKnobs(), the policy table, kDecodeModes): every field and value has its row
// and back, each knob is range-checked once, and what FillParams echoes parses back to itself.
#include "server/proto_convert.h"

#include <set>
#include <string>

#include "gmock/gmock.h"
#include "google/protobuf/descriptor.h"
#include "gtest/gtest.h"

namespace vla::server {
namespace {

using episode::DecodeModeRow;
using episode::EpisodeConfig;
using episode::kDecodeModes;
using episode::kMaxReuseAgeName;
using google::protobuf::FieldDescriptor;
using ::testing::HasSubstr;
namespace pb = vla::v1;

TEST(ProtoConvertTest, EveryReuseParamsFieldIsOneKnob) {
  const google::protobuf::Descriptor* desc = pb::ReuseParams::descriptor();
  std::set<std::string> fields;
  for (int i = 0; i < desc->field_count(); ++i) {
    const FieldDescriptor* field = desc->field(i);
    fields.insert(field->name());
    EXPECT_TRUE(field->cpp_type() == FieldDescriptor::CPPTYPE_UINT32 ||
                field->cpp_type() == FieldDescriptor::CPPTYPE_DOUBLE ||
                field->cpp_type() == FieldDescriptor::CPPTYPE_BOOL)
        << field->name();
    if (field->name() == kMaxReuseAgeName) continue;
    const selection::PolicyKnob* knob = selection::FindPolicyKnob(field->name());
    ASSERT_NE(knob, nullptr) << "ReuseParams." << field->name() << " has no knob";
    EXPECT_TRUE(knob->on_wire) << field->name();
  }
  for (const selection::PolicyKnob& knob : selection::PolicyKnobs()) {
    EXPECT_EQ(fields.count(std::string(knob.name)), knob.on_wire ? 1u : 0u) << knob.name;
  }
}

TEST(ProtoConvertTest, EveryPolicyAndDecodeModeHasItsWireValue) {
  std::set<int> policies;
  for (selection::PolicyKind kind : selection::kAllPolicyKinds) {
    const pb::ReusePolicy wire = ToProto(kind);
    EXPECT_NE(wire, pb::POLICY_UNSPECIFIED) << selection::PolicyName(kind);
    policies.insert(wire);
    pb::StartEpisodeRequest req;
    req.set_policy(wire);
    absl::StatusOr<EpisodeConfig> c = ToEpisodeConfig(req, selection::PolicyKind::kNone);
    ASSERT_TRUE(c.ok()) << c.status();
    EXPECT_EQ(c->policy, kind);
  }
  EXPECT_EQ(static_cast<int>(policies.size()), pb::ReusePolicy_descriptor()->value_count() - 1);
  std::set<int> modes;
  for (const DecodeModeRow& row : kDecodeModes) {
    const pb::DecodeMode wire = ToProto(row.mode);
    EXPECT_NE(wire, pb::DECODE_MODE_UNSPECIFIED) << row.name;
    modes.insert(wire);
    pb::StartEpisodeRequest req;
    req.set_decode_mode(wire);
    absl::StatusOr<EpisodeConfig> c = ToEpisodeConfig(req, selection::PolicyKind::kNone);
    ASSERT_TRUE(c.ok()) << c.status();
    EXPECT_EQ(c->decode_mode, row.mode);
  }
  EXPECT_EQ(static_cast<int>(modes.size()), pb::DecodeMode_descriptor()->value_count() - 1);
}

TEST(ProtoConvertTest, UnknownEnumValuesAreInvalidArgument) {
  pb::StartEpisodeRequest req;
  req.set_policy(static_cast<pb::ReusePolicy>(99));
  EXPECT_THAT(std::string(ToEpisodeConfig(req, selection::PolicyKind::kNone).status().message()),
              HasSubstr("unknown reuse policy value 99"));
  req.set_policy(pb::POLICY_UNSPECIFIED);
  req.set_decode_mode(static_cast<pb::DecodeMode>(42));
  EXPECT_EQ(ToEpisodeConfig(req, selection::PolicyKind::kNone).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(ProtoConvertTest, KnobsAreSetAndRangeCheckedOnce) {
  pb::StartEpisodeRequest req;
  pb::ReuseParams* params = req.mutable_params();
  params->set_schedule_steps(10);
  params->set_fastv_layer(3);
  params->set_static_alpha(0.25);
  params->set_prune_previous_step(true);
  params->set_max_reuse_age(4);
  absl::StatusOr<EpisodeConfig> c = ToEpisodeConfig(req, selection::PolicyKind::kInfoEntropy);
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->params.schedule_steps, 10);
  EXPECT_EQ(c->params.fastv_layer, 3);
  EXPECT_EQ(c->params.static_combined_split, (selection::KSplit{25, 75}));
  EXPECT_EQ(c->params.prune_attention, selection::PruneAttention::kPreviousStep);
  EXPECT_EQ(c->max_reuse_age, 4);
  EXPECT_EQ(c->params.k1, selection::PolicyParams{}.k1);  // unset: the default

  params->set_similarity_threshold(0);  // the knob's range is [1e-9, 1], on the wire and in C++
  absl::Status s = ToEpisodeConfig(req, selection::PolicyKind::kInfoEntropy).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(s.message()),
              HasSubstr("reuse params: policy param similarity_threshold = 0 "
                        "is outside [1e-09, 1]"));
  selection::PolicyParams p;
  p.similarity_threshold = 0;
  EXPECT_THAT(
      std::string(
          selection::ValidatePolicyParams(selection::PolicyKind::kInfoEntropy, p).message()),
      HasSubstr("similarity_threshold = 0 is outside [1e-09, 1]"));
  params->clear_similarity_threshold();
  params->set_max_reuse_age(2000000000);
  EXPECT_THAT(std::string(ToEpisodeConfig(req, selection::PolicyKind::kNone).status().message()),
              HasSubstr("max_reuse_age = 2e+09 is outside [0, 1e+09]"));
}

TEST(ProtoConvertTest, FilledParamsParseBackToThemselves) {
  selection::PolicyParams p;
  p.schedule_steps = 12;
  p.vla_cache_top_k = 7;
  p.static_combined_split = {30, 70};
  p.prune_attention = selection::PruneAttention::kPreviousStep;
  pb::StartEpisodeRequest req;
  FillParams(p, 3, req.mutable_params());
  EXPECT_TRUE(req.params().prune_previous_step());
  absl::StatusOr<EpisodeConfig> c = ToEpisodeConfig(req, selection::PolicyKind::kVlaCache);
  ASSERT_TRUE(c.ok()) << c.status();
  pb::ReuseParams again;
  FillParams(c->params, c->max_reuse_age, &again);
  EXPECT_EQ(again.SerializeAsString(), req.params().SerializeAsString());
  EXPECT_EQ(c->params.schedule_steps, 12);
  EXPECT_EQ(c->params.static_combined_split, (selection::KSplit{30, 70}));
  EXPECT_EQ(c->max_reuse_age, 3);
}

}  // namespace
}  // namespace vla::server
