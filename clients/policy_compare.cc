#include "clients/policy_compare.h"

#include <algorithm>
#include <optional>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace vla::clients {
namespace {

double PrefillMs(const vla::v1::StepResponse& r) {
  const auto it = r.stats().durations_ms().find("prefill");
  return it == r.stats().durations_ms().end() ? 0.0 : it->second;
}

absl::Status WithContext(const absl::Status& s, const std::string& what) {
  return absl::Status(s.code(), absl::StrCat(what, ": ", s.message()));
}

}  // namespace

absl::StatusOr<std::vector<PolicyFigures>> ComparePolicies(
    const std::vector<vla::v1::ReusePolicy>& policies,
    const std::vector<std::vector<vla::v1::StepResponse>>& replies) {
  if (policies.empty() || policies[0] != vla::v1::POLICY_NONE ||
      replies.size() != policies.size()) {
    return absl::InvalidArgumentError(
        "ComparePolicies: policies[0] must be none and there must be one reply list per policy");
  }
  const size_t steps = replies[0].size();
  double none_prefill_ms = 0;
  for (const auto& r : replies[0]) none_prefill_ms += PrefillMs(r);
  std::vector<PolicyFigures> out;
  for (size_t p = 0; p < policies.size(); ++p) {
    if (replies[p].size() != steps) {
      return absl::InvalidArgumentError(absl::StrCat("ComparePolicies: policy ",
                                                     PolicyName(policies[p]), " has ",
                                                     replies[p].size(), " steps, none ", steps));
    }
    PolicyFigures f;
    f.policy = policies[p];
    f.steps = static_cast<int>(steps);
    double reuse = 0, flops = 0, full = 0, ms = 0;
    int64_t tokens = 0, equal_tokens = 0, equal_steps = 0;
    for (size_t t = 0; t < steps; ++t) {
      const vla::v1::StepResponse& r = replies[p][t];
      const vla::v1::StepResponse& ref = replies[0][t];
      reuse += r.stats().reused_tokens() / 256.0;
      flops += static_cast<double>(r.stats().prefill_flops());
      full += static_cast<double>(r.stats().full_prefill_flops());
      ms += PrefillMs(r);
      bool all = r.tokens_size() == ref.tokens_size();
      for (int k = 0; k < std::min(r.tokens_size(), ref.tokens_size()); ++k) {
        ++tokens;
        if (r.tokens(k) == ref.tokens(k)) {
          ++equal_tokens;
        } else {
          all = false;
        }
      }
      equal_steps += all;
    }
    if (steps > 0) {
      f.mean_reuse_ratio = reuse / steps;
      f.mean_prefill_ms = ms / steps;
      f.step_agreement = static_cast<double>(equal_steps) / steps;
    }
    f.flops_saved = full > 0 ? 1.0 - flops / full : 0.0;
    f.prefill_time_saved = none_prefill_ms > 0 ? 1.0 - ms / none_prefill_ms : 0.0;
    f.token_agreement = tokens > 0 ? static_cast<double>(equal_tokens) / tokens : 0.0;
    out.push_back(f);
  }
  return out;
}

absl::StatusOr<std::vector<PolicyFigures>> RunComparison(PolicyClient& client, FrameSource& frames,
                                                         const CompareOptions& options) {
  if (options.steps <= 0) return absl::InvalidArgumentError("steps must be > 0");
  std::vector<vla::v1::ReusePolicy> policies = {vla::v1::POLICY_NONE};
  for (vla::v1::ReusePolicy p : options.policies) {
    if (std::find(policies.begin(), policies.end(), p) == policies.end()) policies.push_back(p);
  }
  // All frames first, so that reading and decoding the source is not part of any step.
  std::vector<vla::v1::Image> images;
  for (int t = 0; t < options.steps; ++t) {
    absl::StatusOr<std::optional<vla::v1::Image>> frame = frames.Next();
    if (!frame.ok()) return WithContext(frame.status(), absl::StrCat("frame ", t));
    if (!frame->has_value()) break;
    images.push_back(std::move(**frame));
  }
  if (images.empty()) return absl::InvalidArgumentError("the frame source has no frames");

  std::vector<std::string> sessions;
  absl::Status failure;
  for (vla::v1::ReusePolicy p : policies) {
    vla::v1::StartEpisodeRequest start = options.start;
    start.set_policy(p);
    start.clear_session_id();
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = client.StartEpisode(start);
    if (!started.ok()) {
      failure = WithContext(started.status(), absl::StrCat("StartEpisode ", PolicyName(p)));
      break;
    }
    sessions.push_back(started->session_id());
  }
  std::vector<std::vector<vla::v1::StepResponse>> replies(policies.size());
  for (size_t t = 0; failure.ok() && t < images.size(); ++t) {
    for (size_t p = 0; p < policies.size(); ++p) {
      vla::v1::StepRequest req;
      req.set_session_id(sessions[p]);
      req.set_timestep(static_cast<uint32_t>(t));
      *req.mutable_image() = images[t];
      absl::StatusOr<vla::v1::StepResponse> reply = client.Step(req);
      if (!reply.ok()) {
        failure =
            WithContext(reply.status(), absl::StrCat("Step ", PolicyName(policies[p]), " t=", t));
        break;
      }
      replies[p].push_back(*std::move(reply));
    }
  }
  for (const std::string& s : sessions) (void)client.EndEpisode(s);
  if (!failure.ok()) return failure;
  return ComparePolicies(policies, replies);
}

std::string FormatComparisonMarkdown(const std::vector<PolicyFigures>& figures) {
  std::string out =
      "| policy | mean reuse | prefill FLOPs saved | prefill time saved | mean prefill ms | "
      "action tokens = none (tokens, steps) |\n"
      "|---|---:|---:|---:|---:|---:|\n";
  for (const PolicyFigures& f : figures) {
    absl::StrAppendFormat(&out, "| %s | %.1f %% | %.1f %% | %.1f %% | %.1f | %.1f %%, %.0f %% |\n",
                          PolicyName(f.policy), 100 * f.mean_reuse_ratio, 100 * f.flops_saved,
                          100 * f.prefill_time_saved, f.mean_prefill_ms, 100 * f.token_agreement,
                          100 * f.step_agreement);
  }
  return out;
}

}  // namespace vla::clients
