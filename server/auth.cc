#include "server/auth.h"

#include <openssl/bio.h>
#include <openssl/crypto.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/sha.h>
#include <openssl/x509.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/string_view.h"
#include "absl/strings/strip.h"

namespace vla::server {
namespace {

constexpr size_t kMaxFileBytes = 1 << 20;
constexpr size_t kMinTokenChars = 16;
constexpr size_t kMaxTokenChars = 4096;
constexpr size_t kMaxIdentityChars = 64;

// Reads a small regular file whole; errors name `what` (the flag) and the path.
absl::StatusOr<std::string> ReadSmallFile(const std::string& path, const std::string& what) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) {
    return absl::NotFoundError(absl::StrCat(what, " ", path, ": not a readable file"));
  }
  const auto size = std::filesystem::file_size(path, ec);
  if (ec || size > kMaxFileBytes) {
    return absl::InvalidArgumentError(
        absl::StrCat(what, " ", path, ": larger than ", kMaxFileBytes, " bytes"));
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::PermissionDeniedError(absl::StrCat(what, " ", path, ": cannot read it"));
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

bool IsIdentityChar(char c) {
  return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '@' ||
         c == '-';
}

std::array<unsigned char, 32> Sha256(absl::string_view s) {
  std::array<unsigned char, 32> d;
  SHA256(reinterpret_cast<const unsigned char*>(s.data()), s.size(), d.data());
  return d;
}

// OpenSSL's queued error, for messages ("" when none); clears the queue.
std::string OpenSslError() {
  const unsigned long e = ERR_peek_last_error();
  std::string out;
  if (e != 0) {
    char buf[256];
    ERR_error_string_n(e, buf, sizeof(buf));
    out = absl::StrCat(" (", buf, ")");
  }
  ERR_clear_error();
  return out;
}

struct BioDeleter {
  void operator()(BIO* b) const { BIO_free(b); }
};
struct X509Deleter {
  void operator()(X509* x) const { X509_free(x); }
};
struct KeyDeleter {
  void operator()(EVP_PKEY* k) const { EVP_PKEY_free(k); }
};
using X509Ptr = std::unique_ptr<X509, X509Deleter>;

std::unique_ptr<BIO, BioDeleter> MemBio(const std::string& pem) {
  return std::unique_ptr<BIO, BioDeleter>(
      BIO_new_mem_buf(pem.data(), static_cast<int>(pem.size())));
}

// Every certificate of a PEM bundle; INVALID_ARGUMENT when there is none.
absl::StatusOr<std::vector<X509Ptr>> ParseCertificates(const std::string& pem,
                                                       const std::string& what) {
  auto bio = MemBio(pem);
  std::vector<X509Ptr> certs;
  while (X509* x = PEM_read_bio_X509(bio.get(), nullptr, nullptr, nullptr)) certs.emplace_back(x);
  ERR_clear_error();  // the read that ends the loop always queues "no start line"
  if (certs.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(what, ": no PEM certificate in it"));
  }
  return certs;
}

// Never prompts for a passphrase: an encrypted key fails to load.
int NoPassphrase(char*, int, int, void*) { return 0; }

}  // namespace

absl::StatusOr<std::vector<AuthToken>> ParseAuthTokens(const std::string& text,
                                                       const std::string& source) {
  std::vector<AuthToken> tokens;
  std::set<std::string> seen;
  int line_no = 0;
  for (absl::string_view line : absl::StrSplit(text, '\n')) {
    ++line_no;
    const auto error = [&](absl::string_view why) {
      return absl::InvalidArgumentError(absl::StrCat(source, ":", line_no, ": ", why));
    };
    line = absl::StripSuffix(line, "\r");
    const absl::string_view stripped = absl::StripAsciiWhitespace(line);
    if (stripped.empty() || stripped[0] == '#') continue;
    std::vector<absl::string_view> fields =
        absl::StrSplit(stripped, absl::ByAnyChar(" \t"), absl::SkipEmpty());
    if (fields.size() != 2) {
      return error(absl::StrCat("expected \"IDENTITY TOKEN\", got ", fields.size(),
                                fields.size() == 1 ? " field" : " fields"));
    }
    const absl::string_view identity = fields[0], token = fields[1];
    if (identity.size() > kMaxIdentityChars) {
      return error(absl::StrCat("identity longer than ", kMaxIdentityChars, " characters"));
    }
    for (char c : identity) {
      if (!IsIdentityChar(c)) {
        return error(
            absl::StrCat("identity \"", identity, "\" may hold only letters, digits and . _ @ -"));
      }
    }
    if (token.size() < kMinTokenChars || token.size() > kMaxTokenChars) {
      return error(absl::StrCat("the token of ", identity, " has ", token.size(),
                                " characters; expected ", kMinTokenChars, "..", kMaxTokenChars));
    }
    for (char c : token) {
      if (!absl::ascii_isgraph(static_cast<unsigned char>(c))) {
        return error(absl::StrCat("the token of ", identity,
                                  " holds a character that is not printable ASCII"));
      }
    }
    if (!seen.insert(std::string(token)).second) {
      return error(
          absl::StrCat("the token of ", identity, " is already listed on an earlier line"));
    }
    tokens.push_back({std::string(identity), std::string(token)});
  }
  if (tokens.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(source, ": no token in it (lines are \"IDENTITY TOKEN\")"));
  }
  return tokens;
}

absl::StatusOr<std::vector<AuthToken>> LoadAuthTokensFile(const std::string& path) {
  absl::StatusOr<std::string> text = ReadSmallFile(path, "--auth_tokens_file");
  if (!text.ok()) return text.status();
  return ParseAuthTokens(*text, path);
}

Authenticator::Authenticator(const std::vector<AuthToken>& tokens) {
  for (const AuthToken& t : tokens) entries_.push_back({Sha256(t.token), t.identity});
}

absl::StatusOr<std::string> Authenticator::IdentifyFrom(
    const std::vector<std::string>& authorization, const std::string& certificate_name) const {
  if (!requires_token()) {
    return certificate_name.empty() ? std::string(kAnonymousIdentity)
                                    : absl::StrCat("x509:", certificate_name);
  }
  if (authorization.empty()) {
    return absl::UnauthenticatedError(
        "no bearer token: send the metadata \"authorization: Bearer TOKEN\" (or \"Api-Key "
        "TOKEN\")");
  }
  if (authorization.size() > 1) {
    return absl::UnauthenticatedError("more than one \"authorization\" metadata entry");
  }
  absl::string_view value = absl::StripAsciiWhitespace(authorization[0]);
  // "Api-Key": what openpi's WebsocketClientPolicy(api_key=...) sends.
  constexpr absl::string_view kSchemes[] = {"bearer ", "api-key "};
  const absl::string_view* scheme =
      std::find_if(std::begin(kSchemes), std::end(kSchemes),
                   [value](absl::string_view s) { return absl::StartsWithIgnoreCase(value, s); });
  if (scheme == std::end(kSchemes)) {
    return absl::UnauthenticatedError(
        "the \"authorization\" metadata is neither \"Bearer TOKEN\" nor \"Api-Key TOKEN\"");
  }
  value = absl::StripLeadingAsciiWhitespace(value.substr(scheme->size()));
  const std::array<unsigned char, 32> digest = Sha256(value);
  // Every entry is compared, whatever matched: the time does not depend on which did.
  const Entry* match = nullptr;
  for (const Entry& e : entries_) {
    const bool equal = CRYPTO_memcmp(e.digest.data(), digest.data(), digest.size()) == 0;
    match = equal ? &e : match;
  }
  if (match == nullptr) return absl::UnauthenticatedError("invalid bearer token");
  return absl::StrCat("token:", match->identity);
}

absl::StatusOr<std::string> Authenticator::Identify(const grpc::ServerContextBase& ctx) const {
  std::vector<std::string> authorization;
  const auto range = ctx.client_metadata().equal_range("authorization");
  for (auto it = range.first; it != range.second; ++it) {
    authorization.emplace_back(it->second.data(), it->second.size());
  }
  std::string certificate_name;
  const std::shared_ptr<const grpc::AuthContext> auth = ctx.auth_context();
  if (auth != nullptr && auth->IsPeerAuthenticated()) {
    for (const char* property : {GRPC_X509_CN_PROPERTY_NAME, GRPC_X509_SUBJECT_PROPERTY_NAME}) {
      const std::vector<grpc::string_ref> values = auth->FindPropertyValues(property);
      if (!values.empty()) {
        certificate_name.assign(values[0].data(), values[0].size());
        break;
      }
    }
  }
  return IdentifyFrom(authorization, certificate_name);
}

absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> MakeServerCredentials(
    const TlsFiles& tls) {
  if (tls.cert_file.empty() && tls.key_file.empty()) {
    if (!tls.client_ca_file.empty()) {
      return absl::InvalidArgumentError("--tls_client_ca needs --tls_cert and --tls_key");
    }
    return grpc::InsecureServerCredentials();
  }
  if (tls.cert_file.empty() || tls.key_file.empty()) {
    return absl::InvalidArgumentError("--tls_cert and --tls_key must be given together");
  }
  absl::StatusOr<std::string> cert_pem = ReadSmallFile(tls.cert_file, "--tls_cert");
  if (!cert_pem.ok()) return cert_pem.status();
  absl::StatusOr<std::string> key_pem = ReadSmallFile(tls.key_file, "--tls_key");
  if (!key_pem.ok()) return key_pem.status();
  absl::StatusOr<std::vector<X509Ptr>> chain =
      ParseCertificates(*cert_pem, "--tls_cert " + tls.cert_file);
  if (!chain.ok()) return chain.status();
  {
    auto bio = MemBio(*key_pem);
    std::unique_ptr<EVP_PKEY, KeyDeleter> key(
        PEM_read_bio_PrivateKey(bio.get(), nullptr, NoPassphrase, nullptr));
    if (key == nullptr) {
      return absl::InvalidArgumentError(absl::StrCat(
          "--tls_key ", tls.key_file, ": no unencrypted PEM private key in it", OpenSslError()));
    }
    if (X509_check_private_key(chain->front().get(), key.get()) != 1) {
      return absl::InvalidArgumentError(
          absl::StrCat("--tls_key ", tls.key_file, " does not match the certificate of --tls_cert ",
                       tls.cert_file, OpenSslError()));
    }
  }
  grpc::SslServerCredentialsOptions options(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
  if (!tls.client_ca_file.empty()) {
    absl::StatusOr<std::string> ca_pem = ReadSmallFile(tls.client_ca_file, "--tls_client_ca");
    if (!ca_pem.ok()) return ca_pem.status();
    absl::StatusOr<std::vector<X509Ptr>> cas =
        ParseCertificates(*ca_pem, "--tls_client_ca " + tls.client_ca_file);
    if (!cas.ok()) return cas.status();
    options.client_certificate_request = GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY;
    options.pem_root_certs = *ca_pem;
  }
  options.pem_key_cert_pairs.push_back({*key_pem, *cert_pem});
  return grpc::SslServerCredentials(options);
}

}  // namespace vla::server
