"""Exceptions of the client: one per gRPC status code the server reports (policy.proto)."""
from __future__ import annotations

from typing import Dict, Type

import grpc


class PolicyError(Exception):
    """A failed RPC. `code` is the grpc.StatusCode, `message` the server's status message
    (which names the offending thing: "image", "session", "instruction", ...)."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code: grpc.StatusCode = code
        self.message: str = message


class InvalidArgumentError(PolicyError):
    """INVALID_ARGUMENT: a malformed field (image, empty instruction, unnorm_key, ...)."""


class NotFoundError(PolicyError):
    """NOT_FOUND: unknown or expired session."""


class FailedPreconditionError(PolicyError):
    """FAILED_PRECONDITION: a timestep out of order, or a Step on an ended session."""


class AlreadyExistsError(PolicyError):
    """ALREADY_EXISTS: a client-chosen session id already in use."""


class ResourceExhaustedError(PolicyError):
    """RESOURCE_EXHAUSTED: no room for a new session's KV cache (or a message too large)."""


class UnavailableError(PolicyError):
    """UNAVAILABLE: the server is draining or cannot be reached."""


class DeadlineExceededError(PolicyError):
    """DEADLINE_EXCEEDED: the call ran past its deadline."""


class UnauthenticatedError(PolicyError):
    """UNAUTHENTICATED: the server wants a bearer token and got none, or an unknown one."""


_BY_CODE: Dict[grpc.StatusCode, Type[PolicyError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.NOT_FOUND: NotFoundError,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPreconditionError,
    grpc.StatusCode.ALREADY_EXISTS: AlreadyExistsError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceededError,
    grpc.StatusCode.UNAUTHENTICATED: UnauthenticatedError,
}


def from_rpc_error(error: grpc.RpcError) -> PolicyError:
    """The PolicyError subclass for a grpc.RpcError (PolicyError itself for other codes)."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    message = (error.details() if hasattr(error, "details") else None) or str(error)
    cls = _BY_CODE.get(code, PolicyError)
    return cls(code, message)
