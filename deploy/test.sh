#!/usr/bin/env bash
# The README's second command: installs the Debian packages, builds everything (CUDA when a
# CUDA compiler is found) and runs every test through ctest (the golden tests on the committed
# tests/golden/data among them). Then it proves the golden reference is live: it makes the
# pinned reference environment (tests/golden/install-reference.sh: Debian's PyTorch + PyPI pins),
# regenerates the golden files into the build tree, checks that they are byte-identical to the
# committed ones and runs the golden tests on the regenerated files too. Exits non-zero on any
# failure. After ctest it also installs the Python client (clients/python/install.sh) and runs its
# pytest tests against the built vla-server, the transport tests (tests/transports: the real
# openpi and deploy.py clients), and the sanitizer builds of the tests and the fuzz
# targets (tests/sanitize/run.sh, tests/fuzz/run.sh). Every long step is bounded by timeout and
# announced.
#
# VLA_REFERENCE=auto (default): skip the regeneration, with a message, only when the Debian
#   archive or PyPI cannot be reached; =require: fail then instead; =off: skip it.
set -euo pipefail
cd "$(dirname "$0")/.."
step() { echo "== test.sh [$(date -u +%H:%M:%S)]: $*"; }

step "deploy/install-deps.sh"
timeout 1200 deploy/install-deps.sh
BUILD_DIR="${BUILD_DIR:-build}"
JOBS="${JOBS:-$(nproc)}"

# --- The pinned Python environments, made in the background ------------------------------------
# The Python client's, the transport tests' and the golden reference's environments are mostly
# downloads and unpacking (apt, pip), so they are made one after another in the background while
# the build and the tests use the CPUs; the step that needs one waits for it (env_ready). Logs
# and exit statuses: $ENV_LOGS/NAME.log, NAME.rc. A mode of off skips an environment.
ENV_LOGS="$BUILD_DIR/env-installs"
env_installers=()  # "NAME SCRIPT TIMEOUT_S"
if [[ "${VLA_PYTHON_CLIENT:-auto}" != off ]]; then
  env_installers+=("python-client clients/python/install.sh 900")
fi
if [[ "${VLA_TRANSPORT_TESTS:-auto}" != off ]]; then
  env_installers+=("transports tests/transports/install.sh 1200")
fi
if [[ "${VLA_REFERENCE:-auto}" != off ]]; then
  env_installers+=("reference tests/golden/install-reference.sh 1800")
fi
mkdir -p "$ENV_LOGS"
rm -f "$ENV_LOGS"/*.rc
step "the Python environments, in the background: ${env_installers[*]:-none}"
(
  for e in "${env_installers[@]}"; do
    read -r name script limit <<<"$e"
    rc=0
    timeout "$limit" "$script" >"$ENV_LOGS/$name.log" 2>&1 </dev/null || rc=$?
    echo "$rc" >"$ENV_LOGS/$name.rc"
  done
) &
ENV_PID=$!
# timeout passes the TERM on to the installer it runs.
trap 'pkill -TERM -P "$ENV_PID" 2>/dev/null || true; kill "$ENV_PID" 2>/dev/null || true' EXIT
# With the sanitizers on, the unit test binaries they run in full are not built here too
# (tests/CMakeLists.txt, VLA_UNIT_TESTS): CI's time goes to the builds.
unit_tests=ON
[[ "${VLA_SANITIZERS:-on}" == off ]] || unit_tests=OFF
step "deploy/build.sh -DVLA_UNIT_TESTS=$unit_tests (the container image's build stage runs the same script)"
BUILD_DIR="$BUILD_DIR" JOBS="$JOBS" deploy/build.sh -DVLA_UNIT_TESTS="$unit_tests"
step "ctest"
(cd "$BUILD_DIR" && timeout 1800 ctest --output-on-failure -j "$JOBS" --timeout 900)

# --- Sanitizers and fuzzing (tests/sanitize/run.sh, tests/fuzz/run.sh) ------------------------
# CPU-only clang builds (-O1 -g) of just the test targets, in build-asan and build-tsan:
# ASan + LSan + UBSan over the selection, unit, golden and server tests and the server's e2e
# suites; the two libFuzzer targets (same build) for VLA_FUZZ_SECONDS each (60) from their
# committed seeds; TSan over the engine worker's threaded tests (tests/sanitize/run.sh says what
# runs where and why). Any report fails. VLA_SANITIZERS=on (default) | off.
# Bounds: at least twice a step's time on an idle machine. Measured on the 2-core dev machine
# (2026-12-21, tests/bench/ci-time-notes.md; 48 min in all): release build 12-14 min, ctest
# 5 min, the ASan build 12 min (bounded by VLA_SANITIZE_BUILD_TIMEOUT_S, default 50 min, in
# tests/sanitize/run.sh) and its tests 5, fuzz 2.3 min, TSan 4.8 min, the Python client 0.4
# min, the transport tests 2-3 min, the golden regeneration 0.6 min.
if [[ "${VLA_SANITIZERS:-on}" == off ]]; then
  step "sanitizer and fuzz runs skipped (VLA_SANITIZERS=off)"
else
  step "tests/sanitize/run.sh asan build-asan"
  JOBS="$JOBS" timeout 3600 tests/sanitize/run.sh asan build-asan
  step "tests/fuzz/run.sh build-asan (${VLA_FUZZ_SECONDS:-60} s per target)"
  JOBS="$JOBS" timeout 600 tests/fuzz/run.sh build-asan
  step "tests/sanitize/run.sh tsan build-tsan"
  JOBS="$JOBS" timeout 1200 tests/sanitize/run.sh tsan build-tsan
fi

# --- The Python client (clients/python) against the real vla-server ---------------------------
# VLA_PYTHON_CLIENT=auto (default): skipped, with a message, only when the Debian archive or PyPI
# cannot be reached; =require: fail then instead; =off: skip it.
# env_ready NAME MODE WHAT: waits for the background installer NAME and prints its log; status
# 75 (or a timeout) means "the Debian archive or PyPI is unreachable". Returns 0 when ready, 2
# when that happened under MODE=auto (the caller skips its tests, saying so), 1 on any failure
# (also unreachable under MODE=require).
env_ready() {
  local name=$1 mode=$2 what=$3 rc
  step "waiting for $what (made in the background, $ENV_LOGS/$name.log)"
  while [[ ! -f "$ENV_LOGS/$name.rc" ]] && kill -0 "$ENV_PID" 2>/dev/null; do sleep 2; done
  sed 's/^/  | /' "$ENV_LOGS/$name.log" 2>/dev/null || true
  rc=$(cat "$ENV_LOGS/$name.rc" 2>/dev/null || echo 1)
  if [[ $rc -eq 75 || $rc -eq 124 ]]; then
    if [[ "$mode" == require ]]; then
      echo "test.sh: $what cannot be installed (status $rc) and is required"
      return 1
    fi
    step "$what SKIPPED: the Debian archive or PyPI is unreachable (status $rc)"
    return 2
  elif [[ $rc -ne 0 ]]; then
    echo "test.sh: the installer of $what failed (status $rc)"
    return 1
  fi
  step "$what ready"
}

# venv_pytest MODE ENV VENV TESTS WHAT: waits for the pinned venv VENV (the background installer
# ENV) and runs pytest on TESTS in it (at most 600 s) against the built vla-server. MODE: auto |
# require | off, as env_ready takes it. 0: passed or skipped.
venv_pytest() {
  local mode=$1 env=$2 venv=$3 tests=$4 what=$5 rc=0
  if [[ "$mode" == off ]]; then
    step "$what skipped (off)"
    return 0
  fi
  env_ready "$env" "$mode" "the environment of $what" || rc=$?
  [[ $rc -eq 2 ]] && return 0
  [[ $rc -ne 0 ]] && return 1
  step "pytest $tests (vla-server from $BUILD_DIR)"
  VLA_BUILD_DIR="$(cd "$BUILD_DIR" && pwd)" timeout 600 "$venv/bin/python" -m pytest -v \
    -p no:cacheprovider "$tests" || rc=$?
  case $rc in
    0) ;;
    5) echo "test.sh: pytest collected none of $what"; return 1 ;;
    124) echo "test.sh: $what ran past 600 s"; return 1 ;;
    *) echo "test.sh: $what failed (pytest status $rc)"; return 1 ;;
  esac
}
venv_pytest "${VLA_PYTHON_CLIENT:-auto}" python-client \
  "${VLA_PY_CLIENT_VENV:-$HOME/.cache/vla-python-client-venv}" clients/python/tests \
  "the Python client tests"

# --- REST /act and openpi's WebSocket with the clients robots run (tests/transports) -------------
# openpi-client's WebsocketClientPolicy, requests + json-numpy (pinned: tests/transports/install.sh)
# against the built vla-server (~3 min). VLA_TRANSPORT_TESTS=auto (default) | require | off, as
# VLA_PYTHON_CLIENT.
venv_pytest "${VLA_TRANSPORT_TESTS:-auto}" transports \
  "${VLA_TRANSPORTS_VENV:-$HOME/.cache/vla-transports-venv}" tests/transports "the transport tests"

# --- The golden reference, regenerated (tests/golden/README.md) --------------------------------
golden_reference() {
  local reference="${VLA_REFERENCE:-auto}" rc=0
  if [[ "$reference" == off ]]; then
    step "golden regeneration skipped (VLA_REFERENCE=off)"
    return 0
  fi
  env_ready reference "$reference" "the golden reference environment" || rc=$?
  [[ $rc -eq 2 ]] && return 0
  [[ $rc -ne 0 ]] && return 1
  local ref_py="${VLA_REFERENCE_VENV:-$HOME/.cache/vla-reference-venv}/bin/python"
  step "unit tests of make_golden.py's helpers"
  timeout 300 "$ref_py" -m unittest tests/golden/test_make_golden_helpers.py
  local regen
  regen="$(cd "$BUILD_DIR" && pwd)/golden-regen"
  step "tests/golden/regenerate.sh $regen"
  timeout 900 tests/golden/regenerate.sh "$regen" "$ref_py" || rc=$?
  case $rc in
    0) ;;  # byte-identical to the committed files
    3) step "other library versions than the committed files: the golden tests decide" ;;
    *) echo "test.sh: golden regeneration failed or differs (status $rc)"; return 1 ;;
  esac
  step "golden tests on the regenerated files (VLA_GOLDEN_DATA=$regen)"
  VLA_GOLDEN_DATA="$regen" timeout 600 "$BUILD_DIR/bin/vla_golden_tests"
  VLA_GOLDEN_DATA="$regen" timeout 600 "$BUILD_DIR/bin/vla_engine_tests" \
    --gtest_filter='Llama2TokenizerTest.GoldenCasePromptIdsMatchTheEnginesPromptPath'
}
golden_reference
step "done"
