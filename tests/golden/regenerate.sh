#!/usr/bin/env bash
# Regenerates the golden files with the pinned reference environment and compares them with the
# committed ones (tests/golden/data/):
#
#   tests/golden/regenerate.sh OUT_DIR [PYTHON]
#
# writes OUT_DIR/v2/... and OUT_DIR/openvla7b_manifest.json (the layout of tests/golden/data, so
# that VLA_GOLDEN_DATA=OUT_DIR runs the C++ tests on them). PYTHON defaults to the environment
# of tests/golden/install-reference.sh.
#
# The generator is deterministic for given library versions (one thread, fixed CPU kernels), so:
# exit 0 when every file is byte-identical to the committed one; exit 1 when a file differs
# although the regenerated files record the same versions (torch, timm, transformers, ...) as
# the committed ones, or on any error; exit 3 when files differ and the versions differ too
# (another stack: the caller then runs the C++ golden tests on OUT_DIR instead).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
committed="$here/data"
out="${1:?usage: regenerate.sh OUT_DIR [PYTHON]}"
py="${2:-${VLA_REFERENCE_VENV:-$HOME/.cache/vla-reference-venv}/bin/python}"
say() { echo "regenerate: $*"; }

rm -rf "$out"
mkdir -p "$out"
say "$py tests/golden/make_golden.py --out $out/v2 --manifest $out/openvla7b_manifest.json"
t0=$SECONDS
if ! timeout 600 "$py" "$here/make_golden.py" --out "$out/v2" \
    --manifest "$out/openvla7b_manifest.json" >"$out/make_golden.log" 2>&1; then
  tail -n 30 "$out/make_golden.log"
  say "make_golden.py failed (log: $out/make_golden.log)"
  exit 1
fi
grep -E '^== done|TOTAL parameters|tokenizer ==|batched tokens' "$out/make_golden.log" | sed 's/^ */  /'
say "generated in $((SECONDS - t0)) s"

differ=()
while IFS= read -r f; do
  if [[ ! -f "$out/$f" ]] || ! cmp -s "$committed/$f" "$out/$f"; then differ+=("$f"); fi
done < <(cd "$committed" && find v2 openvla7b_manifest.json -type f | sort)
while IFS= read -r f; do
  [[ -f "$committed/$f" ]] || differ+=("$f (new)")
done < <(cd "$out" && find v2 openvla7b_manifest.json -type f | sort)

if [[ ${#differ[@]} -eq 0 ]]; then
  say "all $(cd "$committed" && find v2 openvla7b_manifest.json -type f | wc -l) files byte-identical to the committed ones"
  exit 0
fi
say "differ from the committed files: ${differ[*]}"
versions() { "$py" -c 'import json,sys; d=json.load(open(sys.argv[1])); print(json.dumps([d["versions"], d.get("cpu_numerics")], sort_keys=True))' "$1"; }
was="$(versions "$committed/v2/cases.json")"
now="$(versions "$out/v2/cases.json")"
if [[ "$was" == "$now" ]]; then
  say "same library versions and CPU settings as the committed files, yet different bytes:"
  say "  $now"
  say "the generator is not deterministic here (or the committed files are stale)"
  exit 1
fi
say "other library versions than the committed files:"
say "  committed:   $was"
say "  regenerated: $now"
exit 3
