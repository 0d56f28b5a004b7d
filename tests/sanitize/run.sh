#!/usr/bin/env bash
# Runs tests under sanitizers: a clang, CPU-only, -O0 -g build (cmake/VlaSanitizers.cmake; the
# engine, selection and proto at -O1) of only the test targets and the binaries the e2e tests
# spawn, then ctest on them. Every report
# fails its test: a report in a spawned vla-server ends that server (halt_on_error), and LSan
# turns a leak into a non-zero exit that the e2e tests check.
#
# Usage: tests/sanitize/run.sh asan|tsan [BUILD_DIR]   (default build-asan / build-tsan)
#   asan: AddressSanitizer + LeakSanitizer + UBSan over every selection, engine, tools, golden,
#         episode, server, server/http (the REST and WebSocket codecs, request parsing, client
#         episodes) and clients test but ReuseExactnessTest (bit-for-bit reuse against full
#         recomputes: a third of the run's CPU alone, while its reuse paths also run in
#         EngineWorkerTest's every-policy episodes), and the e2e suites below. Its build also
#         holds the fuzz targets (tests/fuzz/run.sh reuses it).
#   tsan: ThreadSanitizer over the engine worker's threaded tests (EngineWorker*: the engine
#         thread, its queue, batching, callbacks on the reply thread and Stop, with client threads
#         calling at once; ReplyDispatcher*: posters racing a drain;
#         not EveryPolicyRunsAWholeEpisode, which only adds model steps on the same threads).
#         Not the e2e tests: Debian's gRPC is not built with TSan, and gRPC's C++ headers (in our
#         objects) are ordered by its uninstrumented core, so every RPC reports gRPC racing with
#         itself (callback tags set on one thread and run on another, its call refcounts) and our
#         reactors' buffers, which only gRPC's completion queue orders. No suppression can tell
#         those from a real race in code that runs under a gRPC callback, so the e2e suites run
#         under ASan only; the selection, engine and golden tests run on one thread.
# E2E_SUITES (asan): the e2e suites of the server's own paths (unary and streaming RPCs,
#   errors, retries, metrics, TLS and tokens, session metadata, malformed requests, a lost
#   device) but the --help of every binary (the tools are not built here; the plain build runs
#   it). Left out, because a step costs 10-15x more CPU under a sanitizer: the suites that only
#   multiply steps over those same paths (every policy's episode, 8-64 concurrent loadgen
#   sessions, farms, overlays, nginx replicas); they run in the plain build's ctest.
# JOBS: build and ctest parallelism (default: nproc).
set -euo pipefail
cd "$(dirname "$0")/../.."
source tests/sanitize/lib.sh
step() { echo "== sanitize [$(date -u +%H:%M:%S)]: $*"; }

mode=${1:?usage: tests/sanitize/run.sh asan|tsan [BUILD_DIR]}
dir=${2:-build-$mode}
jobs=${JOBS:-$(nproc)}
E2E_SUITES='^(ServerE2eTest|HardeningE2eTest|SecurityE2eTest|SessionMetadataE2eTest)\.'
# runs: "LABEL_REGEX TEST_REGEX [EXCLUDE_REGEX]", one ctest each.
case $mode in
  asan)
    targets=(vla_selection_tests vla_engine_tests vla_tools_tests vla_golden_tests vla_episode_tests
             vla_server_tests vla_http_tests vla_clients_tests vla_e2e_tests vla_tiny_model)
    runs=("vla_selection_tests|vla_engine_tests|vla_tools_tests|vla_golden_tests|vla_episode_tests|vla_server_tests|vla_http_tests|vla_clients_tests . ^ReuseExactnessTest\\."
          "vla_e2e_tests $E2E_SUITES ^HardeningE2eTest\\.HelpOfEveryBinaryListsItsOwnFlags$")
    ;;
  tsan)
    targets=(vla_server_tests vla_tiny_model)
    runs=("vla_server_tests ^(EngineWorker|ReplyDispatcher) ^EngineWorkerTest\\.EveryPolicyRunsAWholeEpisode$")
    ;;
  *) echo "usage: tests/sanitize/run.sh asan|tsan [BUILD_DIR]" >&2; exit 2 ;;
esac

step "configure $dir ($mode)"
vla_sanitizer_configure "$dir" "$mode"
step "build ${targets[*]} in $dir (-j $jobs)"
timeout "${VLA_SANITIZE_BUILD_TIMEOUT_S:-3000}" cmake --build "$dir" --target "${targets[@]}" -j "$jobs"
vla_sanitizer_env
for run in "${runs[@]}"; do
  read -r labels tests exclude <<<"$run"
  step "ctest -L '^($labels)\$' -R '$tests'${exclude:+ -E '$exclude'} ($mode)"
  (cd "$dir" && timeout "${VLA_SANITIZE_TEST_TIMEOUT_S:-1200}" \
    ctest -L "^($labels)\$" -R "$tests" ${exclude:+-E "$exclude"} --output-on-failure \
    -j "$jobs" --timeout 900)
done
step "$mode: every test passed"
