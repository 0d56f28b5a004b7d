#!/usr/bin/env bash
# The container image's CUDA toolkit (Dockerfile, build stage, when VLA_CUDA != OFF): NVIDIA's
# apt repository for Debian 12 (its cuda-keyring package), then the compiler, the CUDA runtime
# headers and cuBLAS — what the CUDA backend builds against (engine/CMakeLists.txt: the static
# cudart and cuBLASLt). Root only; needs network to developer.download.nvidia.com.
#
#   deploy/docker/install-cuda.sh [VERSION]     # VERSION: e.g. 13.0 (default)
set -euo pipefail
VERSION=${1:-13.0}
PKG_VERSION=${VERSION//./-}
KEYRING=https://developer.download.nvidia.com/compute/cuda/repos/debian12/x86_64/cuda-keyring_1.1-1_all.deb
export DEBIAN_FRONTEND=noninteractive
echo "install-cuda: NVIDIA's debian12 repository, CUDA $VERSION"
apt-get update -qq
apt-get install -y -qq --no-install-recommends ca-certificates curl
curl -fsSL --retry 3 -o /tmp/cuda-keyring.deb "$KEYRING"
dpkg -i /tmp/cuda-keyring.deb
rm /tmp/cuda-keyring.deb
apt-get update -qq
apt-get install -y -qq --no-install-recommends "cuda-minimal-build-$PKG_VERSION" \
  "libcublas-dev-$PKG_VERSION"
"/usr/local/cuda-$VERSION/bin/nvcc" --version | tail -2
