#!/usr/bin/env bash
# Makes the Python client's environment: a venv on /usr/bin/python3 with
# --system-site-packages (Debian's numpy and Pillow) holding the exact PyPI pins of
# requirements.txt (grpcio, grpcio-tools, protobuf, pytest), then installs this package into
# it (a wheel built from a copy of clients/python; the gRPC stubs are generated from
# proto/vla/v1/policy.proto by setup.py at that build).
#
#   clients/python/install.sh      prints the environment's python on its last line
#
# The venv lives in $VLA_PY_CLIENT_VENV (default ~/.cache/vla-python-client-venv). Idempotent:
# the pins are installed only when requirements.txt changed; the package is rebuilt each run
# (a few seconds). Exit status: 0 ready; 75 the Debian archive or PyPI cannot be reached;
# 1 anything else. Every network step is bounded by timeout.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
req="$here/requirements.txt"
venv="${VLA_PY_CLIENT_VENV:-$HOME/.cache/vla-python-client-venv}"
py=/usr/bin/python3
t0=$SECONDS
say() { echo "install-python-client: $*"; }
. "$repo/deploy/lib/pinned_venv.sh"

DEB_PACKAGES=(python3 python3-venv python3-numpy python3-pil)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [[ ${#missing[@]} -gt 0 ]]; then
  SUDO=""
  if [[ "$(id -u)" -ne 0 ]]; then
    command -v sudo >/dev/null 2>&1 || { say "need root or sudo to install ${missing[*]}"; exit 1; }
    SUDO="sudo"
  fi
  say "apt-get install ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  timeout 300 $SUDO apt-get update -qq || { say "the Debian archive is not reachable"; exit 75; }
  timeout 600 $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" \
    || { say "apt-get install failed"; exit 75; }
fi

pinned_venv "$venv" "$py" "$req" .vla-python-client-stamp "" grpcio 600

# Build from a copy, so that the checkout gets no build/ or *.egg-info.
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp -r "$here" "$tmp/src"
rm -rf "$tmp/src/build" "$tmp/src"/*.egg-info
say "pip install clients/python (stubs from proto/vla/v1/policy.proto)"
VLA_PROTO_DIR="$repo/proto" timeout 300 "$venv/bin/python" -m pip install \
  --disable-pip-version-check --no-input --no-deps --no-build-isolation --force-reinstall \
  --quiet "$tmp/src"
(cd "$tmp" && "$venv/bin/python" -c '
import grpc, google.protobuf, numpy, PIL, pytest, vla_client
from vla_client._gen import policy_pb2
assert policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name == "vla.v1.PolicyService"
print("install-python-client: ready: vla_client %s, grpcio %s, protobuf %s, numpy %s, Pillow %s, pytest %s"
      % (vla_client.__version__, grpc.__version__, google.protobuf.__version__,
         numpy.__version__, PIL.__version__, pytest.__version__))')
say "done in $((SECONDS - t0)) s"
echo "$venv/bin/python"
