// The client side of the server's security (server/auth.h): TLS with the server's CA, a client
// certificate for mutual TLS, and a bearer token sent as "authorization: Bearer TOKEN" with
// every call (by a channel interceptor, so plaintext channels carry it too, e.g. to a TLS proxy
// or over loopback).
#ifndef VLA_CLIENTS_CHANNEL_SECURITY_H_
#define VLA_CLIENTS_CHANNEL_SECURITY_H_

#include <grpcpp/grpcpp.h>

#include <memory>
#include <string>

#include "absl/status/statusor.h"

namespace vla::clients {

struct ClientSecurity {
  // TLS. Implied by any tls_* file; without tls_ca_file the system's root certificates verify
  // the server.
  bool tls = false;
  std::string tls_ca_file;      // PEM CA certificate(s) that signed the server's certificate
  std::string tls_cert_file;    // mutual TLS: this client's PEM certificate chain ...
  std::string tls_key_file;     // ... and its private key (both or neither)
  std::string tls_server_name;  // the name the server's certificate must carry, if not the host
  std::string auth_token;       // bearer token; empty: none is sent

  bool uses_tls() const {
    return tls || !tls_ca_file.empty() || !tls_cert_file.empty() || !tls_key_file.empty() ||
           !tls_server_name.empty();
  }
};

// A channel to `target` with `security` on top of `args`. A file that cannot be read, a
// certificate without its key, or a token that is no valid header value is INVALID_ARGUMENT
// (NOT_FOUND for a missing file), naming the file or the token's defect (never the token).
absl::StatusOr<std::shared_ptr<grpc::Channel>> CreateSecureChannel(const std::string& target,
                                                                   const ClientSecurity& security,
                                                                   grpc::ChannelArguments args);

// The token in a file: its content without surrounding whitespace (one line; '#' lines and
// blank lines are skipped, so a commented token file works). Empty or several tokens: error.
absl::StatusOr<std::string> ReadAuthTokenFile(const std::string& path);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_CHANNEL_SECURITY_H_
