#include "clients/channel_security.h"

#include <grpcpp/support/client_interceptor.h>
#include <grpcpp/support/interceptor.h>

#include <utility>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/string_view.h"
#include "absl/strings/strip.h"
#include "clients/frame_source.h"

namespace vla::clients {
namespace {

// Adds the authorization metadata to every call before its headers go out.
class BearerTokenInterceptor final : public grpc::experimental::Interceptor {
 public:
  explicit BearerTokenInterceptor(const std::string* header) : header_(header) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(
            grpc::experimental::InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      methods->GetSendInitialMetadata()->insert({"authorization", *header_});
    }
    methods->Proceed();
  }

 private:
  const std::string* header_;  // owned by the factory, which the channel keeps
};

class BearerTokenFactory final : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  explicit BearerTokenFactory(const std::string& token) : header_("Bearer " + token) {}
  grpc::experimental::Interceptor* CreateClientInterceptor(
      grpc::experimental::ClientRpcInfo*) override {
    return new BearerTokenInterceptor(&header_);
  }

 private:
  const std::string header_;
};

absl::StatusOr<std::string> ReadPem(const std::string& path, const std::string& what) {
  if (path.empty()) return std::string();
  absl::StatusOr<std::string> pem = ReadFileBytes(path);
  if (!pem.ok())
    return absl::Status(pem.status().code(), absl::StrCat(what, ": ", pem.status().message()));
  if (pem->find("-----BEGIN ") == std::string::npos) {
    return absl::InvalidArgumentError(absl::StrCat(what, " ", path, ": not a PEM file"));
  }
  return pem;
}

}  // namespace

absl::StatusOr<std::shared_ptr<grpc::Channel>> CreateSecureChannel(const std::string& target,
                                                                   const ClientSecurity& security,
                                                                   grpc::ChannelArguments args) {
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
  if (security.uses_tls()) {
    if (security.tls_cert_file.empty() != security.tls_key_file.empty()) {
      return absl::InvalidArgumentError(
          "TLS: a client certificate needs its key (give both, or neither)");
    }
    grpc::SslCredentialsOptions ssl;
    absl::StatusOr<std::string> ca = ReadPem(security.tls_ca_file, "TLS CA file");
    if (!ca.ok()) return ca.status();
    absl::StatusOr<std::string> cert = ReadPem(security.tls_cert_file, "TLS client certificate");
    if (!cert.ok()) return cert.status();
    absl::StatusOr<std::string> key = ReadPem(security.tls_key_file, "TLS client key");
    if (!key.ok()) return key.status();
    ssl.pem_root_certs = std::move(*ca);
    ssl.pem_cert_chain = std::move(*cert);
    ssl.pem_private_key = std::move(*key);
    credentials = grpc::SslCredentials(ssl);
    if (!security.tls_server_name.empty()) args.SetSslTargetNameOverride(security.tls_server_name);
  }
  std::vector<std::unique_ptr<grpc::experimental::ClientInterceptorFactoryInterface>> interceptors;
  if (!security.auth_token.empty()) {
    for (char c : security.auth_token) {
      if (!absl::ascii_isgraph(static_cast<unsigned char>(c))) {
        return absl::InvalidArgumentError(
            "auth token: holds whitespace or a character that is not printable ASCII");
      }
    }
    interceptors.push_back(std::make_unique<BearerTokenFactory>(security.auth_token));
  }
  return grpc::experimental::CreateCustomChannelWithInterceptors(target, credentials, args,
                                                                 std::move(interceptors));
}

absl::StatusOr<std::string> ReadAuthTokenFile(const std::string& path) {
  absl::StatusOr<std::string> text = ReadFileBytes(path);
  if (!text.ok())
    return absl::Status(text.status().code(),
                        absl::StrCat("auth token file: ", text.status().message()));
  std::string token;
  for (absl::string_view line : absl::StrSplit(*text, '\n')) {
    line = absl::StripAsciiWhitespace(line);
    if (line.empty() || line[0] == '#') continue;
    if (!token.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat("auth token file ", path, ": more than one token line"));
    }
    token = std::string(line);
  }
  if (token.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("auth token file ", path, ": no token in it"));
  }
  return token;
}

}  // namespace vla::clients
