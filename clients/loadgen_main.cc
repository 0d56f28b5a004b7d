// vla-loadgen: N concurrent closed-loop episodes against a vla-server on a loopback address.
//
//   vla-loadgen --server=127.0.0.1:50051 --sessions=8 --steps=5 --instruction="pick up ..."
//       [--frames=synthetic|DIR|VIDEO] [--policy=NAME] [--decode_mode=greedy] [--unnorm_key=K]
//       [--rate=STEPS_PER_S] [--deadline_s=600] [--check_isolation] [--json=PATH]
//
// Prints a progress line on stderr and a report on stdout; --json writes the report as one
// JSON object. Exit codes: 0 all steps ok (and isolation ok), 1 RPC errors or cut short by the
// deadline, 2 usage, 3 isolation mismatch, 4 cannot connect.
#include <algorithm>
#include <fstream>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/ascii.h"
#include "absl/time/time.h"
#include "clients/frame_source.h"
#include "clients/loadgen.h"
#include "clients/policy_client.h"
#include "clients/security_flags.h"
#include "engine/core/program_usage.h"
#include "vla/v1/policy.pb.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "Server address HOST:PORT (loopback only).");
ABSL_FLAG(int, sessions, 8, "Number of concurrent sessions (1..1024).");
ABSL_FLAG(int, steps, 5, "Steps per session (1..10000).");
ABSL_FLAG(std::string, frames, "synthetic",
          "synthetic (session i gets seed i), a directory of images, or a video file.");
ABSL_FLAG(std::string, instruction, "pick up the red block", "Task instruction.");
ABSL_FLAG(std::string, unnorm_key, "",
          "Dataset statistics key (empty: the server default, else its first key).");
ABSL_FLAG(std::string, policy, "default", "Reuse policy (see vla-client --help).");
ABSL_FLAG(std::string, params, "", "Reuse parameters, e.g. k1=40,k2=60.");
ABSL_FLAG(std::string, decode_mode, "greedy", "greedy, verify, verify_in_prefill or relaxed.");
ABSL_FLAG(std::string, encoding, "png", "Wire encoding of synthetic/video frames: png, jpeg, raw.");
ABSL_FLAG(double, timeout_s, 60.0, "Deadline of each RPC, seconds.");
ABSL_FLAG(double, connect_timeout_s, 10.0, "How long to wait for the connection, seconds.");
ABSL_FLAG(double, deadline_s, 600.0, "Bound of the whole run, seconds (no RPC starts after it).");
ABSL_FLAG(double, rate, 0,
          "Open loop: target total steps/s, sessions staggered (latency from the due time); "
          "0 = closed loop (each session sends its next step when the reply arrives).");
ABSL_FLAG(bool, check_isolation, false,
          "Afterwards rerun each session alone and check that its tokens are the same.");
ABSL_FLAG(std::string, json, "", "Write the report as JSON to this file.");
ABSL_FLAG(bool, progress, true, "Print a progress line on stderr.");

namespace {

constexpr int kExitOk = 0;
constexpr int kExitErrors = 1;
constexpr int kExitUsage = 2;
constexpr int kExitIsolation = 3;
constexpr int kExitConnect = 4;

int Usage(const std::string& message) {
  std::cerr << "vla-loadgen: " << message << "\n";
  return kExitUsage;
}

}  // namespace

int main(int argc, char** argv) {
  vla::SetProgramUsage("Concurrent closed-loop load against a vla-server.");
  absl::ParseCommandLine(argc, argv);
  using namespace vla::clients;  // NOLINT(build/namespaces)

  const std::string server = absl::GetFlag(FLAGS_server);
  if (!IsLoopbackTarget(server)) {
    return Usage("--server must be a loopback address (127.x.x.x, localhost, [::1]): " + server);
  }
  LoadgenOptions options;
  options.sessions = absl::GetFlag(FLAGS_sessions);
  options.steps = absl::GetFlag(FLAGS_steps);
  if (options.sessions < 1 || options.sessions > 1024) return Usage("--sessions: 1..1024");
  if (options.steps < 1 || options.steps > 10000) return Usage("--steps: 1..10000");
  const double deadline_s = absl::GetFlag(FLAGS_deadline_s);
  const double timeout_s = absl::GetFlag(FLAGS_timeout_s);
  if (!(deadline_s > 0) || deadline_s > 86400) return Usage("--deadline_s: (0, 86400]");
  if (!(timeout_s > 0)) return Usage("--timeout_s must be > 0");
  options.deadline = absl::Seconds(deadline_s);
  options.rate = absl::GetFlag(FLAGS_rate);
  if (!(options.rate >= 0) || options.rate > 1e6) return Usage("--rate: [0, 1e6]");
  options.check_isolation = absl::GetFlag(FLAGS_check_isolation);
  options.progress = absl::GetFlag(FLAGS_progress);
  options.frames = absl::GetFlag(FLAGS_frames);
  absl::StatusOr<WireEncoding> encoding = ParseWireEncoding(absl::GetFlag(FLAGS_encoding));
  if (!encoding.ok()) return Usage(std::string(encoding.status().message()));
  options.frame_options.encoding = *encoding;

  absl::StatusOr<vla::v1::ReusePolicy> policy = ParsePolicyName(absl::GetFlag(FLAGS_policy));
  if (!policy.ok()) return Usage(std::string(policy.status().message()));
  absl::StatusOr<vla::v1::ReuseParams> params = ParseReuseParams(absl::GetFlag(FLAGS_params));
  if (!params.ok()) return Usage(std::string(params.status().message()));
  const std::string mode = absl::GetFlag(FLAGS_decode_mode);
  absl::StatusOr<vla::v1::DecodeMode> decode_mode = ParseDecodeModeName(mode);
  if (!decode_mode.ok()) {
    return Usage("--decode_mode: " + std::string(decode_mode.status().message()));
  }
  options.start.set_instruction(absl::GetFlag(FLAGS_instruction));
  options.start.set_unnorm_key(absl::GetFlag(FLAGS_unnorm_key));
  options.start.set_policy(*policy);
  *options.start.mutable_params() = *params;
  options.start.set_decode_mode(*decode_mode);

  ClientOptions client_options;
  client_options.rpc_timeout = absl::Seconds(std::min(timeout_s, deadline_s));
  client_options.connect_timeout = absl::Seconds(absl::GetFlag(FLAGS_connect_timeout_s));
  absl::StatusOr<ClientSecurity> security = SecurityFromFlags();
  if (!security.ok()) return Usage(std::string(security.status().message()));
  client_options.security = std::move(*security);
  absl::StatusOr<std::unique_ptr<PolicyClient>> client =
      PolicyClient::Connect(server, client_options);
  if (!client.ok()) {
    std::cerr << "vla-loadgen: " << FormatStatus(client.status()) << "\n";
    return kExitConnect;
  }

  if (options.start.unnorm_key().empty()) {
    // The server requires a key when the model holds several: take its default or the first.
    absl::StatusOr<vla::v1::GetModelInfoResponse> info = (*client)->GetModelInfo();
    if (!info.ok()) {
      std::cerr << "vla-loadgen: GetModelInfo: " << FormatStatus(info.status()) << "\n";
      return kExitConnect;
    }
    std::string key = info->default_unnorm_key();
    if (key.empty() && info->unnorm_keys_size() > 0) key = info->unnorm_keys(0);
    options.start.set_unnorm_key(key);
  }

  absl::StatusOr<LoadgenResult> result = RunLoadgen(**client, options);
  if (!result.ok()) {
    std::cerr << "vla-loadgen: " << FormatStatus(result.status()) << "\n";
    return kExitUsage;
  }
  std::cout << FormatLoadgenResult(*result);
  const std::string json_path = absl::GetFlag(FLAGS_json);
  if (!json_path.empty()) {
    nlohmann::json j = LoadgenResultToJson(*result);
    j["config"] = {{"server", server},
                   {"frames", options.frames},
                   {"policy", PolicyName(*policy)},
                   {"decode_mode", absl::AsciiStrToLower(mode)},
                   {"instruction", options.start.instruction()},
                   {"unnorm_key", options.start.unnorm_key()},
                   {"deadline_s", deadline_s},
                   {"rate", options.rate},
                   {"check_isolation", options.check_isolation}};
    std::ofstream out(json_path);
    out << j.dump(2) << "\n";
    if (!out) {
      std::cerr << "vla-loadgen: cannot write " << json_path << "\n";
      return kExitErrors;
    }
  }
  if (!result->isolation_mismatches.empty()) return kExitIsolation;
  return result->ok() ? kExitOk : kExitErrors;
}
