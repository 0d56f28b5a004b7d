# Test executables are built from the files found in each test folder, so a new test file needs
# no edit here. ctest runs every GoogleTest case (gtest_discover_tests) and the e2e scripts.
include(GoogleTest)

# Build time (CI has 2 cores): the test code itself is compiled at -O1 (what it calls, the
# libraries, keeps the build type's flags: a test's time is theirs), with the headers its files
# share precompiled once per binary (cmake/VlaPrecompiledHeaders.cmake).
function(vla_add_gtest_dir name dir)
  file(GLOB srcs CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${dir}/*.cc)
  if(NOT srcs)
    return()
  endif()
  add_executable(${name} ${srcs})
  target_link_libraries(${name} PRIVATE ${ARGN} GTest::gtest GTest::gtest_main GTest::gmock)
  if(NOT VLA_SANITIZE)
    target_compile_options(${name} PRIVATE -O1)
  endif()
  if("vla_client_lib" IN_LIST ARGN)
    vla_precompile_headers(${name} TEST_GRPC)
  else()
    vla_precompile_headers(${name} TEST)
  endif()
  target_compile_definitions(${name} PRIVATE
    VLA_SOURCE_DIR="${CMAKE_SOURCE_DIR}" VLA_BINARY_DIR="${CMAKE_BINARY_DIR}"
    VLA_DEFAULT_MODEL_DIR="${VLA_DEFAULT_MODEL_DIR}")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600 LABELS ${name})
endfunction()

# VLA_UNIT_TESTS=OFF leaves out the binaries that a CPU-only CI runs in full in its ASan build
# instead (tests/sanitize/run.sh asan: selection, tools, server, clients, server/http) and the
# CUDA op tests (they skip without a GPU; deploy/gpu/prepare.sh builds its own). deploy/test.sh's
# release build does so, to keep CI within its time; the engine, golden, episode and e2e binaries
# stay (the golden regeneration, ReuseExactnessTest and the heavy e2e suites run only there).
option(VLA_UNIT_TESTS "Build every unit test binary (OFF: only those the ASan run lacks)" ON)
macro(vla_add_unit_gtest_dir)
  if(VLA_UNIT_TESTS)
    vla_add_gtest_dir(${ARGN})
  endif()
endmacro()

# One binary per module, its tests in tests/<module>/ (fixtures shared by several: tests/common).
vla_add_unit_gtest_dir(vla_selection_tests selection vla_selection)
# PkgConfig::SENTENCEPIECE first: VLA_SENTENCEPIECE_FIRST in cmake/VlaDependencies.cmake.
set(VLA_ENGINE_TEST_LIBS PkgConfig::SENTENCEPIECE vla_engine vla_selection
    nlohmann_json::nlohmann_json)
if(TARGET vla_tools_lib)
  list(APPEND VLA_ENGINE_TEST_LIBS vla_tools_lib)
endif()
vla_add_gtest_dir(vla_engine_tests engine ${VLA_ENGINE_TEST_LIBS})
vla_add_unit_gtest_dir(vla_ops_tests engine/ops vla_engine)  # the Backend's ops (CUDA vs CPU)
vla_add_unit_gtest_dir(vla_tools_tests tools ${VLA_ENGINE_TEST_LIBS})
vla_add_gtest_dir(vla_golden_tests golden vla_engine nlohmann_json::nlohmann_json)
if(VLA_BUILD_SERVER)
  vla_add_gtest_dir(vla_episode_tests episode vla_episode vla_client_lib)
  vla_add_unit_gtest_dir(vla_server_tests server vla_server_lib vla_client_lib)
  vla_add_unit_gtest_dir(vla_clients_tests clients vla_client_lib)
  vla_add_gtest_dir(vla_e2e_tests e2e vla_client_lib)
  vla_add_unit_gtest_dir(vla_http_tests server/http vla_http_lib vla_client_lib)
  add_subdirectory(deploy)  # deploy_tests: deploy/ against the staged server and a real Prometheus
  if(TARGET vla_e2e_tests)
    add_dependencies(vla_e2e_tests vla-server vla-client vla-loadgen vla_tiny_model)
    # hardening_e2e_test.cc runs --help of every binary (not in the sanitizer builds, whose e2e
    # run leaves that test out: tests/sanitize/run.sh).
    if(NOT VLA_SANITIZE)
      add_dependencies(vla_e2e_tests vla-bench vla-kernel-bench vla-llama2-tokenizer-from-json)
    endif()
  endif()
endif()
if(VLA_FUZZ AND VLA_BUILD_SERVER)
  add_subdirectory(fuzz)
endif()
foreach(t vla_engine_tests vla_ops_tests vla_tools_tests vla_episode_tests vla_server_tests)
  if(TARGET ${t})
    add_dependencies(${t} vla_tiny_model)
  endif()
endforeach()

# The soak benchmark's short form (tests/bench/soak.sh, ~45 s): 6 rounds x 12 sessions x 2 steps
# against one server; fails when its round-end or peak RSS grows by more than 10 % after 2
# warm-up rounds, or on any error. The full benchmark: tests/bench/soak-notes.md.
if(VLA_BUILD_SERVER)
  add_test(NAME soak_short COMMAND ${CMAKE_SOURCE_DIR}/tests/bench/soak.sh)
  set(soak_env BUILD_DIR=${CMAKE_BINARY_DIR} OUT=${CMAKE_BINARY_DIR}/soak-short ROUNDS=6
    WARMUP_ROUNDS=2 SESSIONS=12 STEPS=2 POLICIES=default,vla_cache MAX_GROWTH_PCT=10
    ROUND_TIMEOUT_S=120 ENFORCE=1)
  set_tests_properties(soak_short PROPERTIES TIMEOUT 300 ENVIRONMENT "${soak_env}")
endif()
