// server/auth.h without gRPC: the tokens file parser (good files, every kind of bad line, with
// the line number and never the token in the message) and the identity of a call.
#include "server/auth.h"

#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "absl/strings/match.h"

namespace vla::server {
namespace {

constexpr char kTokenA[] = "alice-0123456789abcdef";
constexpr char kTokenB[] = "bob-0123456789abcdef";

TEST(ParseAuthTokensTest, ReadsIdentitiesAndTokensSkippingCommentsAndBlankLines) {
  const std::string text = std::string("# operators\n\n   \nalice ") + kTokenA + "\r\n\tbob\t\t" +
                           kTokenB + "   \n  # indented comment\nalice " +
                           "alice-second-token-0001\n";
  absl::StatusOr<std::vector<AuthToken>> tokens = ParseAuthTokens(text, "tokens.txt");
  ASSERT_TRUE(tokens.ok()) << tokens.status();
  ASSERT_EQ(tokens->size(), 3u);
  EXPECT_EQ((*tokens)[0].identity, "alice");
  EXPECT_EQ((*tokens)[0].token, kTokenA);
  EXPECT_EQ((*tokens)[1].identity, "bob");
  EXPECT_EQ((*tokens)[1].token, kTokenB);
  EXPECT_EQ((*tokens)[2].identity, "alice");  // a second token of one identity (rotation)
  EXPECT_EQ((*tokens)[2].token, "alice-second-token-0001");
}

TEST(ParseAuthTokensTest, AcceptsTheWholeIdentityAlphabetAndAHashInsideAToken) {
  absl::StatusOr<std::vector<AuthToken>> tokens =
      ParseAuthTokens("Robot-7.arm_left@lab tok#en-0123456789abcdef\n", "f");
  ASSERT_TRUE(tokens.ok()) << tokens.status();
  EXPECT_EQ((*tokens)[0].identity, "Robot-7.arm_left@lab");
  EXPECT_EQ((*tokens)[0].token, "tok#en-0123456789abcdef");
}

struct BadLine {
  std::string text;
  std::string message;  // what the error must say, after "f:LINE: "
};

TEST(ParseAuthTokensTest, EveryBadLineIsAClearErrorWithItsLineNumber) {
  const std::string secret = "s3cret-0123456789abcdef";
  const std::vector<BadLine> cases = {
      {"# ok\n" + secret + "\n", "f:2: expected \"IDENTITY TOKEN\", got 1 field"},
      {"alice " + secret + " extra\n", "f:1: expected \"IDENTITY TOKEN\", got 3 fields"},
      {"alice short\n", "f:1: the token of alice has 5 characters; expected 16..4096"},
      {"alice " + std::string(4097, 'x') + "\n", "has 4097 characters"},
      {"al/ice " + secret + "\n", "f:1: identity \"al/ice\" may hold only"},
      {std::string(65, 'a') + " " + secret + "\n", "f:1: identity longer than 64 characters"},
      {"alice " + secret + "\xc3\xa9\n", "f:1: the token of alice holds a character that is not"},
      {"alice " + secret + "\x01\n", "not printable ASCII"},
      {"alice " + secret + "\nbob " + secret + "\n",
       "f:2: the token of bob is already listed on an earlier line"},
  };
  for (const BadLine& c : cases) {
    absl::StatusOr<std::vector<AuthToken>> tokens = ParseAuthTokens(c.text, "f");
    ASSERT_FALSE(tokens.ok()) << c.message;
    EXPECT_EQ(tokens.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StrContains(tokens.status().message(), c.message))
        << "want \"" << c.message << "\", got: " << tokens.status().message();
    EXPECT_FALSE(absl::StrContains(tokens.status().message(), secret))
        << "the message quotes the token: " << tokens.status().message();
  }
}

TEST(ParseAuthTokensTest, AFileWithoutTokensIsAnError) {
  for (const std::string& text : {std::string(), std::string("# only a comment\n\n  \n")}) {
    absl::StatusOr<std::vector<AuthToken>> tokens = ParseAuthTokens(text, "empty.txt");
    ASSERT_FALSE(tokens.ok());
    EXPECT_TRUE(absl::StrContains(tokens.status().message(), "empty.txt: no token"))
        << tokens.status();
  }
}

TEST(LoadAuthTokensFileTest, AMissingFileNamesTheFlagAndThePath) {
  absl::StatusOr<std::vector<AuthToken>> tokens = LoadAuthTokensFile("/nonexistent/tokens.txt");
  ASSERT_FALSE(tokens.ok());
  EXPECT_EQ(tokens.status().code(), absl::StatusCode::kNotFound);
  EXPECT_TRUE(absl::StrContains(tokens.status().message(), "--auth_tokens_file"));
  EXPECT_TRUE(absl::StrContains(tokens.status().message(), "/nonexistent/tokens.txt"));
}

TEST(AuthenticatorTest, WithoutTokensTheCallerIsItsCertificateOrAnonymous) {
  const Authenticator open;
  EXPECT_FALSE(open.requires_token());
  EXPECT_EQ(open.IdentifyFrom({}, "").value(), kAnonymousIdentity);
  EXPECT_EQ(open.IdentifyFrom({}, "robot-a").value(), "x509:robot-a");
  // A token sent to a server that asks none is ignored.
  EXPECT_EQ(open.IdentifyFrom({std::string("Bearer ") + kTokenA}, "").value(), kAnonymousIdentity);
}

TEST(AuthenticatorTest, ATokenIdentifiesItsIdentityAndNothingElseDoes) {
  const Authenticator auth({{"alice", kTokenA}, {"bob", kTokenB}});
  EXPECT_TRUE(auth.requires_token());
  EXPECT_EQ(auth.IdentifyFrom({std::string("Bearer ") + kTokenA}, "").value(), "token:alice");
  EXPECT_EQ(auth.IdentifyFrom({std::string("bearer  ") + kTokenB}, "robot-a").value(),
            "token:bob");  // the token wins over the certificate
  const std::vector<std::vector<std::string>> refused = {
      {},                                                                    // no token
      {std::string(kTokenA)},                                                // no scheme
      {std::string("Basic ") + kTokenA},                                     // another scheme
      {"Bearer "},                                                           // empty token
      {std::string("Bearer ") + kTokenA + "x"},                              // a longer token
      {std::string("Bearer ") + std::string(kTokenA).substr(1)},             // a prefix
      {std::string("Bearer ") + kTokenA, std::string("Bearer ") + kTokenB},  // two headers
  };
  for (const std::vector<std::string>& headers : refused) {
    absl::StatusOr<std::string> id = auth.IdentifyFrom(headers, "robot-a");
    ASSERT_FALSE(id.ok()) << (headers.empty() ? "" : headers[0]);
    EXPECT_EQ(id.status().code(), absl::StatusCode::kUnauthenticated);
    EXPECT_FALSE(absl::StrContains(id.status().message(), kTokenA)) << id.status();
  }
}

TEST(MakeServerCredentialsTest, RefusesHalfATlsConfiguration) {
  EXPECT_TRUE(MakeServerCredentials({}).ok());  // plaintext
  EXPECT_FALSE(MakeServerCredentials({.cert_file = "c.pem"}).ok());
  EXPECT_FALSE(MakeServerCredentials({.key_file = "k.pem"}).ok());
  absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> ca_only =
      MakeServerCredentials({.client_ca_file = "ca.pem"});
  ASSERT_FALSE(ca_only.ok());
  EXPECT_TRUE(absl::StrContains(ca_only.status().message(), "--tls_client_ca needs"));
}

}  // namespace
}  // namespace vla::server
