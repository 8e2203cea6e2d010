"""The engine room: one model, one inference thread, sessions, batching and RTC guidance.

- `core.Engine`: owns the model; a single worker thread batches requests of different sessions and runs them.
- `api.EngineAPI`: the typed interface every transport is written against (the engine implements it).
- `sessions.SessionStore`: each robot's server-side wrist history (TTL, cap, strict step order).
- `preprocess.Preprocessor`: a validated `Observation` -> the model's `Batch` (sizes, normalization, history).
- RTC guidance on the frozen prefix is the model's (`w2vla_core.action_head.rtc`); the engine passes the prefix.

`from w2vla_server.engine import Engine` works without spelling `core`; the heavy module (torch, the model) is
imported only when one of its names is asked for, so `engine.api` stays light for the transports.
"""

from __future__ import annotations

from typing import Any

_CORE = ("Engine", "describe", "request_noise", "request_seed")


def __getattr__(name: str) -> Any:
    if name in _CORE:
        from w2vla_server.engine import core

        return getattr(core, name)
    raise AttributeError(f"module 'w2vla_server.engine' has no attribute {name!r}")


__all__ = list(_CORE)
