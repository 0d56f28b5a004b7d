#!/usr/bin/env bash
# Makes the environment that runs tests/golden/make_golden.py: Debian bookworm's PyTorch (CPU)
# and friends through apt, and a virtual environment on /usr/bin/python3 with
# --system-site-packages holding the exact PyPI pins of requirements-reference.txt (timm,
# transformers, tokenizers, safetensors, accelerate and what they import).
#
#   tests/golden/install-reference.sh        prints the environment's python on its last line
#
# The environment lives in $VLA_REFERENCE_VENV (default ~/.cache/vla-reference-venv): outside
# the repository, so that it neither travels with the working tree nor goes with `rm -rf build`,
# and is shared by every checkout. Idempotent: when the Debian packages are present and the
# venv's stamp matches the pins, it only checks the imports (a second or two).
#
# Exit status: 0 ready; 75 the Debian archive or PyPI cannot be reached (nothing is broken,
# the caller may skip regeneration); 1 anything else. Every network step is bounded by timeout.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
req="$here/requirements-reference.txt"
venv="${VLA_REFERENCE_VENV:-$HOME/.cache/vla-reference-venv}"
py=/usr/bin/python3
t0=$SECONDS
say() { echo "install-reference: $*"; }
. "$here/../../deploy/lib/pinned_venv.sh"

DEB_PACKAGES=(
  python3 python3-venv python3-torch python3-torchvision python3-numpy python3-pil
  python3-yaml python3-psutil python3-requests python3-typing-extensions
)

# --- 1. Debian packages ------------------------------------------------------------------------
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
  if ! timeout 300 $SUDO apt-get update -qq; then
    say "apt-get update failed: the Debian archive is not reachable"
    exit 75
  fi
  if ! timeout 900 $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"; then
    # a download failure is the common cause; apt prints it
    say "apt-get install failed"
    exit 75
  fi
else
  say "Debian packages present: ${DEB_PACKAGES[*]}"
fi
if ! deb_torch="$("$py" -c 'import torch; x = torch.ones(3); assert float(x @ x) == 3.0; print(torch.__version__)')"; then
  say "Debian's python3-torch does not import or compute on this machine (see above)"
  exit 1
fi
say "Debian torch $deb_torch ($py $("$py" -c 'import platform; print(platform.python_version())'))"

# --- 2. virtual environment with the PyPI pins -------------------------------------------------
pinned_venv "$venv" "$py" "$req" .vla-reference-stamp "torch=$deb_torch" timm 900

# --- 3. check: every pin installed, every library imports, torch is Debian's ------------------
"$venv/bin/python" - "$req" <<'PY'
import importlib.metadata as md, re, sys
bad = []
for line in open(sys.argv[1]):
    line = line.split("#", 1)[0].strip()
    if not line:
        continue
    name, want = re.fullmatch(r"([A-Za-z0-9_.-]+)==(\S+)", line).groups()
    got = md.version(name)
    if got != want:
        bad.append(f"{name} {got} (pinned {want})")
if bad:
    sys.exit("install-reference: not as pinned: " + ", ".join(bad))
import torch, torchvision, timm, transformers, tokenizers, safetensors, accelerate, numpy, PIL
assert torch.__file__.startswith("/usr/lib/python3/dist-packages/"), torch.__file__
print("install-reference: ready: " + ", ".join(
    f"{m.__name__} {m.__version__}" for m in
    (torch, torchvision, timm, transformers, tokenizers, safetensors, accelerate, numpy, PIL)))
PY
say "done in $((SECONDS - t0)) s"
echo "$venv/bin/python"
