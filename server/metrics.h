// Prometheus metrics of the server (design.md §5). Base units, `vla_` prefix, bounded labels
// (policy, stage, rpc, code, transport, event, state) — never a session id. Thread-safe.
#pragma once

#include <prometheus/counter.h>
#include <prometheus/gauge.h>
#include <prometheus/histogram.h>
#include <prometheus/registry.h>

#include <atomic>
#include <memory>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace vla::server {

// The /metrics endpoint is a small HTTP/1.0 responder of our own over prometheus-cpp's text
// serializer, not prometheus-cpp's civetweb Exposer: in this process libquadmath (pulled in by
// OpenCV's and OpenBLAS' LAPACK → libgfortran) registers a printf modifier, which sends glibc's
// printf through printf_positional, and civetweb's mg_printf("Content-Length: %lu") then crashes
// its worker thread (seen with gdb; the scrape got headers and no body).
class Metrics {
 public:
  Metrics();
  ~Metrics();
  // Starts the HTTP endpoint serving /metrics on `listen` ("host:port"; port 0 picks one).
  absl::Status Serve(const std::string& listen);
  // The bound "host:port" once serving.
  std::string bound_address() const { return bound_; }

  void ObserveStage(const std::string& stage, double seconds);
  // One step's reuse: tokens reused/recomputed, the LLM prefill FLOPs spent and those a full
  // recompute of the step would have spent (their difference is the FLOPs saved).
  void ObserveStep(const std::string& policy, int reused, int recomputed, double prefill_flops,
                   double full_prefill_flops);
  // One step's action decoding: decode passes run and draft tokens accepted, by decode mode.
  void ObserveDecode(const std::string& mode, int passes, int accepted);
  // `transport`: grpc | http (REST /act) | websocket (openpi); server/http/server.h names the
  // rpc values of the last two.
  void CountRequest(const std::string& rpc, const std::string& code,
                    const std::string& transport = "grpc");
  void SessionEvent(const std::string& event);  // started|ended|expired (no session is evicted)
  void SetSessionsActive(double n);
  void SetKvBytes(double used, double budget);
  void SetModelInfo(const std::string& model, const std::string& device);

  prometheus::Registry& registry() { return *registry_; }

 private:
  std::shared_ptr<prometheus::Registry> registry_;
  void ServeLoop();
  int listen_fd_ = -1;
  std::atomic<bool> stop_{false};
  std::thread http_thread_;
  std::string bound_;
  prometheus::Family<prometheus::Histogram>* step_duration_;
  prometheus::Family<prometheus::Histogram>* reuse_ratio_;
  prometheus::Family<prometheus::Histogram>* decode_passes_;
  prometheus::Family<prometheus::Histogram>* draft_accepted_;
  prometheus::Family<prometheus::Counter>* reused_total_;
  prometheus::Family<prometheus::Counter>* recomputed_total_;
  prometheus::Family<prometheus::Counter>* prefill_flops_total_;
  prometheus::Family<prometheus::Counter>* prefill_flops_full_total_;
  prometheus::Family<prometheus::Counter>* requests_total_;
  prometheus::Family<prometheus::Counter>* sessions_total_;
  prometheus::Gauge* sessions_active_;
  prometheus::Family<prometheus::Gauge>* kv_bytes_;
  prometheus::Family<prometheus::Gauge>* model_info_;
};

}  // namespace vla::server
