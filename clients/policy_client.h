// A thin synchronous wrapper around the vla.v1.PolicyService stub: every RPC has a deadline
// and returns absl::Status(Or), with the gRPC code mapped one to one onto absl::StatusCode
// (the numeric values are the same) and the server's message kept verbatim.
#ifndef VLA_CLIENTS_POLICY_CLIENT_H_
#define VLA_CLIENTS_POLICY_CLIENT_H_

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "clients/channel_security.h"
#include "vla/v1/policy.grpc.pb.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

// The request metadata key that carries the session id on every session RPC (StartEpisode,
// Step, EndEpisode, StreamEpisode), so that a proxy in front of several replicas can route all
// calls of a session to the replica that holds it (deploy/nginx/). Lowercase, as gRPC requires.
inline constexpr char kSessionIdMetadataKey[] = "x-vla-session-id";

// A fresh random 128-bit session id: 32 lowercase hex characters (StartEpisodeRequest's form).
std::string NewSessionId();

// grpc::Status -> absl::Status with the same code and message.
absl::Status FromGrpcStatus(const grpc::Status& status);

// "INVALID_ARGUMENT: image: not a JPEG or PNG" — the form the CLI prints errors in.
std::string FormatStatus(const absl::Status& status);

// Policy names as the CLI and JSON use them: "none", "infoentropy", "visual_entropy",
// "attention_entropy", "static_combined", "vla_cache", "fastv", "sparsevlm"; "" and "default"
// mean POLICY_UNSPECIFIED. Case-insensitive; '-' is accepted for '_'.
absl::StatusOr<vla::v1::ReusePolicy> ParsePolicyName(absl::string_view name);
// The inverse: "default" for POLICY_UNSPECIFIED, "unknown(N)" for values this build lacks.
std::string PolicyName(vla::v1::ReusePolicy policy);

// "greedy", "verify", "verify_in_prefill", "relaxed" (case-insensitive) -> DecodeMode; another
// name (also "unspecified") is INVALID_ARGUMENT naming the known ones.
absl::StatusOr<vla::v1::DecodeMode> ParseDecodeModeName(const std::string& name);

// Parses "k1=40,k2=60,schedule_steps=10,similarity_threshold=0.996" into ReuseParams. Keys are
// the ReuseParams field names; values must parse as the field's type (unsigned integer or
// number). Empty input gives empty params. An unknown key or bad value is INVALID_ARGUMENT.
absl::StatusOr<vla::v1::ReuseParams> ParseReuseParams(absl::string_view text);

// Options of a PolicyClient.
struct ClientOptions {
  // Deadline of each unary RPC, and of each message of a stream.
  absl::Duration rpc_timeout = absl::Seconds(60);
  // How long Connect waits for the channel to become ready; 0 = do not wait.
  absl::Duration connect_timeout = absl::Seconds(10);
  // Largest reply accepted, bytes.
  int max_receive_message_bytes = 64 << 20;
  // TLS, client certificate and bearer token (clients/channel_security.h); default: plaintext,
  // no token.
  ClientSecurity security;
};

// One episode over a StreamEpisode stream. Not thread-safe; the calls must be made in the
// order Start, Step*, Finish. The whole stream shares one deadline (see
// PolicyClient::OpenStream). The call itself is opened by Start, with the session id (the
// request's, or a NewSessionId() when it leaves it empty) as kSessionIdMetadataKey metadata.
class EpisodeStream {
 public:
  ~EpisodeStream();
  EpisodeStream(const EpisodeStream&) = delete;
  EpisodeStream& operator=(const EpisodeStream&) = delete;

  // Sends the `start` message and waits for `started`.
  absl::StatusOr<vla::v1::StartEpisodeResponse> Start(const vla::v1::StartEpisodeRequest& req);
  // Sends one `step` and waits for its reply.
  absl::StatusOr<vla::v1::StepResponse> Step(const vla::v1::StepRequest& req);
  // Half-closes the stream and returns the final status. Idempotent.
  absl::Status Finish();

 private:
  friend class PolicyClient;
  EpisodeStream(vla::v1::PolicyService::Stub* stub, absl::Duration timeout);
  // Sends `msg` and reads one reply; on any failure, finishes the stream and returns its
  // status (or a synthesised one when the server closed without an error).
  absl::StatusOr<vla::v1::StreamEpisodeResponse> RoundTrip(
      const vla::v1::StreamEpisodeRequest& msg);

  vla::v1::PolicyService::Stub* stub_;
  std::chrono::system_clock::time_point deadline_;
  grpc::ClientContext context_;
  // Null until Start opens the call.
  std::unique_ptr<
      grpc::ClientReaderWriter<vla::v1::StreamEpisodeRequest, vla::v1::StreamEpisodeResponse>>
      stream_;
  bool finished_ = false;
  absl::Status final_status_;
};

// Thread-safe (the stub is); each call builds its own ClientContext.
class PolicyClient {
 public:
  // Creates a channel to `target` (HOST:PORT; options.security: TLS and token, else plaintext;
  // a bad security file is an error here). When options.connect_timeout > 0,
  // waits for the channel to connect and returns UNAVAILABLE naming the target otherwise.
  static absl::StatusOr<std::unique_ptr<PolicyClient>> Connect(
      const std::string& target, const ClientOptions& options = ClientOptions());

  absl::StatusOr<vla::v1::GetModelInfoResponse> GetModelInfo();
  absl::StatusOr<vla::v1::PredictResponse> Predict(const vla::v1::PredictRequest& req);
  // The session RPCs send the session id as kSessionIdMetadataKey metadata. StartEpisode
  // chooses the id itself (NewSessionId) when `req` leaves it empty, so that the first call of
  // a session is routed by it too.
  absl::StatusOr<vla::v1::StartEpisodeResponse> StartEpisode(
      const vla::v1::StartEpisodeRequest& req);
  absl::StatusOr<vla::v1::StepResponse> Step(const vla::v1::StepRequest& req);
  absl::StatusOr<vla::v1::EndEpisodeResponse> EndEpisode(const std::string& session_id);

  // Opens a StreamEpisode stream whose deadline is `total_timeout` from now (the stream as a
  // whole: pick it from the number of steps). The stream must not outlive this client.
  std::unique_ptr<EpisodeStream> OpenStream(absl::Duration total_timeout);

  const std::string& target() const { return target_; }
  vla::v1::PolicyService::Stub* stub() { return stub_.get(); }

 private:
  PolicyClient(std::string target, std::shared_ptr<grpc::Channel> channel,
               const ClientOptions& options);
  void SetDeadline(grpc::ClientContext* ctx) const;

  std::string target_;
  ClientOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<vla::v1::PolicyService::Stub> stub_;
};

}  // namespace vla::clients

#endif  // VLA_CLIENTS_POLICY_CLIENT_H_
