#include "server/policy_service.h"

#include <chrono>
#include <cstdio>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/tokenizer/tokenizer.h"
#include "vla/v1/request_parsing.h"

namespace vla::server {
namespace {
using Clock = std::chrono::steady_clock;
namespace pb = vla::v1;

absl::StatusOr<selection::PolicyKind> FromProto(pb::ReusePolicy p, selection::PolicyKind dflt) {
  switch (p) {
    case pb::POLICY_UNSPECIFIED: return dflt;
    case pb::POLICY_NONE: return selection::PolicyKind::kNone;
    case pb::POLICY_INFOENTROPY: return selection::PolicyKind::kInfoEntropy;
    case pb::POLICY_VISUAL_ENTROPY: return selection::PolicyKind::kVisualEntropy;
    case pb::POLICY_ATTENTION_ENTROPY: return selection::PolicyKind::kAttentionEntropy;
    case pb::POLICY_STATIC_COMBINED: return selection::PolicyKind::kStaticCombined;
    case pb::POLICY_VLA_CACHE: return selection::PolicyKind::kVlaCache;
    case pb::POLICY_FASTV: return selection::PolicyKind::kFastV;
    case pb::POLICY_SPARSEVLM: return selection::PolicyKind::kSparseVlm;
    default: break;
  }
  return absl::InvalidArgumentError(absl::StrCat("policy: unknown reuse policy value ", static_cast<int>(p)));
}

pb::ReusePolicy ToProto(selection::PolicyKind k) {
  switch (k) {
    case selection::PolicyKind::kNone: return pb::POLICY_NONE;
    case selection::PolicyKind::kInfoEntropy: return pb::POLICY_INFOENTROPY;
    case selection::PolicyKind::kVisualEntropy: return pb::POLICY_VISUAL_ENTROPY;
    case selection::PolicyKind::kAttentionEntropy: return pb::POLICY_ATTENTION_ENTROPY;
    case selection::PolicyKind::kStaticCombined: return pb::POLICY_STATIC_COMBINED;
    case selection::PolicyKind::kVlaCache: return pb::POLICY_VLA_CACHE;
    case selection::PolicyKind::kFastV: return pb::POLICY_FASTV;
    case selection::PolicyKind::kSparseVlm: return pb::POLICY_SPARSEVLM;
  }
  return pb::POLICY_UNSPECIFIED;
}

absl::StatusOr<openvla::DecodeMode> FromProto(pb::DecodeMode m) {
  switch (m) {
    case pb::DECODE_MODE_UNSPECIFIED:
    case pb::DECODE_MODE_GREEDY: return openvla::DecodeMode::kGreedy;
    case pb::DECODE_MODE_VERIFY: return openvla::DecodeMode::kVerify;
    case pb::DECODE_MODE_VERIFY_IN_PREFILL: return openvla::DecodeMode::kVerifyInPrefill;
    case pb::DECODE_MODE_RELAXED: return openvla::DecodeMode::kRelaxed;
    default: break;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("decode_mode: unknown value ", static_cast<int>(m)));
}

pb::DecodeMode ToProto(openvla::DecodeMode m) {
  switch (m) {
    case openvla::DecodeMode::kGreedy: return pb::DECODE_MODE_GREEDY;
    case openvla::DecodeMode::kVerify: return pb::DECODE_MODE_VERIFY;
    case openvla::DecodeMode::kVerifyInPrefill: return pb::DECODE_MODE_VERIFY_IN_PREFILL;
    case openvla::DecodeMode::kRelaxed: return pb::DECODE_MODE_RELAXED;
  }
  return pb::DECODE_MODE_UNSPECIFIED;
}

absl::Status ApplyParams(const pb::ReuseParams& in, selection::PolicyParams* p, int* max_age) {
  auto range = [](const char* name, double v, double lo, double hi) -> absl::Status {
    if (!(v >= lo && v <= hi)) {
      return absl::InvalidArgumentError(
          absl::StrCat("reuse params: ", name, " = ", v, " outside [", lo, ", ", hi, "]"));
    }
    return absl::OkStatus();
  };
#define VLA_PARAM(field, lo, hi, target)                               \
  if (in.has_##field()) {                                               \
    if (auto s = range(#field, in.field(), lo, hi); !s.ok()) return s;  \
    target = in.field();                                                \
  }
  VLA_PARAM(k1, 0, 256, p->k1);
  VLA_PARAM(k2, 0, 256, p->k2);
  VLA_PARAM(schedule_steps, 1, 1e9, p->T);
  VLA_PARAM(similarity_threshold, 1e-9, 1.0, p->similarity_threshold);
  VLA_PARAM(max_static_tokens, 0, 256, p->max_static);
  VLA_PARAM(vla_cache_top_k, 0, 256, p->vla_cache_top_k);
  VLA_PARAM(fastv_layer, 1, 1e6, p->fastv_k);
  VLA_PARAM(fastv_ratio, 0.0, 1.0, p->fastv_drop_ratio);
  VLA_PARAM(vla_cache_attention_layer, 0, 1e6, p->vla_cache_relevance_layer);
  VLA_PARAM(vla_cache_growth_factor, 0.0, 1.0, p->growth_factor);
  VLA_PARAM(max_reuse_age, 0, 1e9, *max_age);
#undef VLA_PARAM
  if (in.has_static_alpha()) {
    if (auto s = range("static_alpha", in.static_alpha(), 0.0, 1.0); !s.ok()) return s;
    const int total = p->static_combined_split.k_vis + p->static_combined_split.k_attn;
    p->static_combined_split.k_vis = static_cast<int>(std::lround(in.static_alpha() * total));
    p->static_combined_split.k_attn = total - p->static_combined_split.k_vis;
  }
  if (in.has_prune_previous_step()) {
    p->prune_attention = in.prune_previous_step() ? selection::PruneAttention::kPreviousStep
                                                  : selection::PruneAttention::kCurrentStep;
  }
  if (in.has_sparsevlm_keep_tokens()) {
    if (auto s = range("sparsevlm_keep_tokens", in.sparsevlm_keep_tokens(), 1, 256); !s.ok()) return s;
    // Scale the published schedule so that its last stage keeps the requested count.
    const double f = static_cast<double>(in.sparsevlm_keep_tokens()) / p->sparsevlm_keep.back();
    for (int& k : p->sparsevlm_keep) k = std::clamp(static_cast<int>(std::lround(k * f)), 1, 256);
  }
  return absl::OkStatus();
}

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
      return absl::InvalidArgumentError(absl::StrCat("session_id \"", session_id,
                                                     "\" does not match its ", kSessionIdMetadataKey,
                                                     " metadata \"", value, "\""));
    }
  }
  return absl::OkStatus();
}

}  // namespace

grpc::Status ToGrpcStatus(const absl::Status& s) {
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), std::string(s.message()));
}

void FinishRpc(grpc::ServerUnaryReactor* reactor, const char* rpc, const absl::Status& s,
               Metrics* metrics) {
  if (metrics) metrics->CountRequest(rpc, absl::StatusCodeToString(s.code()));
  if (!s.ok()) {
    std::fprintf(stderr, "rpc=%s code=%s message=\"%s\"\n", rpc,
                 absl::StatusCodeToString(s.code()).c_str(), std::string(s.message()).c_str());
  }
  reactor->Finish(ToGrpcStatus(s));
}

void FillParams(selection::PolicyKind kind, const selection::PolicyParams& p, int max_reuse_age,
                pb::ReuseParams* out) {
  out->set_k1(p.k1);
  out->set_k2(p.k2);
  out->set_schedule_steps(p.T);
  out->set_similarity_threshold(p.similarity_threshold);
  out->set_max_static_tokens(p.max_static);
  out->set_vla_cache_top_k(p.vla_cache_top_k);
  out->set_fastv_layer(p.fastv_k);
  out->set_fastv_ratio(p.fastv_drop_ratio);
  const int total = p.static_combined_split.k_vis + p.static_combined_split.k_attn;
  out->set_static_alpha(total > 0 ? static_cast<double>(p.static_combined_split.k_vis) / total : 0.5);
  out->set_vla_cache_attention_layer(p.vla_cache_relevance_layer);
  out->set_vla_cache_growth_factor(p.growth_factor);
  out->set_sparsevlm_keep_tokens(p.sparsevlm_keep.empty() ? 0 : p.sparsevlm_keep.back());
  out->set_max_reuse_age(max_reuse_age);
}

void FillStartResponse(const StartReply& r, pb::StartEpisodeResponse* out) {
  out->set_session_id(r.session_id);
  out->set_prompt_length(r.prompt_length);
  out->set_text_tokens(r.text_tokens);
  out->set_policy(ToProto(r.policy));
  FillParams(r.policy, r.params, r.max_reuse_age, out->mutable_params());
  out->set_ttl_seconds(r.ttl_seconds);
  out->set_unnorm_key(r.unnorm_key);
  out->set_decode_mode(ToProto(r.decode_mode));
}

void FillStepResponse(const StepReply& r, pb::StepResponse* out) {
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
  s->set_reuse_ratio(r.reused / 256.0);
  s->set_decode_passes(static_cast<uint32_t>(r.decode_passes));
  s->set_draft_tokens_accepted(static_cast<uint32_t>(r.draft_accepted));
  for (const auto& [k, v] : r.durations_ms) (*s->mutable_durations_ms())[k] = v;
  for (int i : r.reused_indices) out->add_reused_token_indices(i);
  for (int i : r.important_indices) out->add_important_token_indices(i);
  for (int i : r.static_indices) out->add_static_token_indices(i);
}

PolicyServiceImpl::PolicyServiceImpl(ServiceOptions options, EngineWorker* worker, Metrics* metrics)
    : options_(std::move(options)), worker_(worker), metrics_(metrics) {}

bool PolicyServiceImpl::Admit(grpc::CallbackServerContext* ctx, grpc::ServerUnaryReactor* reactor,
                              const char* rpc, std::string* identity) const {
  absl::StatusOr<std::string> id = Identify(*ctx);
  if (!id.ok()) {
    FinishRpc(reactor, rpc, id.status(), metrics_);
    return false;
  }
  *identity = std::move(*id);
  return true;
}

absl::Status CheckUtf8(const google::protobuf::Message& request) {
  const std::string field = pb::FindInvalidUtf8(request);
  if (field.empty()) return absl::OkStatus();
  return absl::InvalidArgumentError(
      absl::StrCat(field, ": not valid UTF-8 (every string field must be UTF-8)"));
}

bool PolicyServiceImpl::CheckStrings(const google::protobuf::Message& request,
                                     grpc::ServerUnaryReactor* reactor, const char* rpc) const {
  absl::Status s = CheckUtf8(request);
  if (!s.ok()) FinishRpc(reactor, rpc, s, metrics_);
  return s.ok();
}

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

absl::StatusOr<EpisodeConfig> ToEpisodeConfig(const pb::StartEpisodeRequest& req,
                                              selection::PolicyKind default_policy) {
  EpisodeConfig c;
  c.instruction = req.instruction();
  c.unnorm_key = req.unnorm_key();
  c.session_id = req.session_id();
  auto kind = FromProto(req.policy(), default_policy);
  if (!kind.ok()) return kind.status();
  c.policy = *kind;
  if (req.has_params()) {
    if (absl::Status s = ApplyParams(req.params(), &c.params, &c.max_reuse_age); !s.ok()) return s;
  }
  auto mode = FromProto(req.decode_mode());
  if (!mode.ok()) return mode.status();
  c.decode_mode = *mode;
  if (req.relaxed_bins() > 255) {
    return absl::InvalidArgumentError(
        absl::StrCat("relaxed_bins ", req.relaxed_bins(), " exceeds the 256 action bins"));
  }
  if (req.relaxed_bins() > 0) c.relaxed_bins = static_cast<int>(req.relaxed_bins());
  return c;
}

grpc::ServerUnaryReactor* PolicyServiceImpl::GetModelInfo(grpc::CallbackServerContext* ctx,
                                                          const pb::GetModelInfoRequest*,
                                                          pb::GetModelInfoResponse* resp) {
  auto* reactor = ctx->DefaultReactor();
  std::string identity;
  if (!Admit(ctx, reactor, "GetModelInfo", &identity)) return reactor;
  const openvla::ModelInfo& m = worker_->model_info();
  resp->set_model_name(options_.model_name);
  resp->set_model_dir(m.model_dir);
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
  FillParams(worker_->options().default_policy, selection::PolicyParams{}, 0,
             resp->mutable_default_params());
  FinishRpc(reactor, "GetModelInfo", absl::OkStatus(), metrics_);
  return reactor;
}

grpc::ServerUnaryReactor* PolicyServiceImpl::Predict(grpc::CallbackServerContext* ctx,
                                                     const pb::PredictRequest* req,
                                                     pb::PredictResponse* resp) {
  auto* reactor = ctx->DefaultReactor();
  std::string identity;
  if (!Admit(ctx, reactor, "Predict", &identity)) return reactor;
  if (!CheckStrings(*req, reactor, "Predict")) return reactor;
  const auto received = Clock::now();
  double decode_ms = 0;
  auto frame = ToFrame(req->image(), &decode_ms);
  if (!frame.ok()) {
    FinishRpc(reactor, "Predict", frame.status(), metrics_);
    return reactor;
  }
  Metrics* metrics = metrics_;
  worker_->SubmitPredict(req->instruction(), req->unnorm_key(), std::move(*frame), decode_ms,
                         received, [reactor, resp, metrics](absl::StatusOr<StepReply> r) {
                           if (r.ok()) {
                             pb::StepResponse step;
                             FillStepResponse(*r, &step);
                             *resp->mutable_action() = step.action();
                             *resp->mutable_tokens() = step.tokens();
                             *resp->mutable_stats() = step.stats();
                           }
                           FinishRpc(reactor, "Predict", r.status(), metrics);
                         });
  return reactor;
}

grpc::ServerUnaryReactor* PolicyServiceImpl::StartEpisode(grpc::CallbackServerContext* ctx,
                                                          const pb::StartEpisodeRequest* req,
                                                          pb::StartEpisodeResponse* resp) {
  auto* reactor = ctx->DefaultReactor();
  std::string identity;
  if (!Admit(ctx, reactor, "StartEpisode", &identity)) return reactor;
  if (!CheckStrings(*req, reactor, "StartEpisode")) return reactor;
  if (absl::Status s = CheckSessionMetadata(*ctx, req->session_id()); !s.ok()) {
    FinishRpc(reactor, "StartEpisode", s, metrics_);
    return reactor;
  }
  auto config = ToEpisodeConfig(*req);
  if (!config.ok()) {
    FinishRpc(reactor, "StartEpisode", config.status(), metrics_);
    return reactor;
  }
  config->owner = std::move(identity);
  Metrics* metrics = metrics_;
  worker_->SubmitStart(std::move(*config), [reactor, resp, metrics](absl::StatusOr<StartReply> r) {
    if (r.ok()) FillStartResponse(*r, resp);
    FinishRpc(reactor, "StartEpisode", r.status(), metrics);
  });
  return reactor;
}

grpc::ServerUnaryReactor* PolicyServiceImpl::Step(grpc::CallbackServerContext* ctx,
                                                  const pb::StepRequest* req,
                                                  pb::StepResponse* resp) {
  auto* reactor = ctx->DefaultReactor();
  std::string identity;
  if (!Admit(ctx, reactor, "Step", &identity)) return reactor;
  if (!CheckStrings(*req, reactor, "Step")) return reactor;
  if (absl::Status s = CheckSessionMetadata(*ctx, req->session_id()); !s.ok()) {
    FinishRpc(reactor, "Step", s, metrics_);
    return reactor;
  }
  const auto received = Clock::now();
  if (req->session_id().empty()) {
    FinishRpc(reactor, "Step", absl::InvalidArgumentError("session_id is empty"), metrics_);
    return reactor;
  }
  double decode_ms = 0;
  auto frame = ToFrame(req->image(), &decode_ms);
  if (!frame.ok()) {
    FinishRpc(reactor, "Step", frame.status(), metrics_);
    return reactor;
  }
  Metrics* metrics = metrics_;
  worker_->SubmitStep(req->session_id(), static_cast<int>(req->timestep()), std::move(*frame),
                      decode_ms, received, [reactor, resp, metrics](absl::StatusOr<StepReply> r) {
                        if (r.ok()) FillStepResponse(*r, resp);
                        FinishRpc(reactor, "Step", r.status(), metrics);
                      }, std::move(identity));
  return reactor;
}

grpc::ServerUnaryReactor* PolicyServiceImpl::EndEpisode(grpc::CallbackServerContext* ctx,
                                                        const pb::EndEpisodeRequest* req,
                                                        pb::EndEpisodeResponse* resp) {
  auto* reactor = ctx->DefaultReactor();
  std::string identity;
  if (!Admit(ctx, reactor, "EndEpisode", &identity)) return reactor;
  if (!CheckStrings(*req, reactor, "EndEpisode")) return reactor;
  if (absl::Status s = CheckSessionMetadata(*ctx, req->session_id()); !s.ok()) {
    FinishRpc(reactor, "EndEpisode", s, metrics_);
    return reactor;
  }
  Metrics* metrics = metrics_;
  worker_->SubmitEnd(req->session_id(), [reactor, resp, metrics](absl::StatusOr<EndReply> r) {
    if (r.ok()) {
      resp->set_session_id(r->session_id);
      resp->set_steps(r->steps);
      resp->set_mean_reuse_ratio(r->mean_reuse_ratio);
      resp->set_total_prefill_flops(static_cast<uint64_t>(r->total_prefill_flops));
      resp->set_total_full_prefill_flops(static_cast<uint64_t>(r->total_full_prefill_flops));
      resp->set_mean_step_ms(r->mean_step_ms);
    }
    FinishRpc(reactor, "EndEpisode", r.status(), metrics);
  }, std::move(identity));
  return reactor;
}

}  // namespace vla::server
