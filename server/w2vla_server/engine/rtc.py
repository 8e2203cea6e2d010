"""Real-Time Chunking for the engine: the math lives in the core, beside the action head
(`w2vla_core.action_head.rtc`); this module re-exports it for the server's callers.

    >>> from w2vla_server.engine.rtc import prefix_weights
    >>> [round(float(w), 3) for w in prefix_weights(10, delay=2, executed=4, schedule="linear")]
    [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

from w2vla_core.action_head.rtc import (
    MODES,
    SCHEDULES,
    Guide,
    guidance_weight,
    guided_sample,
    prefix_weights,
    sample_guided,
    shift_chunk,
)

__all__ = [
    "MODES",
    "SCHEDULES",
    "Guide",
    "guidance_weight",
    "guided_sample",
    "prefix_weights",
    "sample_guided",
    "shift_chunk",
]
