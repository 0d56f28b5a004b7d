// The HTTP/WebSocket edge of vla-server: OpenVLA's REST /act (server/http/act_request.h),
// GET /healthz, and openpi's WebSocket protocol (server/http/openpi_protocol.h) on one
// Boost.Beast listener layer. Every listening port serves all three: a WebSocket upgrade
// request becomes an openpi connection, anything else is routed as REST. Requests go to the
// same EngineWorker as gRPC, so a WebSocket robot's steps batch with a gRPC robot's.
//
// The same limits and security as the gRPC port: the largest request body or WebSocket
// message (--max_receive_message_bytes), a cap on open connections, an idle timeout (the
// session TTL), TLS from the gRPC port's files, callers identified by Authenticator
// ("Authorization: Bearer TOKEN" or "Api-Key TOKEN"; the verified client certificate), their
// sessions bound to them. Requests are counted in vla_requests_total{transport="http" |
// "websocket"}: rpc "Act" (REST), "Connect" (a refused upgrade), "Infer" and "Reset" (frames).
#pragma once

#include <chrono>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "server/auth.h"
#include "server/engine_worker.h"
#include "server/image_decoder.h"
#include "server/metrics.h"

namespace vla::server::http {

struct TransportOptions {
  ImageLimits image_limits;
  // The observation keys that may hold the camera image, looked up in this order; empty:
  // kDefaultImageKeys (server/http/openpi_protocol.h).
  std::vector<std::string> image_keys;
  int64_t max_message_bytes = 8 << 20;     // a request body, a WebSocket message
  int max_connections = 256;               // open connections of every port together
  std::chrono::seconds idle_timeout{600};  // a connection with no request for this long closes
  int threads = 2;                         // I/O threads (parsing and image decoding run there)
  std::string model_name = "openvla";      // the metadata frame's "model"
  Authenticator authenticator;             // default: no token required
  TlsFiles tls;                            // empty: plaintext
};

class HttpServer {
 public:
  // Checks the options and loads the TLS files (INVALID_ARGUMENT naming what is wrong).
  static absl::StatusOr<std::unique_ptr<HttpServer>> Create(TransportOptions options,
                                                            EngineWorker* worker, Metrics* metrics);
  ~HttpServer();  // Stop()

  // Listens on "HOST:PORT" (port 0 picks one; HOST an IP address, "localhost" or empty for
  // 127.0.0.1); returns the bound "HOST:PORT". Before Start.
  absl::StatusOr<std::string> Listen(const std::string& address);
  void Start();
  // GET /healthz: 200 while serving (the default), 503 after SetServing(false).
  void SetServing(bool serving);
  // Closes the ports and every connection and joins the threads. Call after EngineWorker::Stop:
  // the worker's callbacks post to these threads.
  void Stop();

 private:
  struct Impl;
  explicit HttpServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace vla::server::http
