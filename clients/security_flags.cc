#include "clients/security_flags.h"

#include <string>

#include "absl/flags/flag.h"
#include "absl/status/status.h"

ABSL_FLAG(bool, tls, false,
          "Use TLS, verifying the server with the system's root certificates (implied by "
          "--tls_ca, --tls_cert, --tls_server_name).");
ABSL_FLAG(std::string, tls_ca, "",
          "TLS: PEM CA certificate(s) that signed the server's certificate.");
ABSL_FLAG(std::string, tls_cert, "", "Mutual TLS: this client's PEM certificate chain.");
ABSL_FLAG(std::string, tls_key, "", "Mutual TLS: the PEM private key of --tls_cert.");
ABSL_FLAG(std::string, tls_server_name, "",
          "TLS: the name the server's certificate must carry (default: the host of --server).");
ABSL_FLAG(std::string, auth_token, "",
          "Bearer token sent as \"authorization: Bearer TOKEN\" (visible in ps; prefer "
          "--auth_token_file).");
ABSL_FLAG(std::string, auth_token_file, "", "File holding the bearer token ('#' lines skipped).");

namespace vla::clients {

absl::StatusOr<ClientSecurity> SecurityFromFlags() {
  ClientSecurity s;
  s.tls = absl::GetFlag(FLAGS_tls);
  s.tls_ca_file = absl::GetFlag(FLAGS_tls_ca);
  s.tls_cert_file = absl::GetFlag(FLAGS_tls_cert);
  s.tls_key_file = absl::GetFlag(FLAGS_tls_key);
  s.tls_server_name = absl::GetFlag(FLAGS_tls_server_name);
  s.auth_token = absl::GetFlag(FLAGS_auth_token);
  const std::string token_file = absl::GetFlag(FLAGS_auth_token_file);
  if (!token_file.empty()) {
    if (!s.auth_token.empty()) {
      return absl::InvalidArgumentError("give --auth_token or --auth_token_file, not both");
    }
    absl::StatusOr<std::string> token = ReadAuthTokenFile(token_file);
    if (!token.ok()) return token.status();
    s.auth_token = std::move(*token);
  }
  return s;
}

}  // namespace vla::clients
