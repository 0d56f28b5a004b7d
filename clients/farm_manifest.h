// The manifest of an evaluation farm (`vla-client farm`): the episodes to run, each with its
// frames, task and reuse policy.
//
// Two forms, told apart by the first non-blank character of the file:
//  - JSON lines: one episode object per line; blank lines and lines whose first non-blank
//    character is '#' are skipped;
//  - JSON: an array of episode objects, or an object {"episodes": [...]}.
// An episode object has the keys
//   "id"            string, required: 1..128 of [A-Za-z0-9._-], not starting with '.'; unique.
//                   It names the episode's output files.
//   "frames"        string: "synthetic", "synthetic:SEED", a video file or a directory of images
//   "video"         string: a video file            } exactly one of these three
//   "frame_dir"     string: a directory of images   }
//                   Relative paths are relative to the manifest's directory.
//   "instruction"   string, required, non-empty
//   "unnorm_key"    string (empty or absent: the server's default)
//   "policy"        string, a vla-client policy name (absent: the server's default)
//   "params"        "k1=40,k2=60" or {"k1": 40, "k2": 60}: vla.v1.ReuseParams fields
//   "decode_mode"   "greedy" | "verify" | "verify_in_prefill" | "relaxed"
//   "relaxed_bins"  integer >= 0
//   "max_steps"     integer >= 1 (absent: the runner's default)
// Any other key is an error, so that a typo never silently drops a setting.
#ifndef VLA_CLIENTS_FARM_MANIFEST_H_
#define VLA_CLIENTS_FARM_MANIFEST_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "nlohmann/json.hpp"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

// Which key named the frames: "video" and "frame_dir" are checked to be a file / a directory
// when the episode runs.
enum class FramesKind { kAny, kVideo, kDirectory };

struct FarmEpisode {
  std::string id;
  // OpenFrameSource spec: "synthetic[:SEED]" or a path, resolved against the manifest's dir.
  std::string frames;
  FramesKind frames_kind = FramesKind::kAny;
  // instruction, unnorm_key, policy, params, decode_mode, relaxed_bins (session_id empty).
  vla::v1::StartEpisodeRequest start;
  // Steps to run; 0 = not given (the runner's default applies).
  int max_steps = 0;
  // Where the episode was defined: the line of a JSON-lines manifest, else the 1-based index in
  // the array. For messages.
  int line = 0;
  // The normalised entry (resolved paths, parsed settings). The runner stores it in the
  // episode's summary and reruns an episode whose entry changed.
  nlohmann::json spec;
};

struct FarmManifest {
  std::string path;  // As given; used in messages.
  std::vector<FarmEpisode> episodes;
};

// Parses manifest text. `name` prefixes every error ("farm.jsonl:3: ..."); relative paths are
// resolved against `base_dir` (empty: left as they are). INVALID_ARGUMENT naming the line (or
// the array index) and the key on any problem; an empty manifest is an error too.
absl::StatusOr<FarmManifest> ParseFarmManifest(const std::string& text, const std::string& name,
                                               const std::string& base_dir);

// Reads and parses the file at `path` (relative frame paths against its directory).
// NOT_FOUND if it cannot be read.
absl::StatusOr<FarmManifest> LoadFarmManifest(const std::string& path);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_FARM_MANIFEST_H_
