"""openpi's WebSocket protocol against the real vla-server, driven by the real client package
(openpi-client 0.1.2's WebsocketClientPolicy, pinned in tests/transports/requirements.txt):
metadata, a 20-step episode whose tokens match the same frames over gRPC, episodes started by
reset / session_id / a new prompt, 16 concurrent WebSocket episodes beside gRPC episodes with an
isolation check, tokens (Api-Key), and bad frames answered clearly while the server goes on."""
from __future__ import annotations

import concurrent.futures
import io
import socket
import base64
import os

import msgpack
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from PIL import Image

from conftest import PROMPT, Server, frame, grpc_episode_tokens


def policy(server: Server, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy("127.0.0.1", server.ws_port, **kw)


def obs(img, prompt: str = PROMPT, **extra):
    return {"observation/image": img, "observation/wrist_image": img,
            "observation/state": np.zeros(8, np.float32), "prompt": prompt, **extra}


def test_metadata_names_the_model(server, grpc_client):
    md = policy(server).get_server_metadata()
    info = grpc_client.info()
    assert md["model"] == info.model_name
    assert md["action_dim"] == info.action_dim == 7
    assert md["image_size"] == 224
    assert md["unnorm_keys"] == info.unnorm_keys
    assert md["default_policy"] == "infoentropy"
    assert md["server_version"] == info.server_version
    assert md["image_keys"][0] == "observation/image"


def test_twenty_step_episode_matches_grpc(server, grpc_client, unnorm_key):
    frames = [frame(t) for t in range(20)]
    client = policy(server)
    replies = [client.infer(obs(f, unnorm_key=unnorm_key)) for f in frames]
    for t, r in enumerate(replies):
        assert r["actions"].shape == (1, 7) and r["actions"].dtype == np.float32
        assert r["timestep"] == t
        assert len(r["tokens"]) == 7
        assert r["server_timing"]["infer_ms"] > 0
        assert r["reuse"]["reused_tokens"] + r["reuse"]["recomputed_tokens"] == 256
    assert len({r["session_id"] for r in replies}) == 1, "one connection, one episode"
    assert replies[0]["reuse"]["reused_tokens"] == 0
    assert any(r["reuse"]["reused_tokens"] > 0 for r in replies[1:]), "no reuse after step 0"
    assert [r["tokens"] for r in replies] == grpc_episode_tokens(grpc_client, frames, PROMPT,
                                                                 unnorm_key)
    # The actions too: the same tokens, the same un-normalisation.
    with grpc_client.start_episode(PROMPT, unnorm_key=unnorm_key) as ep:
        for f, r in zip(frames[:3], replies[:3]):
            np.testing.assert_array_equal(r["actions"][0], ep.step(f).action)


def test_images_of_any_size_and_encoded_bytes(server, grpc_client, unnorm_key):
    big = frame(0, h=480, w=640)
    png = io.BytesIO()
    Image.fromarray(big).save(png, format="PNG")
    client = policy(server)
    by_array = client.infer(obs(big, unnorm_key=unnorm_key))
    client = policy(server)
    by_png = client.infer({"image": png.getvalue(), "prompt": PROMPT, "unnorm_key": unnorm_key})
    assert by_png["tokens"] == by_array["tokens"]  # PNG is lossless: the same pixels
    assert by_array["tokens"] == grpc_client.predict(big, PROMPT, unnorm_key).tokens


def test_reset_session_id_and_prompt_start_new_episodes(server, unnorm_key):
    client = policy(server)
    a = [client.infer(obs(frame(t), unnorm_key=unnorm_key)) for t in range(2)]
    assert [r["timestep"] for r in a] == [0, 1]
    reset = client.infer({"endpoint": "reset"})
    assert reset == {"reset": True, "ended_session_id": a[0]["session_id"]}
    b = client.infer(obs(frame(0), unnorm_key=unnorm_key))
    assert b["timestep"] == 0 and b["session_id"] != a[0]["session_id"]
    c = client.infer(obs(frame(1), prompt="open the drawer", unnorm_key=unnorm_key))
    assert c["timestep"] == 0 and c["session_id"] != b["session_id"]  # a new prompt
    d = [client.infer(obs(frame(t), prompt="open the drawer", unnorm_key=unnorm_key,
                          session_id="arena-1", endpoint="infer")) for t in range(2)]
    assert [r["timestep"] for r in d] == [0, 1]  # RoboArena: a new session_id, a new episode
    e = client.infer(obs(frame(2), prompt="open the drawer", unnorm_key=unnorm_key,
                         session_id="arena-2"))
    assert e["timestep"] == 0 and e["session_id"] != d[0]["session_id"]


def run_ws_episode(server: Server, frames, prompt: str, unnorm_key: str):
    client = policy(server)
    return [client.infer(obs(f, prompt=prompt, unnorm_key=unnorm_key))["tokens"] for f in frames]


def test_sixteen_websocket_and_four_grpc_episodes_at_once_stay_isolated(server, grpc_client,
                                                                        unnorm_key):
    prompts = [PROMPT, "open the drawer", "put the spoon in the cup", "wipe the table"]
    episodes = [([frame(t, offset=i) for t in range(6)], prompts[i % 4]) for i in range(20)]
    # Each episode alone first, over gRPC: the reference.
    reference = [grpc_episode_tokens(grpc_client, f, p, unnorm_key) for f, p in episodes]
    distinct = {tuple(map(tuple, r)) for r in reference}
    assert len(distinct) >= 15, "the episodes must differ for the check to mean anything"
    steps_before = server.metric("vla_step_duration_seconds_count", stage="total")
    with concurrent.futures.ThreadPoolExecutor(max_workers=20) as pool:
        ws = [pool.submit(run_ws_episode, server, f, p, unnorm_key) for f, p in episodes[:16]]
        grpc = [pool.submit(grpc_episode_tokens, grpc_client, f, p, unnorm_key)
                for f, p in episodes[16:]]
        got = [x.result(timeout=300) for x in ws + grpc]
    for i, (tokens, ref) in enumerate(zip(got, reference)):
        assert tokens == ref, f"episode {i} ({'ws' if i < 16 else 'grpc'}) differs when concurrent"
    assert server.metric("vla_step_duration_seconds_count", stage="total") - steps_before == 120


def raw_ws(server: Server):
    return websockets.sync.client.connect(f"ws://127.0.0.1:{server.ws_port}", max_size=None,
                                          compression=None)


def expect_error(server: Server, frame_bytes, message: str, text: bool = False) -> None:
    """Sends one frame; the server must answer a text frame holding `message`, then close 1011."""
    with raw_ws(server) as ws:
        ws.recv()  # metadata
        ws.send(frame_bytes if not text else frame_bytes.decode())
        reply = ws.recv()
        assert isinstance(reply, str) and message in reply, reply
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.recv()
        assert closed.value.rcvd.code == 1011


def still_serving(server: Server, grpc_client, unnorm_key) -> None:
    assert server.alive()
    r = policy(server).infer(obs(frame(0), unnorm_key=unnorm_key))
    assert r["actions"].shape == (1, 7)
    assert len(grpc_client.predict(frame(0), PROMPT, unnorm_key).tokens) == 7


def test_bad_frames_are_answered_and_the_server_goes_on(server, grpc_client, unnorm_key):
    good = obs(frame(0), unnorm_key=unnorm_key)
    pack = msgpack_numpy.packb
    cases = [
        (b"\xc1 not msgpack", "frame: not msgpack"),
        (msgpack.packb([1, 2, 3]), "frame: expected a msgpack map"),
        (pack({**good, "observation/image": frame(0).astype(np.float32)}),
         "observation/image: dtype \"<f4\" is not uint8"),
        (pack({**good, "observation/image": frame(0)[:, :, :2].copy()}),
         "observation/image: shape [224, 224, 2] is not [H, W, 3]"),
        (pack({**good, "observation/image": np.zeros((0, 0, 3), np.uint8)}),
         "observation/image: shape [0, 0, 3] has no pixels"),
        (pack({**good, "observation/image": np.zeros((5000, 10, 3), np.uint8)}),
         "exceeds the server limit"),
        (pack({k: v for k, v in good.items() if k != "prompt"}), "prompt: missing"),
        (pack({k: v for k, v in good.items() if k != "observation/image"}),
         "observation/image: missing"),
        (pack({**good, "observation/image": b"\x89PNG\r\n\x1a\n garbage"}),
         "observation/image: PNG"),
        (pack({**good, "unnorm_key": "no_such_dataset"}), "no_such_dataset"),
        # A prompt whose str bytes are not UTF-8 (msgpack can carry them; Python cannot make it).
        (b"\x82\xa6prompt\xa2\xff\xfe\xa5image" + pack(frame(0)), "prompt: not valid UTF-8"),
    ]
    for frame_bytes, message in cases:
        expect_error(server, frame_bytes, message)
    expect_error(server, b"a text frame", "frame: a text frame", text=True)
    # The real client surfaces the error text as its RuntimeError.
    with pytest.raises(RuntimeError, match="prompt: missing"):
        policy(server).infer({"observation/image": frame(0)})
    still_serving(server, grpc_client, unnorm_key)


def test_a_huge_frame_is_refused_with_1009(server, grpc_client, unnorm_key):
    with raw_ws(server) as ws:
        ws.recv()
        huge = msgpack_numpy.packb(obs(np.zeros((1800, 1800, 3), np.uint8)))  # 9.7 MB > 8 MiB
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.send(huge)
            ws.recv()
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    still_serving(server, grpc_client, unnorm_key)


def test_a_socket_closed_mid_frame_ends_only_that_connection(server, grpc_client, unnorm_key):
    port = server.ws_port
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                   "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += s.recv(4096)
        assert head.startswith(b"HTTP/1.1 101")
        # A masked binary frame announcing 1000 bytes, of which 10 are sent.
        s.sendall(bytes([0x82, 0x80 | 126]) + (1000).to_bytes(2, "big") + os.urandom(4) +
                  b"0123456789")
    still_serving(server, grpc_client, unnorm_key)


def test_requests_are_counted_by_transport(server):
    assert server.metric("vla_requests_total", transport="websocket", rpc="Infer", code="OK") > 0
    assert server.metric("vla_requests_total", transport="websocket", rpc="Infer",
                         code="INVALID_ARGUMENT") > 0
    assert server.metric("vla_requests_total", transport="websocket", rpc="Reset", code="OK") > 0
    assert server.metric("vla_requests_total", transport="grpc", rpc="Step", code="OK") > 0


@pytest.fixture(scope="module")
def token_server(tmp_path_factory):
    tokens = tmp_path_factory.mktemp("tokens") / "tokens.txt"
    tokens.write_text("robot-a 0123456789abcdef0123\nrobot-b fedcba9876543210fedc\n")
    s = Server([f"--auth_tokens_file={tokens}"])
    yield s
    s.close()


def test_api_key_is_required_and_binds_the_episode(token_server):
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        policy(token_server)
    assert refused.value.response.status_code == 401
    with pytest.raises(websockets.exceptions.InvalidStatus):
        policy(token_server, api_key="not-a-known-token-at-all")
    client = policy(token_server, api_key="0123456789abcdef0123")
    r = [client.infer(obs(frame(t), unnorm_key=client.get_server_metadata()["unnorm_keys"][0]))
         for t in range(2)]
    assert [x["timestep"] for x in r] == [0, 1]
    assert token_server.metric("vla_requests_total", transport="websocket", rpc="Connect",
                               code="UNAUTHENTICATED") == 2
