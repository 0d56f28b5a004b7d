#!/usr/bin/env bash
# Installs every Debian package the build, the tests and the quickstart need.
# Idempotent: packages already present are skipped by apt. Works as root or through sudo.
set -euo pipefail

PACKAGES=(
  build-essential cmake pkg-config git ca-certificates
  libgrpc++-dev libgrpc-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  libabsl-dev
  libopencv-core-dev libopencv-imgproc-dev libopencv-imgcodecs-dev libopencv-videoio-dev
  prometheus-cpp-dev
  libgtest-dev libgmock-dev
  clang libclang-rt-dev llvm  # tests/sanitize, tests/fuzz: sanitizer + libFuzzer runtimes, llvm-symbolizer
  lld  # the linker of every build (CMakeLists.txt: 10x faster than GNU ld on the test binaries)
  opencv-doc  # examples/data/vtest.avi: the static-camera video of the e2e policy tests
  libsentencepiece-dev sentencepiece
  nlohmann-json3-dev
  libopenblas-dev
  zlib1g-dev libssl-dev libc-ares-dev libre2-dev
  curl
  openssl  # tests/e2e/make_test_pki.sh: the throwaway PKI of the security tests
  prometheus  # promtool + a real Prometheus for tests/deploy (scrape, rules, config checks)
  python3 python3-yaml  # tests/deploy/test_deploy.py
  nginx  # deploy/nginx: the session-affinity gRPC proxy of tests/e2e/nginx_affinity_e2e_test.cc
  libboost-dev libmsgpack-cxx-dev  # server/http: Boost.Beast/Asio (REST + WebSocket), msgpack-cxx
)

SUDO=""
if [[ "$(id -u)" -ne 0 ]]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "install-deps: need root or sudo to install packages" >&2; exit 1
  fi
fi

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [[ ${#missing[@]} -eq 0 ]]; then
  echo "install-deps: all ${#PACKAGES[@]} packages present"
  exit 0
fi

echo "install-deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
echo "install-deps: done"
