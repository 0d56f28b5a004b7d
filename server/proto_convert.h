// vla.v1 messages <-> the episode layer's plain structs (episode/episode_types.h). Protobuf
// types stop here and in the reactors: nothing below server/ sees one.
#pragma once

#include <grpcpp/grpcpp.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "episode/episode_types.h"
#include "selection/policy.h"
#include "vla/v1/policy.pb.h"

namespace vla::server {

// A request whose string fields are not all UTF-8 reaches the service (the server's parsing
// keeps such bytes: vla/v1/request_parsing.h) and is refused here: INVALID_ARGUMENT naming the
// first such field ("session_id: not valid UTF-8 ..."). Every RPC checks this first.
absl::Status CheckUtf8(const google::protobuf::Message& request);

// The episode a StartEpisodeRequest asks for (`default_policy` when it names none), or
// INVALID_ARGUMENT. ReuseParams fields go through their knobs (selection::PolicyKnobs() and
// max_reuse_age), each range-checked once.
absl::StatusOr<episode::EpisodeConfig> ToEpisodeConfig(const vla::v1::StartEpisodeRequest& req,
                                                       selection::PolicyKind default_policy);

vla::v1::ReusePolicy ToProto(selection::PolicyKind kind);
vla::v1::DecodeMode ToProto(openvla::DecodeMode mode);

// absl::Status -> grpc::Status (same code, same message).
grpc::Status ToGrpcStatus(const absl::Status& s);

// Every ReuseParams field from `params` (and max_reuse_age): the parameters in use.
void FillParams(const selection::PolicyParams& params, int max_reuse_age,
                vla::v1::ReuseParams* out);
void FillStartResponse(const episode::StartReply& r, vla::v1::StartEpisodeResponse* out);
void FillStepResponse(const episode::StepReply& r, vla::v1::StepResponse* out);
void FillEndResponse(const episode::EndReply& r, vla::v1::EndEpisodeResponse* out);

}  // namespace vla::server
