// Test helpers for the end-to-end tests: child processes with time limits, temporary
// directories, a minimal HTTP GET over a plain TCP socket. POSIX only. Header-only so that
// every tests/e2e/*.cc can include it without a library target.
#ifndef VLA_TESTS_E2E_PROCESS_UTIL_H_
#define VLA_TESTS_E2E_PROCESS_UTIL_H_

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/time.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace vla::testing {

// Reads a whole file; std::nullopt if it cannot be opened.
inline std::optional<std::string> ReadWholeFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return std::nullopt;
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// The last `max_bytes` of a file (for failure messages), or a note that it is missing.
inline std::string FileTail(const std::string& path, size_t max_bytes = 4000) {
  std::optional<std::string> s = ReadWholeFile(path);
  if (!s) return "<no file " + path + ">";
  return s->size() <= max_bytes ? *s : "..." + s->substr(s->size() - max_bytes);
}

// Creates a fresh directory under the test temp dir; empty string on failure.
inline std::string MakeTempDir(const std::string& prefix = "vla_e2e") {
  std::string base = "/tmp";
  if (const char* t = std::getenv("TEST_TMPDIR"); t != nullptr && *t) base = t;
  std::string templ = base + "/" + prefix + "_XXXXXX";
  std::vector<char> buf(templ.begin(), templ.end());
  buf.push_back('\0');
  if (mkdtemp(buf.data()) == nullptr) return "";
  return std::string(buf.data());
}

// A child process started with fork + execv. stdout and stderr go to files. The child gets
// SIGKILL if this process dies (PR_SET_PDEATHSIG), and the destructor kills and reaps it, so
// no test can leak a server.
class ChildProcess {
 public:
  // Starts argv[0] (a path; no PATH search) with the given arguments. Returns nullptr if fork
  // fails; an exec failure shows as exit code 127 with a message in the stderr file.
  static std::unique_ptr<ChildProcess> Spawn(const std::vector<std::string>& argv,
                                             const std::string& stdout_path,
                                             const std::string& stderr_path) {
    std::vector<char*> cargv;
    cargv.reserve(argv.size() + 1);
    for (const std::string& a : argv) cargv.push_back(const_cast<char*>(a.c_str()));
    cargv.push_back(nullptr);
    const pid_t parent = getpid();
    const pid_t pid = fork();
    if (pid < 0) return nullptr;
    if (pid == 0) {
      // Child: async-signal-safe calls only.
      prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (getppid() != parent) _exit(126);
      const int out = open(stdout_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
      const int err = open(stderr_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
      const int in = open("/dev/null", O_RDONLY | O_CLOEXEC);
      if (out < 0 || err < 0 || in < 0) _exit(125);
      dup2(in, 0);
      dup2(out, 1);
      dup2(err, 2);
      execv(cargv[0], cargv.data());
      static const char kMsg[] = "execv failed\n";
      (void)!write(2, kMsg, sizeof(kMsg) - 1);
      _exit(127);
    }
    return std::unique_ptr<ChildProcess>(new ChildProcess(pid));
  }

  ~ChildProcess() {
    if (!reaped_) {
      kill(pid_, SIGKILL);
      int status;
      while (waitpid(pid_, &status, 0) < 0 && errno == EINTR) {
      }
    }
  }
  ChildProcess(const ChildProcess&) = delete;
  ChildProcess& operator=(const ChildProcess&) = delete;

  pid_t pid() const { return pid_; }

  // True while the child has not exited (reaps it if it has).
  bool Alive() {
    Poll();
    return !reaped_;
  }

  // Waits up to `timeout` for the child to exit; returns its raw wait status, or nullopt if
  // it is still running.
  std::optional<int> WaitFor(std::chrono::milliseconds timeout) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (true) {
      Poll();
      if (reaped_) return status_;
      if (std::chrono::steady_clock::now() >= deadline) return std::nullopt;
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  }

  // Sends `sig` unless the child was already reaped.
  void Signal(int sig) {
    if (!reaped_) kill(pid_, sig);
  }

  // The raw wait status once reaped.
  std::optional<int> status() const { return reaped_ ? std::optional<int>(status_) : std::nullopt; }

 private:
  explicit ChildProcess(pid_t pid) : pid_(pid) {}
  void Poll() {
    if (reaped_) return;
    int status;
    const pid_t r = waitpid(pid_, &status, WNOHANG);
    if (r == pid_) {
      reaped_ = true;
      status_ = status;
    }
  }

  pid_t pid_;
  bool reaped_ = false;
  int status_ = 0;
};

// "exited 0", "killed by signal 15", ...
inline std::string DescribeWaitStatus(int status) {
  if (WIFEXITED(status)) return "exited " + std::to_string(WEXITSTATUS(status));
  if (WIFSIGNALED(status)) return "killed by signal " + std::to_string(WTERMSIG(status));
  return "wait status " + std::to_string(status);
}

struct ProcessResult {
  bool timed_out = false;
  int wait_status = 0;  // Raw; meaningful when !timed_out.
  std::string out;
  std::string err;
  bool ExitedWith(int code) const {
    return !timed_out && WIFEXITED(wait_status) && WEXITSTATUS(wait_status) == code;
  }
  std::string Describe() const {
    return (timed_out ? std::string("timed out") : DescribeWaitStatus(wait_status)) +
           "\n--- stdout ---\n" + out + "\n--- stderr ---\n" + err;
  }
};

// Runs argv to completion, killing it after `timeout`. Output is captured through files in
// `work_dir`.
inline ProcessResult RunProcess(const std::vector<std::string>& argv, const std::string& work_dir,
                                std::chrono::milliseconds timeout) {
  static int counter = 0;
  const std::string base = work_dir + "/run" + std::to_string(counter++);
  ProcessResult result;
  std::unique_ptr<ChildProcess> child = ChildProcess::Spawn(argv, base + ".out", base + ".err");
  if (child == nullptr) {
    result.timed_out = true;
    result.err = "fork failed";
    return result;
  }
  std::optional<int> status = child->WaitFor(timeout);
  if (!status) {
    result.timed_out = true;
    child->Signal(SIGKILL);
    (void)child->WaitFor(std::chrono::seconds(10));
  } else {
    result.wait_status = *status;
  }
  result.out = ReadWholeFile(base + ".out").value_or("");
  result.err = ReadWholeFile(base + ".err").value_or("");
  return result;
}

// GET http://HOST:PORT/path over HTTP/1.0 on an IPv4 literal address. Returns the whole
// response (status line, headers, body), or std::nullopt with *error set.
inline std::optional<std::string> HttpGet(const std::string& host_port, const std::string& path,
                                          std::chrono::seconds timeout, std::string* error) {
  const size_t colon = host_port.rfind(':');
  if (colon == std::string::npos) {
    *error = "no port in " + host_port;
    return std::nullopt;
  }
  const std::string host = host_port.substr(0, colon);
  const int port = std::atoi(host_port.c_str() + colon + 1);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  if (inet_pton(AF_INET, host.c_str(), &addr.sin_addr) != 1) {
    *error = "not an IPv4 address: " + host;
    return std::nullopt;
  }
  const int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) {
    *error = std::string("socket: ") + std::strerror(errno);
    return std::nullopt;
  }
  timeval tv{};
  tv.tv_sec = static_cast<time_t>(timeout.count());
  setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
  setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    *error = "connect " + host_port + ": " + std::strerror(errno);
    close(fd);
    return std::nullopt;
  }
  const std::string req = "GET " + path + " HTTP/1.0\r\nHost: " + host_port +
                          "\r\nConnection: close\r\nAccept: text/plain\r\n\r\n";
  size_t sent = 0;
  while (sent < req.size()) {
    const ssize_t n = send(fd, req.data() + sent, req.size() - sent, MSG_NOSIGNAL);
    if (n <= 0) {
      *error = std::string("send: ") + std::strerror(errno);
      close(fd);
      return std::nullopt;
    }
    sent += static_cast<size_t>(n);
  }
  std::string response;
  char buf[8192];
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    const ssize_t n = recv(fd, buf, sizeof(buf), 0);
    if (n == 0) break;
    if (n < 0) {
      if (errno == EINTR) continue;
      *error = std::string("recv: ") + std::strerror(errno);
      close(fd);
      return std::nullopt;
    }
    response.append(buf, static_cast<size_t>(n));
  }
  close(fd);
  return response;
}

}  // namespace vla::testing

#endif  // VLA_TESTS_E2E_PROCESS_UTIL_H_
