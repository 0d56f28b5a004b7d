#!/usr/bin/env python3
"""Per-step overhead of each transport against gRPC, on one vla-server, with the same frames.

Starts one vla-server (the embedded tiny model unless --model) with its gRPC, REST and
WebSocket ports on loopback, and runs three episodes side by side, one per transport, each
through the real client package: gRPC with vla_client, openpi's WebSocket with openpi-client's
WebsocketClientPolicy, REST /act (with a session_id, so that it is an episode too) with requests
+ json-numpy as deploy.py's clients send it. The steps are interleaved (step t of every
transport before step t+1 of any), one request in flight at a time, so no step waits for or
batches with another and every transport sees the same machine state. Per step it records the
client's round trip and, from each reply, the server's stages; the overhead is the round trip
less the engine's share (the server's "total" less its "decode_image", which for WebSocket and
REST includes the msgpack / JSON parse): client encoding and decoding, the wire both ways, the
server's parsing, image decode and resize, and its reply. Two frame encodings: raw RGB 224x224 and JPEG (REST has no JPEG: deploy.py's protocol
carries arrays only). Frames are encoded before the clock starts.

Run in the transport tests' venv (tests/transports/install.sh):
  ~/.cache/vla-transports-venv/bin/python tests/bench/transport_overhead.py \
      --steps 200 --out tests/bench/results/transport-overhead-cpu-DATE.json
Prints a Markdown table; --out also writes the JSON (every percentile, the setup).
"""
from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np
import requests
from PIL import Image

import json_numpy

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "transports"))
from conftest import PROMPT, Server, frame  # noqa: E402  (the transport tests' server and frames)


def jpeg(img: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(img).save(out, format="JPEG", quality=90)
    return out.getvalue()


def percentile(xs, q):
    return float(np.percentile(np.asarray(xs), q))


class Grpc:
    def __init__(self, server, unnorm_key, encoding):
        from vla_client import PolicyClient

        self.client = PolicyClient(server.addr["grpc"], timeout_s=120)
        self.ep = self.client.start_episode(PROMPT, unnorm_key=unnorm_key)

    def step(self, img):
        r = self.ep.step(img, encoding="raw")  # bytes: sent as the encoded file
        return r.stats["durations_ms"]


class WebSocket:
    def __init__(self, server, unnorm_key, encoding):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.client = WebsocketClientPolicy("127.0.0.1", server.ws_port)
        self.unnorm_key = unnorm_key

    def step(self, img):
        r = self.client.infer({"observation/image": img, "prompt": PROMPT,
                               "unnorm_key": self.unnorm_key})
        return {k[:-3]: v for k, v in r["server_timing"].items() if k.endswith("_ms")}


class Rest:
    def __init__(self, server, unnorm_key, encoding):
        self.session = requests.Session()
        self.url = f"{server.http_url}/act"
        self.unnorm_key = unnorm_key
        self.session_id = f"bench-{encoding}"

    def step(self, img):
        r = self.session.post(self.url, data=json_numpy.dumps(
            {"image": img, "instruction": PROMPT, "unnorm_key": self.unnorm_key,
             "session_id": self.session_id}), headers={"Content-Type": "application/json"})
        r.raise_for_status()
        json_numpy.loads(r.text)  # the action, as the client decodes it
        return {k: float(v) for k, v in
                (part.split(";dur=") for part in r.headers["Server-Timing"].split(", "))}


TRANSPORTS = {"grpc": Grpc, "websocket": WebSocket, "http": Rest}


def run(server, unnorm_key, encoding, steps, warmup):
    names = [n for n in TRANSPORTS if not (n == "http" and encoding == "jpeg")]
    clients = {n: TRANSPORTS[n](server, unnorm_key, encoding) for n in names}
    series = {n: {"round_trip_ms": [], "server_total_ms": [], "decode_image_ms": [],
                  "overhead_ms": []} for n in names}
    for t in range(warmup + steps):
        img = frame(t) if encoding == "raw" else jpeg(frame(t))  # encoded before the clock
        for n, c in clients.items():
            t0 = time.perf_counter()
            stages = c.step(img)
            ms = (time.perf_counter() - t0) * 1e3
            if t < warmup:
                continue
            s = series[n]
            s["round_trip_ms"].append(ms)
            s["server_total_ms"].append(stages["total"])
            s["decode_image_ms"].append(stages["decode_image"])
            # The engine's share is total less decode_image (the wire bytes to the 224x224
            # frame: for WebSocket and REST the msgpack / JSON parse too); the rest is overhead.
            s["overhead_ms"].append(ms - (stages["total"] - stages["decode_image"]))
    return {n: {k: {"p50": percentile(v, 50), "p99": percentile(v, 99),
                    "mean": statistics.fmean(v)} for k, v in s.items()}
            for n, s in series.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--model", default="", help="checkpoint directory (default: the tiny model)")
    ap.add_argument("--out", default="", help="write the JSON here")
    ap.add_argument("--machine", default=f"{platform.node()}: {os.cpu_count()} CPUs")
    a = ap.parse_args()
    flags = [f"--model={a.model}"] if a.model else []
    server = Server(flags)
    try:
        from vla_client import PolicyClient

        with PolicyClient(server.addr["grpc"]) as c:
            c.wait_ready(30)
            info = c.info()
        unnorm_key = info.default_unnorm_key or info.unnorm_keys[0]
        results = {enc: run(server, unnorm_key, enc, a.steps, a.warmup) for enc in ("raw", "jpeg")}
    finally:
        server.close()
    report = {"date": datetime.date.today().isoformat(), "machine": a.machine,
              "model": a.model or "embedded tiny model", "device": info.device,
              "steps": a.steps, "warmup": a.warmup, "frames": "224x224 synthetic (tests/transports"
              "/conftest.py frame), JPEG quality 90", "results": results}
    print("| transport | frames | round trip p50 / p99 ms | server total p50 ms | "
          "decode_image p50 ms | overhead p50 / p99 ms | overhead vs gRPC p50 / p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for enc, by in results.items():
        g = by["grpc"]["overhead_ms"]
        for n, r in by.items():
            o = r["overhead_ms"]
            print(f"| {n} | {enc} | {r['round_trip_ms']['p50']:.2f} / {r['round_trip_ms']['p99']:.2f}"
                  f" | {r['server_total_ms']['p50']:.2f} | {r['decode_image_ms']['p50']:.2f} | "
                  f"{o['p50']:.2f} / {o['p99']:.2f} | "
                  f"{o['p50'] - g['p50']:+.2f} / {o['p99'] - g['p99']:+.2f} |")
    if a.out:
        pathlib.Path(a.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
