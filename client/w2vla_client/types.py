"""The contract's data types, as frozen dataclasses (numpy arrays inside, never protobuf or torch).

    >>> import numpy as np
    >>> from w2vla_client.types import Observation
    >>> obs = Observation(images={"main": np.zeros((224, 224, 3), np.uint8)}, instruction="pick the cube")
    >>> obs.step
    0

The server's engine and the robot SDK both speak these; `w2vla_client.codec` turns them into the protobuf
messages of `proto/w2vla/v1/policy.proto` and back.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

# The values of `RTCRequest.mode` the server accepts (the engine's dispatch is w2vla_core.action_head.rtc.MODES).
RTC_MODES = ("vjp", "jacobian_free", "prefix", "off")
# A session id: 1-64 letters, digits, '-' or '_' (the server refuses any other). \Z, not $: "$" also matches
# before a trailing newline, so "abc\n" passed.
SESSION_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}\Z")


@dataclass(frozen=True)
class RTCRequest:
    """Real-Time Chunking (arXiv 2506.07339) guidance toward the unexecuted rest of the previous chunk."""

    # d: actions that still execute from the previous chunk before the new one takes over.
    delay_steps: int
    # s: actions of the previous chunk already executed when the observation was taken.
    executed_steps: int
    # start_step of the previous chunk d and s refer to.
    prev_chunk_start_step: int
    # "vjp" (exact guidance, default), "jacobian_free", "prefix" (the first d actions are given to the action head
    # clean: a head trained with action_head.prefix_max_delay >= d continues them), or "off".
    mode: str = "vjp"
    # Clip on the guidance weight; 0 = the server's default.
    max_guidance: float = 0.0


@dataclass(frozen=True)
class Observation:
    """One control step of one robot."""

    # Current frame per view name, (H, W, 3) uint8.
    images: Dict[str, np.ndarray]
    # Task instruction.
    instruction: str = ""
    # Proprioceptive state (S,), float32; None when the model has no state token.
    state: Optional[np.ndarray] = None
    # Session id; empty only in stateless mode.
    session_id: str = ""
    # Client control step; strictly increasing by one within a session.
    step: int = 0
    # Client wall time, seconds since the epoch.
    timestamp: float = 0.0
    # Stateless mode: the whole wrist history per wrist view, (h, H, W, 3) uint8, oldest first.
    wrist_history: Dict[str, np.ndarray] = field(default_factory=dict)
    # Stateless mode flag: the server keeps nothing for this request.
    stateless: bool = False
    # Optional RTC guidance.
    rtc: Optional[RTCRequest] = None
    # Only append the wrist frame(s) to the session history (step advances, no inference, empty chunk back).
    observe_only: bool = False


@dataclass(frozen=True)
class StageTimings:
    """Server time per stage, milliseconds (device-synchronized)."""

    queue_ms: float = 0.0
    preprocess_ms: float = 0.0
    vlm_ms: float = 0.0
    wrist_encoder_ms: float = 0.0
    predictor_adapter_ms: float = 0.0
    action_head_ms: float = 0.0
    postprocess_ms: float = 0.0
    total_ms: float = 0.0
    batch_size: int = 1


@dataclass(frozen=True)
class ActionChunk:
    """Actions (H, A) float32 in the robot's action space, starting at `start_step`."""

    actions: np.ndarray
    start_step: int
    timings: StageTimings = field(default_factory=StageTimings)
    server_time: float = 0.0
    session_id: str = ""
    request_id: str = ""
    # The server had lost the session (restart/eviction) and started a fresh history for this request.
    session_recreated: bool = False

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True)
class Metadata:
    """What a client needs to know about the served model."""

    model_id: str
    action_dim: int
    action_horizon: int
    control_hz: float
    image_size: int
    wrist_image_size: int
    main_views: Tuple[str, ...]
    wrist_views: Tuple[str, ...]
    required_views: Tuple[str, ...]
    history_len: int
    history_stride: int
    state_dim: int
    server_version: str = ""
    session_ttl_s: float = 0.0
    max_sessions: int = 0
    # Views the VLM sees (empty from servers that predate the field).
    vlm_views: Tuple[str, ...] = ()


@dataclass(frozen=True)
class Session:
    session_id: str
    next_step: int = 0
    ttl_s: float = 0.0
