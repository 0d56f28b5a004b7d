"""Starts the real vla-server (the embedded tiny model) on a free local port for the tests.

The binary: $VLA_SERVER_BIN, else $VLA_BUILD_DIR/bin/vla-server, else build/bin/vla-server of
the repository.
"""
from __future__ import annotations

import contextlib
import json
import os
import pathlib
import subprocess
import tempfile
import time
from typing import Iterator, Sequence

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


def _server_bin() -> pathlib.Path:
    if os.environ.get("VLA_SERVER_BIN"):
        return pathlib.Path(os.environ["VLA_SERVER_BIN"])
    build = pathlib.Path(os.environ.get("VLA_BUILD_DIR") or REPO / "build")
    return build / "bin" / "vla-server"


@contextlib.contextmanager
def running_server(flags: Sequence[str] = ()) -> Iterator[str]:
    """A vla-server with `flags` on a free local port, until the block ends; yields its
    gRPC address."""
    binary = _server_bin()
    if not binary.is_file():
        pytest.fail(f"vla-server not found at {binary} (set VLA_BUILD_DIR or VLA_SERVER_BIN)")
    with tempfile.TemporaryDirectory(prefix="vla-pyclient-") as tmp:
        ready = pathlib.Path(tmp) / "ready.json"
        log = open(pathlib.Path(tmp) / "server.log", "w+")
        proc = subprocess.Popen(
            [str(binary), "--listen=127.0.0.1:0", "--metrics_listen=127.0.0.1:0",
             f"--ready_file={ready}", "--device=cpu", *flags],
            stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 120
            while not (ready.exists() and ready.stat().st_size > 0):
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.seek(0)
                    pytest.fail(f"vla-server did not become ready:\n{log.read()}")
                time.sleep(0.1)
            time.sleep(0.05)  # the file is written whole, but be safe with a partial read
            yield json.loads(ready.read_text())["grpc"]
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()


@pytest.fixture(scope="session")
def server_address() -> Iterator[str]:
    with running_server() as address:
        yield address


@pytest.fixture()
def client(server_address: str):
    from vla_client import PolicyClient

    with PolicyClient(server_address, timeout_s=60) as c:
        c.wait_ready(30)
        yield c


@pytest.fixture()
def unnorm_key(client) -> str:
    info = client.info()
    return info.default_unnorm_key or info.unnorm_keys[0]
