// Command-line usage for the project's binaries. Call before absl::ParseCommandLine.
//
// Abseil's --help lists only the flags defined in a source file named after the program
// (vla-server.cc, vla-server_main.cc, ...); none of ours is, so --help printed "No flags
// matched". With this, --help and --helpshort list every flag the binary defines itself (any
// flag not defined inside Abseil); --helpfull still adds Abseil's own (--flagfile, ...).
#pragma once

#include <string>

#include "absl/flags/usage.h"
#include "absl/flags/usage_config.h"
#include "absl/strings/match.h"
#include "absl/strings/string_view.h"

namespace vla {

inline void SetProgramUsage(const std::string& usage) {
  absl::SetProgramUsageMessage(usage);
  absl::FlagsUsageConfig config;
  const auto own = [](absl::string_view file) { return !absl::StrContains(file, "absl/flags/"); };
  config.contains_help_flags = own;
  config.contains_helpshort_flags = own;
  absl::SetFlagsUsageConfig(config);
}

}  // namespace vla
