// The gRPC PolicyService (callback API). Reactors validate and convert requests into plain
// structs (server/proto_convert.h), decode images, submit to the EngineWorker and return
// without blocking; the worker's callbacks finish the RPCs. Protobuf types stop here.
#pragma once

#include <memory>
#include <string>

#include "server/auth.h"
#include "server/engine_worker.h"
#include "server/image_decoder.h"
#include "server/metrics.h"
#include "server/proto_convert.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla::server {

struct ServiceOptions {
  ImageLimits image_limits;
  std::string model_name = "openvla";
  // Who is calling (server/auth.h); default-constructed: no token required. Every
  // PolicyService RPC identifies its caller first; a session answers only to its starter.
  Authenticator authenticator;
};

// Records an RPC's outcome: the request metric (rpc, code) and, for a failure, one log line.
void RecordRpc(const char* rpc, const absl::Status& s, Metrics* metrics);

// One unary RPC: its reactor with the preamble every handler runs and the finish. Copyable, so
// a completion callback carries it.
class UnaryRpc {
 public:
  UnaryRpc(grpc::CallbackServerContext* ctx, const char* name, const Authenticator* authenticator,
           Metrics* metrics)
      : ctx_(ctx),
        reactor_(ctx->DefaultReactor()),
        name_(name),
        authenticator_(authenticator),
        metrics_(metrics) {}

  // The caller's identity (UNAUTHENTICATED when it has none), then, for a `request`, its
  // strings (CheckUtf8) and, for a `session_id`, the routing metadata (it must name the same
  // session when present). The identity, or the first error.
  absl::StatusOr<std::string> Admit(const google::protobuf::Message* request = nullptr,
                                    const std::string* session_id = nullptr) const;
  // Records the outcome (RecordRpc) and finishes the RPC; returns the reactor for the handler.
  grpc::ServerUnaryReactor* Finish(const absl::Status& s) const;
  grpc::ServerUnaryReactor* reactor() const { return reactor_; }

 private:
  grpc::CallbackServerContext* ctx_;
  grpc::ServerUnaryReactor* reactor_;
  const char* name_;
  const Authenticator* authenticator_;
  Metrics* metrics_;
};

class PolicyServiceImpl final : public vla::v1::PolicyService::CallbackService {
 public:
  PolicyServiceImpl(ServiceOptions options, EngineWorker* worker, Metrics* metrics);

  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* ctx,
                                         const vla::v1::GetModelInfoRequest* req,
                                         vla::v1::GetModelInfoResponse* resp) override;
  grpc::ServerUnaryReactor* Predict(grpc::CallbackServerContext* ctx,
                                    const vla::v1::PredictRequest* req,
                                    vla::v1::PredictResponse* resp) override;
  grpc::ServerUnaryReactor* StartEpisode(grpc::CallbackServerContext* ctx,
                                         const vla::v1::StartEpisodeRequest* req,
                                         vla::v1::StartEpisodeResponse* resp) override;
  grpc::ServerUnaryReactor* Step(grpc::CallbackServerContext* ctx, const vla::v1::StepRequest* req,
                                 vla::v1::StepResponse* resp) override;
  grpc::ServerUnaryReactor* EndEpisode(grpc::CallbackServerContext* ctx,
                                       const vla::v1::EndEpisodeRequest* req,
                                       vla::v1::EndEpisodeResponse* resp) override;
  grpc::ServerBidiReactor<vla::v1::StreamEpisodeRequest, vla::v1::StreamEpisodeResponse>*
  StreamEpisode(grpc::CallbackServerContext* ctx) override;

  // Shared by the unary and streaming paths.
  absl::StatusOr<EpisodeConfig> ToEpisodeConfig(const vla::v1::StartEpisodeRequest& req) const;
  absl::StatusOr<openvla::RgbImage> ToFrame(const vla::v1::Image& image, double* decode_ms) const;
  // The caller's identity, or UNAUTHENTICATED (see Authenticator::Identify).
  absl::StatusOr<std::string> Identify(const grpc::CallbackServerContext& ctx) const {
    return options_.authenticator.Identify(ctx);
  }
  EngineWorker* worker() const { return worker_; }
  Metrics* metrics() const { return metrics_; }

 private:
  UnaryRpc Begin(grpc::CallbackServerContext* ctx, const char* rpc) const {
    return UnaryRpc(ctx, rpc, &options_.authenticator, metrics_);
  }
  void FillModelInfo(vla::v1::GetModelInfoResponse* resp) const;

  ServiceOptions options_;
  EngineWorker* worker_;
  Metrics* metrics_;
};

}  // namespace vla::server
