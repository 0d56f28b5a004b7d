"""vla_client against the real vla-server (tiny model): info, predict, episodes with raw and
encoded images, a lost Step reply retried, error codes, the infer(obs) adapter."""
from __future__ import annotations

import grpc
import numpy as np
import pytest

import vla_client
from vla_client import images


def frame(t: int, h: int = 120, w: int = 160) -> np.ndarray:
    """A static scene with a square moving one pixel column per step."""
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[:, :, 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[:, :, 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[40:70, 30 + 4 * t:60 + 4 * t] = (250, 250, 40)
    return img


def test_info(client):
    info = client.info()
    assert info.model_name
    assert info.action_dim == 7
    assert info.unnorm_keys == sorted(info.unnorm_keys) and info.unnorm_keys
    assert info.default_policy.startswith("POLICY_")
    assert info.raw.image_size == 224


def test_predict_raw_and_encoded(client, unnorm_key):
    img = frame(0)
    raw = client.predict(img, "pick up the red block", unnorm_key)
    assert raw.action.shape == (7,) and raw.action.dtype == np.float32
    assert len(raw.tokens) == 7
    assert raw.stats["reused_tokens"] == 0 and raw.stats["recomputed_tokens"] == 256
    assert raw.stats["durations_ms"]["total"] > 0
    png = client.predict(images.encode(img, "png"), "pick up the red block", unnorm_key)
    assert png.tokens == raw.tokens  # lossless: the same pixels
    jpeg = client.predict(img, "pick up the red block", unnorm_key, encoding="jpeg")
    assert len(jpeg.tokens) == 7


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_episode_three_steps(client, unnorm_key, encoding):
    with client.start_episode("pick up the red block", unnorm_key=unnorm_key,
                              policy="infoentropy", decode_mode="greedy") as ep:
        assert len(ep.session_id) == 32
        assert ep.policy == "POLICY_INFOENTROPY" and ep.decode_mode == "DECODE_MODE_GREEDY"
        results = [ep.step(frame(t), encoding=encoding) for t in range(3)]
    assert [r.timestep for r in results] == [0, 1, 2]
    for r in results:
        assert r.action.shape == (7,) and len(r.tokens) == 7
        assert r.stats["reused_tokens"] + r.stats["recomputed_tokens"] == 256
        assert len(r.reused_token_indices) == r.stats["reused_tokens"]
    assert results[0].stats["reused_tokens"] == 0
    assert ep.summary is not None and ep.summary.steps == 3
    assert ep.summary.session_id == ep.session_id


def test_episode_with_encoded_bytes(client, unnorm_key):
    ep = client.start_episode("open the drawer", unnorm_key=unnorm_key)
    for t in range(3):
        r = ep.step(images.encode(frame(t), "jpeg"))
        assert r.timestep == t
    assert ep.end().steps == 3


class _RpcError(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode) -> None:
        self._code = code

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return "reply lost (test)"


class DropFirstStepReply(grpc.UnaryUnaryClientInterceptor):
    """Lets the first Step reach the server, then loses its reply (UNAVAILABLE)."""

    def __init__(self) -> None:
        self.dropped = 0
        self.steps_sent = 0

    def intercept_unary_unary(self, continuation, details, request):
        outcome = continuation(details, request)
        if details.method.endswith("/Step"):
            self.steps_sent += 1
            if self.dropped == 0:
                outcome.result()  # the server ran the step
                self.dropped += 1
                raise _RpcError(grpc.StatusCode.UNAVAILABLE)
        return outcome


def test_lost_step_reply_is_retried_with_the_same_timestep(server_address, client, unnorm_key):
    # Reference: the same episode without loss.
    with client.start_episode("pick up the red block", unnorm_key=unnorm_key) as ep:
        want = [ep.step(frame(t)) for t in range(3)]
    dropper = DropFirstStepReply()
    with vla_client.PolicyClient(server_address, timeout_s=60, retry_backoff_s=0.01,
                                 interceptors=[dropper]) as lossy:
        with lossy.start_episode("pick up the red block", unnorm_key=unnorm_key) as ep:
            got = [ep.step(frame(t)) for t in range(3)]
    assert dropper.dropped == 1 and dropper.steps_sent == 4
    assert got[0].retries == 1 and got[1].retries == 0
    assert [r.tokens for r in got] == [r.tokens for r in want]
    assert ep.summary.steps == 3  # the retry is not a new timestep


def test_retries_exhausted_raise_unavailable(server_address, unnorm_key):
    class AlwaysLose(DropFirstStepReply):
        def intercept_unary_unary(self, continuation, details, request):
            if details.method.endswith("/Step"):
                raise _RpcError(grpc.StatusCode.UNAVAILABLE)
            return continuation(details, request)

    with vla_client.PolicyClient(server_address, step_retries=2, retry_backoff_s=0.01,
                                 interceptors=[AlwaysLose()]) as lossy:
        ep = lossy.start_episode("pick up the red block", unnorm_key=unnorm_key)
        with pytest.raises(vla_client.UnavailableError) as e:
            ep.step(frame(0))
        assert e.value.code == grpc.StatusCode.UNAVAILABLE
        assert ep.timestep == 0
        ep.end()


def test_error_codes(client, unnorm_key):
    with pytest.raises(vla_client.InvalidArgumentError) as e:
        client.predict(frame(0), "", unnorm_key)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "instruction" in e.value.message
    with pytest.raises(vla_client.InvalidArgumentError):
        client.start_episode("", unnorm_key=unnorm_key)
    with pytest.raises(vla_client.InvalidArgumentError) as e:
        client.predict(frame(0), "pick", "no_such_dataset")
    assert "unnorm_key" in e.value.message
    with pytest.raises(vla_client.InvalidArgumentError):
        client.predict(b"not an image", "pick", unnorm_key)

    ep = client.start_episode("pick", unnorm_key=unnorm_key)
    ep.session_id = "0" * 32  # unknown session
    with pytest.raises(vla_client.NotFoundError) as e:
        ep.step(frame(0))
    assert e.value.code == grpc.StatusCode.NOT_FOUND and "session" in e.value.message
    assert isinstance(e.value, vla_client.PolicyError)

    ep = client.start_episode("pick", unnorm_key=unnorm_key)
    ep.step(frame(0))
    ep.timestep = 5  # neither last + 1 nor a retry
    with pytest.raises(vla_client.FailedPreconditionError) as e:
        ep.step(frame(1))
    assert "timestep" in e.value.message
    ep.end()


def test_bad_images_are_caught_locally():
    with pytest.raises(ValueError):
        images.to_proto(np.zeros((4, 4), dtype=np.float32))
    with pytest.raises(ValueError):
        images.to_proto(np.zeros((4, 4, 4), dtype=np.uint8))
    raw = images.to_proto(np.zeros((2, 3, 3), dtype=np.uint8))
    assert raw.raw.width == 3 and raw.raw.height == 2 and len(raw.raw.rgb) == 18


def test_infer_adapter(client, unnorm_key):
    policy = vla_client.VlaPolicy(client, unnorm_key=unnorm_key)
    out = [policy.infer({"observation/image": frame(t), "prompt": "pick up the red block"})
           for t in range(3)]
    assert out[0]["actions"].shape == (1, 7) and out[0]["actions"].dtype == np.float32
    assert policy._episode is not None and policy._episode.timestep == 3
    first = policy._episode
    # A new prompt starts a new episode; float CHW images in [0, 1] are accepted.
    chw = np.transpose(frame(0), (2, 0, 1)).astype(np.float32) / 255.0
    out2 = policy.infer({"image": chw, "instruction": "open the drawer"})
    assert out2["actions"].shape == (1, 7)
    assert first.summary is not None and first.summary.steps == 3
    policy.reset()
    stateless = vla_client.VlaPolicy(client, unnorm_key=unnorm_key, episodic=False)
    assert stateless.infer({"image": frame(0), "prompt": "pick"})["actions"].shape == (1, 7)
