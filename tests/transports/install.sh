#!/usr/bin/env bash
# Makes the venv of the transport tests (tests/transports): the Python client's environment
# (clients/python/install.sh: grpcio, protobuf, pytest and vla_client, for the gRPC side of the
# comparisons) plus the exact PyPI pins of requirements.txt here: the clients robots already run,
# openpi-client (WebSocket) and requests + json-numpy (OpenVLA's deploy.py REST /act), with
# their dependencies.
#
#   tests/transports/install.sh      prints the environment's python on its last line
#
# The venv lives in $VLA_TRANSPORTS_VENV (default ~/.cache/vla-transports-venv). Idempotent: each
# pin set is installed only when its requirements file changed. Exit status: 0 ready; 75 the
# Debian archive or PyPI cannot be reached; 1 anything else. Every network step is bounded.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${VLA_TRANSPORTS_VENV:-$HOME/.cache/vla-transports-venv}"
t0=$SECONDS
say() { echo "install-transports-venv: $*"; }
. "$repo/deploy/lib/pinned_venv.sh"

rc=0
VLA_PY_CLIENT_VENV="$venv" "$repo/clients/python/install.sh" || rc=$?
[[ $rc -eq 0 ]] || exit "$rc"
pinned_venv "$venv" /usr/bin/python3 "$here/requirements.txt" .vla-transports-stamp "" \
  openpi-client 600
"$venv/bin/python" -c '
import json_numpy, msgpack, numpy, openpi_client, requests, websockets, vla_client
from openpi_client import websocket_client_policy
print("install-transports-venv: ready: openpi-client (WebsocketClientPolicy), json-numpy %s, "
      "requests %s, msgpack %s, websockets %s, numpy %s, vla_client %s"
      % (json_numpy.__version__, requests.__version__, ".".join(map(str, msgpack.version)),
         websockets.__version__, numpy.__version__, vla_client.__version__))'
say "done in $((SECONDS - t0)) s"
echo "$venv/bin/python"
