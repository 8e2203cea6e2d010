"""No silent random paper-size model: a model config that is not the ``tiny`` preset needs its pretrained weights.

    python -c "from w2vla_core.config import get_config; from w2vla_core.pretrained import check_pretrained_paths; \
check_pretrained_paths(get_config('w2vla-4b'), allow_random_init=False)"

Without ``vlm.pretrained_path`` the model builds a randomly initialised Qwen3-VL with the byte-level tiny tokenizer
(its ``<|image_pad|>`` is id 261, not Qwen's 151655), and without ``wrist_encoder.checkpoint`` a random V-JEPA 2.1
encoder that the trainer never updates (it is frozen). Either is almost never what a paper-size run wants, so the
CLIs call :func:`check_pretrained_paths` before any heavy work and refuse in one line unless the user opts in with
``--allow-random-init``. The ``tiny`` preset (tests, demos) is exempt. A model whose weights come from elsewhere
(``--init-weights``, ``--resume``, a checkpoint folder) is not checked: pass ``allow_random_init=True`` there.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from w2vla_core.config import W2VLAConfig

__all__ = ["DEFAULT_FLAGS", "RandomInitError", "check_pretrained_paths", "needs_pretrained_paths"]

# Config field -> the command-line flag that sets it (w2vla-train's names; callers pass their own).
DEFAULT_FLAGS: Mapping[str, str] = {
    "vlm.pretrained_path": "--vlm-path DIR",
    "wrist_encoder.checkpoint": "--wrist-checkpoint PATH",
    "allow_random_init": "--allow-random-init",
}
_WHAT = {
    "vlm.pretrained_path": "a local Qwen3-VL folder (config.json, *.safetensors, tokenizer files)",
    "wrist_encoder.checkpoint": "the V-JEPA 2.1 encoder .pt (key ema_encoder) or a transformers VJEPA2 folder",
}


class RandomInitError(ValueError):
    """A paper-size config without its pretrained paths (or with a path that does not exist)."""


def needs_pretrained_paths(cfg: W2VLAConfig) -> bool:
    """Whether a model built from ``cfg`` should start from pretrained weights: every config but the tiny preset."""
    return cfg.name != "tiny"


def check_pretrained_paths(
    cfg: W2VLAConfig, *, allow_random_init: bool, flags: Mapping[str, str] | None = None
) -> None:
    """Raise :class:`RandomInitError` (one line naming the fields, their flags and what they should point at) when
    ``cfg`` needs pretrained weights and ``vlm.pretrained_path`` or ``wrist_encoder.checkpoint`` is unset, unless
    ``allow_random_init``; a path that is set but does not exist is always an error. Touches no weights."""
    names = {**DEFAULT_FLAGS, **(flags or {})}
    paths = {"vlm.pretrained_path": cfg.vlm.pretrained_path, "wrist_encoder.checkpoint": cfg.wrist_encoder.checkpoint}
    for field_name, path in paths.items():
        if path and not os.path.exists(path):
            raise RandomInitError(
                f"{field_name} ({names[field_name]}): expected {_WHAT[field_name]}, got {path!r}, which does not exist"
            )
    if allow_random_init or not needs_pretrained_paths(cfg):
        return
    missing = [f for f, p in paths.items() if not p]
    if not missing:
        return
    parts = "; ".join(f"{f} ({names[f]}): expected {_WHAT[f]}, got None" for f in missing)
    raise RandomInitError(
        f"model {cfg.name!r} would start from random weights: {parts}. Pass the local paths, or "
        f"{names['allow_random_init']} to train from a random initialisation on purpose"
    )
