# libFuzzer targets (VLA_FUZZ=ON, clang; cmake/VlaSanitizers.cmake). tests/fuzz/run.sh builds
# and runs each on its seed corpus tests/fuzz/corpus/<target>/ for a bounded time.
foreach(target request_fuzzer checkpoint_fuzzer)
  add_executable(${target} ${target}.cc)
  target_link_options(${target} PRIVATE -fsanitize=fuzzer)
endforeach()
target_link_libraries(request_fuzzer PRIVATE vla_server_lib)
target_link_libraries(checkpoint_fuzzer PRIVATE vla_engine)
