# Precompiled headers: the headers most files of a target parse, compiled once per target.
#
# CI builds the project three times on two cores (the release build, the ASan and the TSan
# builds), and parsing GoogleTest, gRPC, the service's generated code, Abseil and nlohmann/json
# alone took 14 s of every file that includes them (a file of just those includes at -O3;
# tests/bench/ci-time-notes.md). C++ sources only (the CUDA files of vla_engine are compiled by
# nvcc without them).
#
# vla_precompile_headers(TARGET SET): SET is one of
#   BASE  the standard containers and Abseil's status and string helpers
#   GRPC  BASE + gRPC, the service's generated code and nlohmann/json (the client and server
#         libraries, the tests that link them)
#   TEST  BASE + GoogleTest and gMock
#   TEST_GRPC  TEST + GRPC
set(VLA_PCH_BASE <algorithm> <chrono> <cstdint> <functional> <map> <memory> <optional> <string>
    <thread> <vector> <absl/status/status.h> <absl/status/statusor.h> <absl/strings/str_cat.h>
    <absl/strings/string_view.h>)
set(VLA_PCH_GRPC ${VLA_PCH_BASE} <grpcpp/grpcpp.h> <vla/v1/policy.grpc.pb.h>
    <nlohmann/json.hpp>)
set(VLA_PCH_TEST ${VLA_PCH_BASE} <filesystem> <gtest/gtest.h> <gmock/gmock.h>)
set(VLA_PCH_TEST_GRPC ${VLA_PCH_TEST} <grpcpp/grpcpp.h> <vla/v1/policy.grpc.pb.h>
    <nlohmann/json.hpp>)

function(vla_precompile_headers target set)
  if(NOT DEFINED VLA_PCH_${set})
    message(FATAL_ERROR "vla_precompile_headers: unknown set ${set}")
  endif()
  set(headers "")
  foreach(h ${VLA_PCH_${set}})
    list(APPEND headers "$<$<COMPILE_LANGUAGE:CXX>:${h}>")
  endforeach()
  target_precompile_headers(${target} PRIVATE ${headers})
endfunction()
