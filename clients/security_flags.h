// The security flags of the command-line clients (vla-client, vla-loadgen), in one place:
// --tls, --tls_ca, --tls_cert, --tls_key, --tls_server_name, --auth_token, --auth_token_file.
#ifndef VLA_CLIENTS_SECURITY_FLAGS_H_
#define VLA_CLIENTS_SECURITY_FLAGS_H_

#include "absl/status/statusor.h"
#include "clients/channel_security.h"

namespace vla::clients {

// The flags as ClientSecurity; reads --auth_token_file. --auth_token and --auth_token_file
// together are INVALID_ARGUMENT.
absl::StatusOr<ClientSecurity> SecurityFromFlags();

}  // namespace vla::clients

#endif  // VLA_CLIENTS_SECURITY_FLAGS_H_
