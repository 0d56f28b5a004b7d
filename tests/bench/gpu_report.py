#!/usr/bin/env python3
"""Markdown report of one GPU run (deploy/gpu/run-on-gpu.sh's $OUT): vla-bench against the
PyTorch anchors of the same run, against the floor, and each issue-9 target met or missed.

    python3 tests/bench/gpu_report.py RESULTS_DIR        # bench.json, torch_anchor.json, ...

Only reads the JSON the run wrote; prints the tables BENCHMARKS.md takes.
"""
import json
import os
import sys


def load(d, name):
    p = os.path.join(d, name)
    try:
        with open(p) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def p50(x):
    return (x or {}).get("p50")


def fmt(v, nd=1):
    return "—" if v is None else f"{v:.{nd}f}"


def anchor_index(anchor):
    out = {}
    for r in (anchor or {}).get("runs", []):
        if isinstance(r, dict) and r.get("step_ms"):
            out[(r["mode"], r["batch"])] = r
    return out


def bench_table(bench, anchors, title):
    lines = [f"#### {title}", "",
             "| reuse | decode | batch | step p50 ms | floor ms | × floor | actions/s | reused | "
             "passes/step | × PyTorch default | × PyTorch static |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in bench.get("runs", []):
        step = p50(r.get("step_ms"))
        dyn = anchors.get(("dynamic", r["batch"]))
        sta = anchors.get(("static", r["batch"]))
        sp = lambda a: (p50(a["step_ms"]) / step) if a and step else None  # noqa: E731
        lines.append(
            f"| {r['reuse']} | {r['decode']} | {r['batch']} | {fmt(step)} | "
            f"{fmt(r.get('floor_ms', {}).get('step'))} | {fmt(r.get('ratio_to_floor'), 2)} | "
            f"{fmt(r.get('actions_per_s'), 0)} | {fmt(r.get('reused_visual_tokens_mean'), 0)} | "
            f"{fmt(r.get('decode_passes_per_step_mean'), 2)} | {fmt(sp(dyn), 2)} | "
            f"{fmt(sp(sta), 2)} |")
    return lines


def find(bench, reuse, decode, batch):
    for r in (bench or {}).get("runs", []):
        if r["reuse"] == reuse and r["decode"] == decode and r["batch"] == batch:
            return r
    return None


def server_overhead(d):
    """p50 of the server-side time outside the model per step of episode.json (the client's
    JSON lines), the step count, and each stage's p50."""
    try:
        lines = open(os.path.join(d, "episode.json")).read().splitlines()
    except OSError:
        return None
    over, stages = [], {}
    for line in lines:
        try:
            j = json.loads(line)
        except ValueError:
            continue
        du = j.get("durations_ms") if isinstance(j, dict) else None
        if not du or "total" not in du:
            continue
        over.append(du["total"] - sum(du.get(k, 0) for k in ("vision", "prefill", "decode")))
        for k, v in du.items():
            stages.setdefault(k, []).append(v)
    if not over:
        return None
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    return med(over), len(over), {k: round(med(v), 2) for k, v in stages.items()}


def main(argv):
    d = argv[1] if len(argv) > 1 else "."
    bench = load(d, "bench.json")
    anchor = load(d, "torch_anchor.json")
    anchors = anchor_index(anchor)
    out = []
    if bench:
        out.append(f"Card: {bench.get('card')} ({bench.get('backend')}), {bench.get('date')}; "
                   f"command: `{bench.get('command')}`; graphs: {bench.get('cuda_graphs')} "
                   f"{bench.get('graph_scopes')}")
        out.append("")
        out += bench_table(bench, anchors, "vla-bench (OpenVLA-7B shapes, random bf16 weights)")
        eager = bench.get("eager_comparison")
        if eager:
            out.append("")
            out += bench_table(eager, anchors, "the same without CUDA graphs (--cuda_graphs=false)")
    if anchors:
        out += ["", "#### PyTorch anchors (same run)", "",
                "| mode | batch | step p50 ms | vision | prefill | decode total | actions/s |",
                "|---|---:|---:|---:|---:|---:|---:|"]
        for (mode, b), r in sorted(anchors.items()):
            st = r["stages_ms"]
            out.append(f"| {mode} | {b} | {fmt(p50(r['step_ms']))} | "
                       f"{fmt(p50(st['vision_and_projector']))} | {fmt(p50(st['prefill']))} | "
                       f"{fmt(p50(st['decode_total']))} | {fmt(r.get('actions_per_s'), 0)} |")
    # Targets (issue 9).
    out += ["", "#### Targets", ""]
    b1 = find(bench, "none", "greedy", 1)
    if b1:
        s = p50(b1["step_ms"])
        f = b1.get("floor_ms", {}).get("step")
        out.append(f"- batch-1 full recompute: {fmt(s)} ms (target ≤ 36 ms, floor {fmt(f)}): "
                   + ("MET" if s <= 36 else f"missed by {fmt(s - 36)} ms ({fmt(s / 36, 2)}×)"))
        for mode, target in (("dynamic", 5.0), ("static", 2.8)):
            a = anchors.get((mode, 1))
            if a:
                ratio = p50(a["step_ms"]) / s
                out.append(f"  - vs PyTorch {mode}: {fmt(ratio, 2)}× (target ≈ {target}×)")
    full32 = find(bench, "none", "greedy", 32)
    reuse32 = find(bench, "infoentropy", "greedy", 32)
    if full32:
        a = full32["actions_per_s"]
        out.append(f"- 32 sessions full recompute: {fmt(a, 0)} actions/s (target ≥ 150): "
                   + ("MET" if a >= 150 else "missed"))
    if full32 and reuse32:
        ratio = reuse32["actions_per_s"] / full32["actions_per_s"]
        out.append(f"- 32 sessions InfoEntropy / full: {fmt(ratio, 2)}× (target ≥ 1.3): "
                   + ("MET" if ratio >= 1.3 else "missed"))
    held = (bench or {}).get("held_sessions")
    if held:
        out.append(f"- live sessions held: {held['held']} of {held['requested']} "
                   f"({held['kv_bytes_held'] / 1e9:.1f} GB of KV; target ≥ 256): "
                   + ("MET" if held["held"] >= 256 else "missed") + f" — {held['stopped_by']}")
    overhead = server_overhead(d)
    if overhead:
        med, n, stages = overhead
        out.append(f"- server overhead per step (total − vision − prefill − decode: queueing, image "
                   f"decode, preprocessing, selection), p50 over {n} steps of the gRPC episode: "
                   f"{fmt(med, 2)} ms (target ≤ 1.5): " + ("MET" if med <= 1.5 else "missed")
                   + f"; stage p50s {stages}")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
