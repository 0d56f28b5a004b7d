# vla_server_lib: the gRPC transport (service, reactors, wire conversions, auth, image checks),
# the engine worker (queue, batching, engine thread, replies) and the metrics.
add_library(vla_server_lib STATIC
  auth.cc engine_worker.cc image_decoder.cc reply_dispatcher.cc metrics.cc policy_service.cc
  proto_convert.cc stream_reactor.cc)
vla_precompile_headers(vla_server_lib GRPC)
target_include_directories(vla_server_lib PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(vla_server_lib
  PUBLIC vla_proto vla_episode vla_engine vla_selection vla_opencv PkgConfig::GRPCPP
         prometheus-cpp::core OpenSSL::Crypto absl::status absl::statusor absl::strings)
target_compile_options(vla_server_lib PRIVATE -Wall -Wextra -Wno-unused-parameter)

add_subdirectory(http)

add_executable(vla-server main.cc)
target_link_libraries(vla-server PRIVATE vla_server_lib vla_http_lib ${GRPCPP_REFLECTION_LIB}
                      absl::flags absl::flags_parse absl::flags_usage)
target_compile_definitions(vla-server PRIVATE VLA_DEFAULT_MODEL_DIR="${VLA_DEFAULT_MODEL_DIR}")
add_dependencies(vla-server vla_tiny_model)
