#!/usr/bin/env bash
# Configures and builds the project. CI (deploy/test.sh) and the container image's build stage
# (Dockerfile) both build through this script, so CI exercises the image's build. Arguments are
# passed on to the cmake configure step (the Dockerfile passes -DVLA_BUILD_TESTS=OFF).
#
# Environment: BUILD_DIR (default build), JOBS (default nproc), VLA_CUDA (AUTO: the CUDA backend
# when nvcc is found | ON: required | OFF; default AUTO). Each step is bounded by timeout.
set -euo pipefail
cd "$(dirname "$0")/.."
say() { echo "== build.sh [$(date -u +%H:%M:%S)]: $*"; }
BUILD_DIR="${BUILD_DIR:-build}"
JOBS="${JOBS:-$(nproc)}"
say "configure $BUILD_DIR (VLA_CUDA=${VLA_CUDA:-AUTO}${*:+ $*})"
timeout 600 cmake -S . -B "$BUILD_DIR" -DCMAKE_BUILD_TYPE=Release -DVLA_CUDA="${VLA_CUDA:-AUTO}" "$@"
say "build $BUILD_DIR (-j $JOBS)"
timeout 2400 cmake --build "$BUILD_DIR" -j "$JOBS"
