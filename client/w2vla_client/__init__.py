"""w2vla-client: the thin robot-side SDK for the W2-VLA policy server.

    from w2vla_client import W2VLAClient, RealtimeController
    client = W2VLAClient("127.0.0.1:50051")                 # or transport="http" / "zenoh"
    chunk = client.act({"images": {"main": rgb, "wrist": wrist}, "state": q, "prompt": "pick up the cube"})

It must import without torch, transformers or any server module (tests/client/test_client_is_thin.py proves it), and
stays light: the public names below load on first use, and a transport's module (grpc, zenoh) only when that
transport is made. See client/README.md.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, List

__version__ = "0.1.0"

_EXPORTS = {
    "W2VLAClient": "w2vla_client.client",
    "RealtimeController": "w2vla_client.controller",
    "ControllerStats": "w2vla_client.controller",
    "Policy": "w2vla_client.controller",
    "Observation": "w2vla_client.types",
    "ActionChunk": "w2vla_client.types",
    "Metadata": "w2vla_client.types",
    "RTCRequest": "w2vla_client.types",
    "Session": "w2vla_client.types",
    "StageTimings": "w2vla_client.types",
    "W2VLAError": "w2vla_client.errors",
    "InvalidObservationError": "w2vla_client.errors",
    "SessionError": "w2vla_client.errors",
    "StepOrderError": "w2vla_client.errors",
    "ResourceExhaustedError": "w2vla_client.errors",
    "AuthError": "w2vla_client.errors",
    "ServerUnavailableError": "w2vla_client.errors",
    "DeadlineExceededError": "w2vla_client.errors",
    "InferenceError": "w2vla_client.errors",
    "tune_malloc": "w2vla_client.tuning",
    "set_nice": "w2vla_client.tuning",
}

__all__ = [
    "ActionChunk",
    "AuthError",
    "ControllerStats",
    "DeadlineExceededError",
    "InferenceError",
    "InvalidObservationError",
    "Metadata",
    "Observation",
    "Policy",
    "RTCRequest",
    "RealtimeController",
    "ResourceExhaustedError",
    "ServerUnavailableError",
    "Session",
    "SessionError",
    "StageTimings",
    "StepOrderError",
    "W2VLAClient",
    "W2VLAError",
    "__version__",
    "set_nice",
    "tune_malloc",
]
assert set(__all__) == set(_EXPORTS) | {"__version__"}

if TYPE_CHECKING:  # pragma: no cover
    from w2vla_client.client import W2VLAClient
    from w2vla_client.controller import ControllerStats, Policy, RealtimeController
    from w2vla_client.errors import (
        AuthError,
        DeadlineExceededError,
        InferenceError,
        InvalidObservationError,
        ResourceExhaustedError,
        ServerUnavailableError,
        SessionError,
        StepOrderError,
        W2VLAError,
    )
    from w2vla_client.tuning import set_nice, tune_malloc
    from w2vla_client.types import ActionChunk, Metadata, Observation, RTCRequest, Session, StageTimings


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'w2vla_client' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return __all__
