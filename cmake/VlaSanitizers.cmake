# Sanitizer and fuzzing builds (tests/sanitize/run.sh, tests/fuzz/run.sh; CPU only).
#
# VLA_SANITIZE: a -fsanitize= list applied to every target of the build, e.g.
#   "address,undefined" or "thread". Any report is fatal (-fno-sanitize-recover=all), code is
#   built -O0 -g (-O1 where vla_sanitizer_optimize says) with frame pointers so reports have
#   usable stacks. Third-party libraries
#   (Debian's gRPC, protobuf, Abseil, OpenCV, OpenBLAS) are not instrumented.
# VLA_FUZZ: clang only. Adds libFuzzer coverage instrumentation (-fsanitize=fuzzer-no-link) to
#   the sources cmake/fuzz_coverage_allowlist.txt names and builds the fuzz targets of
#   tests/fuzz/.
set(VLA_SANITIZE "" CACHE STRING "-fsanitize= list for the whole build (address,undefined | thread)")
option(VLA_FUZZ "Build the libFuzzer targets of tests/fuzz (clang)" OFF)

if(VLA_SANITIZE OR VLA_FUZZ)
  if(NOT VLA_CUDA STREQUAL "OFF")
    message(FATAL_ERROR "VLA_SANITIZE / VLA_FUZZ builds are CPU only: add -DVLA_CUDA=OFF")
  endif()
endif()

if(VLA_SANITIZE)
  if(VLA_SANITIZE MATCHES "thread" AND VLA_SANITIZE MATCHES "address")
    message(FATAL_ERROR "VLA_SANITIZE: thread and address cannot be combined")
  endif()
  add_compile_options(-fsanitize=${VLA_SANITIZE} -fno-sanitize-recover=all
                      -fno-omit-frame-pointer -O0 -g)
  add_link_options(-fsanitize=${VLA_SANITIZE})
  message(STATUS "VLA: sanitizers ${VLA_SANITIZE}")
endif()

# vla_sanitizer_optimize(TARGET): TARGET's own code at -O1 in the sanitizer builds (the rest is
# -O0). For the code whose speed the tests feel or that the fuzzers run: the engine (every model
# step of the tests), selection and proto (request parsing, fuzzed). Everything else, mostly
# gRPC, Beast and GoogleTest templates, compiles at -O0 in a fraction of the time (-O1 -g took
# clang 7-10 minutes for server/http/server.cc alone; tests/bench/ci-time-notes.md).
function(vla_sanitizer_optimize target)
  if(VLA_SANITIZE OR VLA_FUZZ)
    target_compile_options(${target} PRIVATE -O1)
  endif()
endfunction()

if(VLA_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "VLA_FUZZ needs clang (libFuzzer): -DCMAKE_CXX_COMPILER=clang++")
  endif()
  # Coverage only where the fuzz targets look (the list says why).
  add_compile_options(-fsanitize=fuzzer-no-link
    -fsanitize-coverage-allowlist=${CMAKE_SOURCE_DIR}/cmake/fuzz_coverage_allowlist.txt)
  message(STATUS "VLA: libFuzzer targets")
endif()
