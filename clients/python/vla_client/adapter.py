"""openpi / LeRobot style adapter: `infer(obs: dict) -> dict` over episodes of the server.

Code written against openpi's WebsocketClientPolicy ports with one line:

    policy = vla_client.VlaPolicy("127.0.0.1:50051", unnorm_key="bridge_orig")
    actions = policy.infer({"observation/image": frame, "prompt": "pick up the bowl"})["actions"]
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Union

import numpy as np

from .client import Episode, PolicyClient

IMAGE_KEYS = ("image", "observation/image", "observation.image", "observation.images.image",
              "base_rgb", "observation/exterior_image_1_left")
PROMPT_KEYS = ("prompt", "instruction", "task", "language_instruction")


def _find(obs: Dict[str, Any], keys: tuple, what: str, contains: str) -> Any:
    for k in keys:
        if k in obs:
            return obs[k]
    for k, v in obs.items():  # first key that looks right, e.g. "observation.images.top"
        if contains in k.lower():
            return v
    raise KeyError(f"obs: no {what} (expected one of {', '.join(keys)})")


class VlaPolicy:
    """`infer(obs)` runs one Step of a server episode; the episode starts on the first call
    and restarts when the prompt changes or after `reset()`. obs holds an image (HxWx3 uint8
    array, CHW float in [0, 1] is converted, or encoded bytes) under "image",
    "observation/image", ... and the instruction under "prompt" (or "instruction", "task").
    Returns {"actions": float32 array (1, action_dim)} (an action chunk of one, as openpi's),
    plus "tokens" and "stats". With episodic=False every call is a stateless Predict."""

    def __init__(self, client: Union[PolicyClient, str], unnorm_key: str = "",
                 policy: Union[int, str, None] = None, decode_mode: Union[int, str, None] = None,
                 episodic: bool = True, **client_kwargs: Any) -> None:
        self.client = PolicyClient(client, **client_kwargs) if isinstance(client, str) else client
        self.unnorm_key = unnorm_key
        self.policy = policy
        self.decode_mode = decode_mode
        self.episodic = episodic
        self._episode: Optional[Episode] = None
        self._prompt: Optional[str] = None

    @staticmethod
    def _image(image: Any) -> Any:
        if isinstance(image, (bytes, bytearray, memoryview)):
            return image
        arr = np.asarray(image)
        if arr.ndim == 4 and arr.shape[0] == 1:  # a batch of one
            arr = arr[0]
        if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:  # CHW -> HWC
            arr = np.transpose(arr, (1, 2, 0))
        if arr.dtype != np.uint8:
            if np.issubdtype(arr.dtype, np.floating) and arr.max(initial=0) <= 1.0:
                arr = arr * 255.0
            arr = np.clip(np.rint(arr), 0, 255).astype(np.uint8)
        return arr

    def infer(self, obs: Dict[str, Any]) -> Dict[str, Any]:
        image = self._image(_find(obs, IMAGE_KEYS, "image", "image"))
        prompt = _find(obs, PROMPT_KEYS, "prompt", "prompt")
        if isinstance(prompt, (list, tuple)):
            prompt = prompt[0]
        if not self.episodic:
            r = self.client.predict(image, str(prompt), self.unnorm_key)
        else:
            if self._episode is None or prompt != self._prompt:
                self.reset()
                self._episode = self.client.start_episode(
                    str(prompt), unnorm_key=self.unnorm_key, policy=self.policy,
                    decode_mode=self.decode_mode)
                self._prompt = prompt
            r = self._episode.step(image)
        return {"actions": r.action[None, :], "tokens": np.asarray(r.tokens, dtype=np.int32),
                "stats": r.stats}

    def reset(self) -> None:
        """Ends the current episode (if any); the next infer() starts a new one."""
        if self._episode is not None:
            episode, self._episode = self._episode, None
            try:
                episode.end()
            except Exception:  # an expired session has nothing to free
                pass

    def close(self) -> None:
        self.reset()
        self.client.close()

    def __enter__(self) -> "VlaPolicy":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
