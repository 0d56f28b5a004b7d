# vla_http_lib: the REST (/act, /healthz) and openpi WebSocket edge of vla-server, over the same
# EngineWorker as gRPC (server/http/server.h). Boost.Beast/Asio and msgpack-cxx are header-only.
add_library(vla_http_lib STATIC
  act_request.cc act_sessions.cc client_episode.cc json_numpy.cc msgpack_numpy.cc nd_array.cc
  openpi_protocol.cc server.cc)
vla_precompile_headers(vla_http_lib GRPC)
target_include_directories(vla_http_lib PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(vla_http_lib
  PUBLIC vla_server_lib Boost::headers msgpackc-cxx nlohmann_json::nlohmann_json
  PRIVATE OpenSSL::SSL OpenSSL::Crypto)
target_compile_options(vla_http_lib PRIVATE -Wall -Wextra -Wno-unused-parameter)
