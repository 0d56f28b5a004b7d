"""Python client of the OpenVLA policy server (gRPC vla.v1.PolicyService).

    from vla_client import PolicyClient
    with PolicyClient("127.0.0.1:50051") as client:
        with client.start_episode("pick up the bowl", unnorm_key="bridge_orig") as ep:
            result = ep.step(frame)            # frame: HxWx3 uint8 numpy array or JPEG/PNG bytes
            result.action, result.tokens, result.stats["reuse_ratio"]
"""
from .adapter import VlaPolicy
from .client import (SESSION_ID_METADATA_KEY, Episode, EpisodeSummary, ModelInfo, PolicyClient,
                     StepResult, new_session_id)
from .errors import (AlreadyExistsError, DeadlineExceededError, FailedPreconditionError,
                     InvalidArgumentError, NotFoundError, PolicyError, ResourceExhaustedError,
                     UnauthenticatedError, UnavailableError)
from .images import to_proto

__all__ = [
    "PolicyClient", "Episode", "StepResult", "EpisodeSummary", "ModelInfo", "VlaPolicy",
    "PolicyError", "InvalidArgumentError", "NotFoundError", "FailedPreconditionError",
    "AlreadyExistsError", "ResourceExhaustedError", "UnavailableError", "DeadlineExceededError",
    "UnauthenticatedError",
    "to_proto", "new_session_id", "SESSION_ID_METADATA_KEY",
]
__version__ = "0.1.0"
