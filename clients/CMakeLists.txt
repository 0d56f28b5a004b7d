# vla_client_lib: everything a client needs (gRPC stub wrapper, frame sources, synthetic
# episode generator, JSON/table output, episode runner, overlay pictures, policy comparison,
# load generator, evaluation-farm manifest and runner).
# Code includes "clients/...".
add_library(vla_client_lib STATIC
  channel_security.cc
  episode_runner.cc
  farm_manifest.cc
  farm_runner.cc
  frame_source.cc
  loadgen.cc
  output_format.cc
  overlay.cc
  policy_client.cc
  policy_compare.cc
  synthetic_episode.cc)
vla_precompile_headers(vla_client_lib GRPC)
target_include_directories(vla_client_lib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/..)
target_link_libraries(vla_client_lib PUBLIC
  vla_proto
  vla_opencv
  nlohmann_json::nlohmann_json
  PkgConfig::GRPCPP
  protobuf::libprotobuf
  absl::status
  absl::statusor
  absl::strings
  absl::str_format
  absl::time
  Threads::Threads)

add_executable(vla-client main.cc farm_command.cc security_flags.cc)
target_link_libraries(vla-client PRIVATE
  vla_client_lib
  absl::flags
  absl::flags_parse
  absl::flags_usage)

# vla-loadgen: concurrent closed-loop episodes with latency percentiles and an isolation check.
add_executable(vla-loadgen loadgen_main.cc security_flags.cc)
target_link_libraries(vla-loadgen PRIVATE
  vla_client_lib
  absl::flags
  absl::flags_parse
  absl::flags_usage)

# vla-health-probe: one grpc.health.v1 Check (the container's HEALTHCHECK); exit 0 = SERVING.
add_executable(vla-health-probe health_probe.cc security_flags.cc)
target_link_libraries(vla-health-probe PRIVATE
  vla_client_lib
  absl::flags
  absl::flags_parse
  absl::flags_usage)
