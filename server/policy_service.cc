#include "server/policy_service.h"

#include <chrono>
#include <cstdio>

#include "absl/strings/str_cat.h"
#include "engine/tokenizer/tokenizer.h"

namespace vla::server {
namespace {
using Clock = std::chrono::steady_clock;
namespace pb = vla::v1;

// The session routing metadata (proto/vla/v1/policy.proto; clients' kSessionIdMetadataKey).
constexpr char kSessionIdMetadataKey[] = "x-vla-session-id";

// When the caller sent session routing metadata, it must name the request's session: a proxy
// routes the call by the metadata, so a mismatch would reach the session's replica only by
// chance. INVALID_ARGUMENT then, on a single server too, so the client bug shows at once.
// Absent metadata is fine (a direct caller needs none).
absl::Status CheckSessionMetadata(const grpc::CallbackServerContext& ctx,
                                  const std::string& session_id) {
  const auto range = ctx.client_metadata().equal_range(kSessionIdMetadataKey);
  for (auto it = range.first; it != range.second; ++it) {
    const std::string value(it->second.data(), it->second.size());
    if (value != session_id) {
      return absl::InvalidArgumentError(
          absl::StrCat("session_id \"", session_id, "\" does not match its ", kSessionIdMetadataKey,
                       " metadata \"", value, "\""));
    }
  }
  return absl::OkStatus();
}

}  // namespace

void RecordRpc(const char* rpc, const absl::Status& s, Metrics* metrics) {
  if (metrics) metrics->CountRequest(rpc, absl::StatusCodeToString(s.code()));
  if (!s.ok()) {
    std::fprintf(stderr, "rpc=%s code=%s message=\"%s\"\n", rpc,
                 absl::StatusCodeToString(s.code()).c_str(), std::string(s.message()).c_str());
  }
}

absl::StatusOr<std::string> UnaryRpc::Admit(const google::protobuf::Message* request,
                                            const std::string* session_id) const {
  absl::StatusOr<std::string> identity = authenticator_->Identify(*ctx_);
  if (!identity.ok()) return identity.status();
  if (request != nullptr) {
    if (absl::Status s = CheckUtf8(*request); !s.ok()) return s;
  }
  if (session_id != nullptr) {
    if (absl::Status s = CheckSessionMetadata(*ctx_, *session_id); !s.ok()) return s;
  }
  return identity;
}

grpc::ServerUnaryReactor* UnaryRpc::Finish(const absl::Status& s) const {
  RecordRpc(name_, s, metrics_);
  reactor_->Finish(ToGrpcStatus(s));
  return reactor_;
}

PolicyServiceImpl::PolicyServiceImpl(ServiceOptions options, EngineWorker* worker, Metrics* metrics)
    : options_(std::move(options)), worker_(worker), metrics_(metrics) {}

absl::StatusOr<openvla::RgbImage> PolicyServiceImpl::ToFrame(const pb::Image& image,
                                                             double* decode_ms) const {
  const auto t0 = Clock::now();
  absl::StatusOr<openvla::RgbImage> rgb;
  switch (image.data_case()) {
    case pb::Image::kEncoded:
      rgb = DecodeImage(image.encoded(), options_.image_limits);
      break;
    case pb::Image::kRaw:
      rgb = RawImage(image.raw().rgb(), image.raw().width(), image.raw().height(),
                     options_.image_limits);
      break;
    case pb::Image::DATA_NOT_SET:
      return absl::InvalidArgumentError("image: not set (give encoded bytes or raw RGB)");
  }
  if (!rgb.ok()) return rgb.status();
  auto resized = openvla::ResizeBicubicPil(*rgb, openvla::kImageSize, openvla::kImageSize);
  *decode_ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  return resized;
}

absl::StatusOr<EpisodeConfig> PolicyServiceImpl::ToEpisodeConfig(
    const pb::StartEpisodeRequest& req) const {
  return server::ToEpisodeConfig(req, worker_->options().default_policy);
}

void PolicyServiceImpl::FillModelInfo(pb::GetModelInfoResponse* resp) const {
  const openvla::ModelInfo& m = worker_->model_info();
  resp->set_model_name(options_.model_name);
  resp->set_model_dir(m.model_dir);
  resp->set_weights(m.weights);
  resp->set_device(m.device);
  resp->set_vision_dim(m.dino_dim + m.siglip_dim);
  resp->set_llm_hidden_dim(m.llm_hidden);
  resp->set_num_layers(m.llm_layers);
  resp->set_vocab_size(m.vocab);
  resp->set_prompt_template(tokenizer::OpenVlaPromptText("{instruction}"));
  for (const auto& k : m.unnorm_keys) resp->add_unnorm_keys(k);
  resp->set_action_dim(m.action_dim);
  resp->set_default_policy(ToProto(worker_->options().default_policy));
  resp->set_num_visual_tokens(openvla::kNumVisualTokens);
  resp->set_image_size(openvla::kImageSize);
  resp->set_num_heads(m.llm_heads);
  resp->set_dtype(m.device == "cpu" ? "fp32" : "bf16");
  resp->set_server_version("0.1.0");
  if (m.unnorm_keys.size() == 1) resp->set_default_unnorm_key(m.unnorm_keys[0]);
  FillParams(selection::PolicyParams{}, 0, resp->mutable_default_params());
}

grpc::ServerUnaryReactor* PolicyServiceImpl::GetModelInfo(grpc::CallbackServerContext* ctx,
                                                          const pb::GetModelInfoRequest*,
                                                          pb::GetModelInfoResponse* resp) {
  const UnaryRpc rpc = Begin(ctx, "GetModelInfo");
  if (absl::StatusOr<std::string> identity = rpc.Admit(); !identity.ok()) {
    return rpc.Finish(identity.status());
  }
  FillModelInfo(resp);
  return rpc.Finish(absl::OkStatus());
}

grpc::ServerUnaryReactor* PolicyServiceImpl::Predict(grpc::CallbackServerContext* ctx,
                                                     const pb::PredictRequest* req,
                                                     pb::PredictResponse* resp) {
  const UnaryRpc rpc = Begin(ctx, "Predict");
  if (absl::StatusOr<std::string> identity = rpc.Admit(req); !identity.ok()) {
    return rpc.Finish(identity.status());
  }
  const auto received = Clock::now();
  double decode_ms = 0;
  absl::StatusOr<openvla::RgbImage> frame = ToFrame(req->image(), &decode_ms);
  if (!frame.ok()) return rpc.Finish(frame.status());
  worker_->SubmitPredict(req->instruction(), req->unnorm_key(), *std::move(frame), decode_ms,
                         received, [rpc, resp](absl::StatusOr<StepReply> r) {
                           if (r.ok()) {
                             pb::StepResponse step;
                             FillStepResponse(*r, &step);
                             *resp->mutable_action() = step.action();
                             *resp->mutable_tokens() = step.tokens();
                             *resp->mutable_stats() = step.stats();
                           }
                           rpc.Finish(r.status());
                         });
  return rpc.reactor();
}

grpc::ServerUnaryReactor* PolicyServiceImpl::StartEpisode(grpc::CallbackServerContext* ctx,
                                                          const pb::StartEpisodeRequest* req,
                                                          pb::StartEpisodeResponse* resp) {
  const UnaryRpc rpc = Begin(ctx, "StartEpisode");
  absl::StatusOr<std::string> identity = rpc.Admit(req, &req->session_id());
  if (!identity.ok()) return rpc.Finish(identity.status());
  absl::StatusOr<EpisodeConfig> config = ToEpisodeConfig(*req);
  if (!config.ok()) return rpc.Finish(config.status());
  config->owner = *std::move(identity);
  worker_->SubmitStart(*std::move(config), [rpc, resp](absl::StatusOr<StartReply> r) {
    if (r.ok()) FillStartResponse(*r, resp);
    rpc.Finish(r.status());
  });
  return rpc.reactor();
}

grpc::ServerUnaryReactor* PolicyServiceImpl::Step(grpc::CallbackServerContext* ctx,
                                                  const pb::StepRequest* req,
                                                  pb::StepResponse* resp) {
  const UnaryRpc rpc = Begin(ctx, "Step");
  absl::StatusOr<std::string> identity = rpc.Admit(req, &req->session_id());
  if (!identity.ok()) return rpc.Finish(identity.status());
  const auto received = Clock::now();
  if (req->session_id().empty()) {
    return rpc.Finish(absl::InvalidArgumentError("session_id is empty"));
  }
  double decode_ms = 0;
  absl::StatusOr<openvla::RgbImage> frame = ToFrame(req->image(), &decode_ms);
  if (!frame.ok()) return rpc.Finish(frame.status());
  worker_->SubmitStep(
      req->session_id(), static_cast<int>(req->timestep()), *std::move(frame), decode_ms, received,
      [rpc, resp](absl::StatusOr<StepReply> r) {
        if (r.ok()) FillStepResponse(*r, resp);
        rpc.Finish(r.status());
      },
      *std::move(identity));
  return rpc.reactor();
}

grpc::ServerUnaryReactor* PolicyServiceImpl::EndEpisode(grpc::CallbackServerContext* ctx,
                                                        const pb::EndEpisodeRequest* req,
                                                        pb::EndEpisodeResponse* resp) {
  const UnaryRpc rpc = Begin(ctx, "EndEpisode");
  absl::StatusOr<std::string> identity = rpc.Admit(req, &req->session_id());
  if (!identity.ok()) return rpc.Finish(identity.status());
  worker_->SubmitEnd(
      req->session_id(),
      [rpc, resp](absl::StatusOr<EndReply> r) {
        if (r.ok()) FillEndResponse(*r, resp);
        rpc.Finish(r.status());
      },
      *std::move(identity));
  return rpc.reactor();
}

}  // namespace vla::server
