// Runs the same frames through one episode per reuse policy and tabulates what each policy
// saved against full recompute (POLICY_NONE) in the same run: `vla-client compare`, the
// source of the per-policy table in BENCHMARKS.md.
//
// The episodes are interleaved step by step (t = 0 of every policy, then t = 1, ...) over
// unary RPCs, so no two steps share a batch and a load change on a shared machine hits every
// policy alike.
#ifndef VLA_CLIENTS_POLICY_COMPARE_H_
#define VLA_CLIENTS_POLICY_COMPARE_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "clients/frame_source.h"
#include "clients/policy_client.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

struct CompareOptions {
  // instruction and unnorm_key of every episode (policy and params are set per policy).
  vla::v1::StartEpisodeRequest start;
  // Policies to run; POLICY_NONE is run first whether listed or not (it is the reference).
  std::vector<vla::v1::ReusePolicy> policies;
  // Frames per episode (fewer if the source ends first). Must be > 0.
  int steps = 10;
};

// One policy's figures over its episode. Every mean and sum is over all steps, step 0
// included (as EndEpisode's summary counts them).
struct PolicyFigures {
  vla::v1::ReusePolicy policy = vla::v1::POLICY_UNSPECIFIED;
  int steps = 0;
  double mean_reuse_ratio = 0;    // mean of reused_tokens / 256
  double flops_saved = 0;         // 1 - sum prefill_flops / sum full_prefill_flops
  double mean_prefill_ms = 0;     // mean of durations_ms["prefill"]
  double prefill_time_saved = 0;  // 1 - sum prefill ms / sum prefill ms of POLICY_NONE
  double token_agreement = 0;     // fraction of action tokens equal to POLICY_NONE's, same step
  double step_agreement = 0;      // fraction of steps whose 7 tokens all equal POLICY_NONE's
};

// The figures of replies[p] (the steps of policies[p], in timestep order). policies[0] must be
// POLICY_NONE and every replies[p] as long as replies[0].
absl::StatusOr<std::vector<PolicyFigures>> ComparePolicies(
    const std::vector<vla::v1::ReusePolicy>& policies,
    const std::vector<std::vector<vla::v1::StepResponse>>& replies);

// Reads options.steps frames from `frames`, runs the episodes and computes the figures.
// Errors: the failing RPC's status, prefixed with the policy and timestep.
absl::StatusOr<std::vector<PolicyFigures>> RunComparison(PolicyClient& client, FrameSource& frames,
                                                         const CompareOptions& options);

// A Markdown table: policy | mean reuse | prefill FLOPs saved | prefill time saved | mean
// prefill ms | action tokens = none (tokens, steps).
std::string FormatComparisonMarkdown(const std::vector<PolicyFigures>& figures);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_POLICY_COMPARE_H_
