#include "clients/output_format.h"

#include <cmath>
#include <nlohmann/json.hpp>
#include <string>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "clients/policy_client.h"

namespace vla::clients {
namespace {

using nlohmann::json;

json Durations(const vla::v1::StepStats& stats) {
  json d = json::object();
  for (const auto& [stage, ms] : stats.durations_ms()) d[stage] = ms;
  return d;
}

json Actions(const google::protobuf::RepeatedField<float>& action) {
  json a = json::array();
  // nlohmann prints NaN/inf as null, which a reader can detect as "not finite".
  for (float v : action) a.push_back(static_cast<double>(v));
  return a;
}

void AddStats(const vla::v1::StepStats& s, json* j) {
  (*j)["reused"] = s.reused_tokens();
  (*j)["recomputed"] = s.recomputed_tokens();
  (*j)["important"] = s.important_tokens();
  (*j)["static"] = s.static_tokens();
  (*j)["reuse_ratio"] = s.reuse_ratio();
  (*j)["prefill_flops"] = s.prefill_flops();
  (*j)["full_prefill_flops"] = s.full_prefill_flops();
  (*j)["decode_passes"] = s.decode_passes();
  (*j)["draft_tokens_accepted"] = s.draft_tokens_accepted();
  (*j)["durations_ms"] = Durations(s);
}

std::string FormatAction(const google::protobuf::RepeatedField<float>& action) {
  return absl::StrJoin(action, " ", [](std::string* out, float v) {
    absl::StrAppend(out, absl::StrFormat("%+.4f", v));
  });
}

double Stage(const vla::v1::StepStats& s, const std::string& stage) {
  const auto it = s.durations_ms().find(stage);
  return it == s.durations_ms().end() ? 0.0 : it->second;
}

}  // namespace

json StepToJson(const vla::v1::StepResponse& step) {
  json j = json::object();
  j["timestep"] = step.timestep();
  j["action"] = Actions(step.action());
  j["tokens"] = json(std::vector<int32_t>(step.tokens().begin(), step.tokens().end()));
  AddStats(step.stats(), &j);
  j["reused_indices"] = json(std::vector<uint32_t>(step.reused_token_indices().begin(),
                                                   step.reused_token_indices().end()));
  j["important_indices"] = json(std::vector<uint32_t>(step.important_token_indices().begin(),
                                                      step.important_token_indices().end()));
  return j;
}

json PredictToJson(const vla::v1::PredictResponse& reply) {
  json j = json::object();
  j["action"] = Actions(reply.action());
  j["tokens"] = json(std::vector<int32_t>(reply.tokens().begin(), reply.tokens().end()));
  AddStats(reply.stats(), &j);
  return j;
}

json ModelInfoToJson(const vla::v1::GetModelInfoResponse& info) {
  json j = json::object();
  j["model_name"] = info.model_name();
  j["model_dir"] = info.model_dir();
  j["weights"] = info.weights();
  j["device"] = info.device();
  j["dtype"] = info.dtype();
  j["vision_dim"] = info.vision_dim();
  j["llm_hidden_dim"] = info.llm_hidden_dim();
  j["num_layers"] = info.num_layers();
  j["num_heads"] = info.num_heads();
  j["vocab_size"] = info.vocab_size();
  j["num_visual_tokens"] = info.num_visual_tokens();
  j["image_size"] = info.image_size();
  j["action_dim"] = info.action_dim();
  j["prompt_template"] = info.prompt_template();
  j["unnorm_keys"] =
      json(std::vector<std::string>(info.unnorm_keys().begin(), info.unnorm_keys().end()));
  j["default_unnorm_key"] = info.default_unnorm_key();
  j["default_policy"] = PolicyName(info.default_policy());
  j["server_version"] = info.server_version();
  return j;
}

std::string JsonLine(const json& j) {
  // Replace invalid UTF-8 rather than throwing: server strings are data, not trusted.
  return j.dump(-1, ' ', false, json::error_handler_t::replace);
}

std::string StepTableHeader() {
  return absl::StrFormat("%5s %6s %6s %9s %9s %8s %8s  %s", "step", "reused", "recomp", "GFLOP",
                         "fullGFLOP", "prefill", "total", "action (7)");
}

std::string StepTableRow(const vla::v1::StepResponse& step) {
  const vla::v1::StepStats& s = step.stats();
  return absl::StrFormat("%5u %6u %6u %9.2f %9.2f %6.1fms %6.1fms  %s", step.timestep(),
                         s.reused_tokens(), s.recomputed_tokens(), s.prefill_flops() * 1e-9,
                         s.full_prefill_flops() * 1e-9, Stage(s, "prefill"), Stage(s, "total"),
                         FormatAction(step.action()));
}

std::string FormatModelInfo(const vla::v1::GetModelInfoResponse& info) {
  std::string out;
  absl::StrAppendFormat(&out, "model           %s (%s)\n", info.model_name(), info.model_dir());
  if (!info.weights().empty()) absl::StrAppendFormat(&out, "weights         %s\n", info.weights());
  absl::StrAppendFormat(&out, "device          %s  dtype %s\n", info.device(), info.dtype());
  absl::StrAppendFormat(&out, "vision dim      %u  visual tokens %u  image %ux%u\n",
                        info.vision_dim(), info.num_visual_tokens(), info.image_size(),
                        info.image_size());
  absl::StrAppendFormat(&out, "llm             hidden %u  layers %u  heads %u  vocab %u\n",
                        info.llm_hidden_dim(), info.num_layers(), info.num_heads(),
                        info.vocab_size());
  absl::StrAppendFormat(&out, "action dim      %u\n", info.action_dim());
  absl::StrAppendFormat(&out, "prompt          %s\n", info.prompt_template());
  absl::StrAppendFormat(&out, "unnorm keys     %s%s\n", absl::StrJoin(info.unnorm_keys(), " "),
                        info.default_unnorm_key().empty()
                            ? ""
                            : absl::StrCat("  (default ", info.default_unnorm_key(), ")"));
  absl::StrAppendFormat(&out, "default policy  %s\n", PolicyName(info.default_policy()));
  if (!info.server_version().empty()) {
    absl::StrAppendFormat(&out, "server version  %s\n", info.server_version());
  }
  return out;
}

std::string FormatPredict(const vla::v1::PredictResponse& reply) {
  const vla::v1::StepStats& s = reply.stats();
  return absl::StrFormat("action  %s\ntokens  %s\nprefill %.2f GFLOP  total %.1f ms\n",
                         FormatAction(reply.action()), absl::StrJoin(reply.tokens(), " "),
                         s.prefill_flops() * 1e-9, Stage(s, "total"));
}

std::string FormatEpisodeSummary(const vla::v1::EndEpisodeResponse& summary) {
  const double saved = summary.total_full_prefill_flops() > 0
                           ? 1.0 - static_cast<double>(summary.total_prefill_flops()) /
                                       static_cast<double>(summary.total_full_prefill_flops())
                           : 0.0;
  return absl::StrFormat(
      "episode %s: %u steps, mean reuse %.1f%%, prefill FLOPs saved %.1f%%, mean step %.1f ms\n",
      summary.session_id(), summary.steps(), 100.0 * summary.mean_reuse_ratio(), 100.0 * saved,
      summary.mean_step_ms());
}

}  // namespace vla::clients
