cmake_minimum_required(VERSION 3.25)
project(openvla_server LANGUAGES C CXX)

# VLA_CUDA: AUTO builds the CUDA backend when a CUDA compiler is found; ON requires it; OFF skips.
set(VLA_CUDA "AUTO" CACHE STRING "Build the CUDA backend: AUTO, ON or OFF")
set_property(CACHE VLA_CUDA PROPERTY STRINGS AUTO ON OFF)
option(VLA_BUILD_SERVER "Build the gRPC server, clients and their tests" ON)
option(VLA_BUILD_TESTS "Build the tests" ON)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
list(APPEND CMAKE_MODULE_PATH ${CMAKE_SOURCE_DIR}/cmake)

include(VlaDependencies)
include(VlaSanitizers)  # VLA_SANITIZE, VLA_FUZZ
include(VlaPrecompiledHeaders)  # vla_precompile_headers
# lld where it is installed (deploy/install-deps.sh installs it): GNU ld took 4.0 s to link
# vla_e2e_tests, lld 0.3 s, and CI links ~25 binaries in each of its three builds.
include(CheckLinkerFlag)
check_linker_flag(CXX "-fuse-ld=lld" VLA_HAVE_LLD)
if(VLA_HAVE_LLD)
  add_link_options($<$<LINK_LANGUAGE:CXX>:-fuse-ld=lld>)
endif()

# The embedded default model: vla-make-tiny-model writes it here; vla-server reads it when
# --model is not given.
set(VLA_DEFAULT_MODEL_DIR "${CMAKE_BINARY_DIR}/models/openvla-tiny")

add_subdirectory(selection)
add_subdirectory(engine)
add_subdirectory(episode)
add_subdirectory(tools)
if(VLA_BUILD_SERVER)
  add_subdirectory(proto)
  add_subdirectory(server)
  add_subdirectory(clients)
endif()
if(VLA_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
