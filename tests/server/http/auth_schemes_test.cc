// The authorization schemes of every transport (server/auth.h): "Bearer TOKEN" (gRPC
// metadata, HTTP) and "Api-Key TOKEN" (what openpi's WebsocketClientPolicy(api_key=...) sends).
#include <gtest/gtest.h>

#include "absl/strings/match.h"
#include "server/auth.h"

namespace vla::server {
namespace {

constexpr char kToken[] = "0123456789abcdef0123";

TEST(AuthSchemesTest, BearerAndApiKeyIdentifyTheSameCaller) {
  const Authenticator auth(std::vector<AuthToken>{{"robot-a", kToken}});
  for (const char* scheme : {"Bearer ", "bearer ", "Api-Key ", "api-key  ", "API-KEY "}) {
    absl::StatusOr<std::string> id = auth.IdentifyFrom({std::string(scheme) + kToken}, "");
    ASSERT_TRUE(id.ok()) << scheme << id.status();
    EXPECT_EQ(*id, "token:robot-a");
  }
  for (const char* scheme : {"ApiKey ", "Api-Key", "Token ", "Basic "}) {
    absl::StatusOr<std::string> id = auth.IdentifyFrom({std::string(scheme) + kToken}, "");
    ASSERT_FALSE(id.ok()) << scheme;
    EXPECT_EQ(id.status().code(), absl::StatusCode::kUnauthenticated);
    EXPECT_FALSE(absl::StrContains(id.status().message(), kToken));
  }
  EXPECT_FALSE(auth.IdentifyFrom({"Api-Key wrong-token-of-enough-length"}, "").ok());
}

}  // namespace
}  // namespace vla::server
