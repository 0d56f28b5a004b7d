#!/usr/bin/env python3
"""Per-kernel device time of one profiled vla-bench step, from Nsight Compute's CSV.

deploy/gpu/run-on-gpu.sh's `profile` step runs
  ncu --metrics gpu__time_duration.sum --csv --page raw ... vla-bench --steps=1 --warmup=0
(the weight initialisation left out by name) and this groups the kernels by short name and
grid: count, total and mean microseconds, largest first, with the sum over all kernels. The
sum against the un-profiled step time tells how much of a step is the device idling (launch or
host work) rather than kernels.

  python3 tests/bench/ncu_summary.py ncu.csv [--top 45]
"""
import argparse
import collections
import csv
import re
import sys


def short_name(name):
    name = re.sub(r"^void ", "", name)
    name = re.sub(r"vla::cuda::\(anonymous namespace\)::", "", name)
    name = re.sub(r"\(anonymous namespace\)::", "", name)
    depth, out = 0, []
    # Drop the trailing argument list (the last top-level parenthesised group).
    cut = len(name)
    for i in range(len(name) - 1, -1, -1):
        c = name[i]
        if c == ")":
            depth += 1
        elif c == "(":
            depth -= 1
            if depth == 0:
                cut = i
                break
    name = name[:cut]
    return name[:90]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("csv")
    ap.add_argument("--top", type=int, default=45)
    args = ap.parse_args()
    rows = []
    with open(args.csv, newline="", errors="replace") as f:
        lines = [l for l in f if l.startswith('"')]
    reader = csv.reader(lines)
    header = None
    for r in reader:
        if header is None:
            if "Kernel Name" in r:
                header = r
            continue
        if len(r) != len(header):
            continue
        rows.append(dict(zip(header, r)))  # the units row (empty ID) included
    if header is None:
        print("ncu_summary: no CSV header with 'Kernel Name' found")
        return 1
    col = next((h for h in header if h.startswith("gpu__time_duration")), None)
    unit_ns = 1.0
    groups = collections.defaultdict(lambda: [0, 0.0])
    total = 0.0
    n = 0
    for r in rows:
        v = r.get(col, "")
        try:
            t = float(v.replace(",", ""))
        except ValueError:
            if r.get("ID", "") == "" and v in ("ns", "usecond", "us", "msecond", "ms", "nsecond"):
                unit_ns = {"ns": 1, "nsecond": 1, "us": 1e3, "usecond": 1e3, "ms": 1e6,
                           "msecond": 1e6}[v]
            continue
        t *= unit_ns
        key = (short_name(r["Kernel Name"]), r.get("Grid Size", ""))
        groups[key][0] += 1
        groups[key][1] += t
        total += t
        n += 1
    print(f"ncu: {n} kernels, {total / 1e6:.3f} ms of kernel time in all")
    print(f"  {'count':>6} {'total_ms':>9} {'mean_us':>8}  kernel [grid]")
    for (name, grid), (c, t) in sorted(groups.items(), key=lambda kv: -kv[1][1])[: args.top]:
        print(f"  {c:6d} {t / 1e6:9.3f} {t / c / 1e3:8.2f}  {name} [{grid}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
