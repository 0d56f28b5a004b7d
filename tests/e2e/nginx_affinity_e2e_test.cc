// Session affinity across replicas through Debian's nginx: two real vla-server replicas (tiny
// model, ephemeral ports) behind a real nginx configured by deploy/nginx/render.sh (gRPC over
// cleartext HTTP/2, consistent hash on the x-vla-session-id metadata that PolicyClient sends).
// Checks that every call of a session lands on the replica that holds it, that sessions spread
// over both replicas, and that once one replica is gone its sessions answer NOT_FOUND or
// UNAVAILABLE through nginx (never another session's state) while the other's go on.
//
// Which replica holds a session is asked of the replicas themselves, directly (not through
// nginx): a Step with a far-off timestep changes nothing and answers FAILED_PRECONDITION
// "... expects N" on the holder, NOT_FOUND elsewhere. nginx's access log (which upstream served
// each call) and each replica's request counters are checked against that.
//
// Bounded: replicas ready 60 s, nginx ready 20 s, each RPC 60 s; about 15 s on 2 cores.
#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "clients/policy_client.h"
#include "clients/synthetic_episode.h"
#include "process_util.h"
#include "test_server.h"
#include "vla/v1/policy.pb.h"

namespace vla {
namespace {

using clients::FormatStatus;
using clients::PolicyClient;
using testing::ChildProcess;
using testing::FileTail;
using testing::TestServer;

constexpr int kSessionsPerReplica = 3;
constexpr int kMaxStarts = 40;  // P(a replica still has < 3 after 40 random ids) is ~1e-9.
constexpr int kSteps = 2;       // Steps of each session before the failure.
// A timestep no session reaches here: a Step with it is refused without touching the session.
constexpr uint32_t kProbeTimestep = 1000000;

std::string NginxBinary() {
  const char* env = std::getenv("VLA_NGINX");
  return env != nullptr && *env ? env : "/usr/sbin/nginx";
}
std::string RenderScript() { return std::string(VLA_SOURCE_DIR) + "/deploy/nginx/render.sh"; }

// A loopback port that was free a moment ago (nginx cannot listen on port 0 and tell).
int FreeLoopbackPort() {
  const int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t len = sizeof(addr);
  int port = 0;
  if (fd >= 0 && bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0 &&
      getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) == 0) {
    port = ntohs(addr.sin_port);
  }
  if (fd >= 0) close(fd);
  return port;
}

bool CanConnect(int port) {
  const int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return false;
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  const bool ok = connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0;
  close(fd);
  return ok;
}

// A real nginx in the foreground, its prefix (config, pid, logs, temp files) in `dir`, rendered
// by deploy/nginx/render.sh --prefix. `runner` (e.g. setpriv to another user) goes before the
// commands. Stopped with SIGTERM (nginx's fast shutdown: the master ends its workers, then
// exits), SIGKILL after 10 s.
class NginxProxy {
 public:
  NginxProxy(std::string dir, std::vector<std::string> replicas,
             std::vector<std::string> runner = {})
      : dir_(std::move(dir)), replicas_(std::move(replicas)), runner_(std::move(runner)) {}
  ~NginxProxy() { Stop(); }

  // Renders the config on a free port and starts nginx; a port taken in between is retried.
  // Use with ASSERT_NO_FATAL_FAILURE.
  void Start() {
    ASSERT_TRUE(std::filesystem::exists(NginxBinary()))
        << NginxBinary() << " is missing: deploy/install-deps.sh installs Debian's nginx";
    for (int attempt = 0; attempt < 3; ++attempt) {
      port_ = FreeLoopbackPort();
      ASSERT_GT(port_, 0);
      std::vector<std::string> render = runner_;
      render.insert(render.end(), {"/bin/bash", RenderScript(), "--listen",
                                   absl::StrCat("127.0.0.1:", port_), "--prefix", dir_});
      for (const std::string& r : replicas_) render.insert(render.end(), {"--replica", r});
      const testing::ProcessResult rendered =
          testing::RunProcess(render, dir_, std::chrono::seconds(30));
      ASSERT_TRUE(rendered.ExitedWith(0)) << rendered.Describe();
      std::vector<std::string> argv = runner_;
      argv.insert(argv.end(), {NginxBinary(), "-p", dir_, "-e", dir_ + "/error.log", "-c",
                               dir_ + "/nginx.conf"});
      process_ = ChildProcess::Spawn(argv, dir_ + "/nginx.out", dir_ + "/nginx.err");
      ASSERT_NE(process_, nullptr) << "fork failed";
      const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(20);
      while (std::chrono::steady_clock::now() < deadline && process_->Alive()) {
        if (CanConnect(port_)) return;
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
      const bool port_taken = absl::StrContains(Log(), "Address already in use");
      Stop();
      if (!port_taken) FAIL() << "nginx did not start listening on " << port_ << Log();
    }
    FAIL() << "nginx: no free port in 3 attempts" << Log();
  }

  void Stop() {
    if (process_ == nullptr || !process_->Alive()) return;
    process_->Signal(SIGTERM);
    if (!process_->WaitFor(std::chrono::seconds(10))) process_->Signal(SIGKILL);
    (void)process_->WaitFor(std::chrono::seconds(10));
  }

  std::string address() const { return absl::StrCat("127.0.0.1:", port_); }
  const std::string& dir() const { return dir_; }
  std::string AccessLog() const {
    return testing::ReadWholeFile(dir_ + "/access.log").value_or("");
  }
  std::string Log() const {
    return "\n--- nginx error.log ---\n" + FileTail(dir_ + "/error.log") +
           "\n--- nginx stderr ---\n" + FileTail(dir_ + "/nginx.err", 2000);
  }

 private:
  std::string dir_;
  std::vector<std::string> replicas_;
  std::vector<std::string> runner_;
  int port_ = 0;
  std::unique_ptr<ChildProcess> process_;
};

vla::v1::Image Frame(int step) {
  vla::v1::Image image;
  image.set_encoded(clients::EncodePng(clients::SyntheticFrame(step)));
  return image;
}

vla::v1::StepRequest StepRequest(const std::string& session, uint32_t timestep) {
  vla::v1::StepRequest req;
  req.set_session_id(session);
  req.set_timestep(timestep);
  *req.mutable_image() = Frame(static_cast<int>(timestep));
  return req;
}

std::unique_ptr<PolicyClient> Connect(const std::string& address) {
  clients::ClientOptions options;
  options.rpc_timeout = absl::Seconds(60);
  options.connect_timeout = absl::Seconds(20);
  absl::StatusOr<std::unique_ptr<PolicyClient>> client = PolicyClient::Connect(address, options);
  EXPECT_TRUE(client.ok()) << FormatStatus(client.status());
  return client.ok() ? std::move(*client) : nullptr;
}

// The sum of the samples of `family` whose labels contain every one of `labels` (e.g.
// `rpc="Step"`), in Prometheus text from `metrics_address`; -1 if it could not be read.
double MetricSum(const std::string& metrics_address, const std::string& family,
                 const std::vector<std::string>& labels) {
  std::string error;
  const std::optional<std::string> text =
      testing::HttpGet(metrics_address, "/metrics", std::chrono::seconds(20), &error);
  if (!text) return -1;
  double sum = 0;
  for (absl::string_view line : absl::StrSplit(*text, '\n')) {
    if (!absl::StartsWith(line, family + "{") && !absl::StartsWith(line, family + " ")) continue;
    if (!std::all_of(labels.begin(), labels.end(),
                     [&](const std::string& l) { return absl::StrContains(line, l); })) {
      continue;
    }
    double v = 0;
    if (absl::SimpleAtod(line.substr(line.rfind(' ') + 1), &v)) sum += v;
  }
  return sum;
}

// One line of the vla_grpc access log (deploy/nginx/vla-grpc.conf.template): key=value fields.
std::map<std::string, std::string> ParseLogLine(absl::string_view line) {
  std::map<std::string, std::string> fields;
  for (absl::string_view word : absl::StrSplit(line, ' ', absl::SkipEmpty())) {
    const size_t eq = word.find('=');
    if (eq != absl::string_view::npos) {
      fields[std::string(word.substr(0, eq))] = std::string(word.substr(eq + 1));
    }
  }
  return fields;
}

class NginxAffinityE2eTest : public ::testing::Test {
 protected:
  void SetUp() override {
    tmp_ = testing::MakeTempDir("vla_nginx");
    ASSERT_FALSE(tmp_.empty());
  }
  void TearDown() override {
    if (HasFailure()) {
      if (nginx_ != nullptr) std::cerr << nginx_->Log() << "\n";
      for (const auto& r : replicas_) std::cerr << r->Log() << "\n";
    }
    proxied_.reset();
    direct_.clear();
    nginx_.reset();
    replicas_.clear();
    if (!HasFailure()) {
      std::error_code ec;
      std::filesystem::remove_all(tmp_, ec);
    }
  }

  // Starts `n` replicas in parallel and waits for all of them.
  void StartReplicas(int n) {
    for (int i = 0; i < n; ++i) {
      const std::string dir = absl::StrCat(tmp_, "/replica", i);
      std::filesystem::create_directories(dir);
      replicas_.push_back(
          std::make_unique<TestServer>(dir, std::vector<std::string>{"--device=cpu"}));
    }
    for (auto& r : replicas_) ASSERT_NO_FATAL_FAILURE(r->WaitReady());
    for (auto& r : replicas_) {
      direct_.push_back(Connect(r->grpc_address()));
      ASSERT_NE(direct_.back(), nullptr);
    }
    absl::StatusOr<vla::v1::GetModelInfoResponse> info = direct_[0]->GetModelInfo();
    ASSERT_TRUE(info.ok()) << FormatStatus(info.status());
    start_.set_instruction("pick up the red block");
    start_.set_unnorm_key(info->default_unnorm_key().empty() ? info->unnorm_keys(0)
                                                             : info->default_unnorm_key());
  }

  void StartNginx(std::vector<std::string> runner = {}) {
    const std::string dir = tmp_ + "/nginx";
    std::filesystem::create_directories(dir);
    std::vector<std::string> upstreams;
    for (const auto& r : replicas_) upstreams.push_back(r->grpc_address());
    nginx_ = std::make_unique<NginxProxy>(dir, upstreams, std::move(runner));
    ASSERT_NO_FATAL_FAILURE(nginx_->Start());
    proxied_ = Connect(nginx_->address());
    ASSERT_NE(proxied_, nullptr);
  }

  // Asks every live replica directly whether it holds `session`: the index of the one that
  // does (and *expects its next timestep), -1 if none; a failure if several do or a replica
  // answers anything but FAILED_PRECONDITION / NOT_FOUND.
  int Holder(const std::string& session, uint32_t* expects = nullptr) {
    int holder = -1;
    for (size_t i = 0; i < replicas_.size(); ++i) {
      if (!replicas_[i]->Alive()) continue;
      const absl::Status s = direct_[i]->Step(StepRequest(session, kProbeTimestep)).status();
      if (s.code() == absl::StatusCode::kFailedPrecondition) {
        EXPECT_EQ(holder, -1) << "session " << session << " is held by two replicas";
        holder = static_cast<int>(i);
        // "... expects N" or "... expects N (or N-1 to retry)".
        const size_t at = s.message().rfind("expects ");
        const absl::string_view rest =
            at == absl::string_view::npos ? absl::string_view() : s.message().substr(at + 8);
        uint32_t t = 0;
        EXPECT_TRUE(absl::SimpleAtoi(rest.substr(0, rest.find(' ')), &t)) << s.message();
        if (expects != nullptr) *expects = t;
      } else {
        EXPECT_EQ(s.code(), absl::StatusCode::kNotFound)
            << "replica " << i << ": " << FormatStatus(s);
        EXPECT_TRUE(absl::StrContains(s.message(), session)) << s.message();
      }
    }
    return holder;
  }

  std::string tmp_;
  std::vector<std::unique_ptr<TestServer>> replicas_;
  std::vector<std::unique_ptr<PolicyClient>> direct_;
  std::unique_ptr<NginxProxy> nginx_;
  std::unique_ptr<PolicyClient> proxied_;
  vla::v1::StartEpisodeRequest start_;
};

TEST_F(NginxAffinityE2eTest, EveryCallOfASessionReachesItsReplicaAndALostReplicaLeaksNothing) {
  ASSERT_NO_FATAL_FAILURE(StartReplicas(2));
  ASSERT_NO_FATAL_FAILURE(StartNginx());
  ASSERT_TRUE(proxied_->GetModelInfo().ok()) << nginx_->Log();

  // Sessions started through nginx (PolicyClient picks each id and sends it as metadata)
  // until each replica holds kSessionsPerReplica: they spread over both. A session beyond that
  // on a replica is ended at once (through nginx as well), to keep the work fixed.
  std::vector<std::string> sessions;
  std::map<std::string, int> holder;
  std::vector<int> held(2, 0);
  for (int starts = 0; std::min(held[0], held[1]) < kSessionsPerReplica; ++starts) {
    ASSERT_LT(starts, kMaxStarts) << "the consistent hash put " << held[0] << " and " << held[1]
                                  << " of " << starts << " sessions on the two replicas";
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = proxied_->StartEpisode(start_);
    ASSERT_TRUE(started.ok()) << FormatStatus(started.status()) << nginx_->Log();
    const std::string& id = started->session_id();
    const int h = Holder(id);
    ASSERT_GE(h, 0) << "no replica holds the new session " << id;
    if (held[h] == kSessionsPerReplica) {
      absl::StatusOr<vla::v1::EndEpisodeResponse> ended = proxied_->EndEpisode(id);
      ASSERT_TRUE(ended.ok()) << id << ": " << FormatStatus(ended.status());  // NOT_FOUND elsewhere
      EXPECT_EQ(ended->session_id(), id);
      continue;
    }
    sessions.push_back(id);
    holder[id] = h;
    ++held[h];
  }

  // kSteps steps of every session through nginx, the sessions concurrently (each replica
  // batches its own). A Step routed to the replica that does not hold the session would
  // answer NOT_FOUND.
  {
    std::vector<std::thread> threads;
    std::vector<absl::Status> failures(sessions.size());
    for (size_t k = 0; k < sessions.size(); ++k) {
      threads.emplace_back([&, k] {
        const std::string& id = sessions[k];
        for (uint32_t t = 0; t < kSteps; ++t) {
          absl::StatusOr<vla::v1::StepResponse> r = proxied_->Step(StepRequest(id, t));
          if (!r.ok()) {
            failures[k] = r.status();
            return;
          }
          if (r->session_id() != id || r->timestep() != t) {
            failures[k] = absl::InternalError(absl::StrCat(
                "reply for ", r->session_id(), " t=", r->timestep(), ", sent ", id, " t=", t));
            return;
          }
        }
      });
    }
    for (std::thread& t : threads) t.join();
    for (size_t k = 0; k < sessions.size(); ++k) {
      EXPECT_TRUE(failures[k].ok()) << sessions[k] << ": " << FormatStatus(failures[k]);
    }
    ASSERT_FALSE(HasFailure()) << nginx_->Log();
  }

  // One episode over a StreamEpisode stream through nginx as well.
  std::string streamed;
  {
    std::unique_ptr<clients::EpisodeStream> stream = proxied_->OpenStream(absl::Seconds(120));
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = stream->Start(start_);
    ASSERT_TRUE(started.ok()) << FormatStatus(started.status()) << nginx_->Log();
    streamed = started->session_id();
    ASSERT_GE(Holder(streamed), 0);
    for (uint32_t t = 0; t < kSteps; ++t) {
      vla::v1::StepRequest req = StepRequest("", t);
      absl::StatusOr<vla::v1::StepResponse> r = stream->Step(req);
      ASSERT_TRUE(r.ok()) << FormatStatus(r.status());
      EXPECT_EQ(r->session_id(), streamed);
    }
    EXPECT_TRUE(stream->Finish().ok());
  }

  // Each replica holds exactly its sessions, at the timestep nginx's clients reached, and ran
  // exactly their Steps (the probes are refused, not counted as OK).
  for (const std::string& id : sessions) {
    uint32_t expects = 0;
    EXPECT_EQ(Holder(id, &expects), holder[id]) << id;
    EXPECT_EQ(expects, static_cast<uint32_t>(kSteps)) << id;
  }
  for (int i = 0; i < 2; ++i) {
    EXPECT_EQ(MetricSum(replicas_[i]->metrics_address(), "vla_requests_total",
                        {"rpc=\"Step\"", "code=\"OK\""}),
              static_cast<double>(kSteps * held[i]))
        << "replica " << i;
  }
  // nginx's own record: every call of a session went to its holder's address, and only there.
  {
    std::map<std::string, std::set<std::string>> upstreams;
    for (absl::string_view line : absl::StrSplit(nginx_->AccessLog(), '\n', absl::SkipEmpty())) {
      std::map<std::string, std::string> f = ParseLogLine(line);
      if (holder.count(f["session"]) != 0) upstreams[f["session"]].insert(f["upstream"]);
    }
    for (const std::string& id : sessions) {
      EXPECT_EQ(upstreams[id], std::set<std::string>{replicas_[holder[id]]->grpc_address()})
          << id << " in nginx's access log:\n"
          << nginx_->AccessLog();
    }
  }

  // Replica 1 dies (SIGKILL). Its sessions answer NOT_FOUND (nginx passes the call on to
  // replica 0, which does not hold them) or UNAVAILABLE, never a step; replica 0's go on.
  replicas_[1]->Kill();
  ASSERT_FALSE(replicas_[1]->Alive());
  for (const std::string& id : sessions) {
    absl::StatusOr<vla::v1::StepResponse> r = proxied_->Step(StepRequest(id, kSteps));
    if (holder[id] == 0) {
      ASSERT_TRUE(r.ok()) << id << ": " << FormatStatus(r.status()) << nginx_->Log();
      EXPECT_EQ(r->session_id(), id);
      EXPECT_EQ(r->timestep(), static_cast<uint32_t>(kSteps));
      continue;
    }
    ASSERT_FALSE(r.ok()) << id << " of the stopped replica answered a step for session "
                         << r->session_id();
    EXPECT_TRUE(r.status().code() == absl::StatusCode::kNotFound ||
                r.status().code() == absl::StatusCode::kUnavailable)
        << id << ": " << FormatStatus(r.status());
    if (r.status().code() == absl::StatusCode::kNotFound) {
      EXPECT_TRUE(absl::StrContains(r.status().message(), id)) << r.status().message();
    }
    const absl::Status ended = proxied_->EndEpisode(id).status();
    EXPECT_TRUE(ended.code() == absl::StatusCode::kNotFound ||
                ended.code() == absl::StatusCode::kUnavailable)
        << id << ": " << FormatStatus(ended);
  }
  // New sessions land on the live replica and work.
  for (int k = 0; k < 2; ++k) {
    absl::StatusOr<vla::v1::StartEpisodeResponse> started = proxied_->StartEpisode(start_);
    ASSERT_TRUE(started.ok()) << FormatStatus(started.status()) << nginx_->Log();
    EXPECT_EQ(Holder(started->session_id()), 0);
    absl::StatusOr<vla::v1::StepResponse> r = proxied_->Step(StepRequest(started->session_id(), 0));
    ASSERT_TRUE(r.ok()) << FormatStatus(r.status()) << nginx_->Log();
    EXPECT_TRUE(proxied_->EndEpisode(started->session_id()).ok());
  }
  for (const std::string& id : sessions) {
    if (holder[id] != 0) continue;
    absl::StatusOr<vla::v1::EndEpisodeResponse> ended = proxied_->EndEpisode(id);
    ASSERT_TRUE(ended.ok()) << id << ": " << FormatStatus(ended.status());
    EXPECT_EQ(ended->steps(), static_cast<uint32_t>(kSteps + 1));
  }
  // No replica left: nginx itself answers UNAVAILABLE.
  replicas_[0]->Kill();
  const absl::Status none = proxied_->Step(StepRequest(sessions[0], 0)).status();
  EXPECT_EQ(none.code(), absl::StatusCode::kUnavailable) << FormatStatus(none);
  EXPECT_TRUE(absl::StrContains(none.message(), "no vla-server replica")) << none.message();
}

// As root, the standalone config also runs under an unprivileged user (setpriv to nobody):
// nothing in it needs root (ports > 1024, every path under its prefix).
TEST_F(NginxAffinityE2eTest, StandaloneConfigRunsUnprivileged) {
  if (geteuid() != 0) GTEST_SKIP() << "needs root to switch to nobody; the other test runs as you";
  ASSERT_NO_FATAL_FAILURE(StartReplicas(1));
  std::filesystem::create_directories(tmp_ + "/nginx");
  std::filesystem::permissions(tmp_, std::filesystem::perms::others_exec,
                               std::filesystem::perm_options::add);
  ASSERT_EQ(chown((tmp_ + "/nginx").c_str(), 65534, 65534), 0) << "chown to nobody";
  ASSERT_NO_FATAL_FAILURE(
      StartNginx({"/usr/bin/setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--"}));
  const std::string conf = testing::ReadWholeFile(nginx_->dir() + "/nginx.conf").value_or("");
  EXPECT_FALSE(absl::StrContains(conf, "\nuser ")) << conf;
  absl::StatusOr<vla::v1::StartEpisodeResponse> started = proxied_->StartEpisode(start_);
  ASSERT_TRUE(started.ok()) << FormatStatus(started.status()) << nginx_->Log();
  absl::StatusOr<vla::v1::StepResponse> r = proxied_->Step(StepRequest(started->session_id(), 0));
  ASSERT_TRUE(r.ok()) << FormatStatus(r.status()) << nginx_->Log();
  EXPECT_TRUE(proxied_->EndEpisode(started->session_id()).ok());
}

}  // namespace
}  // namespace vla
