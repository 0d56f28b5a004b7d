// vla-server: the OpenVLA policy server. Parses flags into config structs (no library reads a
// flag), loads the model, serves gRPC + health + reflection, and Prometheus metrics.
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>

#include <csignal>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <optional>
#include <thread>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "engine/backend.h"
#include "engine/core/program_usage.h"
#include "engine/openvla/pipeline.h"
#include "server/auth.h"
#include "server/engine_worker.h"
#include "server/http/server.h"
#include "server/metrics.h"
#include "server/policy_service.h"

#ifndef VLA_DEFAULT_MODEL_DIR
#define VLA_DEFAULT_MODEL_DIR "models/openvla-tiny"
#endif

ABSL_FLAG(std::string, model, VLA_DEFAULT_MODEL_DIR,
          "checkpoint directory (HF OpenVLA format); default: the embedded tiny model");
ABSL_FLAG(std::string, random_weights_seed, "",
          "empty: load the checkpoint of --model. A number N: generate random weights from seed N "
          "on the device instead, at the shapes of --model's config.json (--model then needs "
          "only config.json and tokenizer.model, e.g. vla-make-tiny-model --config_only "
          "--shapes=openvla-7b); for benchmarks where the checkpoint cannot go: the actions are "
          "meaningless");
ABSL_FLAG(std::string, listen, "127.0.0.1:50051", "gRPC address HOST:PORT (port 0 picks one)");
ABSL_FLAG(std::string, metrics_listen, "127.0.0.1:9464",
          "Prometheus /metrics address HOST:PORT (port 0 picks one; empty disables)");
ABSL_FLAG(std::string, device, "auto",
          "auto (CUDA device 0 if usable, else cpu) | cpu | cuda | cuda:N");
ABSL_FLAG(int64_t, max_receive_message_bytes, 8 << 20, "largest accepted request message");
ABSL_FLAG(int, max_image_side, 4096, "largest accepted image width or height, in pixels");
ABSL_FLAG(int64_t, max_image_pixels, 4096LL * 4096, "largest accepted image width*height");
ABSL_FLAG(int64_t, kv_cache_budget_bytes, 0,
          "byte budget of all sessions' KV caches; 0 = auto: the device's free memory after the "
          "weights (the host's MemAvailable on the CPU) less max(4 GiB, a tenth of it)");
ABSL_FLAG(int, max_sessions, 1024, "largest number of live sessions");
ABSL_FLAG(int, session_ttl_seconds, 600, "idle time after which a session expires");
ABSL_FLAG(int, max_batch, 8, "most Steps of distinct sessions run as one batch");
ABSL_FLAG(bool, reply_thread, true,
          "send replies from a thread of their own, so the engine never waits on a send (false: "
          "from the engine thread; for comparison)");
ABSL_FLAG(std::string, default_policy, "infoentropy", "policy when a request leaves it unset");
ABSL_FLAG(std::string, ready_file, "",
          "when serving, write {\"grpc\": HOST:PORT, \"metrics\": HOST:PORT} to this file");
ABSL_FLAG(std::string, tls_cert, "",
          "PEM certificate chain of the gRPC port (with --tls_key: TLS; the metrics port stays "
          "plain HTTP)");
ABSL_FLAG(std::string, tls_key, "", "PEM private key (unencrypted) of --tls_cert");
ABSL_FLAG(std::string, tls_client_ca, "",
          "PEM CA certificate(s): mutual TLS, every client must present a certificate it signed");
ABSL_FLAG(std::string, auth_tokens_file, "",
          "bearer tokens, one \"IDENTITY TOKEN\" per line ('#' comments); every RPC must then "
          "send \"authorization: Bearer TOKEN\"");

// REST /act + /healthz and openpi's WebSocket protocol (server/http/server.h), on the engine
// worker of the gRPC port, with its limits, TLS files and tokens.
ABSL_FLAG(std::string, http_listen, "",
          "REST address HOST:PORT (OpenVLA deploy.py's POST /act, GET /healthz; e.g. "
          "0.0.0.0:8000); empty: off. Either of --http_listen and --ws_listen serves both "
          "protocols");
ABSL_FLAG(std::string, ws_listen, "",
          "openpi WebSocket address HOST:PORT (openpi-client's WebsocketClientPolicy; e.g. "
          "0.0.0.0:8001); empty: off");
ABSL_FLAG(std::string, ws_image_keys, "observation/image,image,observation/exterior_image_1_left",
          "observation keys that may hold the camera image, looked up in this order");
ABSL_FLAG(int, http_max_connections, 256,
          "most open REST + WebSocket connections (past it: 503); idle ones close after "
          "--session_ttl_seconds; bodies and messages are capped at --max_receive_message_bytes");
ABSL_FLAG(int, http_threads, 2, "I/O threads of the REST + WebSocket ports");
ABSL_FLAG(std::string, debug_inject_fault, "",
          "testing only: KIND[@STEPS] makes the backend have the fault device_lost (as a sticky "
          "CUDA error; on CUDA a real one) or out_of_memory (the next allocation fails) after "
          "STEPS (default 0) Step batches; a lost device makes the server exit with status 3");

namespace {

// The REST/WebSocket server of --http_listen / --ws_listen (null when both are empty);
// `addresses` gets "http" and "ws" -> bound address.
absl::StatusOr<std::unique_ptr<vla::server::http::HttpServer>> StartHttpServer(
    vla::server::EngineWorker* worker, vla::server::Metrics* metrics,
    const vla::server::ServiceOptions& service, const vla::server::TlsFiles& tls,
    std::map<std::string, std::string>* addresses) {
  const std::map<std::string, std::string> listen = {{"http", absl::GetFlag(FLAGS_http_listen)},
                                                     {"ws", absl::GetFlag(FLAGS_ws_listen)}};
  if (listen.at("http").empty() && listen.at("ws").empty()) return nullptr;
  vla::server::http::TransportOptions o;
  o.image_limits = service.image_limits;
  o.image_keys = absl::StrSplit(absl::GetFlag(FLAGS_ws_image_keys), ',', absl::SkipEmpty());
  o.max_message_bytes = absl::GetFlag(FLAGS_max_receive_message_bytes);
  o.max_connections = absl::GetFlag(FLAGS_http_max_connections);
  o.idle_timeout = worker->options().session_ttl;
  o.threads = absl::GetFlag(FLAGS_http_threads);
  o.model_name = service.model_name;
  o.authenticator = service.authenticator;
  o.tls = tls;
  auto server = vla::server::http::HttpServer::Create(std::move(o), worker, metrics);
  if (!server.ok()) return server.status();
  for (const auto& [name, address] : listen) {
    if (address.empty()) continue;
    absl::StatusOr<std::string> bound = (*server)->Listen(address);
    if (!bound.ok()) return bound.status();
    (*addresses)[name] = *bound;
  }
  (*server)->Start();
  return server;
}

std::atomic<bool> g_stop{false};
constexpr int kExitDeviceLost = 3;  // the exit status after a lost device (--help says so)
void OnSignal(int) { g_stop = true; }

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "vla-server: %s\n", std::string(s.ToString()).c_str());
  return 1;
}

// The authenticator --auth_tokens_file asks for (no file: no token required); *num_tokens is
// how many tokens it holds.
absl::StatusOr<vla::server::Authenticator> LoadAuthenticator(size_t* num_tokens) {
  *num_tokens = 0;
  const std::string path = absl::GetFlag(FLAGS_auth_tokens_file);
  if (path.empty()) return vla::server::Authenticator();
  absl::StatusOr<std::vector<vla::server::AuthToken>> tokens =
      vla::server::LoadAuthTokensFile(path);
  if (!tokens.ok()) return tokens.status();
  *num_tokens = tokens->size();
  return vla::server::Authenticator(*tokens);
}

// --random_weights_seed: unset when empty, else the seed (InvalidArgument unless a uint64).
absl::StatusOr<std::optional<uint64_t>> RandomWeightsSeedFromFlag() {
  const std::string text = absl::GetFlag(FLAGS_random_weights_seed);
  if (text.empty()) return std::nullopt;
  uint64_t seed = 0;
  if (!absl::SimpleAtoi(text, &seed)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--random_weights_seed=", text, ": expected an unsigned 64-bit integer (or empty)"));
  }
  return seed;
}

absl::StatusOr<std::unique_ptr<vla::openvla::Pipeline>> LoadPipeline(
    vla::openvla::PipelineOptions* options) {
  absl::StatusOr<std::optional<uint64_t>> seed = RandomWeightsSeedFromFlag();
  if (!seed.ok()) return seed.status();
  absl::StatusOr<std::unique_ptr<vla::Backend>> backend =
      vla::MakeBackendFromSpec(absl::GetFlag(FLAGS_device));
  if (!backend.ok()) return backend.status();
  options->model_dir = absl::GetFlag(FLAGS_model);
  options->random_weights_seed = *seed;
  options->kv_budget_bytes = absl::GetFlag(FLAGS_kv_cache_budget_bytes);
  return vla::openvla::Pipeline::Create(*options, std::move(*backend));
}

absl::StatusOr<vla::server::WorkerOptions> WorkerOptionsFromFlags(
    vla::selection::PolicyKind default_policy) {
  vla::server::WorkerOptions options;
  if (const std::string fault = absl::GetFlag(FLAGS_debug_inject_fault); !fault.empty()) {
    absl::StatusOr<vla::server::FaultInjection> injection = vla::server::ParseFaultInjection(fault);
    if (!injection.ok()) return injection.status();
    options.inject_fault = *injection;
  }
  options.max_batch = std::max(1, absl::GetFlag(FLAGS_max_batch));
  options.session_ttl = std::chrono::seconds(absl::GetFlag(FLAGS_session_ttl_seconds));
  options.max_sessions = absl::GetFlag(FLAGS_max_sessions);
  options.default_policy = default_policy;
  options.reply_thread = absl::GetFlag(FLAGS_reply_thread);
  return options;
}

vla::server::ServiceOptions ServiceOptionsFromFlags(const std::string& model_dir,
                                                    vla::server::Authenticator authenticator) {
  vla::server::ServiceOptions options;
  options.image_limits.max_side = absl::GetFlag(FLAGS_max_image_side);
  options.image_limits.max_pixels = absl::GetFlag(FLAGS_max_image_pixels);
  options.model_name = std::filesystem::path(model_dir).filename().string();
  options.authenticator = std::move(authenticator);
  return options;
}

// The gRPC server on --listen with the service, health and reflection; the bound "host:port".
absl::StatusOr<std::unique_ptr<grpc::Server>> StartGrpc(
    vla::server::PolicyServiceImpl* service,
    const std::shared_ptr<grpc::ServerCredentials>& credentials, std::string* address) {
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int bound_port = 0;
  const std::string listen = absl::GetFlag(FLAGS_listen);
  builder.AddListeningPort(listen, credentials, &bound_port);
  builder.SetMaxReceiveMessageSize(
      static_cast<int>(absl::GetFlag(FLAGS_max_receive_message_bytes)));
  // Request decompression is off: a compressed request could expand past the size limit.
  builder.AddChannelArgument(GRPC_ARG_ENABLE_PER_MESSAGE_DECOMPRESSION, 0);
  builder.RegisterService(service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (server == nullptr || bound_port == 0) {
    return absl::UnavailableError(absl::StrCat("cannot listen on ", listen));
  }
  *address = absl::StrCat(listen.substr(0, listen.rfind(':')), ":", bound_port);
  return server;
}

void PrintBanner(const std::string& grpc_addr, const vla::openvla::PipelineOptions& popts,
                 const vla::server::EngineWorker& worker, const vla::server::Metrics& metrics,
                 int64_t kv_budget, size_t num_tokens) {
  std::fprintf(stderr,
               "vla-server: serving %s on %s (model %s, weights %s, device %s), metrics on %s\n",
               "vla.v1.PolicyService", grpc_addr.c_str(), popts.model_dir.c_str(),
               worker.model_info().weights.c_str(), worker.model_info().device.c_str(),
               metrics.bound_address().c_str());
  if (popts.random_weights_seed.has_value()) {
    std::fprintf(stderr, "vla-server: random weights: the actions are meaningless\n");
  }
  std::fprintf(stderr, "vla-server: KV cache budget %.2f GiB%s\n",
               static_cast<double>(kv_budget) / (1LL << 30),
               popts.kv_budget_bytes == 0 ? " (auto)" : "");
  const bool tls = !absl::GetFlag(FLAGS_tls_cert).empty();
  std::fprintf(stderr, "vla-server: gRPC port: %s%s, %s\n", tls ? "TLS" : "plaintext",
               absl::GetFlag(FLAGS_tls_client_ca).empty() ? "" : ", client certificates required",
               num_tokens > 0 ? absl::StrCat("bearer tokens required (", num_tokens, ")").c_str()
                              : "no bearer token required");
  if (num_tokens > 0 && !tls) {
    std::fprintf(stderr,
                 "vla-server: warning: bearer tokens over plaintext gRPC (use --tls_cert "
                 "unless a TLS proxy or loopback carries the traffic)\n");
  }
}

// The REST / WebSocket ports' lines of the banner.
void PrintHttpBanner(const std::map<std::string, std::string>& http_addrs) {
  const bool tls = !absl::GetFlag(FLAGS_tls_cert).empty();
  for (const auto& [name, address] : http_addrs) {
    std::fprintf(stderr, "vla-server: %s on %s (REST /act, /healthz, openpi WebSocket; %s)\n",
                 name == "http" ? "--http_listen" : "--ws_listen", address.c_str(),
                 tls ? "TLS" : "plaintext");
  }
}

// --ready_file, written atomically once serving: the gRPC, metrics and REST / WebSocket
// addresses.
void WriteReadyFile(const std::string& grpc_addr, const vla::server::Metrics& metrics,
                    const std::map<std::string, std::string>& http_addrs) {
  const std::string ready = absl::GetFlag(FLAGS_ready_file);
  if (ready.empty()) return;
  const std::string tmp = ready + ".tmp";
  std::ofstream out(tmp);
  out << "{\"grpc\": \"" << grpc_addr << "\", \"metrics\": \"" << metrics.bound_address() << "\"";
  for (const auto& [name, address] : http_addrs) {
    out << ", \"" << name << "\": \"" << address << "\"";
  }
  out << "}\n";
  out.close();
  std::filesystem::rename(tmp, ready);
}

}  // namespace

int main(int argc, char** argv) {
  vla::SetProgramUsage("vla-server --model=DIR --listen=HOST:PORT --metrics_listen=HOST:PORT");
  absl::ParseCommandLine(argc, argv);
  std::signal(SIGINT, OnSignal);
  std::signal(SIGTERM, OnSignal);

  // Security files are checked before the model loads, so that a bad one fails fast.
  const vla::server::TlsFiles tls_files{absl::GetFlag(FLAGS_tls_cert), absl::GetFlag(FLAGS_tls_key),
                                        absl::GetFlag(FLAGS_tls_client_ca)};
  auto credentials = vla::server::MakeServerCredentials(tls_files);
  if (!credentials.ok()) return Fail(credentials.status());
  size_t num_tokens = 0;
  absl::StatusOr<vla::server::Authenticator> authenticator = LoadAuthenticator(&num_tokens);
  if (!authenticator.ok()) return Fail(authenticator.status());
  auto policy = vla::selection::ParsePolicyKind(absl::GetFlag(FLAGS_default_policy));
  if (!policy.ok()) return Fail(policy.status());
  absl::StatusOr<vla::server::WorkerOptions> worker_options = WorkerOptionsFromFlags(*policy);
  if (!worker_options.ok()) return Fail(worker_options.status());
  vla::openvla::PipelineOptions popts;
  auto pipeline = LoadPipeline(&popts);
  if (!pipeline.ok()) return Fail(pipeline.status());
  const int64_t kv_budget = (*pipeline)->kv_budget_bytes();

  vla::server::Metrics metrics;
  const std::string metrics_listen = absl::GetFlag(FLAGS_metrics_listen);
  if (!metrics_listen.empty()) {
    if (absl::Status s = metrics.Serve(metrics_listen); !s.ok()) return Fail(s);
  }
  metrics.SetModelInfo(std::filesystem::path(popts.model_dir).filename().string(),
                       (*pipeline)->info().device);
  vla::server::EngineWorker worker(*worker_options, std::move(*pipeline), &metrics);
  worker.Start();
  const vla::server::ServiceOptions service_options =
      ServiceOptionsFromFlags(popts.model_dir, *std::move(authenticator));
  vla::server::PolicyServiceImpl service(service_options, &worker, &metrics);
  std::string grpc_addr;
  absl::StatusOr<std::unique_ptr<grpc::Server>> server =
      StartGrpc(&service, *credentials, &grpc_addr);
  if (!server.ok()) return Fail(server.status());
  PrintBanner(grpc_addr, popts, worker, metrics, kv_budget, num_tokens);
  std::map<std::string, std::string> http_addrs;
  auto http = StartHttpServer(&worker, &metrics, service_options, tls_files, &http_addrs);
  if (!http.ok()) return Fail(http.status());
  PrintHttpBanner(http_addrs);
  // Health NOT_SERVING on both ports: when draining, and at once when the device is lost.
  grpc::Server* grpc_server = server->get();
  vla::server::http::HttpServer* http_server = http->get();
  const auto stop_serving = [grpc_server, http_server] {
    grpc_server->GetHealthCheckService()->SetServingStatus(false);
    if (http_server != nullptr) http_server->SetServing(false);
  };
  worker.OnDeviceLost(stop_serving);
  WriteReadyFile(grpc_addr, metrics, http_addrs);
  while (!g_stop && !worker.device_lost()) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  // A lost device (a sticky CUDA error) cannot recover in this process: stop serving (health
  // NOT_SERVING, every call UNAVAILABLE) and exit non-zero so that the supervisor restarts it.
  const bool device_lost = worker.device_lost();
  if (device_lost) {
    std::fprintf(stderr, "vla-server: the device is lost: not serving, exiting with status %d\n",
                 kExitDeviceLost);
  } else {
    std::fprintf(stderr, "vla-server: draining\n");
  }
  stop_serving();
  worker.Stop();               // queued jobs finish; new ones get UNAVAILABLE
  if (*http) (*http)->Stop();  // after the worker: its callbacks post to the HTTP threads
  (*server)->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(5));
  return device_lost ? kExitDeviceLost : 0;
}
