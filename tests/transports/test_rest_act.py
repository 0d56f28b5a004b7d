"""OpenVLA's REST /act (vla-scripts/deploy.py) against the real vla-server, with the real
client packages (requests + json-numpy, pinned in tests/transports/requirements.txt) used
exactly as deploy.py's docstring shows; the "encoded" variant; episodes by session_id; bad
bodies answered with real HTTP statuses naming the field, the server serving on; TLS and tokens
from the gRPC port's flags."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import requests

import json_numpy

json_numpy.patch()  # as deploy.py's client does: requests' .json() now decodes arrays

from conftest import PROMPT, REPO, Server, frame, grpc_episode_tokens  # noqa: E402


def test_deploy_py_docstring_request(server, grpc_client, unnorm_key):
    # deploy.py's docstring, with its URL and the model's unnorm key (the tiny model has several).
    action = requests.post(
        f"{server.http_url}/act",
        json={"image": np.zeros((256, 256, 3), dtype=np.uint8), "instruction": "do something",
              "unnorm_key": unnorm_key}
    ).json()
    assert isinstance(action, np.ndarray) and action.shape == (7,) and action.dtype == np.float64
    want = grpc_client.predict(np.zeros((256, 256, 3), np.uint8), "do something", unnorm_key)
    np.testing.assert_array_equal(action, want.action.astype(np.float64))


def test_reply_headers_and_the_encoded_variant(server, grpc_client, unnorm_key):
    img = frame(3, h=300, w=400)
    r = requests.post(f"{server.http_url}/act",
                      json={"image": img, "instruction": PROMPT, "unnorm_key": unnorm_key})
    assert r.status_code == 200 and r.headers["Content-Type"] == "application/json"
    want = grpc_client.predict(img, PROMPT, unnorm_key)
    assert [int(t) for t in r.headers["X-Vla-Tokens"].split(",")] == want.tokens
    assert "total;dur=" in r.headers["Server-Timing"]
    # deploy.py's "double-encoded" form for clients without json-numpy: a JSON string in, out.
    r = requests.post(f"{server.http_url}/act", json={"encoded": json_numpy.dumps(
        {"image": img, "instruction": PROMPT, "unnorm_key": unnorm_key})})
    assert r.status_code == 200
    reply = r.json()
    assert isinstance(reply, str)
    np.testing.assert_array_equal(json_numpy.loads(reply), want.action.astype(np.float64))


def test_session_id_makes_an_episode(server, grpc_client, unnorm_key):
    frames = [frame(t) for t in range(5)]
    replies = [requests.post(f"{server.http_url}/act",
                             json={"image": f, "instruction": PROMPT, "unnorm_key": unnorm_key,
                                   "session_id": "robot-7/episode-1"}) for f in frames]
    assert all(r.status_code == 200 for r in replies), [r.text for r in replies]
    assert [int(r.headers["X-Vla-Timestep"]) for r in replies] == list(range(5))
    assert len({r.headers["X-Vla-Session-Id"] for r in replies}) == 1
    assert int(replies[0].headers["X-Vla-Reused-Tokens"]) == 0
    assert any(int(r.headers["X-Vla-Reused-Tokens"]) > 0 for r in replies[1:])
    tokens = [[int(t) for t in r.headers["X-Vla-Tokens"].split(",")] for r in replies]
    assert tokens == grpc_episode_tokens(grpc_client, frames, PROMPT, unnorm_key)
    # A new instruction under the same id starts a new episode.
    r = requests.post(f"{server.http_url}/act",
                      json={"image": frames[0], "instruction": "open the drawer",
                            "unnorm_key": unnorm_key, "session_id": "robot-7/episode-1"})
    assert r.headers["X-Vla-Timestep"] == "0"


def post_raw(server: Server, data: bytes, path: str = "/act", method: str = "POST"):
    return requests.request(method, f"{server.http_url}{path}", data=data,
                            headers={"Content-Type": "application/json"}, timeout=60)


def test_bad_bodies_get_http_statuses_naming_the_field(server, grpc_client, unnorm_key):
    img = frame(0)
    good = {"image": img, "instruction": PROMPT, "unnorm_key": unnorm_key}
    dumps = json_numpy.dumps
    cases = [
        (b"not json", 400, "body"),
        (b'{"instruction": "\xff\xfe", "image": 1}', 400, "body"),  # invalid UTF-8
        (b"[" * 100 + b"]" * 100, 400, "body"),
        (dumps({"instruction": PROMPT}).encode(), 400, "image"),
        (dumps({"image": img}).encode(), 400, "instruction"),
        (dumps({**good, "image": img.astype(np.float32)}).encode(), 400, "image"),
        (dumps({**good, "image": img[:, :, 0].copy()}).encode(), 400, "image"),
        (dumps({**good, "image": np.zeros((0, 0, 3), np.uint8)}).encode(), 400, "image"),
        (dumps({**good, "instruction": 7}).encode(), 400, "instruction"),
        (dumps({**good, "unnorm_key": "no_such_dataset"}).encode(), 400, None),
        (dumps({**good, "image": np.zeros((1800, 1800, 3), np.uint8)}).encode(), 413, "body"),
    ]
    for body, status, field in cases:
        r = post_raw(server, body)
        assert r.status_code == status, (body[:80], r.status_code, r.text)
        err = json.loads(r.text)  # the plain json module would do: no arrays in an error
        assert err["code"] and err["error"], err
        assert err.get("field") == field, (body[:80], err)
    assert post_raw(server, b"", method="GET").status_code == 405
    r = post_raw(server, b"{}", path="/predict")
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND"
    health = requests.get(f"{server.http_url}/healthz", timeout=10)
    assert health.status_code == 200 and health.json() == {"status": "SERVING"}
    assert server.alive()
    assert requests.post(f"{server.http_url}/act", json=good).status_code == 200
    assert len(grpc_client.predict(img, PROMPT, unnorm_key).tokens) == 7
    assert server.metric("vla_requests_total", transport="http", rpc="Act", code="OK") > 0
    assert server.metric("vla_requests_total", transport="http", rpc="Act",
                         code="INVALID_ARGUMENT") >= len(cases) - 1


def test_session_requests_come_one_at_a_time(server, unnorm_key):
    """Two requests of one session_id at once: one runs, the other is told 409 (ABORTED)."""
    import concurrent.futures

    body = {"image": frame(0), "instruction": PROMPT, "unnorm_key": unnorm_key,
            "session_id": "concurrent"}
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        statuses = sorted(r.status_code for r in pool.map(
            lambda _: requests.post(f"{server.http_url}/act", json=body, timeout=60), range(8)))
    assert statuses[0] == 200 and set(statuses) <= {200, 409}, statuses


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pki")
    subprocess.run([str(REPO / "tests/e2e/make_test_pki.sh"), str(tmp)], check=True,
                   capture_output=True, timeout=120)
    tokens = tmp / "tokens.txt"
    tokens.write_text("robot-a 0123456789abcdef0123\n")
    s = Server([f"--tls_cert={tmp}/server.pem", f"--tls_key={tmp}/server.key",
                f"--auth_tokens_file={tokens}"])
    s.ca = str(tmp / "ca.pem")
    yield s
    s.close()


def test_tls_and_tokens_from_the_grpc_flags(tls_server, monkeypatch):
    port = tls_server.addr["http"].rsplit(":", 1)[1]
    url = f"https://localhost:{port}/act"
    info = requests.get(f"https://localhost:{port}/healthz", verify=tls_server.ca, timeout=10)
    assert info.status_code == 200  # no token needed for health
    body = {"image": frame(0), "instruction": PROMPT, "unnorm_key": "bridge_orig"}
    r = requests.post(url, json=body, verify=tls_server.ca, timeout=60)
    assert r.status_code == 401 and r.json()["code"] == "UNAUTHENTICATED"
    assert "Bearer" in r.headers["WWW-Authenticate"]
    for scheme in ("Bearer", "Api-Key"):
        r = requests.post(url, json=body, verify=tls_server.ca, timeout=60,
                          headers={"Authorization": f"{scheme} 0123456789abcdef0123"})
        assert r.status_code == 200, r.text
    with pytest.raises(requests.exceptions.ConnectionError):  # plaintext to a TLS port
        requests.post(f"http://localhost:{port}/act", json=body, timeout=10)
    # openpi's client over wss://, trusting the test CA through OpenSSL's SSL_CERT_FILE.
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    monkeypatch.setenv("SSL_CERT_FILE", tls_server.ca)
    ws_port = tls_server.ws_port
    client = WebsocketClientPolicy("wss://localhost", ws_port, api_key="0123456789abcdef0123")
    r = client.infer({"observation/image": frame(0), "prompt": PROMPT,
                      "unnorm_key": "bridge_orig"})
    assert r["actions"].shape == (1, 7)


def test_client_certificates_with_tls_client_ca(tmp_path):
    subprocess.run([str(REPO / "tests/e2e/make_test_pki.sh"), str(tmp_path)], check=True,
                   capture_output=True, timeout=120)
    s = Server([f"--tls_cert={tmp_path}/server.pem", f"--tls_key={tmp_path}/server.key",
                f"--tls_client_ca={tmp_path}/ca.pem"])
    try:
        url = f"https://localhost:{s.addr['http'].rsplit(':', 1)[1]}/act"
        body = {"image": frame(0), "instruction": PROMPT, "unnorm_key": "bridge_orig"}
        cert = (f"{tmp_path}/client-a.pem", f"{tmp_path}/client-a.key")
        r = requests.post(url, json=body, verify=f"{tmp_path}/ca.pem", cert=cert, timeout=60)
        assert r.status_code == 200, r.text
        # No client certificate, one of another CA: the handshake is refused (under TLS 1.3 the
        # client may see it as a reset rather than an SSL error: ConnectionError covers both).
        with pytest.raises(requests.exceptions.ConnectionError):
            requests.post(url, json=body, verify=f"{tmp_path}/ca.pem", timeout=10)
        rogue = (f"{tmp_path}/rogue.pem", f"{tmp_path}/rogue.key")
        with pytest.raises(requests.exceptions.ConnectionError):
            requests.post(url, json=body, verify=f"{tmp_path}/ca.pem", cert=rogue, timeout=10)
    finally:
        s.close()
