#!/usr/bin/env bash
# Runs THERE: the GPU machine (bare Ubuntu 24.04, one H100, no network), in the repository root,
# with .gpu-stage/ carried (made here by deploy/gpu/prepare.sh). One call does everything:
#
#   bash deploy/gpu/run-on-gpu.sh            # the lead's call; carry=[".gpu-stage"]
#
# Steps (each bounded by `timeout`; a failing step never stops the next; all within BUDGET s):
#   unpack  the bundle into build-gpu/ (binaries, tiny model, runtime closure of shared libs)
#   env     nvidia-smi, driver/CUDA libraries found, `ldd` of every binary (missing libs)
#   ops     vla_ops_tests (CUDA against CPU, every op)
#   model_kernels  the whole-model CUDA-vs-CPU tests with each kernel choice reverted in turn
#   golden  vla_golden_tests (the golden cases, on CUDA where the tests do so)
#   bench   vla-bench --device=cuda at batch 1, 8, 16, 32, with and without reuse (InfoEntropy)
#   ablation  greedy full-recompute passes with one kernel choice reverted at a time, and all of
#             them reverted (the landed kernels of 3289a7a: per-row attention, one decode block per
#             head, norms and SiLU.mul apart), with measured cuBLASLt algorithms, and without CUDA graphs: the
#             baseline of every change, measured in the same run (bench.json "ablation")
#   anchor  python3 tests/bench/torch_anchor.py (timm + transformers, dynamic and static cache)
#   episode vla-server --device=cuda on the embedded tiny model + vla-client episode --json
#   device_fault  vla-server --debug_inject_fault=device_lost@2: UNAVAILABLE, exit status 3
#   loadgen vla-loadgen, 32 sessions x 10 steps (none, InfoEntropy; isolation checked) against
#           vla-server at OpenVLA-7B shapes with random weights (merged into bench.json)
#   profile ncu: every kernel's duration in one eager batch-1 step, grouped (tests/bench/ncu_summary.py)
#   sanitizer  compute-sanitizer (memcheck) on vla_ops_tests, then on vla_golden_tests if time
#              is left; meanwhile the CPU-side unit/selection/server/e2e tests run normally
#
# Results, under $OUT (at most 8 files come back): summary.txt, run.log (every step's output,
# long logs cut in the middle), env.txt, tests.json (every gtest binary's JSON report plus
# counts), bench.json, torch_anchor.json, episode.json (the client's JSON lines).
#
# Environment knobs: BUDGET (default 560 s for the whole script), BENCH_STEPS (10),
# BENCH_BATCHES (1,8,16,32), BENCH_REUSE (none,infoentropy), ANCHOR_BATCHES (1,8,16,32),
# SERVER_DEVICE (cuda; cpu for a dry run without a GPU),
# SKIP (space-separated step names to skip, e.g. "anchor sanitizer").
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT" || exit 2
OUT=${OUT:-$ROOT/gpu-out}
mkdir -p "$OUT"
BUDGET=${BUDGET:-560}
BENCH_STEPS=${BENCH_STEPS:-10}
BENCH_BATCHES=${BENCH_BATCHES:-1,8,16,32}
BENCH_REUSE=${BENCH_REUSE:-none,infoentropy}
BENCH_DECODE=${BENCH_DECODE:-greedy,verify,verify_prefill}
BENCH_HOLD=${BENCH_HOLD:-256}
ANCHOR_BATCHES=${ANCHOR_BATCHES:-1,8,16,32}
SKIP=" ${SKIP:-} "
T0=$SECONDS
WORK=$(mktemp -d /tmp/vla-gpu.XXXXXX)
mkdir -p "$WORK/logs" "$WORK/gtest"
LOG="$OUT/run.log"
SUMMARY="$OUT/summary.txt"
ENVF="$OUT/env.txt"
BIN="$ROOT/build-gpu/bin"
: >"$LOG"
: >"$SUMMARY"
export GTEST_COLOR=no

elapsed() { echo $((SECONDS - T0)); }
remaining() { echo $((BUDGET - (SECONDS - T0))); }
note() { echo "[$(elapsed)s] $*" | tee -a "$LOG"; }

# Appends a step's log to run.log, cut to its first 300 and last 900 lines when longer.
append_log() {
  local name=$1 f=$2 n
  n=$(wc -l <"$f")
  {
    echo "================================================================ $name ($n lines)"
    if ((n > 1200)); then
      head -n 300 "$f"; echo "... [$((n - 1200)) lines cut] ..."; tail -n 900 "$f"
    else
      cat "$f"
    fi
  } >>"$LOG"
}

# run_step NAME LIMIT_S CMD...: runs CMD with a timeout of min(LIMIT_S, time left - 20 s).
run_step() {
  local name=$1 limit=$2
  shift 2
  local left=$(( $(remaining) - 20 ))
  if [[ "$SKIP" == *" $name "* ]]; then
    echo "$name: skipped (SKIP)" >>"$SUMMARY"; note "$name: skipped (SKIP)"; return 0
  fi
  ((limit > left)) && limit=$left
  if ((limit < 10)); then
    echo "$name: skipped (no time left)" >>"$SUMMARY"; note "$name: skipped (no time left)"
    return 0
  fi
  note "$name: start (limit ${limit}s)"
  local t=$SECONDS rc
  # bash -c: the command may be one of the exported shell functions below. timeout signals
  # the whole process group, so a server started by a step ends with it.
  timeout -k 10 "$limit" bash -c '"$@"' step "$@" >"$WORK/logs/$name.log" 2>&1
  rc=$?
  local status=ok
  ((rc != 0)) && status="FAILED rc=$rc"
  ((rc == 124 || rc == 137)) && status="TIMEOUT after ${limit}s"
  echo "$name: $status ($((SECONDS - t))s)" >>"$SUMMARY"
  note "$name: $status ($((SECONDS - t))s)"
  append_log "$name" "$WORK/logs/$name.log"
  return $rc
}

# --- unpack -------------------------------------------------------------------------------------
if [[ ! -f .gpu-stage/bundle.tar.xz ]]; then
  note "no .gpu-stage/bundle.tar.xz: run deploy/gpu/prepare.sh here and pass carry=[\".gpu-stage\"]"
  exit 2
fi
note "unpacking .gpu-stage/bundle.tar.xz"
rm -rf build-gpu/bin build-gpu/lib build-gpu/lib-fallback build-gpu/models build-gpu/data
tar -C "$ROOT" -xJf .gpu-stage/bundle.tar.xz || { note "unpack failed"; exit 2; }
# The tests read the source/binary dirs compiled in at prepare time: make that path this tree.
SRC_DIR=$(sed -n 's/^source dir compiled in: //p' build-gpu/manifest.txt)
if [[ -n "$SRC_DIR" && "$SRC_DIR" != "$ROOT" ]]; then
  if [[ ! -e "$SRC_DIR" ]]; then
    mkdir -p "$(dirname "$SRC_DIR")" && ln -s "$ROOT" "$SRC_DIR" && note "linked $SRC_DIR -> $ROOT"
  elif [[ "$(cd "$SRC_DIR" && pwd -P)" != "$(pwd -P)" ]]; then
    note "WARNING: $SRC_DIR exists and is not this tree; tests may read the wrong files"
  fi
fi

# --- libraries ----------------------------------------------------------------------------------
# Our binaries get the carried closure first; CUDA's libraries come from the machine. Python
# (the anchor) runs without any of this.
find_lib_dir() {  # soname -> directory holding it ("" when ldconfig already knows it)
  local so=$1
  ldconfig -p 2>/dev/null | grep -q "[[:space:]]$so " && return 0
  local d
  for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib /usr/local/cuda-13*/lib64 \
           /usr/local/nvidia/lib64 /usr/local/nvidia/lib /usr/lib/x86_64-linux-gnu; do
    [[ -e "$d/$so" ]] && { echo "$d"; return 0; }
  done
  local f
  f=$(timeout 30 find / -xdev \( -path /proc -o -path /sys \) -prune -o -name "$so" -print 2>/dev/null | head -n 1)
  [[ -n "$f" ]] && dirname "$f"
  return 0
}
VLA_LIBS="$ROOT/build-gpu/lib"
for so in libcuda.so.1 libcublasLt.so.13 libcublas.so.13 libcudart.so.13; do
  d=$(find_lib_dir "$so")
  if [[ -n "$d" && ":$VLA_LIBS:" != *":$d:"* ]]; then VLA_LIBS="$VLA_LIBS:$d"; fi
  if [[ -z "$d" ]] && ! ldconfig -p | grep -q "[[:space:]]$so "; then
    if [[ -e "$ROOT/build-gpu/lib-fallback/$so" ]]; then
      VLA_LIBS="$VLA_LIBS:$ROOT/build-gpu/lib-fallback"; note "$so: using the carried fallback"
    else
      note "WARNING: $so not found on this machine"
    fi
  fi
done
# The carried static-camera video for the policy e2e tests (prepare.sh stages it).
if [[ -z "${VLA_VTEST_AVI:-}" && -f "$ROOT/build-gpu/data/vtest.avi" ]]; then
  export VLA_VTEST_AVI="$ROOT/build-gpu/data/vtest.avi"
fi
vrun() { LD_LIBRARY_PATH="$VLA_LIBS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$@"; }
export VLA_LIBS BIN WORK OUT ROOT BENCH_STEPS BENCH_BATCHES BENCH_REUSE ANCHOR_BATCHES BENCH_DECODE BENCH_HOLD
export -f vrun
note "LD_LIBRARY_PATH for our binaries: $VLA_LIBS"

{
  echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)   host: $(hostname)   root: $ROOT"
  echo "--- bundle manifest (head)"; head -n 8 build-gpu/manifest.txt
  echo "--- nvidia-smi"; timeout 20 nvidia-smi 2>&1
  echo "--- nvidia-smi -q (clocks, memory, ECC)"
  timeout 20 nvidia-smi -q -d CLOCK,MEMORY,ECC,PERFORMANCE 2>&1 | head -n 120
  echo "--- os"; cat /etc/os-release 2>/dev/null | head -n 3; uname -a; nproc; free -g
  echo "--- nvcc"; (nvcc --version || /usr/local/cuda/bin/nvcc --version) 2>&1 | tail -n 2
  echo "--- python"; timeout 60 python3 -c 'import torch, timm, transformers; print(torch.__version__, timm.__version__, transformers.__version__, torch.cuda.is_available())' 2>&1 | tail -n 2
  echo "--- CUDA libraries in ldconfig"; ldconfig -p | grep -E 'libcuda\.|libcudart|libcublas' | head -n 20
  echo "--- LD_LIBRARY_PATH for our binaries: $VLA_LIBS"
  echo "--- missing libraries (ldd, with that path)"
  for b in "$BIN"/*; do
    m=$(vrun ldd "$b" 2>&1 | grep "not found")
    [[ -n "$m" ]] && echo "$(basename "$b"): $m"
  done
  echo "(end of missing list)"
} >"$ENVF" 2>&1
note "env: $(grep -c 'not found' "$ENVF") missing-library lines; GPU: $(timeout 10 nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | head -n 1)"
SANITIZER=$(command -v compute-sanitizer || ls /usr/local/cuda/bin/compute-sanitizer \
            /usr/local/cuda*/bin/compute-sanitizer /opt/nvidia/*/compute-sanitizer 2>/dev/null | head -n 1)
export SANITIZER

gtest() {  # gtest NAME BINARY [args...]: JSON report into $WORK/gtest/NAME.json
  local name=$1 bin=$2
  shift 2
  vrun "$BIN/$bin" --gtest_output="json:$WORK/gtest/$name.json" "$@"
}
export -f gtest

# --- tests (normally) ------------------------------------------------------------------------
run_step ops 90 gtest ops vla_ops_tests
# The whole-model CUDA-vs-CPU tests once per kernel choice reverted (VLA_TEST_CUDA_KERNELS,
# tests/engine/ops/tiny_model_cuda_test.cc): which kernel moves the logits' error, in ~3 s each.
model_kernels() {
  local v rc=0
  for v in attention=tiled split_decode=0 fused_gemv=0 attention=per_row,split_decode=0,fused_gemv=0; do
    echo "=== VLA_TEST_CUDA_KERNELS=$v"
    VLA_TEST_CUDA_KERNELS=$v gtest "model_${v//[=,]/_}" vla_ops_tests \
      --gtest_filter='ModelTest.CudaMatchesCpu*' 2>&1 | grep -E "relative error|OK \]|FAILED \]" || rc=1
  done
  return $rc
}
export -f model_kernels
run_step model_kernels 40 model_kernels
run_step golden 90 gtest golden vla_golden_tests
kernels() { vrun "$BIN/vla-kernel-bench" --device=cuda --iters=20 --json="$OUT/kernels.json"; }
export -f kernels
run_step kernels 60 kernels

# --- benchmarks -----------------------------------------------------------------------------
bench() {
  vrun "$BIN/vla-bench" --device=cuda --batch="$BENCH_BATCHES" --steps="$BENCH_STEPS" --warmup=3 \
    --reuse="$1" --decode="$BENCH_DECODE" --hold_sessions="$BENCH_HOLD" --json="$OUT/bench.json" \
    --card="$(timeout 10 nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1)"
}
bench_with_fallback() {
  bench "$BENCH_REUSE"
  local rc=$?
  if ((rc == 2)) && grep -q "without vla_selection" "$WORK/logs/bench.log" 2>/dev/null; then
    echo "vla-bench has no selection library: reuse falls back to fixed:0.5"
    bench "none,fixed:0.5"
    rc=$?
  fi
  return $rc
}
export -f bench bench_with_fallback
run_step bench 170 bench_with_fallback
# A variant of the greedy full-recompute passes, merged into bench.json under KEY (the files that
# come back are limited to 8): bench_variant KEY BATCHES FLAG...
bench_variant() {
  local key=$1 batches=$2
  shift 2
  vrun "${VARIANT_BIN:-$BIN/vla-bench}" --device=cuda --batch="$batches" --steps="$BENCH_STEPS" \
    --warmup=3 --reuse=none --decode=greedy "$@" --json="$WORK/$key.json" || return $?
  python3 - "$OUT/bench.json" "$WORK/$key.json" "$key" <<'PY'
import json, sys
main_path, variant_path, key = sys.argv[1], sys.argv[2], sys.argv[3]
variant = json.load(open(variant_path))
try:
    main = json.load(open(main_path))
except (OSError, ValueError):
    main = {"note": "the main bench wrote no JSON"}
main[key] = variant
json.dump(main, open(main_path, "w"), indent=1)
for r in variant.get("runs", []):
    print(key, r.get("batch"), r.get("reuse"), r.get("decode"), "step p50 ms",
          r.get("step_ms", {}).get("p50"))
PY
}
# The kernel choices one at a time (each variant reverts one to the landed kernel) and all at once
# ("landed_kernels"), merged into bench.json under "ablation".<key>.
ablation() {
  local variants=(
    "landed_kernels:1,8,32:--cuda_attention=per_row --cuda_split_decode_attention=false --cuda_fused_gemv=false"
    "without_tensor_core_attention:1,8:--cuda_attention=tiled"
    "without_split_decode_attention:1,8:--cuda_split_decode_attention=false"
    "without_fused_gemv:1,8:--cuda_fused_gemv=false"
    "with_measured_gemms:1,8:--cuda_measure_gemms=true"
    "skinny_gemv_m1:1,8:--cuda_skinny_gemv_max_rows=1 --decode=greedy,verify"
    "skinny_gemv_m4:1,8:--cuda_skinny_gemv_max_rows=4 --decode=greedy,verify"
    "without_cuda_graphs:1,8:--cuda_graphs=false"
    "reuse_fixed_37:1,8:--reuse=fixed:0.37"
    "infoentropy_measured_gemms:8:--reuse=infoentropy --cuda_measure_gemms=true")
  # The previous bundle's vla-bench (build-gpu/bin/vla-bench-base, when prepare.sh was given
  # one): the landed baseline of this bundle's changes, in the same call.
  if [[ -x "$BIN/vla-bench-base" ]]; then
    variants=("base_binary:1,8,32:" "base_binary_verify:1,8:--decode=verify" "${variants[@]}")
  fi
  local v key rest batches flags rc=0 bin
  for v in "${variants[@]}"; do
    # KEY:BATCHES:FLAGS (the flags may hold colons, e.g. --reuse=fixed:0.37)
    key=${v%%:*}; rest=${v#*:}; batches=${rest%%:*}; flags=${rest#*:}
    bin=""
    [[ "$key" == base_binary* ]] && bin="$BIN/vla-bench-base"
    # shellcheck disable=SC2086
    VARIANT_BIN=$bin bench_variant "ablation_$key" "$batches" $flags || rc=1
  done
  return $rc
}
export -f bench_variant ablation
run_step ablation 150 ablation
anchor() {  # anchor BUDGET_S: configurations not started within it are skipped
  PYTHONUNBUFFERED=1 python3 tests/bench/torch_anchor.py --json "$OUT/torch_anchor.json" \
    --batch "$ANCHOR_BATCHES" --modes dynamic,static --steps 5 --warmup 2 --static-warmup 3 \
    --time-budget "$1"
}
export -f anchor
ANCHOR_LEFT=$(( $(remaining) - 110 ))   # leaves time for the episode and the sanitizer
((ANCHOR_LEFT > 180)) && ANCHOR_LEFT=180
((ANCHOR_LEFT < 30)) && ANCHOR_LEFT=30
run_step anchor $((ANCHOR_LEFT + 60)) anchor "$ANCHOR_LEFT"

# start_server NAME WAIT_S [vla-server flags...]: starts vla-server on $SERVER_DEVICE with the
# flags, logging to $WORK/NAME.log, and waits up to WAIT_S for its ready file; sets SERVER_PID,
# SERVER_ADDR (gRPC) and SERVER_METRICS. A simple command (not vrun) so that $! is the server.
start_server() {
  local name=$1 wait_s=$2
  shift 2
  local ready="$WORK/$name.ready.json"
  LD_LIBRARY_PATH="$VLA_LIBS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$BIN/vla-server" \
    --device="${SERVER_DEVICE:-cuda}" --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 \
    --ready_file="$ready" "$@" >"$WORK/$name.log" 2>&1 &
  SERVER_PID=$!
  for _ in $(seq 1 $((wait_s * 2))); do
    [[ -f "$ready" ]] && break
    kill -0 "$SERVER_PID" 2>/dev/null || break
    sleep 0.5
  done
  if [[ ! -f "$ready" ]]; then
    echo "server did not become ready"; cat "$WORK/$name.log"; kill -9 "$SERVER_PID" 2>/dev/null
    return 1
  fi
  SERVER_ADDR=$(sed -n 's/.*"grpc": "\([^"]*\)".*/\1/p' "$ready")
  SERVER_METRICS=$(sed -n 's/.*"metrics": "\([^"]*\)".*/\1/p' "$ready")
}
# stop_server NAME: SIGINT, up to 10 s to drain, then SIGKILL; the tail of its log.
stop_server() {
  kill -INT "$SERVER_PID" 2>/dev/null
  for _ in $(seq 1 20); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.5; done
  kill -9 "$SERVER_PID" 2>/dev/null && echo "server did not stop on SIGINT within 10 s: killed"
  echo "--- server log"; tail -n 40 "$WORK/$1.log"
}
export -f start_server stop_server

# --- one gRPC episode on the GPU ---------------------------------------------------------------
episode() {
  local addr maddr
  start_server server 60 || return 1
  addr=$SERVER_ADDR maddr=$SERVER_METRICS
  echo "server ready on $addr (metrics $maddr)"
  vrun "$BIN/vla-client" --server="$addr" info
  vrun "$BIN/vla-client" --server="$addr" episode --json --steps=12 --frames=synthetic \
    --instruction="pick up the black bowl" --unnorm_key=bridge_orig >"$OUT/episode.json"
  local rc=$?
  vrun "$BIN/vla-client" --server="$addr" episode --steps=12 --frames=synthetic \
    --instruction="pick up the black bowl" --unnorm_key=bridge_orig --policy=none | tail -n 20
  echo "--- metrics (vla_step_duration_seconds, reuse)"
  python3 - "$maddr" <<'PY' 2>&1 | grep -E '^vla_(step_duration_seconds_(sum|count)|reuse_ratio_(sum|count)|tokens_|sessions_total|prefill_flops)' | head -n 60
import sys, urllib.request
print(urllib.request.urlopen("http://%s/metrics" % sys.argv[1], timeout=5).read().decode())
PY
  stop_server server
  return $rc
}
export -f episode
run_step episode 60 episode

# --- a lost device, once on the GPU: the server answers UNAVAILABLE and exits 3 ---------------------
device_fault() {
  local pid addr status
  start_server fault_server 60 --debug_inject_fault=device_lost@2 || return 1
  pid=$SERVER_PID addr=$SERVER_ADDR
  vrun "$BIN/vla-client" --server="$addr" episode --steps=6 --frames=synthetic \
    --instruction="pick up the black bowl" --unnorm_key=bridge_orig 2>&1 | tail -n 12
  echo "client rc=${PIPESTATUS[0]} (expected non-zero: UNAVAILABLE from the third Step on)"
  for _ in $(seq 1 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
  if kill -0 "$pid" 2>/dev/null; then
    echo "server still running 20 s after the lost device: killed"; kill -9 "$pid"; return 1
  fi
  wait "$pid"; status=$?
  echo "server exit status $status (expected 3)"
  echo "--- server log"; tail -n 20 "$WORK/fault_server.log"
  ((status == 3))
}
export -f device_fault
run_step device_fault 40 device_fault

# --- 32 concurrent sessions against the GPU server at OpenVLA-7B shapes (random weights) ---------
loadgen() {
  local dir="$WORK/openvla-7b-random" addr policy rc=0
  vrun "$BIN/vla-make-tiny-model" --out "$dir" --config_only \
    --shapes="${LOADGEN_SHAPES:-openvla-7b}" || return 1
  start_server lg_server 120 --model="$dir" --random_weights_seed=1 --max_batch=32 || return 1
  addr=$SERVER_ADDR
  for policy in none infoentropy; do
    vrun "$BIN/vla-loadgen" --server="$addr" --sessions="${LOADGEN_SESSIONS:-32}" \
      --steps="${LOADGEN_STEPS:-10}" --frames=synthetic --policy="$policy" --check_isolation \
      --progress=false --deadline_s=100 --json="$WORK/loadgen_$policy.json" | tail -n 25 || rc=1
  done
  stop_server lg_server
  python3 - "$OUT/bench.json" "$WORK" <<'PY'
import json, os, sys
main_path, work = sys.argv[1], sys.argv[2]
try:
    main = json.load(open(main_path))
except (OSError, ValueError):
    main = {"note": "the main bench wrote no JSON"}
main["loadgen"] = {}
for policy in ("none", "infoentropy"):
    f = os.path.join(work, "loadgen_%s.json" % policy)
    if os.path.exists(f):
        main["loadgen"][policy] = json.load(open(f))
json.dump(main, open(main_path, "w"), indent=1)
PY
  return $rc
}
export -f loadgen
run_step loadgen 150 loadgen

# --- where the device time of one batch-1 step goes: Nsight Compute's duration of every kernel ---
# Eager (no graphs) so each kernel is its own launch; the weights' RandomFill kernels are left out
# by name; one untimed-warmup step (--warmup=0 --steps=1): the first launch of each product pays
# cuBLASLt's host-side planning, never kernel time.
profile() {  # profile REUSE WARMUP KERNELS
  local ncu
  ncu=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu /usr/local/cuda/bin/ncu 2>/dev/null | head -n 1)
  [[ -n "$ncu" ]] || { echo "ncu not found"; return 1; }
  LD_LIBRARY_PATH="$VLA_LIBS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$ncu" --clock-control none \
    --cache-control none --metrics gpu__time_duration.sum --csv --page raw \
    --kernel-name 'regex:^(?!.*RandomFill)' --launch-count "$3" \
    "$BIN/vla-bench" --device=cuda --batch=1 --steps=1 --warmup="$2" --reuse="$1" \
    --decode=greedy --cuda_graphs=false --json="$WORK/profile_bench.json" \
    >"$WORK/ncu_$1.csv" 2>"$WORK/ncu_$1.err"
  local rc=$?
  tail -n 5 "$WORK/ncu_$1.err"
  echo "(reuse $1, $(( $2 + 1 )) step(s) profiled)"
  python3 tests/bench/ncu_summary.py "$WORK/ncu_$1.csv" --top 50 || rc=1
  return $rc
}
export -f profile
run_step profile 100 profile none 0 "${PROFILE_KERNELS:-4000}"
sed -n '/^ncu: /,$p' "$WORK/logs/profile.log" >>"$SUMMARY"
# InfoEntropy's step (its attention statistics in the prefill): a warmup step, then the timed one.
run_step profile_infoentropy 120 profile infoentropy 1 8000
sed -n '/^(reuse/,$p' "$WORK/logs/profile_infoentropy.log" | head -n 40 >>"$SUMMARY"

# --- compute-sanitizer, with the CPU-side tests alongside ----------------------------------------
cpu_tests() {
  local rc=0 t
  for t in engine:vla_engine_tests selection:vla_selection_tests episode:vla_episode_tests server:vla_server_tests e2e:vla_e2e_tests; do
    [[ -x "$BIN/${t#*:}" ]] || continue
    echo "=== ${t#*:}"
    gtest "${t%%:*}" "${t#*:}" || rc=1
  done
  return $rc
}
export -f cpu_tests
left=$(( $(remaining) - 25 ))
if ((left > 20)) && [[ "$SKIP" != *" cpu_tests "* ]]; then
  (timeout -k 5 "$left" bash -c cpu_tests >"$WORK/logs/cpu_tests.log" 2>&1
   echo "cpu_tests: rc=$? ($((SECONDS - T0))s into the run)" >"$WORK/cpu_tests.rc") &
  CPU_PID=$!
else
  CPU_PID=""
fi
sanitize() {  # sanitize NAME BINARY [gtest args]
  if [[ -z "$SANITIZER" ]]; then echo "compute-sanitizer not found"; return 1; fi
  local name=$1 bin=$2
  shift 2
  vrun "$SANITIZER" --tool memcheck --error-exitcode 99 --print-limit 100 --leak-check no \
    "$BIN/$bin" --gtest_output="json:$WORK/gtest/sanitizer_$name.json" "$@"
}
export -f sanitize
# CudaFaultTest traps a kernel on purpose: memcheck would (rightly) report it.
run_step sanitizer_ops 150 sanitize ops vla_ops_tests --gtest_filter=-CudaFaultTest.*
run_step sanitizer_golden 120 sanitize golden vla_golden_tests
if [[ -n "$CPU_PID" ]]; then
  wait "$CPU_PID"
  cat "$WORK/cpu_tests.rc" >>"$SUMMARY" 2>/dev/null || echo "cpu_tests: no result" >>"$SUMMARY"
  append_log cpu_tests "$WORK/logs/cpu_tests.log"
fi

# --- tests.json and the summary ----------------------------------------------------------------
python3 - "$WORK/gtest" "$OUT/tests.json" >>"$SUMMARY" 2>&1 <<'PY'
import glob, json, os, sys
src, dst = sys.argv[1], sys.argv[2]
doc = {"binaries": {}}
for f in sorted(glob.glob(os.path.join(src, "*.json"))):
    name = os.path.basename(f)[:-5]
    try:
        with open(f) as fh:
            d = json.load(fh)
    except Exception as e:
        doc["binaries"][name] = {"error": repr(e)}
        continue
    failed = [f"{s['name']}.{t['name']}" for s in d.get("testsuites", []) for t in s.get("testsuite", [])
              if t.get("failures")]
    skipped = [f"{s['name']}.{t['name']}" for s in d.get("testsuites", []) for t in s.get("testsuite", [])
               if t.get("result") == "SKIPPED" or t.get("status") == "NOTRUN"]
    doc["binaries"][name] = {"tests": d.get("tests"), "failures": d.get("failures"),
                             "disabled": d.get("disabled"), "time": d.get("time"),
                             "failed": failed, "skipped": skipped, "report": d}
    print(f"gtest {name}: {d.get('tests')} tests, {d.get('failures')} failures, "
          f"{len(skipped)} skipped" + (f"; failed: {', '.join(failed[:10])}" if failed else ""))
with open(dst, "w") as fh:
    json.dump(doc, fh, indent=1)
PY
python3 - "$OUT" >>"$SUMMARY" 2>&1 <<'PY'
import json, os, sys
out = sys.argv[1]
def load(n):
    try:
        with open(os.path.join(out, n)) as f:
            return json.load(f)
    except Exception:
        return None
b = load("bench.json")
if b:
    stage = lambda r, k: (r.get("stages_ms", {}).get(k) or {}).get("p50", float("nan"))
    print(f"vla-bench on {b.get('card')} ({b.get('backend')}):  reuse decode batch step_p50 floor x_floor actions/s reused")
    for r in b.get("runs", []):
        if "error" in r:
            print(f"  {r['reuse']} B={r['batch']}: ERROR {r['error'][:200]}")
            continue
        print(f"  {r['reuse']:12} {r.get('decode', '-'):14} {r['batch']:3} {r['step_ms']['p50']:9.2f} "
              f"{r['floor_ms']['step']:7.2f} {r['ratio_to_floor']:6.2f} {r['actions_per_s']:8.1f} "
              f"{r['reused_visual_tokens_mean']:6.1f}  vision {stage(r, 'vision_and_projector'):6.2f} "
              f"prefill {stage(r, 'prefill'):6.2f} decode {stage(r, 'decode_total'):6.2f} "
              f"passes {r.get('decode_passes_per_step_mean', float('nan')):4.2f}")
    stage = lambda r, k: (r.get("stages_ms", {}).get(k) or {}).get("p50", float("nan"))
    for key in sorted(k for k in b if k.startswith("ablation_")):
        for r in b[key].get("runs", []):
            if "error" in r:
                print(f"  {key} B={r.get('batch')}: ERROR {r['error'][:200]}")
                continue
            print(f"  {key[9:]:32} B={r['batch']:<3} step {r['step_ms']['p50']:8.2f}  vision "
                  f"{stage(r, 'vision_and_projector'):6.2f}  prefill {stage(r, 'prefill'):6.2f}  "
                  f"decode {stage(r, 'decode_total'):6.2f}")
    for policy, r in (b.get("loadgen") or {}).items():
        lat = r.get("latency_ms", {})
        e2e, ovh = lat.get("end_to_end", {}), lat.get("server_overhead", {})
        iso = r.get("isolation", {})
        print(f"  loadgen {policy:12} {r.get('sessions')} sessions x {r.get('steps_per_session')}: "
              f"{r.get('steps_per_s', 0):.1f} steps/s, e2e p50 {e2e.get('p50', 0):.1f} p99 "
              f"{e2e.get('p99', 0):.1f} ms, overhead p50 {ovh.get('p50', 0):.2f} ms, reuse "
              f"{r.get('mean_reuse_ratio', 0):.3f}, errors {r.get('errors', {}).get('total')}, "
              f"isolation {iso.get('compared_steps')} compared, "
              f"{len(iso.get('mismatches') or [])} mismatches")
    kv = b.get("kv", {})
    print(f"  KV {kv.get('bytes_per_session')} B/session; {kv.get('sessions_in_card_memory_after_weights')} sessions fit next to the weights in 80 GB (derived)")
a = load("torch_anchor.json")
if a:
    print(f"torch anchor on {a.get('card')} {a.get('versions')}:  mode batch step_p50 vision prefill decode generate")
    for r in a.get("runs", []):
        if not r.get("step_ms"):
            print(f"  {r.get('mode')} B={r.get('batch')}: {r.get('error') or r.get('skipped')}")
            continue
        s = r["stages_ms"]
        g = lambda k: (s.get(k) or {}).get("p50", float("nan"))
        print(f"  {r['mode']:8} {r['batch']:3} {r['step_ms']['p50']:8.1f} {g('vision_and_projector'):7.1f} "
              f"{g('prefill'):7.1f} {g('decode_total'):7.1f} {g('generate_llm_only'):8.1f}"
              f"  cache={r.get('cache_class')} same_tokens={r.get('first_step_tokens_equal_dynamic', '-')}")
PY
note "done in $(elapsed)s"
# Keep run.log under the 16 MiB a returned file may have.
if (( $(stat -c %s "$LOG") > 15000000 )); then
  tail -c 15000000 "$LOG" >"$WORK/run.log.tail" && mv "$WORK/run.log.tail" "$LOG"
fi
echo "================================================================ summary"
cat "$SUMMARY"
ls -la "$OUT"
