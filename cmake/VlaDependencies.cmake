# Finds every external dependency once, as imported targets the modules link against.
find_package(Threads REQUIRED)
find_package(absl CONFIG REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(SENTENCEPIECE REQUIRED IMPORTED_TARGET sentencepiece)
# VLA_SENTENCEPIECE_FIRST: Debian's libsentencepiece bundles its own small "absl" flags and
# exports the globals FLAGS_help and FLAGS_version (32-byte objects), which Abseil's
# libabsl_flags_usage_internal also defines (1-byte absl::Flag<bool>). Its constructors reach
# them through the dynamic linker, so if Abseil's library comes first in the executable's
# NEEDED order they write 32 bytes into Abseil's flags and the statics next to them (a mutex:
# every ParseCommandLine then aborts, "Mutex corrupt"; seen in the clang sanitizer builds, whose
# executables list every Abseil library as NEEDED). Linking libsentencepiece before any Abseil
# library binds its globals to itself. Every target that links PkgConfig::SENTENCEPIECE lists
# it first.
find_package(nlohmann_json 3 REQUIRED)
find_package(ZLIB REQUIRED)

# BLAS: OpenBLAS through its cblas interface.
pkg_check_modules(OPENBLAS REQUIRED IMPORTED_TARGET openblas)


# OpenCV: Debian's per-module -dev packages ship no CMake config, so the modules are found by
# hand.
find_path(OPENCV_INCLUDE_DIR opencv2/core.hpp PATH_SUFFIXES opencv4 REQUIRED)
add_library(vla_opencv INTERFACE)
foreach(m core imgproc imgcodecs videoio)
  find_library(OPENCV_${m}_LIB opencv_${m} REQUIRED)
  target_link_libraries(vla_opencv INTERFACE ${OPENCV_${m}_LIB})
endforeach()
target_include_directories(vla_opencv SYSTEM INTERFACE ${OPENCV_INCLUDE_DIR})

if(VLA_BUILD_SERVER)
  find_package(Protobuf REQUIRED)
  pkg_check_modules(GRPCPP REQUIRED IMPORTED_TARGET grpc++)
  find_library(GRPCPP_REFLECTION_LIB grpc++_reflection REQUIRED)
  find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
  find_package(prometheus-cpp CONFIG REQUIRED)
  find_package(OpenSSL REQUIRED)  # server/auth.cc: PEM checks, token digests
  # server/http: Boost.Beast/Asio (REST + WebSocket) and msgpack-cxx, both header-only
  # (Debian libboost-dev, libmsgpack-cxx-dev).
  find_package(Boost 1.74 REQUIRED CONFIG COMPONENTS headers)
  find_package(msgpack CONFIG REQUIRED)  # target msgpackc-cxx
endif()

if(VLA_BUILD_TESTS)
  find_package(GTest REQUIRED)
endif()

# CUDA
set(VLA_HAVE_CUDA OFF)
if(NOT VLA_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  if(NOT CMAKE_CUDA_COMPILER AND EXISTS /usr/local/cuda/bin/nvcc)
    set(CMAKE_CUDA_COMPILER /usr/local/cuda/bin/nvcc)
  endif()
  check_language(CUDA)
  if(CMAKE_CUDA_COMPILER)
    # Hopper machine code (sm_90a: H100/H200) plus compute_90 PTX for newer GPUs; the flags are
    # spelled out because this CMake predates the "90a" architecture name.
    set(CMAKE_CUDA_ARCHITECTURES OFF)
    set(VLA_CUDA_GENCODE "-gencode=arch=compute_90a,code=sm_90a;-gencode=arch=compute_90,code=compute_90"
        CACHE STRING "nvcc -gencode flags of the CUDA backend")
    set(CMAKE_CUDA_STANDARD 17)
    enable_language(CUDA)
    find_package(CUDAToolkit REQUIRED)
    set(VLA_HAVE_CUDA ON)
  elseif(VLA_CUDA STREQUAL "ON")
    message(FATAL_ERROR "VLA_CUDA=ON but no CUDA compiler was found")
  endif()
endif()
message(STATUS "VLA: CUDA backend ${VLA_HAVE_CUDA}")
