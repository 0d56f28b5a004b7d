// The gRPC PolicyService (callback API). Reactors validate and convert requests into plain
// structs (server/proto_convert.h), decode images, submit to the EngineWorker and return without blocking; the worker's
// callbacks finish the RPCs. Protobuf types stop here.
#pragma once

#include <memory>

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
  grpc::ServerUnaryReactor* Step(grpc::CallbackServerContext* ctx,
                                 const vla::v1::StepRequest* req,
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
  // Identifies the caller into `identity`; when that fails, finishes the RPC with the error
  // (counted and logged as `rpc`) and returns false.
  bool Admit(grpc::CallbackServerContext* ctx, grpc::ServerUnaryReactor* reactor, const char* rpc,
             std::string* identity) const;
  // CheckUtf8(request); when that fails, finishes the RPC with the error (as Admit) and returns
  // false.
  bool CheckStrings(const google::protobuf::Message& request, grpc::ServerUnaryReactor* reactor,
                    const char* rpc) const;

  ServiceOptions options_;
  EngineWorker* worker_;
  Metrics* metrics_;
};

// Records the request metric and logs one line for a failed RPC.
void FinishRpc(grpc::ServerUnaryReactor* reactor, const char* rpc, const absl::Status& s,
               Metrics* metrics);

}  // namespace vla::server
