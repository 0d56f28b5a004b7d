#include "server/proto_convert.h"

#include <cmath>
#include <string>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "google/protobuf/descriptor.h"
#include "google/protobuf/reflection.h"
#include "vla/v1/request_parsing.h"

namespace vla::server {
namespace {

namespace pb = vla::v1;
using google::protobuf::FieldDescriptor;

// A ReuseParams field's value as a number (its scalar types: uint32, double, bool).
double FieldValue(const pb::ReuseParams& params, const FieldDescriptor* field) {
  const google::protobuf::Reflection* r = params.GetReflection();
  switch (field->cpp_type()) {
    case FieldDescriptor::CPPTYPE_UINT32:
      return r->GetUInt32(params, field);
    case FieldDescriptor::CPPTYPE_DOUBLE:
      return r->GetDouble(params, field);
    case FieldDescriptor::CPPTYPE_BOOL:
      return r->GetBool(params, field) ? 1 : 0;
    default:
      return std::nan("");  // no knob has another type (proto_convert_test checks)
  }
}

void SetField(pb::ReuseParams* params, const FieldDescriptor* field, double value) {
  const google::protobuf::Reflection* r = params->GetReflection();
  switch (field->cpp_type()) {
    case FieldDescriptor::CPPTYPE_UINT32:
      r->SetUInt32(params, field, static_cast<uint32_t>(value));
      return;
    case FieldDescriptor::CPPTYPE_DOUBLE:
      r->SetDouble(params, field, value);
      return;
    case FieldDescriptor::CPPTYPE_BOOL:
      r->SetBool(params, field, value != 0);
      return;
    default:
      return;
  }
}

// Sets every knob `in` carries, each checked against its range.
absl::Status ApplyParams(const pb::ReuseParams& in, selection::PolicyParams* params,
                         int* max_reuse_age) {
  const google::protobuf::Descriptor* desc = in.GetDescriptor();
  for (int i = 0; i < desc->field_count(); ++i) {
    const FieldDescriptor* field = desc->field(i);
    if (!in.GetReflection()->HasField(in, field)) continue;
    const double value = FieldValue(in, field);
    absl::Status s;
    if (field->name() == episode::kMaxReuseAgeName) {
      s = selection::CheckParamRange(episode::kMaxReuseAgeName, value, 0, episode::kMaxReuseAgeMax);
      if (s.ok()) *max_reuse_age = static_cast<int>(value);
    } else if (const selection::PolicyKnob* knob = selection::FindPolicyKnob(field->name());
               knob != nullptr && knob->on_wire) {
      s = knob->CheckRange(value);
      if (s.ok()) knob->set(*params, value);
    } else {
      s = absl::InternalError(absl::StrCat("ReuseParams.", field->name(), " has no knob"));
    }
    if (!s.ok()) return absl::Status(s.code(), absl::StrCat("reuse params: ", s.message()));
  }
  return absl::OkStatus();
}

absl::StatusOr<selection::PolicyKind> FromProto(pb::ReusePolicy policy,
                                                selection::PolicyKind default_policy) {
  if (policy == pb::POLICY_UNSPECIFIED) return default_policy;
  absl::StatusOr<selection::PolicyKind> kind =
      selection::PolicyKindFromWireName(pb::ReusePolicy_Name(policy));
  if (kind.ok()) return kind;
  return absl::InvalidArgumentError(
      absl::StrCat("policy: unknown reuse policy value ", static_cast<int>(policy)));
}

// vla.v1.DecodeMode values are DECODE_MODE_<the mode's name in upper case>.
std::string DecodeModeWireName(std::string_view name) {
  return absl::StrCat("DECODE_MODE_",
                      absl::AsciiStrToUpper(absl::string_view(name.data(), name.size())));
}

absl::StatusOr<openvla::DecodeMode> FromProto(pb::DecodeMode mode) {
  if (mode == pb::DECODE_MODE_UNSPECIFIED) return openvla::DecodeMode::kGreedy;
  for (const episode::DecodeModeRow& row : episode::kDecodeModes) {
    if (pb::DecodeMode_Name(mode) == DecodeModeWireName(row.name)) return row.mode;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("decode_mode: unknown value ", static_cast<int>(mode)));
}

}  // namespace

absl::Status CheckUtf8(const google::protobuf::Message& request) {
  const std::string field = pb::InvalidUtf8FieldPath(request);
  if (field.empty()) return absl::OkStatus();
  return absl::InvalidArgumentError(
      absl::StrCat(field, ": not valid UTF-8 (every string field must be UTF-8)"));
}

absl::StatusOr<episode::EpisodeConfig> ToEpisodeConfig(const pb::StartEpisodeRequest& req,
                                                       selection::PolicyKind default_policy) {
  episode::EpisodeConfig c;
  c.instruction = req.instruction();
  c.unnorm_key = req.unnorm_key();
  c.session_id = req.session_id();
  absl::StatusOr<selection::PolicyKind> kind = FromProto(req.policy(), default_policy);
  if (!kind.ok()) return kind.status();
  c.policy = *kind;
  if (req.has_params()) {
    if (absl::Status s = ApplyParams(req.params(), &c.params, &c.max_reuse_age); !s.ok()) return s;
  }
  absl::StatusOr<openvla::DecodeMode> mode = FromProto(req.decode_mode());
  if (!mode.ok()) return mode.status();
  c.decode_mode = *mode;
  if (req.relaxed_bins() > 255) {
    return absl::InvalidArgumentError(
        absl::StrCat("relaxed_bins ", req.relaxed_bins(), " exceeds the 256 action bins"));
  }
  if (req.relaxed_bins() > 0) c.relaxed_bins = static_cast<int>(req.relaxed_bins());
  return c;
}

pb::ReusePolicy ToProto(selection::PolicyKind kind) {
  pb::ReusePolicy value = pb::POLICY_UNSPECIFIED;
  pb::ReusePolicy_Parse(std::string(selection::Policy(kind).wire_name), &value);
  return value;
}

pb::DecodeMode ToProto(openvla::DecodeMode mode) {
  pb::DecodeMode value = pb::DECODE_MODE_UNSPECIFIED;
  pb::DecodeMode_Parse(DecodeModeWireName(episode::DecodeModeName(mode)), &value);
  return value;
}

grpc::Status ToGrpcStatus(const absl::Status& s) {
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), std::string(s.message()));
}

void FillParams(const selection::PolicyParams& params, int max_reuse_age, pb::ReuseParams* out) {
  const google::protobuf::Descriptor* desc = out->GetDescriptor();
  for (int i = 0; i < desc->field_count(); ++i) {
    const FieldDescriptor* field = desc->field(i);
    if (field->name() == episode::kMaxReuseAgeName) {
      SetField(out, field, max_reuse_age);
    } else if (const selection::PolicyKnob* knob = selection::FindPolicyKnob(field->name());
               knob != nullptr) {
      SetField(out, field, knob->get(params));
    }
  }
}

void FillStartResponse(const episode::StartReply& r, pb::StartEpisodeResponse* out) {
  out->set_session_id(r.session_id);
  out->set_prompt_length(r.prompt_length);
  out->set_text_tokens(r.text_tokens);
  out->set_policy(ToProto(r.policy));
  FillParams(r.params, r.max_reuse_age, out->mutable_params());
  out->set_ttl_seconds(r.ttl_seconds);
  out->set_unnorm_key(r.unnorm_key);
  out->set_decode_mode(ToProto(r.decode_mode));
}

void FillStepResponse(const episode::StepReply& r, pb::StepResponse* out) {
  for (float a : r.action) out->add_action(a);
  for (int t : r.tokens) out->add_tokens(t);
  out->set_timestep(r.timestep);
  out->set_session_id(r.session_id);
  pb::StepStats* s = out->mutable_stats();
  s->set_reused_tokens(r.reused);
  s->set_recomputed_tokens(r.recomputed);
  s->set_prefill_flops(static_cast<uint64_t>(r.prefill_flops));
  s->set_full_prefill_flops(static_cast<uint64_t>(r.full_prefill_flops));
  s->set_important_tokens(r.important);
  s->set_static_tokens(r.static_count);
  s->set_reuse_ratio(r.reused / static_cast<double>(openvla::kNumVisualTokens));
  s->set_decode_passes(static_cast<uint32_t>(r.decode_passes));
  s->set_draft_tokens_accepted(static_cast<uint32_t>(r.draft_accepted));
  for (const auto& [k, v] : r.durations_ms) (*s->mutable_durations_ms())[k] = v;
  for (int i : r.reused_indices) out->add_reused_token_indices(i);
  for (int i : r.important_indices) out->add_important_token_indices(i);
  for (int i : r.static_indices) out->add_static_token_indices(i);
}

void FillEndResponse(const episode::EndReply& r, pb::EndEpisodeResponse* out) {
  out->set_session_id(r.session_id);
  out->set_steps(r.steps);
  out->set_mean_reuse_ratio(r.mean_reuse_ratio);
  out->set_total_prefill_flops(static_cast<uint64_t>(r.total_prefill_flops));
  out->set_total_full_prefill_flops(static_cast<uint64_t>(r.total_full_prefill_flops));
  out->set_mean_step_ms(r.mean_step_ms);
}

}  // namespace vla::server
