#include "clients/policy_client.h"

#include <chrono>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/str_split.h"
#include "absl/strings/string_view.h"
#include "absl/strings/strip.h"
#include "google/protobuf/descriptor.h"
#include "google/protobuf/reflection.h"

namespace vla::clients {
namespace {

using vla::v1::ReusePolicy;

// The CLI's policy names are the vla.v1.ReusePolicy value names without POLICY_, in lower case
// (POLICY_VLA_CACHE: "vla_cache"); POLICY_UNSPECIFIED is "default".
constexpr absl::string_view kPolicyPrefix = "POLICY_";

std::string CliPolicyName(const google::protobuf::EnumValueDescriptor& value) {
  return absl::AsciiStrToLower(absl::StripPrefix(value.name(), kPolicyPrefix));
}

std::chrono::system_clock::time_point DeadlineAfter(absl::Duration d) {
  return std::chrono::system_clock::now() + absl::ToChronoMilliseconds(d);
}

// The session id the StartEpisode call is sent with: the request's, or a fresh one.
vla::v1::StartEpisodeRequest WithSessionId(const vla::v1::StartEpisodeRequest& req) {
  vla::v1::StartEpisodeRequest out = req;
  if (out.session_id().empty()) out.set_session_id(NewSessionId());
  return out;
}

// Attaches the session id as routing metadata. An empty id, or one that is no valid header
// value (the server rejects such an id anyway), is left out rather than failing the call here.
void AddSessionMetadata(grpc::ClientContext* ctx, const std::string& session_id) {
  if (session_id.empty()) return;
  for (char c : session_id) {
    if (c < 0x20 || c > 0x7e) return;
  }
  ctx->AddMetadata(kSessionIdMetadataKey, session_id);
}

}  // namespace

std::string NewSessionId() {
  std::random_device rd;  // The OS's entropy source (getrandom) on Linux.
  std::string id;
  id.reserve(32);
  for (int word = 0; word < 4; ++word) {
    absl::StrAppend(&id, absl::Hex(static_cast<uint32_t>(rd()), absl::kZeroPad8));
  }
  return id;
}

absl::Status FromGrpcStatus(const grpc::Status& status) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
}

std::string FormatStatus(const absl::Status& status) {
  return absl::StrCat(absl::StatusCodeToString(status.code()), ": ", status.message());
}

absl::StatusOr<vla::v1::DecodeMode> ParseDecodeModeName(const std::string& name) {
  vla::v1::DecodeMode mode;
  if (!vla::v1::DecodeMode_Parse("DECODE_MODE_" + absl::AsciiStrToUpper(name), &mode) ||
      mode == vla::v1::DECODE_MODE_UNSPECIFIED) {
    return absl::InvalidArgumentError(absl::StrCat(
        "unknown decode mode \"", name, "\"; known: greedy verify verify_in_prefill relaxed"));
  }
  return mode;
}

absl::StatusOr<ReusePolicy> ParsePolicyName(absl::string_view name) {
  std::string key = absl::StrReplaceAll(absl::AsciiStrToLower(name), {{"-", "_"}});
  if (key.empty() || key == "default" || key == "unspecified") {
    return vla::v1::POLICY_UNSPECIFIED;
  }
  const google::protobuf::EnumDescriptor* policies = vla::v1::ReusePolicy_descriptor();
  std::string known;
  for (int i = 0; i < policies->value_count(); ++i) {
    const google::protobuf::EnumValueDescriptor& value = *policies->value(i);
    if (value.number() == vla::v1::POLICY_UNSPECIFIED) continue;
    if (key == CliPolicyName(value)) return static_cast<ReusePolicy>(value.number());
    absl::StrAppend(&known, " ", CliPolicyName(value));
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown policy \"", name, "\"; known: default", known));
}

std::string PolicyName(ReusePolicy policy) {
  if (policy == vla::v1::POLICY_UNSPECIFIED) return "default";
  const google::protobuf::EnumValueDescriptor* value =
      vla::v1::ReusePolicy_descriptor()->FindValueByNumber(policy);
  if (value != nullptr) return CliPolicyName(*value);
  return absl::StrCat("unknown(", static_cast<int>(policy), ")");
}

absl::StatusOr<vla::v1::ReuseParams> ParseReuseParams(absl::string_view text) {
  using google::protobuf::FieldDescriptor;
  vla::v1::ReuseParams params;
  const google::protobuf::Descriptor* desc = params.GetDescriptor();
  const google::protobuf::Reflection* refl = params.GetReflection();
  for (absl::string_view item : absl::StrSplit(text, ',', absl::SkipWhitespace())) {
    std::vector<absl::string_view> kv = absl::StrSplit(item, absl::MaxSplits('=', 1));
    if (kv.size() != 2) {
      return absl::InvalidArgumentError(
          absl::StrCat("reuse params: \"", item, "\" is not key=value"));
    }
    const absl::string_view key = absl::StripAsciiWhitespace(kv[0]);
    const absl::string_view value = absl::StripAsciiWhitespace(kv[1]);
    const FieldDescriptor* field = desc->FindFieldByName(std::string(key));
    if (field == nullptr || field->is_repeated()) {
      return absl::InvalidArgumentError(
          absl::StrCat("reuse params: unknown parameter \"", key, "\"; see vla.v1.ReuseParams"));
    }
    const auto bad = [&] {
      return absl::InvalidArgumentError(
          absl::StrCat("reuse params: bad value \"", value, "\" for ", key));
    };
    switch (field->cpp_type()) {
      case FieldDescriptor::CPPTYPE_UINT32: {
        uint32_t v;
        if (!absl::SimpleAtoi(value, &v)) return bad();
        refl->SetUInt32(&params, field, v);
        break;
      }
      case FieldDescriptor::CPPTYPE_INT32: {
        int32_t v;
        if (!absl::SimpleAtoi(value, &v)) return bad();
        refl->SetInt32(&params, field, v);
        break;
      }
      case FieldDescriptor::CPPTYPE_UINT64: {
        uint64_t v;
        if (!absl::SimpleAtoi(value, &v)) return bad();
        refl->SetUInt64(&params, field, v);
        break;
      }
      case FieldDescriptor::CPPTYPE_DOUBLE: {
        double v;
        if (!absl::SimpleAtod(value, &v)) return bad();
        refl->SetDouble(&params, field, v);
        break;
      }
      case FieldDescriptor::CPPTYPE_FLOAT: {
        float v;
        if (!absl::SimpleAtof(value, &v)) return bad();
        refl->SetFloat(&params, field, v);
        break;
      }
      case FieldDescriptor::CPPTYPE_BOOL: {
        bool v;
        if (!absl::SimpleAtob(value, &v)) return bad();
        refl->SetBool(&params, field, v);
        break;
      }
      default:
        return absl::InvalidArgumentError(
            absl::StrCat("reuse params: parameter ", key, " cannot be set from the CLI"));
    }
  }
  return params;
}

// ---------------------------------------------------------------------------------------------
// EpisodeStream

EpisodeStream::EpisodeStream(vla::v1::PolicyService::Stub* stub, absl::Duration timeout)
    : stub_(stub), deadline_(DeadlineAfter(timeout)) {}

EpisodeStream::~EpisodeStream() {
  if (stream_ != nullptr && !finished_) {
    context_.TryCancel();
    (void)stream_->Finish();
  }
}

absl::StatusOr<vla::v1::StreamEpisodeResponse> EpisodeStream::RoundTrip(
    const vla::v1::StreamEpisodeRequest& msg) {
  if (finished_) {
    return absl::FailedPreconditionError(
        absl::StrCat("stream already finished: ", FormatStatus(final_status_)));
  }
  if (stream_ == nullptr) return absl::FailedPreconditionError("stream: Start was not called");
  vla::v1::StreamEpisodeResponse reply;
  if (stream_->Write(msg) && stream_->Read(&reply)) return reply;
  // The stream broke: the real reason is in the final status.
  (void)stream_->WritesDone();
  absl::Status status = FromGrpcStatus(stream_->Finish());
  finished_ = true;
  if (status.ok()) {
    status = absl::InternalError("stream: server closed the stream without replying");
  }
  final_status_ = status;
  return status;
}

absl::StatusOr<vla::v1::StartEpisodeResponse> EpisodeStream::Start(
    const vla::v1::StartEpisodeRequest& req) {
  if (stream_ != nullptr) return absl::FailedPreconditionError("stream: Start called twice");
  vla::v1::StreamEpisodeRequest msg;
  *msg.mutable_start() = WithSessionId(req);
  context_.set_deadline(deadline_);
  AddSessionMetadata(&context_, msg.start().session_id());
  stream_ = stub_->StreamEpisode(&context_);
  absl::StatusOr<vla::v1::StreamEpisodeResponse> reply = RoundTrip(msg);
  if (!reply.ok()) return reply.status();
  if (!reply->has_started()) {
    return absl::InternalError("stream: reply to start is not `started`");
  }
  return std::move(*reply->mutable_started());
}

absl::StatusOr<vla::v1::StepResponse> EpisodeStream::Step(const vla::v1::StepRequest& req) {
  vla::v1::StreamEpisodeRequest msg;
  *msg.mutable_step() = req;
  absl::StatusOr<vla::v1::StreamEpisodeResponse> reply = RoundTrip(msg);
  if (!reply.ok()) return reply.status();
  if (!reply->has_step()) {
    return absl::InternalError("stream: reply to step is not `step`");
  }
  return std::move(*reply->mutable_step());
}

absl::Status EpisodeStream::Finish() {
  if (stream_ == nullptr) return absl::FailedPreconditionError("stream: Start was not called");
  if (!finished_) {
    (void)stream_->WritesDone();
    // The server sends nothing after the half-close; drain defensively.
    vla::v1::StreamEpisodeResponse extra;
    while (stream_->Read(&extra)) {
    }
    final_status_ = FromGrpcStatus(stream_->Finish());
    finished_ = true;
  }
  return final_status_;
}

// ---------------------------------------------------------------------------------------------
// PolicyClient

PolicyClient::PolicyClient(std::string target, std::shared_ptr<grpc::Channel> channel,
                           const ClientOptions& options)
    : target_(std::move(target)),
      options_(options),
      channel_(std::move(channel)),
      stub_(vla::v1::PolicyService::NewStub(channel_)) {}

absl::StatusOr<std::unique_ptr<PolicyClient>> PolicyClient::Connect(const std::string& target,
                                                                    const ClientOptions& options) {
  if (target.empty()) return absl::InvalidArgumentError("server address is empty");
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(options.max_receive_message_bytes);
  args.SetMaxSendMessageSize(-1);
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel =
      CreateSecureChannel(target, options.security, args);
  if (!channel.ok()) return channel.status();
  if (options.connect_timeout > absl::ZeroDuration() &&
      !(*channel)->WaitForConnected(DeadlineAfter(options.connect_timeout))) {
    return absl::UnavailableError(absl::StrCat(
        "cannot connect to server ", target, " within ",
        absl::FormatDuration(options.connect_timeout),
        options.security.uses_tls() ? " (TLS: is the server's certificate signed by the CA, "
                                      "and does it accept this client's?)"
                                    : ""));
  }
  return std::unique_ptr<PolicyClient>(new PolicyClient(target, std::move(*channel), options));
}

void PolicyClient::SetDeadline(grpc::ClientContext* ctx) const {
  ctx->set_deadline(DeadlineAfter(options_.rpc_timeout));
}

absl::StatusOr<vla::v1::GetModelInfoResponse> PolicyClient::GetModelInfo() {
  grpc::ClientContext ctx;
  SetDeadline(&ctx);
  vla::v1::GetModelInfoResponse resp;
  absl::Status s = FromGrpcStatus(stub_->GetModelInfo(&ctx, vla::v1::GetModelInfoRequest(), &resp));
  if (!s.ok()) return s;
  return resp;
}

absl::StatusOr<vla::v1::PredictResponse> PolicyClient::Predict(const vla::v1::PredictRequest& req) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx);
  vla::v1::PredictResponse resp;
  absl::Status s = FromGrpcStatus(stub_->Predict(&ctx, req, &resp));
  if (!s.ok()) return s;
  return resp;
}

absl::StatusOr<vla::v1::StartEpisodeResponse> PolicyClient::StartEpisode(
    const vla::v1::StartEpisodeRequest& req) {
  const vla::v1::StartEpisodeRequest sent = WithSessionId(req);
  grpc::ClientContext ctx;
  SetDeadline(&ctx);
  AddSessionMetadata(&ctx, sent.session_id());
  vla::v1::StartEpisodeResponse resp;
  absl::Status s = FromGrpcStatus(stub_->StartEpisode(&ctx, sent, &resp));
  if (!s.ok()) return s;
  return resp;
}

absl::StatusOr<vla::v1::StepResponse> PolicyClient::Step(const vla::v1::StepRequest& req) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx);
  AddSessionMetadata(&ctx, req.session_id());
  vla::v1::StepResponse resp;
  absl::Status s = FromGrpcStatus(stub_->Step(&ctx, req, &resp));
  if (!s.ok()) return s;
  return resp;
}

absl::StatusOr<vla::v1::EndEpisodeResponse> PolicyClient::EndEpisode(
    const std::string& session_id) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx);
  AddSessionMetadata(&ctx, session_id);
  vla::v1::EndEpisodeRequest req;
  req.set_session_id(session_id);
  vla::v1::EndEpisodeResponse resp;
  absl::Status s = FromGrpcStatus(stub_->EndEpisode(&ctx, req, &resp));
  if (!s.ok()) return s;
  return resp;
}

std::unique_ptr<EpisodeStream> PolicyClient::OpenStream(absl::Duration total_timeout) {
  return std::unique_ptr<EpisodeStream>(new EpisodeStream(stub_.get(), total_timeout));
}

}  // namespace vla::clients
