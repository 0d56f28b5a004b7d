#include "server/metrics.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <prometheus/text_serializer.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cstring>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "engine/openvla/reuse_plan.h"

namespace vla::server {
namespace {
using prometheus::BuildCounter;
using prometheus::BuildGauge;
using prometheus::BuildHistogram;
using prometheus::Histogram;

Histogram::BucketBoundaries DurationBuckets() {
  return {0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30};
}
}  // namespace

Metrics::Metrics() : registry_(std::make_shared<prometheus::Registry>()) {
  step_duration_ = &BuildHistogram()
                        .Name("vla_step_duration_seconds")
                        .Help("Server-side duration of a Step/Predict by stage")
                        .Register(*registry_);
  reuse_ratio_ = &BuildHistogram()
                      .Name("vla_reuse_ratio")
                      .Help("Fraction of the 256 visual tokens reused or dropped per step")
                      .Register(*registry_);
  decode_passes_ = &BuildHistogram()
                       .Name("vla_decode_passes")
                       .Help("Decode passes per step after the prefill (6 for greedy decoding)")
                       .Register(*registry_);
  draft_accepted_ = &BuildHistogram()
                        .Name("vla_draft_tokens_accepted")
                        .Help("Action tokens per step taken from accepted draft guesses")
                        .Register(*registry_);
  reused_total_ = &BuildCounter()
                       .Name("vla_tokens_reused_total")
                       .Help("Visual tokens whose K/V were reused or dropped")
                       .Register(*registry_);
  recomputed_total_ = &BuildCounter()
                           .Name("vla_tokens_recomputed_total")
                           .Help("Visual tokens computed in every layer")
                           .Register(*registry_);
  prefill_flops_total_ = &BuildCounter()
                              .Name("vla_prefill_flops_total")
                              .Help("LLM prefill FLOPs spent")
                              .Register(*registry_);
  prefill_flops_full_total_ = &BuildCounter()
                                   .Name("vla_prefill_flops_full_total")
                                   .Help(
                                       "LLM prefill FLOPs of recomputing the same steps in "
                                       "full (minus vla_prefill_flops_total: FLOPs saved)")
                                   .Register(*registry_);
  requests_total_ = &BuildCounter()
                         .Name("vla_requests_total")
                         .Help("Requests by method, status code and transport")
                         .Register(*registry_);
  sessions_total_ = &BuildCounter()
                         .Name("vla_sessions_total")
                         .Help("Session lifecycle events")
                         .Register(*registry_);
  sessions_active_ = &BuildGauge()
                          .Name("vla_sessions_active")
                          .Help("Live sessions")
                          .Register(*registry_)
                          .Add({});
  kv_bytes_ = &BuildGauge()
                   .Name("vla_kv_cache_bytes")
                   .Help("KV cache bytes in use and the budget")
                   .Register(*registry_);
  model_info_ = &BuildGauge()
                     .Name("vla_model_info")
                     .Help("The loaded model (value 1)")
                     .Register(*registry_);
  for (const char* stage : {"queue", "decode_image", "preprocess", "vision", "selection", "prefill",
                            "decode", "total"}) {
    step_duration_->Add({{"stage", stage}}, DurationBuckets());
  }
}

Metrics::~Metrics() {
  stop_ = true;
  if (http_thread_.joinable()) http_thread_.join();
  if (listen_fd_ >= 0) ::close(listen_fd_);
}

absl::Status Metrics::Serve(const std::string& listen) {
  const size_t colon = listen.rfind(':');
  int port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(listen.substr(colon + 1), &port) ||
      port < 0 || port > 65535) {
    return absl::InvalidArgumentError(absl::StrCat("metrics address \"", listen, "\" is not HOST:PORT"));
  }
  std::string host = listen.substr(0, colon);
  if (host.empty() || host == "localhost") host = "127.0.0.1";
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  if (host == "0.0.0.0") {
    addr.sin_addr.s_addr = htonl(INADDR_ANY);
  } else if (inet_pton(AF_INET, host.c_str(), &addr.sin_addr) != 1) {
    return absl::InvalidArgumentError(absl::StrCat("metrics host \"", host, "\" is not an IPv4 address"));
  }
  listen_fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  const int one = 1;
  setsockopt(listen_fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
  if (listen_fd_ < 0 || ::bind(listen_fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0 ||
      ::listen(listen_fd_, 16) != 0) {
    return absl::UnavailableError(absl::StrCat("metrics endpoint ", listen, ": ", strerror(errno)));
  }
  socklen_t len = sizeof(addr);
  getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&addr), &len);
  bound_ = absl::StrCat(host, ":", ntohs(addr.sin_port));
  http_thread_ = std::thread([this] { ServeLoop(); });
  return absl::OkStatus();
}

// One connection at a time: read the request head (bounded), answer GET /metrics with the text
// exposition format, anything else with 404, then close.
void Metrics::ServeLoop() {
  while (!stop_) {
    pollfd p{listen_fd_, POLLIN, 0};
    if (poll(&p, 1, 200) <= 0) continue;
    const int fd = ::accept4(listen_fd_, nullptr, nullptr, SOCK_CLOEXEC);
    if (fd < 0) continue;
    timeval tv{2, 0};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
    setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
    std::string req;
    char buf[4096];
    while (req.size() < 16384 && req.find("\r\n\r\n") == std::string::npos) {
      const ssize_t n = ::recv(fd, buf, sizeof(buf), 0);
      if (n <= 0) break;
      req.append(buf, static_cast<size_t>(n));
    }
    std::string status = "404 Not Found", body = "not found\n";
    if (req.rfind("GET /metrics", 0) == 0 &&
        (req.size() <= 12 || req[12] == ' ' || req[12] == '?')) {
      status = "200 OK";
      body = prometheus::TextSerializer().Serialize(registry_->Collect());
    }
    const std::string head = absl::StrCat("HTTP/1.0 ", status,
                                          "\r\nContent-Type: text/plain; version=0.0.4; charset=utf-8"
                                          "\r\nContent-Length: ", body.size(),
                                          "\r\nConnection: close\r\n\r\n");
    const std::string out = head + body;
    size_t sent = 0;
    while (sent < out.size()) {
      const ssize_t n = ::send(fd, out.data() + sent, out.size() - sent, MSG_NOSIGNAL);
      if (n <= 0) break;
      sent += static_cast<size_t>(n);
    }
    ::close(fd);
  }
}

void Metrics::ObserveStage(const std::string& stage, double seconds) {
  step_duration_->Add({{"stage", stage}}, DurationBuckets()).Observe(seconds);
}

void Metrics::ObserveStep(const std::string& policy, int reused, int recomputed,
                          double prefill_flops, double full_prefill_flops) {
  reuse_ratio_
      ->Add({{"policy", policy}},
            Histogram::BucketBoundaries{0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0})
      .Observe(reused / static_cast<double>(openvla::kNumVisualTokens));
  reused_total_->Add({{"policy", policy}}).Increment(reused);
  recomputed_total_->Add({{"policy", policy}}).Increment(recomputed);
  prefill_flops_total_->Add({{"policy", policy}}).Increment(prefill_flops);
  prefill_flops_full_total_->Add({{"policy", policy}}).Increment(full_prefill_flops);
}

void Metrics::ObserveDecode(const std::string& mode, int passes, int accepted) {
  const Histogram::BucketBoundaries counts{0, 1, 2, 3, 4, 5, 6};
  decode_passes_->Add({{"mode", mode}}, counts).Observe(passes);
  draft_accepted_->Add({{"mode", mode}}, counts).Observe(accepted);
}

void Metrics::CountRequest(const std::string& rpc, const std::string& code,
                           const std::string& transport) {
  requests_total_->Add({{"rpc", rpc}, {"code", code}, {"transport", transport}}).Increment();
}

void Metrics::SessionEvent(const std::string& event) {
  sessions_total_->Add({{"event", event}}).Increment();
}

void Metrics::SetSessionsActive(double n) { sessions_active_->Set(n); }

void Metrics::SetKvBytes(double used, double budget) {
  kv_bytes_->Add({{"state", "used"}}).Set(used);
  kv_bytes_->Add({{"state", "budget"}}).Set(budget);
}

void Metrics::SetModelInfo(const std::string& model, const std::string& device) {
  model_info_->Add({{"model", model}, {"device", device}}).Set(1);
}

}  // namespace vla::server
