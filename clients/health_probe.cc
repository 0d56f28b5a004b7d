// vla-health-probe: one grpc.health.v1.Health/Check against a server, for container
// HEALTHCHECKs and scripts (Kubernetes uses its native `grpc:` probe instead).
//
//   vla-health-probe [--server=HOST:PORT] [--service=NAME] [--timeout_s=S] [--tls ...]
//
// With the security flags of vla-client (--tls, --tls_ca, --tls_cert, --tls_key,
// --tls_server_name) it probes a TLS / mutual-TLS port; the server answers health checks
// without a bearer token.
//
// Exit status: 0 when the server answers SERVING for `service` ("" = the server as a whole);
// 1 when it answers anything else, or the RPC fails (e.g. UNAVAILABLE: nothing listens;
// NOT_FOUND: unknown service; DEADLINE_EXCEEDED) — the status is printed on stderr; 2 on a
// usage error. The whole probe, connection included, is bounded by --timeout_s.
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <iostream>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "clients/channel_security.h"
#include "clients/policy_client.h"
#include "clients/security_flags.h"
#include "grpc/health/v1/health.grpc.pb.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "Server address, HOST:PORT.");
ABSL_FLAG(std::string, service, "", "Service name to check (empty: the server as a whole).");
ABSL_FLAG(double, timeout_s, 5.0, "Deadline of the whole probe, seconds.");

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "vla-health-probe [--server=HOST:PORT] [--service=NAME] [--timeout_s=S] [--tls ...]: "
      "exits 0 when grpc.health.v1.Health/Check answers SERVING");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  const double timeout_s = absl::GetFlag(FLAGS_timeout_s);
  if (args.size() != 1 || !(timeout_s > 0)) {
    std::cerr << "vla-health-probe: takes no arguments and --timeout_s > 0; see --help\n";
    return 2;
  }
  const std::string server = absl::GetFlag(FLAGS_server);
  absl::StatusOr<vla::clients::ClientSecurity> security = vla::clients::SecurityFromFlags();
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel =
      security.ok() ? vla::clients::CreateSecureChannel(server, *security, grpc::ChannelArguments())
                    : security.status();
  if (!channel.ok()) {
    std::cerr << "vla-health-probe: " << vla::clients::FormatStatus(channel.status()) << "\n";
    return 2;
  }
  auto stub = grpc::health::v1::Health::NewStub(*channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() +
                   std::chrono::milliseconds(static_cast<int64_t>(timeout_s * 1000)));
  ctx.set_wait_for_ready(true);  // a server still starting is waited for, within the deadline
  grpc::health::v1::HealthCheckRequest req;
  req.set_service(absl::GetFlag(FLAGS_service));
  grpc::health::v1::HealthCheckResponse resp;
  const grpc::Status status = stub->Check(&ctx, req, &resp);
  if (!status.ok()) {
    std::cerr << "vla-health-probe: " << server << ": "
              << vla::clients::FormatStatus(vla::clients::FromGrpcStatus(status)) << "\n";
    return 1;
  }
  const std::string name = grpc::health::v1::HealthCheckResponse::ServingStatus_Name(resp.status());
  if (resp.status() != grpc::health::v1::HealthCheckResponse::SERVING) {
    std::cerr << "vla-health-probe: " << server << ": " << name << "\n";
    return 1;
  }
  std::cout << name << "\n";
  return 0;
}
