# syntax=docker/dockerfile:1
# The OpenVLA policy server image (README, "Deploy"):
#
#   docker build -t vla-server .                               # CUDA backend (sm_90a + PTX)
#   docker build --build-arg VLA_CUDA=OFF -t vla-server:cpu .  # CPU only
#   docker run --gpus all -p 50051:50051 -p 9464:9464 vla-server            # embedded tiny model
#   docker run --gpus all -v /ckpt/openvla-7b:/models/openvla-7b:ro -p 50051:50051 -p 9464:9464 \
#     vla-server --model=/models/openvla-7b
#   docker run --gpus all -p 50051:50051 -p 8000:8000 -p 8001:8001 vla-server \
#     --http_listen=0.0.0.0:8000 --ws_listen=0.0.0.0:8001   # + deploy.py's /act, openpi's WebSocket
#
# The build stage runs the scripts CI runs: deploy/install-deps.sh, deploy/build.sh (the configure
# and build of deploy/test.sh) and deploy/docker/stage.sh (tests/deploy runs it on CI's build and
# serves from what it staged; tests/deploy also checks that these RUN lines call those scripts).
# The runtime stage holds the three binaries, the tiny model and the runtime libraries only: the
# Debian packages that own the libraries the binaries link (stage.sh lists them) and, for CUDA,
# NVIDIA's cuBLAS; the GPU driver comes from the host through the NVIDIA container runtime.

ARG BUILD_IMAGE=debian:bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

# --- build -----------------------------------------------------------------------------------
FROM ${BUILD_IMAGE} AS build
# ON: the CUDA backend (NVIDIA's CUDA toolkit from its Debian 12 apt repository) | OFF: CPU only.
ARG VLA_CUDA=ON
ARG CUDA_VERSION=13.0
# Extra cmake configure arguments, e.g. -DVLA_CUDA_GENCODE=... for other GPUs than Hopper.
ARG CMAKE_ARGS=""
ARG JOBS=""
WORKDIR /src
COPY deploy/install-deps.sh deploy/
RUN deploy/install-deps.sh && rm -rf /var/lib/apt/lists/*
COPY deploy/docker/install-cuda.sh deploy/docker/
RUN if [ "$VLA_CUDA" != OFF ]; then deploy/docker/install-cuda.sh "$CUDA_VERSION"; fi \
 && rm -rf /var/lib/apt/lists/*
COPY . .
RUN if [ "$VLA_CUDA" != OFF ]; then export CUDACXX="/usr/local/cuda-$CUDA_VERSION/bin/nvcc"; fi \
 && BUILD_DIR=/src/build VLA_CUDA="$VLA_CUDA" JOBS="${JOBS:-$(nproc)}" \
    deploy/build.sh -DVLA_BUILD_TESTS=OFF $CMAKE_ARGS \
 && deploy/docker/stage.sh /src/build /stage

# --- runtime ---------------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime
COPY --from=build /stage/ /
# ca-certificates first: NVIDIA's apt source (staged only for CUDA builds) is https.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ca-certificates \
 && if [ -f /opt/vla/apt/cuda-archive-keyring.gpg ]; then \
      cp /opt/vla/apt/cuda-archive-keyring.gpg /usr/share/keyrings/ \
      && cp /opt/vla/apt/cuda-*.list /etc/apt/sources.list.d/ && apt-get update; \
    fi \
 && xargs -a /opt/vla/runtime-packages.txt \
      env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
 && rm -rf /var/lib/apt/lists/* \
 && if ldd /opt/vla/bin/* | grep 'not found'; then exit 1; fi \
 && groupadd --system --gid 10001 vla \
 && useradd --system --uid 10001 --gid vla --home-dir /nonexistent --shell /usr/sbin/nologin vla
ENV PATH=/opt/vla/bin:$PATH \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
# Real checkpoints (HF OpenVLA format) are mounted here, read-only: --model=/models/NAME.
VOLUME ["/models"]
USER vla:vla
EXPOSE 50051 9464
# grpc.health.v1 on the gRPC port; a 7B checkpoint takes a while to load before the port opens.
# With --tls_cert on the server, override it with the probe's --tls_ca (mutual TLS: also
# --tls_cert/--tls_key); health checks need no bearer token.
HEALTHCHECK --interval=15s --timeout=5s --start-period=300s --retries=3 \
  CMD ["/opt/vla/bin/vla-health-probe", "--server=127.0.0.1:50051", "--timeout_s=4"]
# Flags after the image name are appended, and the last of a repeated flag wins: --model=DIR
# replaces the embedded tiny model. --device=auto takes the GPU when one is visible, else the CPU.
ENTRYPOINT ["/opt/vla/bin/vla-server", "--listen=0.0.0.0:50051", "--metrics_listen=0.0.0.0:9464", \
            "--model=/opt/vla/models/openvla-tiny"]
CMD []
