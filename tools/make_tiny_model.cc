// vla-make-tiny-model --out DIR [--seed N] [--shards K]
//
// Writes the tiny random OpenVLA checkpoint (tools/lib/tiny_model.h) to DIR. The build
// runs it with --seed 0 to make the embedded default model.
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

int main(int argc, char** argv) {
  vla::SetProgramUsage("vla-make-tiny-model --out DIR [--seed N] [--shards K]");
  absl::ParseCommandLine(argc, argv);
  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) {
    std::cerr << "vla-make-tiny-model: --out is required\n";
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
