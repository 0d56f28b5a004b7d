// vla-client: command-line client of the OpenVLA policy server.
//
//   vla-client [--server=HOST:PORT] info [--json]
//   vla-client predict --image=FILE --instruction=TEXT [--unnorm_key=K] [--json]
//   vla-client episode --frames=DIR|VIDEO|synthetic[:SEED] --instruction=TEXT --steps=N
//              [--policy=NAME] [--params=k1=40,k2=60,...] [--unnorm_key=K] [--json] [--stream]
//              [--overlay_dir=DIR]
//   vla-client compare --frames=DIR|VIDEO|synthetic[:SEED] --instruction=TEXT --steps=N
//              [--policies=none,infoentropy,...] [--unnorm_key=K] [--json]
//   vla-client farm --manifest=FILE --out_dir=DIR [--concurrency=N] [--max_steps=N]
//              [--max_episodes=N] [--rerun_failed=false]   (clients/farm_runner.h; resumable)
//
// Exit status: 0 on success, 1 when an RPC or a frame source fails (the gRPC code and message
// are printed on stderr), 2 on a usage error. With --json, stdout holds only JSON lines.
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/time/time.h"
#include "clients/episode_runner.h"
#include "clients/farm_command.h"
#include "clients/frame_source.h"
#include "clients/output_format.h"
#include "clients/overlay.h"
#include "clients/policy_client.h"
#include "clients/policy_compare.h"
#include "clients/security_flags.h"
#include "engine/core/program_usage.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "Server address, HOST:PORT.");
ABSL_FLAG(double, timeout_s, 60.0, "Deadline of each RPC (and each stream message), seconds.");
ABSL_FLAG(double, connect_timeout_s, 10.0, "How long to wait for the connection, seconds.");
ABSL_FLAG(bool, json, false, "Print JSON lines instead of a table.");
ABSL_FLAG(std::string, image, "", "predict: image file (JPEG or PNG).");
ABSL_FLAG(std::string, instruction, "", "Task instruction, e.g. \"pick up the red block\".");
ABSL_FLAG(std::string, unnorm_key, "", "Dataset statistics key (empty: the server default).");
ABSL_FLAG(std::string, frames, "synthetic",
          "episode: a directory of images, a video file, or synthetic[:SEED].");
ABSL_FLAG(int, steps, 10, "episode: number of steps (stops earlier if the frames run out).");
ABSL_FLAG(std::string, policy, "default",
          "episode: reuse policy: default none infoentropy visual_entropy attention_entropy "
          "static_combined vla_cache fastv sparsevlm.");
ABSL_FLAG(std::string, params, "",
          "episode: reuse parameters as key=value,... with vla.v1.ReuseParams field names, e.g. "
          "k1=40,k2=60,schedule_steps=10.");
ABSL_FLAG(std::string, decode_mode, "greedy",
          "episode: greedy | verify | verify_in_prefill | relaxed (multi-token verification).");
ABSL_FLAG(int, relaxed_bins, 0, "episode: relaxed acceptance in action bins (0: default 9).");
ABSL_FLAG(bool, stream, false, "episode: use one StreamEpisode stream instead of unary RPCs.");
ABSL_FLAG(std::string, session_id, "", "episode: client-chosen session id (32 hex chars).");
ABSL_FLAG(std::string, encoding, "png",
          "episode: wire format of video and synthetic frames: png, jpeg or raw.");
ABSL_FLAG(int, width, 224, "episode: synthetic frame width.");
ABSL_FLAG(int, height, 224, "episode: synthetic frame height.");
ABSL_FLAG(std::string, overlay_dir, "",
          "episode: write one PNG per step into this directory (created if needed): the frame "
          "with its 16x16 patch grid tinted by token role (reused/dropped, important, static, "
          "recomputed).");
ABSL_FLAG(std::string, policies,
          "none,infoentropy,visual_entropy,attention_entropy,static_combined,vla_cache,fastv,"
          "sparsevlm",
          "compare: comma-separated policies (none always runs, as the reference).");

namespace vla::clients {
namespace {

constexpr int kExitOk = 0;
constexpr int kExitError = 1;
constexpr int kExitUsage = 2;

int Fail(const absl::Status& s) {
  std::cerr << "vla-client: " << FormatStatus(s) << "\n";
  return kExitError;
}

int Usage(const std::string& why) {
  std::cerr << "vla-client: " << why << "\n"
            << "usage: vla-client [--server=HOST:PORT] info|predict|episode|compare|farm [flags]; "
               "see --help\n";
  return kExitUsage;
}

absl::StatusOr<std::unique_ptr<PolicyClient>> ConnectFromFlags() {
  ClientOptions o;
  o.rpc_timeout = absl::Seconds(absl::GetFlag(FLAGS_timeout_s));
  o.connect_timeout = absl::Seconds(absl::GetFlag(FLAGS_connect_timeout_s));
  absl::StatusOr<ClientSecurity> security = SecurityFromFlags();
  if (!security.ok()) return security.status();
  o.security = std::move(*security);
  return PolicyClient::Connect(absl::GetFlag(FLAGS_server), o);
}

int RunInfo(PolicyClient& client) {
  absl::StatusOr<vla::v1::GetModelInfoResponse> info = client.GetModelInfo();
  if (!info.ok()) return Fail(info.status());
  if (absl::GetFlag(FLAGS_json)) {
    std::cout << JsonLine(ModelInfoToJson(*info)) << std::endl;
  } else {
    std::cout << FormatModelInfo(*info);
  }
  return kExitOk;
}

int RunPredict(PolicyClient& client) {
  const std::string path = absl::GetFlag(FLAGS_image);
  if (path.empty()) return Usage("predict needs --image=FILE");
  absl::StatusOr<std::string> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return Fail(bytes.status());
  vla::v1::PredictRequest req;
  req.mutable_image()->set_encoded(std::move(*bytes));
  req.set_instruction(absl::GetFlag(FLAGS_instruction));
  req.set_unnorm_key(absl::GetFlag(FLAGS_unnorm_key));
  absl::StatusOr<vla::v1::PredictResponse> reply = client.Predict(req);
  if (!reply.ok()) return Fail(reply.status());
  if (absl::GetFlag(FLAGS_json)) {
    std::cout << JsonLine(PredictToJson(*reply)) << std::endl;
  } else {
    std::cout << FormatPredict(*reply);
  }
  return kExitOk;
}

int RunEpisodeCommand(PolicyClient& client) {
  const bool json = absl::GetFlag(FLAGS_json);
  EpisodeOptions options;
  options.steps = absl::GetFlag(FLAGS_steps);
  if (options.steps <= 0) return Usage("--steps must be > 0");
  options.stream = absl::GetFlag(FLAGS_stream);
  options.stream_timeout_per_message = absl::Seconds(absl::GetFlag(FLAGS_timeout_s));
  absl::StatusOr<vla::v1::ReusePolicy> policy = ParsePolicyName(absl::GetFlag(FLAGS_policy));
  if (!policy.ok()) return Usage(std::string(policy.status().message()));
  absl::StatusOr<vla::v1::ReuseParams> params = ParseReuseParams(absl::GetFlag(FLAGS_params));
  if (!params.ok()) return Usage(std::string(params.status().message()));
  options.start.set_instruction(absl::GetFlag(FLAGS_instruction));
  options.start.set_unnorm_key(absl::GetFlag(FLAGS_unnorm_key));
  options.start.set_session_id(absl::GetFlag(FLAGS_session_id));
  options.start.set_policy(*policy);
  *options.start.mutable_params() = *params;
  absl::StatusOr<vla::v1::DecodeMode> decode_mode =
      ParseDecodeModeName(absl::GetFlag(FLAGS_decode_mode));
  if (!decode_mode.ok()) {
    return Usage("--decode_mode: " + std::string(decode_mode.status().message()));
  }
  options.start.set_decode_mode(*decode_mode);
  if (absl::GetFlag(FLAGS_relaxed_bins) < 0) return Usage("--relaxed_bins must be >= 0");
  options.start.set_relaxed_bins(static_cast<uint32_t>(absl::GetFlag(FLAGS_relaxed_bins)));

  FrameSourceOptions fo;
  absl::StatusOr<WireEncoding> encoding = ParseWireEncoding(absl::GetFlag(FLAGS_encoding));
  if (!encoding.ok()) return Usage(std::string(encoding.status().message()));
  fo.encoding = *encoding;
  fo.synthetic_width = absl::GetFlag(FLAGS_width);
  fo.synthetic_height = absl::GetFlag(FLAGS_height);
  absl::StatusOr<std::unique_ptr<FrameSource>> frames =
      OpenFrameSource(absl::GetFlag(FLAGS_frames), fo);
  if (!frames.ok()) return Fail(frames.status());
  const std::string overlay_dir = absl::GetFlag(FLAGS_overlay_dir);
  if (!overlay_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(overlay_dir, ec);
    if (ec) {
      return Fail(absl::InvalidArgumentError(
          absl::StrCat("--overlay_dir ", overlay_dir, ": ", ec.message())));
    }
  }

  // With --json, stdout carries only the step lines; everything else goes to stderr.
  std::ostream& info_out = json ? std::cerr : std::cout;
  EpisodeCallbacks cb;
  cb.on_start = [&](const vla::v1::StartEpisodeResponse& r) {
    info_out << "session " << r.session_id() << "  policy " << PolicyName(r.policy()) << "  prompt "
             << r.prompt_length() << " positions  frames " << (*frames)->description() << "\n";
    if (!json) info_out << StepTableHeader() << "\n";
  };
  cb.on_step = [&](const vla::v1::StepResponse& step) {
    if (json) {
      std::cout << JsonLine(StepToJson(step)) << std::endl;
    } else {
      std::cout << StepTableRow(step) << std::endl;
    }
  };
  if (!overlay_dir.empty()) {
    cb.on_step_frame = [&](const vla::v1::Image& frame, const vla::v1::StepResponse& step) {
      return WriteOverlay(overlay_dir, frame, step);
    };
  }
  absl::StatusOr<vla::v1::EndEpisodeResponse> summary = RunEpisode(client, **frames, options, cb);
  if (!summary.ok()) return Fail(summary.status());
  info_out << FormatEpisodeSummary(*summary);
  if (!overlay_dir.empty()) {
    info_out << "overlay pictures: " << overlay_dir << "/" << OverlayFileName(0) << " ...\n";
  }
  if (summary->steps() < static_cast<uint32_t>(options.steps)) {
    std::cerr << "vla-client: frames ran out after " << summary->steps() << " of " << options.steps
              << " steps\n";
  }
  return kExitOk;
}

int RunCompareCommand(PolicyClient& client) {
  CompareOptions options;
  options.steps = absl::GetFlag(FLAGS_steps);
  if (options.steps <= 0) return Usage("--steps must be > 0");
  for (absl::string_view name :
       absl::StrSplit(absl::GetFlag(FLAGS_policies), ',', absl::SkipWhitespace())) {
    absl::StatusOr<vla::v1::ReusePolicy> p = ParsePolicyName(name);
    if (!p.ok()) return Usage(std::string(p.status().message()));
    options.policies.push_back(*p);
  }
  options.start.set_instruction(absl::GetFlag(FLAGS_instruction));
  options.start.set_unnorm_key(absl::GetFlag(FLAGS_unnorm_key));
  absl::StatusOr<vla::v1::ReuseParams> params = ParseReuseParams(absl::GetFlag(FLAGS_params));
  if (!params.ok()) return Usage(std::string(params.status().message()));
  *options.start.mutable_params() = *params;
  FrameSourceOptions fo;
  absl::StatusOr<WireEncoding> encoding = ParseWireEncoding(absl::GetFlag(FLAGS_encoding));
  if (!encoding.ok()) return Usage(std::string(encoding.status().message()));
  fo.encoding = *encoding;
  fo.synthetic_width = absl::GetFlag(FLAGS_width);
  fo.synthetic_height = absl::GetFlag(FLAGS_height);
  absl::StatusOr<std::unique_ptr<FrameSource>> frames =
      OpenFrameSource(absl::GetFlag(FLAGS_frames), fo);
  if (!frames.ok()) return Fail(frames.status());
  absl::StatusOr<std::vector<PolicyFigures>> figures = RunComparison(client, **frames, options);
  if (!figures.ok()) return Fail(figures.status());
  if (absl::GetFlag(FLAGS_json)) {
    for (const PolicyFigures& f : *figures) {
      nlohmann::json j = {{"policy", PolicyName(f.policy)},
                          {"steps", f.steps},
                          {"mean_reuse_ratio", f.mean_reuse_ratio},
                          {"flops_saved", f.flops_saved},
                          {"mean_prefill_ms", f.mean_prefill_ms},
                          {"prefill_time_saved", f.prefill_time_saved},
                          {"token_agreement", f.token_agreement},
                          {"step_agreement", f.step_agreement}};
      std::cout << JsonLine(j) << std::endl;
    }
  } else {
    std::cout << "frames " << (*frames)->description() << ", " << (*figures)[0].steps
              << " steps per policy\n"
              << FormatComparisonMarkdown(*figures);
  }
  return kExitOk;
}

int Main(int argc, char** argv) {
  vla::SetProgramUsage(
      "vla-client [--server=HOST:PORT] info | predict --image=F --instruction=S | episode "
      "--frames=DIR|VIDEO|synthetic --instruction=S --steps=N [--policy=P] [--json] "
      "[--stream] [--overlay_dir=DIR] | compare --frames=... --steps=N [--policies=a,b,...] | "
      "farm --manifest=F --out_dir=D [--concurrency=N] [--max_steps=N] [--max_episodes=N]");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) {
    return Usage("expected exactly one subcommand: info, predict, episode, compare, farm");
  }
  const std::string command = args[1];
  if (command == "farm") return RunFarmCommand(ConnectFromFlags);
  if (command != "info" && command != "predict" && command != "episode" && command != "compare") {
    return Usage(absl::StrCat("unknown subcommand \"", command, "\""));
  }
  absl::StatusOr<std::unique_ptr<PolicyClient>> client = ConnectFromFlags();
  if (!client.ok()) return Fail(client.status());
  if (command == "info") return RunInfo(**client);
  if (command == "predict") return RunPredict(**client);
  if (command == "compare") return RunCompareCommand(**client);
  return RunEpisodeCommand(**client);
}

}  // namespace
}  // namespace vla::clients

int main(int argc, char** argv) { return vla::clients::Main(argc, argv); }
