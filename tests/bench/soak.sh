#!/usr/bin/env bash
# Soak benchmark (issue 13, item 7): one vla-server (the embedded tiny model unless MODEL is
# set) takes ROUNDS rounds of vla-loadgen, each SESSIONS concurrent episodes of STEPS steps
# (default 20 x 64 x 8 = 10,240 steps, 1,280 sessions started and ended), the rounds cycling
# through POLICIES. A sampler reads the server's VmRSS / RssAnon / RssFile from
# /proc/PID/status every SAMPLE_S seconds, and each round's end (every session ended) is
# sampled too, with the server's vla_sessions_active and vla_kv_cache_bytes{state="used"}.
# tests/bench/soak_report.py then reports, after the first WARMUP_ROUNDS rounds, how far the
# round-end RSS and the in-round peak RSS move (±TOLERANCE_PCT, default 2 %).
#
#   tests/bench/soak.sh                        # the benchmark (~30 min on an idle 2-core CPU)
#   ROUNDS=3 SESSIONS=4 STEPS=2 tests/bench/soak.sh   # a smoke run
#
# Environment: BUILD_DIR (build), OUT (BUILD_DIR/soak-DATE), SESSIONS, STEPS, ROUNDS,
# WARMUP_ROUNDS (4), SAMPLE_S (1), POLICIES (default,vla_cache,fastv,none), TOLERANCE_PCT (2),
# SERVER_FLAGS (extra vla-server flags), ROUND_TIMEOUT_S (3600), RPC_TIMEOUT_S (600),
# MAX_GROWTH_PCT (judge "bounded growth" instead of ±TOLERANCE_PCT: the short CI form), ENFORCE=1
# (exit 1 when not flat / not bounded).
# Writes OUT/rss.tsv, OUT/rounds.tsv, OUT/round-N.json (vla-loadgen reports), OUT/soak.json.
set -euo pipefail
cd "$(dirname "$0")/../.."

BUILD_DIR="${BUILD_DIR:-build}"
SESSIONS="${SESSIONS:-64}"
STEPS="${STEPS:-8}"
ROUNDS="${ROUNDS:-20}"
WARMUP_ROUNDS="${WARMUP_ROUNDS:-4}"
SAMPLE_S="${SAMPLE_S:-1}"
POLICIES="${POLICIES:-default,vla_cache,fastv,none}"
TOLERANCE_PCT="${TOLERANCE_PCT:-2}"
ROUND_TIMEOUT_S="${ROUND_TIMEOUT_S:-3600}"
# A Step waits behind the other sessions' (~SESSIONS / throughput s): a generous per-RPC deadline.
RPC_TIMEOUT_S="${RPC_TIMEOUT_S:-600}"
OUT="${OUT:-$BUILD_DIR/soak-$(date -u +%Y%m%dT%H%M%SZ)}"
SERVER="$BUILD_DIR/bin/vla-server"
LOADGEN="$BUILD_DIR/bin/vla-loadgen"
for b in "$SERVER" "$LOADGEN"; do
  [[ -x "$b" ]] || { echo "soak.sh: $b is missing: build vla-server and vla-loadgen" >&2; exit 2; }
done
mkdir -p "$OUT"
rm -f "$OUT/ready.json"
say() { echo "== soak.sh [$(date -u +%H:%M:%S)]: $*"; }

server_args=(--listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 --ready_file="$OUT/ready.json")
[[ -n "${MODEL:-}" ]] && server_args+=(--model="$MODEL")
# shellcheck disable=SC2206
[[ -n "${SERVER_FLAGS:-}" ]] && server_args+=($SERVER_FLAGS)
"$SERVER" "${server_args[@]}" >"$OUT/server.out" 2>"$OUT/server.err" &
server_pid=$!
sampler_pid=""
cleanup() {
  [[ -n "$sampler_pid" ]] && kill "$sampler_pid" 2>/dev/null || true
  if kill -0 "$server_pid" 2>/dev/null; then
    kill -TERM "$server_pid" 2>/dev/null || true
    timeout 30 tail --pid="$server_pid" -f /dev/null || kill -KILL "$server_pid" 2>/dev/null || true
  fi
}
trap cleanup EXIT

for _ in $(seq 600); do
  [[ -s "$OUT/ready.json" ]] && break
  kill -0 "$server_pid" 2>/dev/null || { echo "soak.sh: vla-server exited" >&2; cat "$OUT/server.err" >&2; exit 1; }
  sleep 0.1
done
[[ -s "$OUT/ready.json" ]] || { echo "soak.sh: vla-server not ready in 60 s" >&2; exit 1; }
read -r grpc metrics < <(python3 -c 'import json,sys; j=json.load(open(sys.argv[1])); print(j["grpc"], j["metrics"])' "$OUT/ready.json")
say "vla-server pid $server_pid on $grpc (metrics $metrics); $ROUNDS rounds x $SESSIONS sessions x $STEPS steps, policies $POLICIES"

# One line: unix time, VmRSS, RssAnon, RssFile (kB).
rss_line() {
  awk -v t="$(date +%s.%N)" '/^VmRSS:/{r=$2} /^RssAnon:/{a=$2} /^RssFile:/{f=$2}
    END{if (r != "") printf "%s\t%s\t%s\t%s\n", t, r, a, f}' "/proc/$server_pid/status"
}
echo -e "time_s\tvmrss_kb\trss_anon_kb\trss_file_kb" >"$OUT/rss.tsv"
(
  while kill -0 "$server_pid" 2>/dev/null; do
    rss_line >>"$OUT/rss.tsv" || true
    sleep "$SAMPLE_S"
  done
) &
sampler_pid=$!

# The server's vla_sessions_active and vla_kv_cache_bytes{state="used"}.
server_gauges() {
  python3 - "$metrics" <<'EOF'
import sys, urllib.request
text = urllib.request.urlopen("http://%s/metrics" % sys.argv[1], timeout=10).read().decode()
vals = {}
for line in text.splitlines():
    if line.startswith("vla_sessions_active "):
        vals["active"] = line.split()[1]
    if line.startswith('vla_kv_cache_bytes{state="used"}'):
        vals["kv"] = line.split()[1]
print(vals.get("active", "nan"), vals.get("kv", "nan"))
EOF
}

IFS=, read -r -a policy_list <<<"$POLICIES"
echo -e "round\tpolicy\tsteps_total\tend_time_s\tvmrss_kb\trss_anon_kb\trss_file_kb\tsessions_active\tkv_used_bytes\tround_wall_s\tsteps_ok\terrors" >"$OUT/rounds.tsv"
steps_total=0
start_rss="$(rss_line)"
echo -e "0\t-\t0\t$(cut -f1 <<<"$start_rss")\t$(cut -f2- <<<"$start_rss")\t0\t0\t0\t0\t0" >>"$OUT/rounds.tsv"
for round in $(seq 1 "$ROUNDS"); do
  policy="${policy_list[$(((round - 1) % ${#policy_list[@]}))]}"
  rc=0
  timeout "$ROUND_TIMEOUT_S" "$LOADGEN" --server="$grpc" --sessions="$SESSIONS" --steps="$STEPS" \
    --policy="$policy" --unnorm_key=bridge_orig --progress=false --deadline_s="$ROUND_TIMEOUT_S" \
    --timeout_s="$RPC_TIMEOUT_S" \
    --json="$OUT/round-$round.json" >"$OUT/round-$round.out" 2>&1 || rc=$?
  read -r steps_ok errors wall < <(python3 -c 'import json,sys; j=json.load(open(sys.argv[1])); print(j["steps_ok"], j["errors"]["total"], round(j["wall_s"], 2))' "$OUT/round-$round.json" 2>/dev/null || echo "0 -1 0")
  steps_total=$((steps_total + steps_ok))
  read -r active kv < <(server_gauges)
  line="$(rss_line)"
  echo -e "$round\t$policy\t$steps_total\t$(cut -f1 <<<"$line")\t$(cut -f2- <<<"$line")\t$active\t$kv\t$wall\t$steps_ok\t$errors" >>"$OUT/rounds.tsv"
  say "round $round/$ROUNDS ($policy): $steps_ok steps in $wall s, errors $errors, loadgen exit $rc; VmRSS $(cut -f2 <<<"$line") kB, sessions active $active"
  if [[ $rc -ne 0 ]]; then
    echo "soak.sh: vla-loadgen failed in round $round (exit $rc):" >&2
    tail -20 "$OUT/round-$round.out" >&2
    exit 1
  fi
done
kill "$sampler_pid" 2>/dev/null || true
wait "$sampler_pid" 2>/dev/null || true
sampler_pid=""

report_rc=0
report_args=(--warmup_rounds="$WARMUP_ROUNDS" --tolerance_pct="$TOLERANCE_PCT")
[[ -n "${MAX_GROWTH_PCT:-}" ]] && report_args+=(--max_growth_pct="$MAX_GROWTH_PCT")
python3 tests/bench/soak_report.py "$OUT" "${report_args[@]}" || report_rc=$?
if [[ $report_rc -ne 0 && "${ENFORCE:-0}" == 1 ]]; then exit 1; fi
[[ $report_rc -le 1 ]] || exit "$report_rc"
exit 0
