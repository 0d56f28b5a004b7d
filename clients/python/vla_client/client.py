"""PolicyClient and Episode: the vla.v1.PolicyService over a grpc channel."""
from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, TypeVar, Union

import grpc
import numpy as np

from . import errors, security
from ._gen import policy_pb2 as pb
from ._gen import policy_pb2_grpc as pb_grpc
from .images import ImageLike, to_proto

T = TypeVar("T")

#: Status codes after which a Step is resent with the same timestep (the server answers a
#: resent last timestep with the stored reply, so a lost reply costs no second inference).
RETRYABLE_CODES = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)

#: The request metadata key that carries the session id on every session RPC, so that a proxy
#: in front of several replicas routes all calls of a session to the replica that holds it
#: (deploy/nginx/ in the repository).
SESSION_ID_METADATA_KEY = "x-vla-session-id"


def new_session_id() -> str:
    """A fresh random 128-bit session id: 32 lowercase hex characters."""
    return secrets.token_hex(16)


def _session_metadata(session_id: str) -> Tuple[Tuple[str, str], ...]:
    """The routing metadata of a session RPC. None for an empty id, or for one that is no
    valid header value (the server rejects such an id anyway)."""
    ok = session_id and session_id.isascii() and session_id.isprintable()
    return ((SESSION_ID_METADATA_KEY, session_id),) if ok else ()


def _enum(enum_type: Any, value: Union[int, str, None], prefix: str) -> int:
    """Accepts an enum number, its full name ("POLICY_VLA_CACHE") or its short name
    ("vla_cache"); None is 0 (unspecified)."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value
    name = value.upper()
    if not name.startswith(prefix):
        name = prefix + name
    return enum_type.Value(name)


def _stats(stats: pb.StepStats) -> Dict[str, Any]:
    """StepStats as a plain dict (every field, durations_ms as a dict of floats)."""
    d: Dict[str, Any] = {f.name: getattr(stats, f.name) for f in stats.DESCRIPTOR.fields}
    d["durations_ms"] = dict(stats.durations_ms)
    return d


@dataclass
class ModelInfo:
    """GetModelInfoResponse as a dict-like dataclass (all fields of the proto in `raw`)."""

    model_name: str
    device: str
    action_dim: int
    unnorm_keys: List[str]
    default_unnorm_key: str
    default_policy: str
    server_version: str
    raw: pb.GetModelInfoResponse = field(repr=False)


@dataclass
class StepResult:
    """One control step: the un-normalised action (float32, action_dim), the 7 action token
    ids, the step's statistics (StepStats as a dict: reused_tokens, reuse_ratio,
    prefill_flops, durations_ms, ...), and the reused/important/static visual token indices."""

    action: np.ndarray
    tokens: List[int]
    stats: Dict[str, Any]
    timestep: int = 0
    reused_token_indices: List[int] = field(default_factory=list)
    important_token_indices: List[int] = field(default_factory=list)
    static_token_indices: List[int] = field(default_factory=list)
    retries: int = 0


@dataclass
class EpisodeSummary:
    """EndEpisodeResponse: steps run (retries not counted) and the episode's totals."""

    session_id: str
    steps: int
    mean_reuse_ratio: float
    total_prefill_flops: int
    total_full_prefill_flops: int
    mean_step_ms: float


class PolicyClient:
    """A client of one vla-server.

    >>> with PolicyClient("127.0.0.1:50051") as client:
    ...     with client.start_episode("pick up the bowl", unnorm_key="bridge_orig") as ep:
    ...         action = ep.step(frame).action

    `timeout_s` is the deadline of every call; `step_retries` how many times a Step whose
    reply was lost (UNAVAILABLE / DEADLINE_EXCEEDED) is resent with the same timestep;
    `encoding` ("raw", "jpeg", "png") how numpy images are sent. Failed calls raise
    vla_client.PolicyError subclasses carrying the gRPC code and the server's message.

    Security (vla_client.security): `root_certificates` (the CA of the server's certificate),
    `private_key` + `certificate_chain` (this client's certificate, for mutual TLS) are PEM
    bytes or paths to PEM files; any of them, `server_name` (the name the server's certificate
    must carry, if not the address's host) or `tls=True` (the system's roots) makes the
    channel TLS. `token` is sent as "authorization: Bearer TOKEN" with every call. A server
    that wants a token answers UnauthenticatedError without one; a refused TLS handshake
    shows as UnavailableError.
    """

    def __init__(
        self,
        address: str,
        timeout_s: float = 30.0,
        step_retries: int = 3,
        retry_backoff_s: float = 0.1,
        encoding: str = "raw",
        max_message_bytes: int = 64 << 20,
        interceptors: Sequence[grpc.UnaryUnaryClientInterceptor] = (),
        channel: Optional[grpc.Channel] = None,
        root_certificates: Optional[security.PemSource] = None,
        private_key: Optional[security.PemSource] = None,
        certificate_chain: Optional[security.PemSource] = None,
        token: Optional[str] = None,
        server_name: Optional[str] = None,
        tls: bool = False,
    ) -> None:
        self.address = address
        self.timeout_s = timeout_s
        self.step_retries = step_retries
        self.retry_backoff_s = retry_backoff_s
        self.encoding = encoding
        if channel is None:
            channel = security.make_channel(address, options=[
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
            ], tls=tls, root_certificates=root_certificates, private_key=private_key,
                certificate_chain=certificate_chain, server_name=server_name)
        self._own_channel = channel
        if token is not None:
            interceptors = (security.BearerToken(token), *interceptors)
        if interceptors:
            channel = grpc.intercept_channel(channel, *interceptors)
        self._channel = channel
        self._stub = pb_grpc.PolicyServiceStub(channel)

    # --- plumbing ----------------------------------------------------------------------------
    def _call(self, fn: Callable[..., T], request: Any, timeout_s: Optional[float] = None,
              metadata: Sequence[Tuple[str, str]] = ()) -> T:
        try:
            return fn(request, timeout=self.timeout_s if timeout_s is None else timeout_s,
                      metadata=tuple(metadata))
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Blocks until the channel is connected (raises UnavailableError after timeout_s)."""
        try:
            grpc.channel_ready_future(self._own_channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            raise errors.UnavailableError(grpc.StatusCode.UNAVAILABLE,
                                          f"server {self.address} not ready after {timeout_s} s") from None

    def close(self) -> None:
        self._own_channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- RPCs ------------------------------------------------------------------------------
    def info(self) -> ModelInfo:
        """GetModelInfo: the loaded model and the server's defaults."""
        r = self._call(self._stub.GetModelInfo, pb.GetModelInfoRequest())
        return ModelInfo(model_name=r.model_name, device=r.device, action_dim=r.action_dim,
                         unnorm_keys=list(r.unnorm_keys), default_unnorm_key=r.default_unnorm_key,
                         default_policy=pb.ReusePolicy.Name(r.default_policy),
                         server_version=r.server_version, raw=r)

    def predict(self, image: ImageLike, instruction: str, unnorm_key: str = "",
                encoding: Optional[str] = None) -> StepResult:
        """Predict: one stateless full-prefill inference, one action."""
        req = pb.PredictRequest(image=to_proto(image, encoding or self.encoding),
                                instruction=instruction, unnorm_key=unnorm_key)
        r = self._call(self._stub.Predict, req)
        return StepResult(action=np.asarray(r.action, dtype=np.float32), tokens=list(r.tokens),
                          stats=_stats(r.stats))

    def start_episode(
        self,
        instruction: str,
        unnorm_key: str = "",
        policy: Union[int, str, None] = None,
        decode_mode: Union[int, str, None] = None,
        params: Optional[Dict[str, Any]] = None,
        session_id: str = "",
        relaxed_bins: int = 0,
    ) -> "Episode":
        """StartEpisode. `policy` is a ReusePolicy ("infoentropy", "vla_cache", "none",
        "POLICY_FASTV", or the number), `decode_mode` a DecodeMode ("greedy", "verify", ...),
        `params` ReuseParams fields by name (unset: the server's defaults). An empty
        `session_id` is chosen here (new_session_id()) so that it can be sent as routing
        metadata on this first call too."""
        session_id = session_id or new_session_id()
        req = pb.StartEpisodeRequest(
            instruction=instruction, unnorm_key=unnorm_key, session_id=session_id,
            policy=_enum(pb.ReusePolicy, policy, "POLICY_"),
            decode_mode=_enum(pb.DecodeMode, decode_mode, "DECODE_MODE_"),
            relaxed_bins=relaxed_bins)
        if params:
            req.params.CopyFrom(pb.ReuseParams(**params))
        r = self._call(self._stub.StartEpisode, req, metadata=_session_metadata(session_id))
        return Episode(self, r)


class Episode:
    """One session: `step(image)` per control step (timesteps 0, 1, ... kept here), `end()`
    to free it; a context manager that ends the session on exit."""

    def __init__(self, client: PolicyClient, started: pb.StartEpisodeResponse) -> None:
        self._client = client
        self.started = started
        self.session_id: str = started.session_id
        self.policy: str = pb.ReusePolicy.Name(started.policy)
        self.decode_mode: str = pb.DecodeMode.Name(started.decode_mode)
        self.unnorm_key: str = started.unnorm_key
        self.timestep: int = 0  # the next timestep to send
        self.summary: Optional[EpisodeSummary] = None

    def step(self, image: ImageLike, encoding: Optional[str] = None) -> StepResult:
        """Step: runs the next timestep on `image`. A reply lost to UNAVAILABLE or
        DEADLINE_EXCEEDED is asked for again by resending the same timestep (up to the
        client's step_retries, with exponential backoff); other errors raise at once and
        leave the session unchanged (the same timestep is sent next time)."""
        c = self._client
        req = pb.StepRequest(session_id=self.session_id, timestep=self.timestep,
                             image=to_proto(image, encoding or c.encoding))
        attempt = 0
        while True:
            try:
                r = c._stub.Step(req, timeout=c.timeout_s,
                                 metadata=_session_metadata(self.session_id))
                break
            except grpc.RpcError as e:
                code = e.code() if hasattr(e, "code") else None
                if code in RETRYABLE_CODES and attempt < c.step_retries:
                    time.sleep(c.retry_backoff_s * (2 ** attempt))
                    attempt += 1
                    continue
                raise errors.from_rpc_error(e) from None
        self.timestep += 1
        return StepResult(action=np.asarray(r.action, dtype=np.float32), tokens=list(r.tokens),
                          stats=_stats(r.stats), timestep=r.timestep,
                          reused_token_indices=list(r.reused_token_indices),
                          important_token_indices=list(r.important_token_indices),
                          static_token_indices=list(r.static_token_indices), retries=attempt)

    def end(self) -> EpisodeSummary:
        """EndEpisode: frees the session and returns its summary (idempotent here)."""
        if self.summary is None:
            r = self._client._call(self._client._stub.EndEpisode,
                                   pb.EndEpisodeRequest(session_id=self.session_id),
                                   metadata=_session_metadata(self.session_id))
            self.summary = EpisodeSummary(
                session_id=r.session_id, steps=r.steps, mean_reuse_ratio=r.mean_reuse_ratio,
                total_prefill_flops=r.total_prefill_flops,
                total_full_prefill_flops=r.total_full_prefill_flops, mean_step_ms=r.mean_step_ms)
        return self.summary

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        try:
            self.end()
        except errors.PolicyError:
            if exc_type is None:
                raise
