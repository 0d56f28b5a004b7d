# Sourced by the scripts that make a pinned Python environment (tests/golden/install-reference.sh,
# clients/python/install.sh). Defines one function:
#
#   pinned_venv VENV PYTHON REQUIREMENTS STAMP EXTRA PROBE PIP_TIMEOUT_S
#
# Makes (or keeps) VENV, a `--system-site-packages` venv on PYTHON (Debian's packages stay
# visible), with REQUIREMENTS installed as exact pins (`--no-deps --only-binary=:all:`). The
# file VENV/STAMP holds the requirements' sha256 plus EXTRA: when it matches, nothing is done.
# Exits 75 when the package index pip is configured with is unreachable (PROBE: a package name
# pip looks up there with `pip index versions`), 1 when pip fails otherwise. Needs a `say`
# function in the caller.
pinned_venv() {
  local venv=$1 py=$2 req=$3 stamp="$1/$4" extra=$5 probe=$6 pip_timeout=$7
  local stamp_want
  stamp_want="$(sha256sum "$req" | cut -d' ' -f1)${extra:+ $extra}"
  if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$stamp_want" ]]; then
    say "venv present at $venv (pins unchanged)"
    return 0
  fi
  if [[ ! -x "$venv/bin/python" ]] || ! "$venv/bin/python" -c 'import sys; assert sys.base_prefix == "/usr"' 2>/dev/null; then
    rm -rf "$venv"
    say "python3 -m venv --system-site-packages $venv"
    mkdir -p "$(dirname "$venv")"
    "$py" -m venv --system-site-packages "$venv"
  fi
  say "pip install --no-deps -r $req"
  if ! timeout "$pip_timeout" "$venv/bin/python" -m pip install --disable-pip-version-check \
      --no-input --no-deps --only-binary=:all: --timeout 60 --retries 2 -r "$req"; then
    # Whether the index pip is configured with (pip.conf, PIP_INDEX_URL: a mirror too) answers.
    if ! timeout 60 "$venv/bin/python" -m pip index versions --disable-pip-version-check \
        --no-input --timeout 20 --retries 1 "$probe" >/dev/null 2>&1; then
      say "the package index is not reachable"
      exit 75
    fi
    say "pip install failed"
    exit 1
  fi
  echo "$stamp_want" >"$stamp"
}
