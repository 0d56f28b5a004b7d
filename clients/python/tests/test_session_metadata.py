"""The session routing metadata (x-vla-session-id) against the real vla-server: the client
chooses the id for StartEpisode and sends it on every session call; the server refuses a call
whose metadata names another session (INVALID_ARGUMENT)."""
from __future__ import annotations

import re
from typing import List, Tuple

import grpc
import pytest

import vla_client
from vla_client._gen import policy_pb2 as pb
from vla_client._gen import policy_pb2_grpc as pb_grpc

from test_client import frame


class RecordMetadata(grpc.UnaryUnaryClientInterceptor):
    """Records (method, outgoing metadata, request) of every call, then sends it unchanged."""

    def __init__(self) -> None:
        self.calls: List[Tuple[str, dict, object]] = []

    def intercept_unary_unary(self, continuation, details, request):
        self.calls.append((details.method.rsplit("/", 1)[-1], dict(details.metadata or ()),
                           request))
        return continuation(details, request)


def test_new_session_id_is_random_128_bit_lowercase_hex():
    ids = {vla_client.new_session_id() for _ in range(1000)}
    assert len(ids) == 1000
    assert all(re.fullmatch(r"[0-9a-f]{32}", i) for i in ids)


def test_every_session_call_carries_the_session_id(server_address, unnorm_key):
    rec = RecordMetadata()
    key = vla_client.SESSION_ID_METADATA_KEY
    with vla_client.PolicyClient(server_address, timeout_s=60, interceptors=[rec]) as client:
        client.info()
        with client.start_episode("pick up the red block", unnorm_key=unnorm_key) as ep:
            ep.step(frame(0))
            ep.step(frame(1))
    methods = [m for m, _, _ in rec.calls]
    assert methods == ["GetModelInfo", "StartEpisode", "Step", "Step", "EndEpisode"]
    assert key not in rec.calls[0][1]  # not a session call
    start_request = rec.calls[1][2]
    assert re.fullmatch(r"[0-9a-f]{32}", start_request.session_id)  # chosen by the client
    assert ep.session_id == start_request.session_id
    for method, metadata, _ in rec.calls[1:]:
        assert metadata.get(key) == ep.session_id, method


def test_metadata_naming_another_session_is_invalid_argument(server_address, client, unnorm_key):
    key = vla_client.SESSION_ID_METADATA_KEY
    other = vla_client.new_session_id()
    ep = client.start_episode("pick up the red block", unnorm_key=unnorm_key)
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server_address))
    calls = [
        (stub.Step, pb.StepRequest(session_id=ep.session_id, timestep=0,
                                   image=vla_client.to_proto(frame(0), "raw"))),
        (stub.EndEpisode, pb.EndEpisodeRequest(session_id=ep.session_id)),
        (stub.StartEpisode, pb.StartEpisodeRequest(instruction="x", unnorm_key=unnorm_key,
                                                   session_id=vla_client.new_session_id())),
        # Metadata but no id: the server would pick one that the proxy never routed by.
        (stub.StartEpisode, pb.StartEpisodeRequest(instruction="x", unnorm_key=unnorm_key)),
    ]
    for fn, request in calls:
        with pytest.raises(grpc.RpcError) as e:
            fn(request, timeout=60, metadata=((key, other),))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "session_id" in e.value.details() and key in e.value.details()
    # Nothing happened to the session: its first step still works, then it ends.
    assert ep.step(frame(0)).timestep == 0
    assert ep.end().steps == 1
