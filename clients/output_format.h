// How the CLI prints replies: one JSON object per line (--json) or a readable table.
#ifndef VLA_CLIENTS_OUTPUT_FORMAT_H_
#define VLA_CLIENTS_OUTPUT_FORMAT_H_

#include <nlohmann/json.hpp>
#include <string>

#include "vla/v1/policy.pb.h"

namespace vla::clients {

// The JSON object of one step. Keys (always present):
//   "timestep"            uint
//   "action"              [7 numbers]   (a non-finite value prints as null)
//   "tokens"              [7 ints]
//   "reused", "recomputed", "important", "static"   uint (visual token counts)
//   "reuse_ratio"         number
//   "prefill_flops", "full_prefill_flops"           uint
//   "durations_ms"        {stage: number}, the server's map as is
//   "reused_indices", "important_indices"           [uint]
nlohmann::json StepToJson(const vla::v1::StepResponse& step);

// As StepToJson for a Predict reply (no "timestep" or index lists).
nlohmann::json PredictToJson(const vla::v1::PredictResponse& reply);

// The model description as JSON (field names as in the proto).
nlohmann::json ModelInfoToJson(const vla::v1::GetModelInfoResponse& info);

// One compact line (no newline) of `j`.
std::string JsonLine(const nlohmann::json& j);

// The readable table of an episode: a header, then one row per step. Rows hold the timestep,
// reused/recomputed counts, prefill GFLOPs (actual/full), total and prefill ms, and the
// action.
std::string StepTableHeader();
std::string StepTableRow(const vla::v1::StepResponse& step);

// Multi-line readable summaries.
std::string FormatModelInfo(const vla::v1::GetModelInfoResponse& info);
std::string FormatPredict(const vla::v1::PredictResponse& reply);
std::string FormatEpisodeSummary(const vla::v1::EndEpisodeResponse& summary);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_OUTPUT_FORMAT_H_
