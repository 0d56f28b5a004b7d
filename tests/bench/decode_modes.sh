#!/usr/bin/env bash
# Decode passes per step and step time by decode mode, through the real server and client:
#
#   tests/bench/decode_modes.sh [BUILD_DIR] [STEPS] [DEVICE]
#
# Starts vla-server (embedded tiny model, DEVICE default cpu) on ephemeral loopback ports and runs
# the same episode once per mode (greedy, verify, verify_in_prefill, relaxed) on the synthetic
# scene and on opencv-doc's static-camera vtest.avi, with reuse off (policy none) and on
# (infoentropy). Prints a Markdown table: mean / p90 decode passes, accepted draft tokens,
# mean server-side decode and total ms per step, and tokens equal to greedy's (same frames).
# With random weights the acceptance is only a proxy for the real model's.
set -euo pipefail
cd "$(dirname "$0")/../.."
BUILD_DIR=${1:-build}
STEPS=${2:-20}
DEVICE=${3:-cpu}
VIDEO=${VLA_VTEST_AVI:-/usr/share/doc/opencv-doc/examples/data/vtest.avi}
TMP=$(mktemp -d)
trap 'kill "$SERVER" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$TMP"' EXIT
"$BUILD_DIR/bin/vla-server" --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 --device="$DEVICE" \
  --ready_file="$TMP/ready.json" 2>"$TMP/server.log" &
SERVER=$!
for _ in $(seq 1 300); do [[ -s "$TMP/ready.json" ]] && break; sleep 0.1; done
[[ -s "$TMP/ready.json" ]] || { cat "$TMP/server.log"; exit 1; }
ADDR=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["grpc"])' "$TMP/ready.json")
for frames in synthetic "$VIDEO"; do
  [[ "$frames" != synthetic && ! -f "$frames" ]] && { echo "no $frames: skipped" >&2; continue; }
  for policy in none infoentropy; do
    for mode in greedy verify verify_in_prefill relaxed; do
      timeout 900 "$BUILD_DIR/bin/vla-client" --server="$ADDR" episode --frames="$frames" \
        --steps="$STEPS" --json --policy="$policy" --decode_mode="$mode" \
        --instruction="put the cup on the plate" --unnorm_key=bridge_orig >"$TMP/$(basename "$frames").$policy.$mode.jsonl"
    done
  done
done
python3 - "$TMP" "$STEPS" <<'PY'
import glob, json, os, statistics, sys
tmp, steps = sys.argv[1], int(sys.argv[2])
def load(p): return [json.loads(l) for l in open(p) if l.strip()]
print(f"| frames | policy | mode | passes mean | passes p90 | accepted mean | decode ms | total ms | tokens = greedy |")
print("|---|---|---|---|---|---|---|---|---|")
for path in sorted(glob.glob(os.path.join(tmp, "*.jsonl"))):
    frames, policy, mode = os.path.basename(path)[:-6].rsplit(".", 2)
    rows = load(path)
    greedy = load(os.path.join(tmp, f"{frames}.{policy}.greedy.jsonl"))
    p = sorted(r["decode_passes"] for r in rows)
    same = sum(r["tokens"] == g["tokens"] for r, g in zip(rows, greedy))
    dec = statistics.mean(r["durations_ms"].get("decode", 0) for r in rows)
    tot = statistics.mean(r["durations_ms"].get("total", 0) for r in rows)
    acc = statistics.mean(r["draft_tokens_accepted"] for r in rows)
    print(f"| {frames} | {policy} | {mode} | {statistics.mean(p):.2f} | {p[int(0.9 * (len(p) - 1))]} "
          f"| {acc:.2f} | {dec:.1f} | {tot:.1f} | {same}/{len(rows)} |")
PY
