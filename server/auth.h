// Who is calling, and the TLS server credentials. A caller's identity is, in this order:
//   "token:NAME"   the bearer token of the call matched NAME's line of --auth_tokens_file;
//   "x509:CN"      the common name (else the subject) of the verified client certificate
//                  (mutual TLS, --tls_client_ca);
//   "anonymous"    neither.
// The prefixes keep a certificate whose CN is "alice" from passing for token user "alice".
// Sessions are bound to the identity that started them (EngineWorker compares the strings).
// Protobuf and gRPC types stop in server/: only Identify and MakeServerCredentials see them.
#pragma once

#include <grpcpp/grpcpp.h>

#include <array>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace vla::server {

inline constexpr char kAnonymousIdentity[] = "anonymous";

// One line of a tokens file.
struct AuthToken {
  std::string identity;
  std::string token;
};

// Parses the text of a tokens file. Format, one token per line:
//
//   # comment
//   IDENTITY  TOKEN
//
// IDENTITY and TOKEN are separated by spaces or tabs; blank lines and lines whose first
// non-blank character is '#' are skipped; nothing may follow TOKEN. IDENTITY is 1..64
// characters of [A-Za-z0-9._@-]; TOKEN is 16..4096 printable ASCII characters without
// whitespace. An identity may have several tokens (rotation); a token may appear only once.
// A file with no token is an error (it would lock every caller out). Errors are
// INVALID_ARGUMENT "SOURCE:LINE: ...", and never quote a token.
absl::StatusOr<std::vector<AuthToken>> ParseAuthTokens(const std::string& text,
                                                       const std::string& source);
// Reads (at most 1 MiB) and parses `path`; a missing or unreadable file is an error naming it.
absl::StatusOr<std::vector<AuthToken>> LoadAuthTokensFile(const std::string& path);

// Maps a call to its identity. Default-constructed: no token is required (callers are
// identified by their certificate, else anonymous). Thread-safe (immutable).
class Authenticator {
 public:
  Authenticator() = default;
  explicit Authenticator(const std::vector<AuthToken>& tokens);

  bool requires_token() const { return !entries_.empty(); }

  // `authorization`: the values of the call's "authorization" metadata (expected: exactly one,
  // "Bearer TOKEN" or "Api-Key TOKEN", scheme case-insensitive); `certificate_name`: the
  // verified client certificate's CN or subject, "" when none. When tokens are required, a call without one,
  // with several, or with an unknown one is UNAUTHENTICATED. The token is compared with every
  // known token in constant time (SHA-256 digests, CRYPTO_memcmp, no early exit).
  absl::StatusOr<std::string> IdentifyFrom(const std::vector<std::string>& authorization,
                                           const std::string& certificate_name) const;
  // The same from a gRPC call's metadata and auth context.
  absl::StatusOr<std::string> Identify(const grpc::ServerContextBase& ctx) const;

 private:
  struct Entry {
    std::array<unsigned char, 32> digest;
    std::string identity;
  };
  std::vector<Entry> entries_;
};

// The PEM files of the gRPC port. All empty: plaintext. cert_file and key_file: TLS.
// client_ca_file too: mutual TLS, every client must present a certificate signed by that CA.
struct TlsFiles {
  std::string cert_file;       // server certificate chain, leaf first
  std::string key_file;        // its private key (unencrypted)
  std::string client_ca_file;  // CA certificate(s) that sign client certificates
};

// Insecure credentials for empty TlsFiles, else SSL credentials. Every file is read and checked
// here (readable, PEM, the key matches the leaf certificate), so that a bad file is a startup
// error naming the flag and the file, not a failed handshake later.
absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> MakeServerCredentials(const TlsFiles& tls);

}  // namespace vla::server
