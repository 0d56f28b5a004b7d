#include "server/http/server.h"

#include <openssl/ssl.h>
#include <openssl/x509.h>

#include <atomic>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/ssl.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/ssl.hpp>
#include <boost/beast/websocket.hpp>
#include <boost/beast/websocket/ssl.hpp>
#include <cstdio>
#include <optional>
#include <thread>

#include "absl/strings/escaping.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "server/http/act_request.h"
#include "server/http/act_sessions.h"
#include "server/http/client_episode.h"
#include "server/http/openpi_protocol.h"
#include "vla/v1/request_parsing.h"

namespace vla::server::http {
namespace {

namespace beast = boost::beast;
namespace bhttp = boost::beast::http;
namespace websocket = boost::beast::websocket;
namespace net = boost::asio;
namespace ssl = boost::asio::ssl;
using tcp = boost::asio::ip::tcp;
using Clock = EngineWorker::Clock;
using PlainStream = beast::tcp_stream;
using TlsStream = beast::ssl_stream<beast::tcp_stream>;
using Request = bhttp::request<bhttp::string_body>;
using Response = bhttp::response<bhttp::string_body>;

constexpr auto kHandshakeTimeout = std::chrono::seconds(30);
constexpr uint32_t kMaxHeaderBytes = 16 << 10;
constexpr char kServerVersion[] = "0.1.0";  // as GetModelInfo's server_version

// State every connection shares; lives as long as the server.
struct Shared {
  TransportOptions options;
  ObservationOptions observation;
  EngineWorker* worker;
  Metrics* metrics;
  std::string metadata_frame;  // PackMetadata, sent on every WebSocket connect
  ActSessions act_sessions;
  std::atomic<int> open_connections{0};
  std::atomic<bool> serving{true};

  Shared(TransportOptions o, EngineWorker* w, Metrics* m)
      : options(std::move(o)),
        worker(w),
        metrics(m),
        act_sessions(w, options.idle_timeout, static_cast<size_t>(w->options().max_sessions)) {}

  // Counts the request and logs a failed one (one line, as the gRPC side does).
  void Record(const char* transport, const char* rpc, const absl::Status& s) const {
    if (metrics) metrics->CountRequest(rpc, absl::StatusCodeToString(s.code()), transport);
    if (!s.ok()) {
      std::fprintf(stderr, "transport=%s rpc=%s code=%s message=\"%s\"\n", transport, rpc,
                   absl::StatusCodeToString(s.code()).c_str(), std::string(s.message()).c_str());
    }
  }
};

// One open connection's share of the cap; moves from the HTTP to the WebSocket handler.
class ConnectionSlot {
 public:
  explicit ConnectionSlot(Shared* s) : shared_(s) {
    over_cap_ = shared_->open_connections.fetch_add(1) >= shared_->options.max_connections;
  }
  ConnectionSlot(ConnectionSlot&& o) noexcept
      : shared_(std::exchange(o.shared_, nullptr)), over_cap_(o.over_cap_) {}
  ConnectionSlot& operator=(ConnectionSlot&&) = delete;
  ~ConnectionSlot() {
    if (shared_) shared_->open_connections.fetch_sub(1);
  }
  bool over_cap() const { return over_cap_; }

 private:
  Shared* shared_;
  bool over_cap_ = false;
};

// The verified client certificate's common name (else its subject), "" when none: the
// x509 identity of server/auth.h.
std::string PeerCertificateName(PlainStream&) { return ""; }
std::string PeerCertificateName(TlsStream& stream) {
  SSL* ssl = stream.native_handle();
  X509* cert = SSL_get_peer_certificate(ssl);
  if (cert == nullptr) return "";
  std::string name;
  if (SSL_get_verify_result(ssl) == X509_V_OK) {
    X509_NAME* subject = X509_get_subject_name(cert);
    char buf[256];
    const int n = X509_NAME_get_text_by_NID(subject, NID_commonName, buf, sizeof(buf));
    if (n > 0) {
      name.assign(buf, static_cast<size_t>(n));
    } else if (char* line = X509_NAME_oneline(subject, nullptr, 0)) {
      name = line;
      OPENSSL_free(line);
    }
  }
  X509_free(cert);
  return name;
}

template <class Stream>
absl::StatusOr<std::string> Identify(const Shared& shared, const Request& req, Stream& stream) {
  std::vector<std::string> authorization;
  for (auto [it, end] = req.equal_range(bhttp::field::authorization); it != end; ++it) {
    authorization.emplace_back(it->value());
  }
  return shared.options.authenticator.IdentifyFrom(authorization, PeerCertificateName(stream));
}

Response JsonResponse(unsigned status, std::string body, const Request& req) {
  Response res{static_cast<bhttp::status>(status), req.version()};
  res.set(bhttp::field::server, "vla-server");
  res.set(bhttp::field::content_type, "application/json");
  res.keep_alive(req.keep_alive());
  res.body() = std::move(body);
  res.prepare_payload();
  return res;
}

Response ErrorResponse(const absl::Status& s, const Request& req, unsigned status = 0) {
  Response res = JsonResponse(status ? status : HttpStatusOf(s.code()), ErrorBody(s), req);
  if (s.code() == absl::StatusCode::kUnauthenticated) {
    res.set(bhttp::field::www_authenticate, "Bearer, Api-Key");
  }
  return res;
}

// Post-handshake: one openpi WebSocket connection, one episode (ClientEpisode). Frames are
// handled one at a time: the next is read once the reply to the last is written.
template <class Stream>
class WsConnection : public std::enable_shared_from_this<WsConnection<Stream>> {
 public:
  WsConnection(Stream stream, Shared* shared, std::string identity, ConnectionSlot slot)
      : ws_(std::move(stream)),
        shared_(shared),
        slot_(std::move(slot)),
        episode_(shared->worker, std::move(identity)) {}

  void Accept(Request req) {
    beast::get_lowest_layer(ws_).expires_never();  // the websocket timeouts take over
    websocket::stream_base::timeout timeout{kHandshakeTimeout, shared_->options.idle_timeout,
                                            /*keep_alive_pings=*/false};
    ws_.set_option(timeout);
    ws_.set_option(websocket::stream_base::decorator(
        [](websocket::response_type& res) { res.set(bhttp::field::server, "vla-server"); }));
    ws_.read_message_max(static_cast<size_t>(shared_->options.max_message_bytes));
    ws_.async_accept(req, [self = this->shared_from_this()](beast::error_code ec) {
      if (ec) return;
      self->ws_.binary(true);
      self->Send(self->shared_->metadata_frame);
    });
  }

 private:
  void Send(std::string frame) {
    out_ = std::move(frame);
    ws_.async_write(net::buffer(out_),
                    [self = this->shared_from_this()](beast::error_code ec, size_t) {
                      if (!ec) self->Read();
                    });
  }

  void Read() {
    in_.clear();
    ws_.async_read(in_, [self = this->shared_from_this()](beast::error_code ec, size_t) {
      self->OnFrame(ec);
    });
  }

  void OnFrame(beast::error_code ec) {
    if (ec) {  // closed, reset, idle, or a protocol error Beast answered with its close code
      if (ec == websocket::error::message_too_big) {
        shared_->Record("websocket", "Infer",
                        absl::InvalidArgumentError(absl::StrCat(
                            "frame: larger than the server's limit of ",
                            shared_->options.max_message_bytes, " bytes (closed with 1009)")));
      }
      episode_.End();
      return;
    }
    const auto received = Clock::now();
    if (!ws_.got_binary()) {
      return Fail("Infer", absl::InvalidArgumentError(
                               "frame: a text frame; send the observation as a binary msgpack "
                               "frame"));
    }
    const absl::string_view bytes(static_cast<const char*>(in_.cdata().data()), in_.size());
    absl::StatusOr<Observation> obs = ParseObservation(bytes, shared_->observation);
    if (!obs.ok()) return Fail("Infer", obs.status());
    std::string ended;
    if (!obs->session_id.empty() && obs->session_id != client_session_id_) {
      ended = episode_.End();  // RoboArena: a new session_id is a new episode
      client_session_id_ = obs->session_id;
    }
    if (obs->endpoint == Endpoint::kReset) {
      shared_->Record("websocket", "Reset", absl::OkStatus());
      if (std::string running = episode_.End(); !running.empty()) ended = running;
      return Send(PackResetReply(ended));
    }
    absl::StatusOr<EngineFrame> frame = ToEngineFrame(obs->image, received);
    if (!frame.ok()) return Fail("Infer", frame.status());
    episode_.Step(obs->prompt, obs->unnorm_key, *std::move(frame),
                  [self = this->shared_from_this()](absl::StatusOr<StepReply> r) {
                    net::post(self->ws_.get_executor(),
                              [self, r = std::move(r)]() { self->OnStep(r); });
                  });
  }

  void OnStep(const absl::StatusOr<StepReply>& r) {
    if (!r.ok()) return Fail("Infer", r.status());
    shared_->Record("websocket", "Infer", absl::OkStatus());
    Send(PackStepReply(*r));
  }

  // openpi's error path: the message as a text frame, then close code 1011. The episode ends.
  void Fail(const char* rpc, const absl::Status& s) {
    shared_->Record("websocket", rpc, s);
    episode_.End();
    out_ = s.ToString();
    if (!vla::v1::IsValidUtf8(out_)) out_ = absl::CHexEscape(out_);  // a text frame is UTF-8
    ws_.text(true);
    ws_.async_write(net::buffer(out_), [self = this->shared_from_this()](beast::error_code ec,
                                                                         size_t) {
      if (ec) return;
      self->ws_.async_close(websocket::close_reason(websocket::close_code::internal_error,
                                                    "error; the message is in the previous frame"),
                            [self](beast::error_code) {});
    });
  }

  websocket::stream<Stream> ws_;
  Shared* shared_;
  ConnectionSlot slot_;
  ClientEpisode episode_;
  std::string client_session_id_;  // the observation's "session_id" (RoboArena), if any
  beast::flat_buffer in_;
  std::string out_;
};

// An accepted connection until it upgrades to a WebSocket or closes: REST requests one at a
// time (keep-alive; the next request is read once the reply to the last is written).
template <class Stream>
class HttpConnection : public std::enable_shared_from_this<HttpConnection<Stream>> {
 public:
  template <class... Args>
  HttpConnection(Shared* shared, Args&&... stream_args)
      : stream_(std::forward<Args>(stream_args)...), shared_(shared), slot_(shared) {}

  void Run() {
    if constexpr (std::is_same_v<Stream, TlsStream>) {
      beast::get_lowest_layer(stream_).expires_after(kHandshakeTimeout);
      stream_.async_handshake(ssl::stream_base::server,
                              [self = this->shared_from_this()](beast::error_code ec) {
                                if (!ec) self->Read();
                              });
    } else {
      Read();
    }
  }

 private:
  void Read() {
    parser_.emplace();
    parser_->body_limit(static_cast<uint64_t>(shared_->options.max_message_bytes));
    parser_->header_limit(kMaxHeaderBytes);
    beast::get_lowest_layer(stream_).expires_after(shared_->options.idle_timeout);
    bhttp::async_read(
        stream_, buffer_, *parser_,
        [self = this->shared_from_this()](beast::error_code ec, size_t) { self->OnRequest(ec); });
  }

  void OnRequest(beast::error_code ec) {
    if (ec == bhttp::error::end_of_stream || ec == bhttp::error::partial_message) return Close();
    if (ec == bhttp::error::body_limit) {
      const absl::Status s =
          absl::InvalidArgumentError(absl::StrCat("body: larger than the server's limit of ",
                                                  shared_->options.max_message_bytes, " bytes"));
      shared_->Record("http", "Act", s);
      Request head = parser_->release();
      head.keep_alive(false);  // the rest of the body is not read
      return Respond(ErrorResponse(s, head, 413));
    }
    if (ec && ec.category() == bhttp::make_error_code(bhttp::error::bad_target).category()) {
      Request head;
      head.keep_alive(false);
      return Respond(ErrorResponse(absl::InvalidArgumentError(absl::StrCat(
                                       "request: not valid HTTP/1.1 (", ec.message(), ")")),
                                   head));
    }
    if (ec) return Close();  // reset, or idle past the timeout
    Request req = parser_->release();
    if (slot_.over_cap()) {
      req.keep_alive(false);
      return Respond(ErrorResponse(absl::UnavailableError(absl::StrCat(
                                       "server: its limit of ", shared_->options.max_connections,
                                       " open connections is reached; retry later")),
                                   req));
    }
    if (websocket::is_upgrade(req)) return Upgrade(std::move(req));
    Route(std::move(req));
  }

  void Route(Request req) {
    const absl::string_view target(req.target().data(), req.target().size());
    const absl::string_view path = target.substr(0, target.find('?'));
    const bool get = req.method() == bhttp::verb::get;
    if (path == "/healthz" && get) {
      const bool serving = shared_->serving.load();
      return Respond(
          JsonResponse(serving ? 200 : 503,
                       serving ? R"({"status":"SERVING"})" : R"({"status":"NOT_SERVING"})", req));
    }
    if (path == "/act" && req.method() == bhttp::verb::post) return Act(std::move(req));
    if (path == "/act" || path == "/healthz") {
      Response res = ErrorResponse(absl::InvalidArgumentError(absl::StrCat(
                                       "method: ", std::string(req.method_string()), " ", path,
                                       " is not served (", path == "/act" ? "POST" : "GET", ")")),
                                   req, 405);
      res.set(bhttp::field::allow, path == "/act" ? "POST" : "GET");
      return Respond(std::move(res));
    }
    Respond(ErrorResponse(
        absl::NotFoundError(absl::StrCat("path: ", path,
                                         " is not served (POST /act, GET /healthz, or a "
                                         "WebSocket upgrade)")),
        req));
  }

  void Act(Request req) {
    absl::StatusOr<std::string> identity = Identify(*shared_, req, stream_);
    if (!identity.ok()) return FinishAct(identity.status(), req, false);
    const auto received = Clock::now();
    absl::StatusOr<ActRequest> act = ParseActRequest(req.body(), shared_->options.image_limits);
    if (!act.ok()) return FinishAct(act.status(), req, false);
    absl::StatusOr<EngineFrame> frame = ToEngineFrame(act->image, received);
    if (!frame.ok()) return FinishAct(frame.status(), req, false);
    auto head = std::make_shared<Request>(req.base());  // the reply needs version, keep-alive
    EngineWorker::Callback<StepReply> done =
        [self = this->shared_from_this(), head,
         dbl = act->double_encoded](absl::StatusOr<StepReply> r) {
          net::post(self->stream_.get_executor(),
                    [self, head, dbl, r = std::move(r)]() { self->FinishAct(r, *head, dbl); });
        };
    if (act->session_id.empty()) {
      shared_->worker->SubmitPredict(act->instruction, act->unnorm_key, std::move(frame->rgb224),
                                     frame->decode_ms, frame->received, std::move(done));
    } else {
      shared_->act_sessions.Step(*identity, act->session_id, act->instruction, act->unnorm_key,
                                 *std::move(frame), std::move(done));
    }
  }

  void FinishAct(const absl::StatusOr<StepReply>& r, const Request& req, bool double_encoded) {
    shared_->Record("http", "Act", r.status());
    if (!r.ok()) return Respond(ErrorResponse(r.status(), req));
    Response res = JsonResponse(200, ActResponseBody(r->action, double_encoded), req);
    for (const auto& [name, value] : ActResponseHeaders(*r)) res.set(name, value);
    Respond(std::move(res));
  }

  void Upgrade(Request req) {
    absl::StatusOr<std::string> identity = Identify(*shared_, req, stream_);
    if (!identity.ok()) {
      shared_->Record("websocket", "Connect", identity.status());
      return Respond(ErrorResponse(identity.status(), req));
    }
    std::make_shared<WsConnection<Stream>>(std::move(stream_), shared_, *std::move(identity),
                                           std::move(slot_))
        ->Accept(std::move(req));
  }

  void Respond(Response res) {
    response_ = std::move(res);
    beast::get_lowest_layer(stream_).expires_after(shared_->options.idle_timeout);
    bhttp::async_write(stream_, *response_,
                       [self = this->shared_from_this()](beast::error_code ec, size_t) {
                         if (ec) return;
                         if (self->response_->need_eof()) return self->Close();
                         self->Read();
                       });
  }

  void Close() {
    if constexpr (std::is_same_v<Stream, TlsStream>) {
      beast::get_lowest_layer(stream_).expires_after(std::chrono::seconds(5));
      stream_.async_shutdown([self = this->shared_from_this()](beast::error_code) {});
    } else {
      beast::error_code ec;
      stream_.socket().shutdown(tcp::socket::shutdown_send, ec);
    }
  }

  Stream stream_;
  Shared* shared_;
  ConnectionSlot slot_;
  beast::flat_buffer buffer_;
  std::optional<bhttp::request_parser<bhttp::string_body>> parser_;
  std::optional<Response> response_;
};

absl::StatusOr<std::unique_ptr<ssl::context>> MakeTlsContext(const TlsFiles& tls) {
  auto ctx = std::make_unique<ssl::context>(ssl::context::tls_server);
  ctx->set_options(ssl::context::default_workarounds | ssl::context::no_sslv2 |
                   ssl::context::no_sslv3 | ssl::context::no_tlsv1 | ssl::context::no_tlsv1_1);
  beast::error_code ec;
  ctx->use_certificate_chain_file(tls.cert_file, ec);
  if (ec)
    return absl::InvalidArgumentError(
        absl::StrCat("--tls_cert ", tls.cert_file, ": ", ec.message()));
  ctx->use_private_key_file(tls.key_file, ssl::context::pem, ec);
  if (ec)
    return absl::InvalidArgumentError(absl::StrCat("--tls_key ", tls.key_file, ": ", ec.message()));
  if (!tls.client_ca_file.empty()) {
    ctx->load_verify_file(tls.client_ca_file, ec);
    if (ec) {
      return absl::InvalidArgumentError(
          absl::StrCat("--tls_client_ca ", tls.client_ca_file, ": ", ec.message()));
    }
    ctx->set_verify_mode(ssl::verify_peer | ssl::verify_fail_if_no_peer_cert);
  }
  return ctx;
}

ServerMetadata MakeMetadata(const Shared& s) {
  const openvla::ModelInfo& m = s.worker->model_info();
  ServerMetadata md;
  md.model = s.options.model_name;
  md.server_version = kServerVersion;
  md.action_dim = m.action_dim;
  md.image_size = openvla::kImageSize;
  md.unnorm_keys = m.unnorm_keys;
  md.default_policy = std::string(selection::PolicyName(s.worker->options().default_policy));
  md.image_keys = s.observation.image_keys;
  md.session_ttl_seconds = s.options.idle_timeout.count();
  return md;
}

}  // namespace

struct HttpServer::Impl {
  Impl(TransportOptions options, EngineWorker* worker, Metrics* metrics)
      : shared(std::move(options), worker, metrics), ioc(std::max(1, shared.options.threads)) {}

  void Accept(tcp::acceptor& acceptor) {
    acceptor.async_accept(
        net::make_strand(ioc), [this, &acceptor](beast::error_code ec, tcp::socket socket) {
          if (ec == net::error::operation_aborted) return;  // closed by Stop
          if (!ec) {
            // Far past the cap, a connection is closed at once; up to twice the cap it is told why.
            if (shared.open_connections.load() >= 2 * shared.options.max_connections) {
              socket.close(ec);
            } else if (tls) {
              std::make_shared<HttpConnection<TlsStream>>(&shared, std::move(socket), *tls)->Run();
            } else {
              std::make_shared<HttpConnection<PlainStream>>(&shared, std::move(socket))->Run();
            }
          }
          Accept(acceptor);
        });
  }

  // Destroyed in reverse: the io_context (with any handler still queued) before the TLS context
  // its streams use and the Shared state its connections point to.
  Shared shared;
  std::unique_ptr<ssl::context> tls;
  net::io_context ioc;
  std::vector<std::unique_ptr<tcp::acceptor>> acceptors;
  std::vector<std::thread> threads;
};

absl::StatusOr<std::unique_ptr<HttpServer>> HttpServer::Create(TransportOptions options,
                                                               EngineWorker* worker,
                                                               Metrics* metrics) {
  if (options.max_connections < 1) {
    return absl::InvalidArgumentError("the connection limit must be at least 1");
  }
  if (options.max_message_bytes < 1) {
    return absl::InvalidArgumentError("the message size limit must be at least 1 byte");
  }
  auto impl = std::make_unique<Impl>(std::move(options), worker, metrics);
  Shared& s = impl->shared;
  s.observation.image_keys =
      s.options.image_keys.empty() ? kDefaultImageKeys : s.options.image_keys;
  s.observation.image_limits = s.options.image_limits;
  s.metadata_frame = PackMetadata(MakeMetadata(s));
  const TlsFiles& tls = s.options.tls;
  if (!tls.cert_file.empty() || !tls.key_file.empty()) {
    absl::StatusOr<std::unique_ptr<ssl::context>> ctx = MakeTlsContext(tls);
    if (!ctx.ok()) return ctx.status();
    impl->tls = *std::move(ctx);
  }
  return std::unique_ptr<HttpServer>(new HttpServer(std::move(impl)));
}

HttpServer::HttpServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

HttpServer::~HttpServer() { Stop(); }

absl::StatusOr<std::string> HttpServer::Listen(const std::string& address) {
  const size_t colon = address.rfind(':');
  unsigned port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(address.substr(colon + 1), &port) ||
      port > 65535) {
    return absl::InvalidArgumentError(absl::StrCat("address \"", address, "\" is not HOST:PORT"));
  }
  std::string host = address.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') {
    host = host.substr(1, host.size() - 2);
  }
  if (host.empty() || host == "localhost") host = "127.0.0.1";
  beast::error_code ec;
  const net::ip::address ip = net::ip::make_address(host, ec);
  if (ec)
    return absl::InvalidArgumentError(absl::StrCat("host \"", host, "\" is not an IP address"));
  auto acceptor = std::make_unique<tcp::acceptor>(impl_->ioc);
  const tcp::endpoint endpoint(ip, static_cast<uint16_t>(port));
  acceptor->open(endpoint.protocol(), ec);
  if (!ec) acceptor->set_option(net::socket_base::reuse_address(true), ec);
  if (!ec) acceptor->bind(endpoint, ec);
  if (!ec) acceptor->listen(net::socket_base::max_listen_connections, ec);
  if (ec)
    return absl::UnavailableError(absl::StrCat("cannot listen on ", address, ": ", ec.message()));
  const std::string bound =
      absl::StrCat(address.substr(0, colon), ":", acceptor->local_endpoint().port());
  impl_->acceptors.push_back(std::move(acceptor));
  return bound;
}

void HttpServer::Start() {
  for (auto& acceptor : impl_->acceptors) impl_->Accept(*acceptor);
  for (int i = 0; i < std::max(1, impl_->shared.options.threads); ++i) {
    impl_->threads.emplace_back([this] { impl_->ioc.run(); });
  }
}

void HttpServer::SetServing(bool serving) { impl_->shared.serving = serving; }

void HttpServer::Stop() {
  if (!impl_) return;
  impl_->shared.serving = false;
  for (auto& acceptor : impl_->acceptors) {
    net::post(impl_->ioc, [a = acceptor.get()] {
      beast::error_code ec;
      a->close(ec);
    });
  }
  impl_->ioc.stop();
  for (std::thread& t : impl_->threads) t.join();
  impl_->threads.clear();
}

}  // namespace vla::server::http
