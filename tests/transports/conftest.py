"""The real vla-server (embedded tiny model) with its REST and WebSocket ports open, for the
transport tests. Each `Server` is one process with --http_listen and --ws_listen on free
local ports; `addr` holds the ready file's addresses (grpc, metrics, http, ws).

The binary: $VLA_SERVER_BIN, else $VLA_BUILD_DIR/bin/vla-server, else build/bin/vla-server.
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import tempfile
import time
import urllib.request
from typing import Dict, List, Sequence

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
PROMPT = "pick up the black bowl and place it on the plate"


def server_binary() -> pathlib.Path:
    if os.environ.get("VLA_SERVER_BIN"):
        return pathlib.Path(os.environ["VLA_SERVER_BIN"])
    return pathlib.Path(os.environ.get("VLA_BUILD_DIR") or REPO / "build") / "bin" / "vla-server"


class Server:
    """A vla-server process serving gRPC, REST and WebSocket until close()."""

    def __init__(self, flags: Sequence[str] = ()) -> None:
        binary = server_binary()
        if not binary.is_file():
            pytest.fail(f"vla-server not found at {binary} (set VLA_BUILD_DIR or VLA_SERVER_BIN)")
        self._tmp = tempfile.TemporaryDirectory(prefix="vla-transports-")
        ready = pathlib.Path(self._tmp.name) / "ready.json"
        self.log_path = pathlib.Path(self._tmp.name) / "server.log"
        self._log = open(self.log_path, "w+")
        self.proc = subprocess.Popen(
            [str(binary), "--listen=127.0.0.1:0", "--metrics_listen=127.0.0.1:0",
             "--http_listen=127.0.0.1:0", "--ws_listen=127.0.0.1:0", f"--ready_file={ready}",
             "--device=cpu", *flags],
            stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while not (ready.exists() and ready.stat().st_size > 0):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                pytest.fail(f"vla-server did not become ready:\n{self.log()}")
            time.sleep(0.1)
        self.addr: Dict[str, str] = json.loads(ready.read_text())
        self.ws_port = int(self.addr["ws"].rsplit(":", 1)[1])
        self.http_url = f"http://{self.addr['http']}"

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def metric(self, name: str, **labels: str) -> float:
        """The sum of `name`'s samples whose labels include `labels`."""
        text = urllib.request.urlopen(f"http://{self.addr['metrics']}/metrics", timeout=10).read()
        total = 0.0
        for line in text.decode().splitlines():
            if not line.startswith(name + "{"):
                continue
            head, value = line.rsplit(" ", 1)
            if all(f'{k}="{v}"' in head for k, v in labels.items()):
                total += float(value)
        return total

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        self._tmp.cleanup()


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture(scope="module")
def grpc_client(server):
    from vla_client import PolicyClient

    with PolicyClient(server.addr["grpc"], timeout_s=120) as c:
        c.wait_ready(30)
        yield c


@pytest.fixture(scope="module")
def unnorm_key(grpc_client) -> str:
    info = grpc_client.info()
    return info.default_unnorm_key or info.unnorm_keys[0]


def frame(t: int, h: int = 224, w: int = 224, offset: int = 0) -> np.ndarray:
    """A static scene of 16-pixel blocks (random colours seeded by `offset`, so that episodes
    differ; the tiny model's tokens vary with them) with a square moving 4 pixels per step."""
    rng = np.random.default_rng(offset)
    blocks = rng.integers(0, 256, (-(-h // 16), -(-w // 16), 3), dtype=np.uint8)
    img = np.ascontiguousarray(np.kron(blocks, np.ones((16, 16, 1), np.uint8))[:h, :w])
    x = 20 + (4 * t) % max(1, w - 60)
    img[60:100, x:x + 30] = (250, 250, 40)
    return img


def grpc_episode_tokens(client, frames: List[np.ndarray], prompt: str,
                        unnorm_key: str) -> List[List[int]]:
    """The tokens of one gRPC episode over `frames` (the server's default policy)."""
    with client.start_episode(prompt, unnorm_key=unnorm_key) as ep:
        return [ep.step(f).tokens for f in frames]
