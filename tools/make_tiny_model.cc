// vla-make-tiny-model --out DIR [--seed N] [--shards K]
// vla-make-tiny-model --out DIR --config_only [--shapes=tiny|openvla-7b]
//
// Writes the tiny random OpenVLA checkpoint (tools/lib/tiny_model.h) to DIR. The build
// runs it with --seed 0 to make the embedded default model. With --config_only it writes only
// config.json and tokenizer.model (WriteConfigOnlyModel), at the tiny or the openvla-7b shapes:
// a model directory for vla-server --random_weights_seed, small enough to copy anywhere.
#include <cstdint>
#include <iostream>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "engine/core/program_usage.h"
#include "tools/lib/tiny_model.h"

ABSL_FLAG(std::string, out, "", "output directory (created if needed)");
ABSL_FLAG(uint64_t, seed, 0, "seed of the random weights");
ABSL_FLAG(int, shards, 1, "number of safetensors shards (>1 also writes the index json)");
ABSL_FLAG(bool, config_only, false,
          "write only config.json and tokenizer.model, no weights (for vla-server "
          "--random_weights_seed); --seed and --shards do not apply");
ABSL_FLAG(std::string, shapes, "tiny",
          "tiny | openvla-7b (the released openvla-7b config and a 32000-piece tokenizer; only "
          "with --config_only)");

namespace {

// The --config_only run; the process's exit status.
int WriteConfigOnly(const std::string& out) {
  const std::string name = absl::GetFlag(FLAGS_shapes);
  absl::StatusOr<vla::tools::ModelShapes> shapes = vla::tools::ParseModelShapes(name);
  const absl::Status s =
      shapes.ok() ? vla::tools::WriteConfigOnlyModel(out, *shapes) : shapes.status();
  if (!s.ok()) {
    std::cerr << "vla-make-tiny-model: " << s << "\n";
    return 1;
  }
  std::cout << "vla-make-tiny-model: wrote " << out << " (" << name
            << " shapes, config.json and tokenizer.model only)\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  vla::SetProgramUsage(
      "vla-make-tiny-model --out DIR [--seed N] [--shards K] | --out DIR --config_only "
      "[--shapes=tiny|openvla-7b]");
  absl::ParseCommandLine(argc, argv);
  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) {
    std::cerr << "vla-make-tiny-model: --out is required\n";
    return 2;
  }
  if (absl::GetFlag(FLAGS_config_only)) return WriteConfigOnly(out);
  if (absl::GetFlag(FLAGS_shapes) != "tiny") {
    std::cerr << "vla-make-tiny-model: --shapes=" << absl::GetFlag(FLAGS_shapes)
              << " needs --config_only (only the tiny model's weights are written)\n";
    return 2;
  }
  const absl::Status s =
      vla::tools::WriteTinyModel(out, absl::GetFlag(FLAGS_seed), absl::GetFlag(FLAGS_shards));
  if (!s.ok()) {
    std::cerr << "vla-make-tiny-model: " << s << "\n";
    return 1;
  }
  std::cout << "vla-make-tiny-model: wrote " << out << " (seed " << absl::GetFlag(FLAGS_seed)
            << ", " << absl::GetFlag(FLAGS_shards) << " shard(s))\n";
  return 0;
}
