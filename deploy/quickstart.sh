#!/usr/bin/env bash
# The README's first command: installs, builds, makes the embedded tiny model (the build does
# it), starts vla-server on a free local port, runs one 20-step synthetic episode (a static
# camera, a moving gripper) through the C++ client with the default policy (InfoEntropy),
# prints actions and reuse figures, writes one overlay picture per step (which patches were
# reused, important, static) into $BUILD_DIR/quickstart-overlays, stops.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/install-deps.sh
BUILD_DIR="${BUILD_DIR:-build}"
cmake -S . -B "$BUILD_DIR" -DCMAKE_BUILD_TYPE=Release -DVLA_CUDA="${VLA_CUDA:-AUTO}" >/dev/null
cmake --build "$BUILD_DIR" -j "$(nproc)" --target vla-server vla-client vla_tiny_model
TMP="$(mktemp -d)"
trap 'kill "${SERVER_PID:-}" 2>/dev/null || true; rm -rf "$TMP"' EXIT
"$BUILD_DIR/bin/vla-server" --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 \
  --ready_file="$TMP/ready.json" 2>"$TMP/server.log" &
SERVER_PID=$!
for _ in $(seq 1 600); do
  [[ -s "$TMP/ready.json" ]] && break
  kill -0 "$SERVER_PID" 2>/dev/null || { cat "$TMP/server.log"; exit 1; }
  sleep 0.1
done
GRPC="$(sed -E 's/.*"grpc": "([^"]+)".*/\1/' "$TMP/ready.json")"
METRICS="$(sed -E 's/.*"metrics": "([^"]+)".*/\1/' "$TMP/ready.json")"
echo "quickstart: vla-server on $GRPC (metrics on http://$METRICS/metrics)"
"$BUILD_DIR/bin/vla-client" --server="$GRPC" episode --frames=synthetic \
  --instruction="pick up the black bowl and place it on the plate" --steps=20 \
  --unnorm_key=bridge_orig --overlay_dir="$BUILD_DIR/quickstart-overlays"
echo "quickstart: done"
