// `vla-client farm`: the command-line front of the evaluation-farm runner (farm_runner.h).
#ifndef VLA_CLIENTS_FARM_COMMAND_H_
#define VLA_CLIENTS_FARM_COMMAND_H_

#include <functional>
#include <memory>

#include "absl/status/statusor.h"
#include "clients/policy_client.h"

namespace vla::clients {

// Runs `vla-client farm` from its flags (--manifest, --out_dir, --concurrency, --max_steps,
// --max_episodes, --rerun_failed, and vla-client's --stream, --timeout_s, --encoding, --width,
// --height). The manifest is parsed before `connect` is called, so a bad manifest needs no
// server. SIGINT / SIGTERM stop it cleanly: running episodes end after their current step and
// are rerun next time; a second signal kills it.
// Exit status: 0 every episode of the manifest complete; 1 an episode failed (or no
// connection); 2 usage or manifest error; 3 episodes left pending (interrupted, --max_episodes).
int RunFarmCommand(const std::function<absl::StatusOr<std::unique_ptr<PolicyClient>>()>& connect);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_FARM_COMMAND_H_
