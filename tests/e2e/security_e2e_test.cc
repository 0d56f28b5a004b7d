// End-to-end tests of the server's security (server/auth.h) with the real vla-server, the
// client library and the vla-client / vla-loadgen binaries: TLS, mutual TLS, bearer tokens, and
// sessions bound to the identity that started them. The certificates are made at test time by
// tests/e2e/make_test_pki.sh (openssl CLI) in the test's temp dir.
//
// Every wait is bounded: PKI 60 s, server start 60 s, each RPC 20 s, each client run 120 s,
// shutdown 30 s (then SIGKILL).
#include <gtest/gtest.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/str_replace.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.pb.h"

namespace vla {
namespace {

using clients::ClientSecurity;
using clients::FormatStatus;
using clients::PolicyClient;
using vla::testing::ProcessResult;
using vla::testing::RunProcess;
using vla::testing::ServerBinary;
using vla::testing::TestServer;

constexpr auto kToolTimeout = std::chrono::seconds(120);
constexpr char kAliceToken[] = "alice-0123456789-abcdef";
constexpr char kBobToken[] = "bob-0123456789-abcdef-xyz";

std::string BinDir() { return std::string(VLA_BINARY_DIR) + "/bin/"; }

class SecurityE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = vla::testing::MakeTempDir("vla_security_e2e");
    ASSERT_FALSE(tmp_.empty());
    ASSERT_TRUE(std::filesystem::exists(ServerBinary())) << "build the vla-server target";
    pki_ = tmp_ + "/pki";
    const ProcessResult made =
        RunProcess({"/bin/bash", std::string(VLA_SOURCE_DIR) + "/tests/e2e/make_test_pki.sh", pki_},
                   tmp_, std::chrono::seconds(60));
    ASSERT_TRUE(made.ExitedWith(0)) << "make_test_pki.sh: " << made.Describe();
    tokens_file_ = tmp_ + "/tokens.txt";
    std::ofstream(tokens_file_) << "# identity token\n\nalice  " << kAliceToken << "\nbob\t"
                                << kBobToken << "\n";
  }

  void TearDown() override {
    if (server_ != nullptr) {
      EXPECT_TRUE(server_->Alive()) << "the server died" << server_->Log();
      server_->StopAndExpectCleanExit();
      if (HasFailure()) std::cerr << server_->Log() << "\n";
    }
    server_.reset();
    if (!tmp_.empty() && !HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  std::string Pem(const std::string& name) const { return pki_ + "/" + name; }
  std::vector<std::string> TlsFlags(bool mutual) const {
    std::vector<std::string> f = {"--tls_cert=" + Pem("server.pem"),
                                  "--tls_key=" + Pem("server.key")};
    if (mutual) f.push_back("--tls_client_ca=" + Pem("ca.pem"));
    return f;
  }

  void StartServer(std::vector<std::string> flags) {
    server_ = std::make_unique<TestServer>(tmp_, std::move(flags));
    ASSERT_NO_FATAL_FAILURE(server_->WaitReady());
  }

  // A client that trusts the test CA, presents `cert` (client-a, client-b, rogue; "" none) and
  // sends `token` ("" none).
  ClientSecurity Security(const std::string& cert, const std::string& token) const {
    ClientSecurity s;
    s.tls_ca_file = Pem("ca.pem");
    if (!cert.empty()) {
      s.tls_cert_file = Pem(cert + ".pem");
      s.tls_key_file = Pem(cert + ".key");
    }
    s.auth_token = token;
    return s;
  }

  // Connects without waiting, so that a refused handshake shows as the first RPC's status.
  std::unique_ptr<PolicyClient> Client(const ClientSecurity& security) {
    clients::ClientOptions o;
    o.rpc_timeout = absl::Seconds(20);
    o.connect_timeout = absl::ZeroDuration();
    o.security = security;
    absl::StatusOr<std::unique_ptr<PolicyClient>> c =
        PolicyClient::Connect(server_->grpc_address(), o);
    EXPECT_TRUE(c.ok()) << FormatStatus(c.status());
    return c.ok() ? std::move(*c) : nullptr;
  }

  absl::StatusCode InfoCode(const ClientSecurity& security) {
    std::unique_ptr<PolicyClient> c = Client(security);
    if (c == nullptr) return absl::StatusCode::kUnknown;
    return c->GetModelInfo().status().code();
  }

  static vla::v1::StartEpisodeRequest StartRequest() {
    vla::v1::StartEpisodeRequest req;
    req.set_instruction("pick up the red block");
    req.set_unnorm_key("bridge_orig");
    return req;
  }
  static vla::v1::StepRequest StepRequest(const std::string& session, uint32_t t) {
    vla::v1::StepRequest req;
    req.set_session_id(session);
    req.set_timestep(t);
    req.mutable_image()->set_encoded(
        clients::EncodePng(clients::SyntheticFrame(static_cast<int>(t))));
    return req;
  }

  // Identity `thief` tries the session of `owner`; both clients are connected already.
  // Checks that every attempt answers exactly as for an unknown id and that the owner's session
  // is untouched (its next timestep still runs).
  void ExpectSessionTheftRefused(PolicyClient& owner, PolicyClient& thief) {
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = owner.StartEpisode(StartRequest());
    ASSERT_TRUE(started.ok()) << FormatStatus(started.status());
    const std::string id = started->session_id();
    ASSERT_TRUE(owner.Step(StepRequest(id, 0)).ok());
    const std::string unknown_id(32, 'f');
    // The same answer, with the id swapped, as for an id nobody holds.
    const auto expect_like_unknown = [&](const absl::Status& stolen, const absl::Status& unknown) {
      EXPECT_EQ(stolen.code(), absl::StatusCode::kNotFound) << FormatStatus(stolen);
      EXPECT_EQ(unknown.code(), absl::StatusCode::kNotFound) << FormatStatus(unknown);
      EXPECT_EQ(absl::StrReplaceAll(stolen.message(), {{id, unknown_id}}), unknown.message());
    };
    expect_like_unknown(thief.Step(StepRequest(id, 1)).status(),
                        thief.Step(StepRequest(unknown_id, 1)).status());
    expect_like_unknown(thief.Step(StepRequest(id, 0)).status(),  // a "retry" of the last step
                        thief.Step(StepRequest(unknown_id, 0)).status());
    expect_like_unknown(thief.EndEpisode(id).status(), thief.EndEpisode(unknown_id).status());
    // A stream belongs to its own session: another id in its steps is refused the same way.
    for (const std::string& other : {id, unknown_id}) {
      std::unique_ptr<clients::EpisodeStream> stream = thief.OpenStream(absl::Seconds(30));
      ASSERT_TRUE(stream->Start(StartRequest()).ok());
      const absl::Status s = stream->Step(StepRequest(other, 0)).status();
      EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << FormatStatus(s);
    }
    // The owner's session did not move: timestep 1 is still the next one, and it ends with 2.
    absl::StatusOr<vla::v1::StepResponse> next = owner.Step(StepRequest(id, 1));
    ASSERT_TRUE(next.ok()) << FormatStatus(next.status());
    absl::StatusOr<vla::v1::EndEpisodeResponse> ended = owner.EndEpisode(id);
    ASSERT_TRUE(ended.ok()) << FormatStatus(ended.status());
    EXPECT_EQ(ended->steps(), 2u);
  }

  ProcessResult RunTool(const std::string& binary, std::vector<std::string> args) {
    args.insert(args.begin(), {BinDir() + binary, "--server=" + server_->grpc_address()});
    return RunProcess(args, tmp_, kToolTimeout);
  }

  std::string tmp_, pki_, tokens_file_;
  std::unique_ptr<TestServer> server_;
};

TEST_F(SecurityE2eTest, MutualTlsAndTokensAdmitOnlyTheRightCaller) {
  std::vector<std::string> flags = TlsFlags(/*mutual=*/true);
  flags.push_back("--auth_tokens_file=" + tokens_file_);
  ASSERT_NO_FATAL_FAILURE(StartServer(flags));

  // The right certificate and token: a unary episode and a stream episode run.
  std::unique_ptr<PolicyClient> alice = Client(Security("client-a", kAliceToken));
  ASSERT_NE(alice, nullptr);
  absl::StatusOr<vla::v1::GetModelInfoResponse> info = alice->GetModelInfo();
  ASSERT_TRUE(info.ok()) << FormatStatus(info.status());
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = alice->StartEpisode(StartRequest());
  ASSERT_TRUE(started.ok()) << FormatStatus(started.status());
  EXPECT_TRUE(alice->Step(StepRequest(started->session_id(), 0)).ok());
  EXPECT_TRUE(alice->EndEpisode(started->session_id()).ok());
  {
    std::unique_ptr<clients::EpisodeStream> stream = alice->OpenStream(absl::Seconds(30));
    ASSERT_TRUE(stream->Start(StartRequest()).ok());
    EXPECT_TRUE(stream->Step(StepRequest("", 0)).ok());
    EXPECT_TRUE(stream->Finish().ok());
  }

  // No token, a wrong one, a token of the right length but one character off: every RPC,
  // the stream too, is UNAUTHENTICATED.
  for (const std::string& token : {std::string(), std::string("wrong-token-0123456789"),
                                   std::string(kAliceToken).replace(0, 1, "A")}) {
    SCOPED_TRACE("token \"" + token + "\"");
    std::unique_ptr<PolicyClient> c = Client(Security("client-a", token));
    ASSERT_NE(c, nullptr);
    EXPECT_EQ(c->GetModelInfo().status().code(), absl::StatusCode::kUnauthenticated);
    EXPECT_EQ(c->StartEpisode(StartRequest()).status().code(), absl::StatusCode::kUnauthenticated);
    EXPECT_EQ(c->Step(StepRequest(started->session_id(), 1)).status().code(),
              absl::StatusCode::kUnauthenticated);
    EXPECT_EQ(c->EndEpisode(started->session_id()).status().code(),
              absl::StatusCode::kUnauthenticated);
    std::unique_ptr<clients::EpisodeStream> stream = c->OpenStream(absl::Seconds(20));
    EXPECT_EQ(stream->Start(StartRequest()).status().code(), absl::StatusCode::kUnauthenticated);
  }

  // The handshake is refused: a certificate of an untrusted CA (with the CN robot-a), no
  // certificate, a plaintext client; and a client that does not trust the server's CA.
  EXPECT_EQ(InfoCode(Security("rogue", kAliceToken)), absl::StatusCode::kUnavailable);
  EXPECT_EQ(InfoCode(Security("", kAliceToken)), absl::StatusCode::kUnavailable);
  ClientSecurity plaintext;
  plaintext.auth_token = kAliceToken;
  EXPECT_EQ(InfoCode(plaintext), absl::StatusCode::kUnavailable);
  ClientSecurity distrusting = Security("client-a", kAliceToken);
  distrusting.tls_ca_file = Pem("rogue-ca.pem");
  EXPECT_EQ(InfoCode(distrusting), absl::StatusCode::kUnavailable);

  // The server is still up and serves the right caller.
  ASSERT_TRUE(server_->Alive()) << server_->Log();
  EXPECT_TRUE(Client(Security("client-a", kAliceToken))->GetModelInfo().ok());
}

TEST_F(SecurityE2eTest, TlsChecksTheServerName) {
  ASSERT_NO_FATAL_FAILURE(StartServer(TlsFlags(/*mutual=*/false)));
  EXPECT_EQ(InfoCode(Security("", "")), absl::StatusCode::kOk);  // SAN IP:127.0.0.1
  ClientSecurity named = Security("", "");
  named.tls_server_name = "localhost";  // SAN DNS:localhost
  EXPECT_EQ(InfoCode(named), absl::StatusCode::kOk);
  named.tls_server_name = "not-this-server.example";
  EXPECT_EQ(InfoCode(named), absl::StatusCode::kUnavailable);
  // Without --tls_client_ca no certificate is asked for; one sent anyway does no harm.
  EXPECT_EQ(InfoCode(Security("client-a", "")), absl::StatusCode::kOk);
  EXPECT_EQ(InfoCode(ClientSecurity()), absl::StatusCode::kUnavailable);  // plaintext client
}

// Identities from tokens (here over plaintext, as behind a TLS-terminating proxy).
TEST_F(SecurityE2eTest, ATokenIdentityCannotUseAnothersSession) {
  ASSERT_NO_FATAL_FAILURE(StartServer({"--auth_tokens_file=" + tokens_file_}));
  ClientSecurity alice, bob;
  alice.auth_token = kAliceToken;
  bob.auth_token = kBobToken;
  std::unique_ptr<PolicyClient> a = Client(alice), b = Client(bob);
  ASSERT_TRUE(a != nullptr && b != nullptr);
  ExpectSessionTheftRefused(*a, *b);
}

// Identities from client certificates (mutual TLS, no tokens).
TEST_F(SecurityE2eTest, ACertificateIdentityCannotUseAnothersSession) {
  ASSERT_NO_FATAL_FAILURE(StartServer(TlsFlags(/*mutual=*/true)));
  std::unique_ptr<PolicyClient> a = Client(Security("client-a", "")),
                                b = Client(Security("client-b", ""));
  ASSERT_TRUE(a != nullptr && b != nullptr);
  ExpectSessionTheftRefused(*a, *b);
}

TEST_F(SecurityE2eTest, TheCommandLineClientsTakeTheSecurityFlags) {
  std::vector<std::string> flags = TlsFlags(/*mutual=*/true);
  flags.push_back("--auth_tokens_file=" + tokens_file_);
  ASSERT_NO_FATAL_FAILURE(StartServer(flags));
  const std::string token_file = tmp_ + "/alice.token";
  std::ofstream(token_file) << kAliceToken << "\n";
  const std::vector<std::string> tls = {"--tls_ca=" + Pem("ca.pem"),
                                        "--tls_cert=" + Pem("client-a.pem"),
                                        "--tls_key=" + Pem("client-a.key")};
  std::vector<std::string> args = tls;
  args.insert(args.end(), {"--auth_token_file=" + token_file, "info"});
  ProcessResult r = RunTool("vla-client", args);
  EXPECT_TRUE(r.ExitedWith(0)) << r.Describe();

  args = tls;
  args.push_back("info");
  r = RunTool("vla-client", args);
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.err, "UNAUTHENTICATED")) << r.err;

  args = tls;
  args.insert(args.end(), {"--auth_token_file=" + tmp_ + "/missing.token", "info"});
  r = RunTool("vla-client", args);
  EXPECT_TRUE(r.ExitedWith(1)) << r.Describe();
  EXPECT_TRUE(absl::StrContains(r.err, "missing.token")) << r.err;

  args = tls;
  args.insert(args.end(), {"--auth_token=" + std::string(kAliceToken), "--sessions=2", "--steps=2",
                           "--deadline_s=100", "--progress=false"});
  r = RunTool("vla-loadgen", args);
  EXPECT_TRUE(r.ExitedWith(0)) << r.Describe();
}

TEST_F(SecurityE2eTest, BadSecurityFilesAreAStartupError) {
  const std::string garbage = tmp_ + "/garbage.pem";
  std::ofstream(garbage) << "not a certificate\n";
  const std::string bad_tokens = tmp_ + "/bad_tokens.txt";
  std::ofstream(bad_tokens) << "alice " << kAliceToken << " extra\n";
  const std::string cert = "--tls_cert=" + Pem("server.pem"),
                    key = "--tls_key=" + Pem("server.key");
  struct Case {
    std::vector<std::string> flags;
    std::string message;  // what stderr must name
  };
  const std::vector<Case> cases = {
      {{cert}, "--tls_key"},
      {{"--tls_cert=" + tmp_ + "/missing.pem", key}, "missing.pem"},
      {{"--tls_cert=" + garbage, key}, "no PEM certificate"},
      {{cert, "--tls_key=" + garbage}, "no unencrypted PEM private key"},
      {{cert, "--tls_key=" + Pem("client-a.key")}, "does not match"},
      {{cert, key, "--tls_client_ca=" + garbage}, "--tls_client_ca"},
      {{"--tls_client_ca=" + Pem("ca.pem")}, "needs --tls_cert"},
      {{"--auth_tokens_file=" + tmp_ + "/missing.txt"}, "missing.txt"},
      {{"--auth_tokens_file=" + bad_tokens}, "bad_tokens.txt:1:"},
  };
  for (const Case& c : cases) {
    std::vector<std::string> argv = {ServerBinary(), "--listen=127.0.0.1:0", "--metrics_listen="};
    argv.insert(argv.end(), c.flags.begin(), c.flags.end());
    const ProcessResult r = RunProcess(argv, tmp_, std::chrono::seconds(60));
    EXPECT_TRUE(r.ExitedWith(1)) << c.flags.back() << ": " << r.Describe();
    EXPECT_TRUE(absl::StrContains(r.err, c.message)) << c.flags.back() << ": " << r.err;
    EXPECT_FALSE(absl::StrContains(r.err, kAliceToken)) << "a token in a message: " << r.err;
  }
}

}  // namespace
}  // namespace vla
