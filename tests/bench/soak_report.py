#!/usr/bin/env python3
"""Reports a soak run of tests/bench/soak.sh: is the server's RSS flat after warm-up?

Reads OUT/rounds.tsv (one row per round end, every session ended; row 0 = before the first
round) and OUT/rss.tsv (the sampler's rows). Two series are judged over the rounds after the
first --warmup_rounds:
  round_end  the VmRSS when a round's sessions have all ended (what a leak grows);
  peak       the highest sampled VmRSS during a round (live sessions' KV caches included).
For each: median, min, max, the largest deviation from the median (the "±" figure), the drift
from the first to the last round, and a least-squares slope in % per 1,000 steps. Flat means
every value of both series lies within ±tolerance of its median. With --max_growth_pct the
verdict is "bounded" instead (the short CI form): neither series' last value exceeds its first
by more than that. Writes OUT/soak.json. Exit status: 0 flat (or bounded), 1 not, 2 unusable
data.
"""

import argparse
import csv
import json
import os
import statistics
import sys


def read_tsv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def slope(xs, ys):
    """Least-squares slope of ys over xs (0 when xs do not vary)."""
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return 0.0 if den == 0 else sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / den


def judge(name, steps, values, tolerance_pct):
    med = statistics.median(values)
    dev = max(abs(v - med) for v in values) / med * 100.0
    per_1000 = slope(steps, values) * 1000.0 / med * 100.0
    return {
        "series": name,
        "rounds": len(values),
        "median_kb": med,
        "min_kb": min(values),
        "max_kb": max(values),
        "first_kb": values[0],
        "last_kb": values[-1],
        "max_deviation_pct": dev,
        "drift_pct": (values[-1] - values[0]) / values[0] * 100.0,
        "slope_pct_per_1000_steps": per_1000,
        "flat": dev <= tolerance_pct,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir")
    ap.add_argument("--warmup_rounds", type=int, default=4)
    ap.add_argument("--tolerance_pct", type=float, default=2.0)
    ap.add_argument("--max_growth_pct", type=float, default=None)
    args = ap.parse_args()

    rounds = read_tsv(os.path.join(args.out_dir, "rounds.tsv"))
    samples = read_tsv(os.path.join(args.out_dir, "rss.tsv"))
    done = [r for r in rounds if int(r["round"]) > 0]
    measured = [r for r in done if int(r["round"]) > args.warmup_rounds]
    if len(measured) < 2:
        print(f"soak_report: {len(measured)} rounds after a warm-up of {args.warmup_rounds}: "
              "need at least 2", file=sys.stderr)
        return 2
    if any(int(r["errors"]) != 0 for r in done):
        print("soak_report: a round had errors (see round-N.json)", file=sys.stderr)
        return 2

    # Peak VmRSS of each round: samples after the previous round's end, up to its own.
    peaks = {}
    for prev, cur in zip(rounds, rounds[1:]):
        lo, hi = float(prev["end_time_s"]), float(cur["end_time_s"])
        inside = [int(s["vmrss_kb"]) for s in samples if lo < float(s["time_s"]) <= hi]
        inside.append(int(cur["vmrss_kb"]))
        peaks[int(cur["round"])] = max(inside)

    steps = [int(r["steps_total"]) for r in measured]
    end_series = judge("round_end", steps, [int(r["vmrss_kb"]) for r in measured],
                       args.tolerance_pct)
    peak_series = judge("peak", steps, [peaks[int(r["round"])] for r in measured],
                        args.tolerance_pct)
    total_steps = int(done[-1]["steps_total"])
    wall = float(done[-1]["end_time_s"]) - float(rounds[0]["end_time_s"])
    report = {
        "rounds": len(done),
        "warmup_rounds": args.warmup_rounds,
        "steps": total_steps,
        "wall_s": wall,
        "steps_per_s": total_steps / wall if wall > 0 else 0.0,
        "tolerance_pct": args.tolerance_pct,
        "start_vmrss_kb": int(rounds[0]["vmrss_kb"]),
        "after_warmup_vmrss_kb": int(done[args.warmup_rounds - 1]["vmrss_kb"])
        if args.warmup_rounds > 0 else int(rounds[0]["vmrss_kb"]),
        "sessions_active_at_round_ends": sorted({r["sessions_active"] for r in done}),
        "kv_used_bytes_at_round_ends": sorted({r["kv_used_bytes"] for r in done}),
        "round_end": end_series,
        "peak": peak_series,
        "flat": end_series["flat"] and peak_series["flat"],
        "max_growth_pct": args.max_growth_pct,
        "bounded": None if args.max_growth_pct is None else all(
            s["drift_pct"] <= args.max_growth_pct for s in (end_series, peak_series)),
        "per_round": [
            {"round": int(r["round"]), "policy": r["policy"], "steps_total": int(r["steps_total"]),
             "round_end_kb": int(r["vmrss_kb"]), "rss_anon_kb": int(r["rss_anon_kb"]),
             "rss_file_kb": int(r["rss_file_kb"]), "peak_kb": peaks[int(r["round"])],
             "wall_s": float(r["round_wall_s"])}
            for r in done
        ],
    }
    with open(os.path.join(args.out_dir, "soak.json"), "w") as f:
        json.dump(report, f, indent=2)

    print(f"soak: {report['rounds']} rounds, {total_steps} steps in {wall:.0f} s "
          f"({report['steps_per_s']:.2f} steps/s); VmRSS at start {report['start_vmrss_kb']} kB, "
          f"after {args.warmup_rounds} warm-up rounds {report['after_warmup_vmrss_kb']} kB")
    print("round policy            steps  end_kB   anon_kB  file_kB  peak_kB")
    for r in report["per_round"]:
        mark = "w" if r["round"] <= args.warmup_rounds else " "
        print(f"{r['round']:>4}{mark} {r['policy']:<16} {r['steps_total']:>6} {r['round_end_kb']:>8} "
              f"{r['rss_anon_kb']:>8} {r['rss_file_kb']:>8} {r['peak_kb']:>8}")
    for s in (end_series, peak_series):
        print(f"{s['series']:>9}: median {s['median_kb']:.0f} kB, min {s['min_kb']} max "
              f"{s['max_kb']}, max deviation ±{s['max_deviation_pct']:.2f} %, drift "
              f"{s['drift_pct']:+.2f} %, slope {s['slope_pct_per_1000_steps']:+.3f} %/1000 steps "
              f"-> {'flat' if s['flat'] else 'NOT flat'} (±{args.tolerance_pct} %)")
    print(f"sessions active at round ends: {report['sessions_active_at_round_ends']}; "
          f"KV bytes used: {report['kv_used_bytes_at_round_ends']}")
    if args.max_growth_pct is not None:
        print(f"growth after warm-up (last vs first): round_end {end_series['drift_pct']:+.2f} %, "
              f"peak {peak_series['drift_pct']:+.2f} % -> "
              f"{'bounded' if report['bounded'] else 'NOT bounded'} (<= {args.max_growth_pct} %)")
        return 0 if report["bounded"] else 1
    return 0 if report["flat"] else 1


if __name__ == "__main__":
    sys.exit(main())
