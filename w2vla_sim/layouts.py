"""Layout seeds: one integer fixes a simulator layout (object and goal placement), split into train and eval.

    >>> from w2vla_sim.layouts import layout_seeds, split_of_seed
    >>> layout_seeds("train", 3)
    [1000, 1001, 1002]
    >>> layout_seeds("eval", 3), split_of_seed(1500)
    ([0, 1, 2], 'train')

Convention (shared by every adapter in this package):

- **eval** layouts are seeds ``0 .. 999``: ``w2vla-eval`` and ``w2vla-demo`` draw from here, so evaluation
  numbers are comparable across runs (the figures in docs/demo.md use seeds 0..99);
- **train** layouts are seeds ``1000`` and up: ``w2vla-sim record`` draws from here only.

The two ranges are disjoint by construction. ``w2vla-sim record`` also writes the seeds it used to
``DIR/meta/w2vla_layouts.json``; :func:`load_used_seeds` reads them back so evaluation can check that it
never runs on a layout a demonstration came from (:func:`eval_seeds` with ``exclude``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

TRAIN_SEED_BASE = 1000  # first train layout seed; eval seeds are [0, TRAIN_SEED_BASE)
LAYOUTS_FILE = "meta/w2vla_layouts.json"  # relative to a recorded dataset root
SPLITS = ("train", "eval")


class LayoutRefused(ValueError):
    """A train layout seed an adapter will not use (e.g. its placement copies a fixed evaluation layout).

    ``w2vla-sim record`` skips such seeds (listed as ``refused_seeds``) instead of counting an expert failure."""


def split_of_seed(seed: int) -> str:
    """Return ``"train"`` or ``"eval"`` for a layout seed; negative seeds raise ``ValueError``."""
    if seed < 0:
        raise ValueError(f"layout seed: expected >= 0, got {seed}")
    return "train" if seed >= TRAIN_SEED_BASE else "eval"


def layout_seed(split: str, index: int) -> int:
    """Seed of the ``index``-th layout of a split (eval: ``index < 1000``)."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    if index < 0:
        raise ValueError(f"layout index: expected >= 0, got {index}")
    if split == "eval":
        if index >= TRAIN_SEED_BASE:
            raise ValueError(
                f"eval layout index: expected < {TRAIN_SEED_BASE} (seeds >= {TRAIN_SEED_BASE} are "
                f"train layouts), got {index}"
            )
        return index
    return TRAIN_SEED_BASE + index


def layout_seeds(split: str, n: int, start: int = 0) -> list[int]:
    """``n`` consecutive layout seeds of ``split`` beginning at layout index ``start``."""
    return [layout_seed(split, start + i) for i in range(n)]


def eval_seeds(n: int, start: int = 0, exclude: Iterable[int] = ()) -> list[int]:
    """``n`` eval seeds from ``start`` on, skipping any in ``exclude`` (e.g. :func:`load_used_seeds`)."""
    bad = {int(s) for s in exclude}
    out: list[int] = []
    i = start
    while len(out) < n:
        s = layout_seed("eval", i)
        if s not in bad:
            out.append(s)
        i += 1
    return out


def write_layouts(
    root: str | Path, env: str, seeds: list[int], failed_seeds: list[int], extra: dict[str, Any] | None = None
) -> Path:
    """Write ``root/meta/w2vla_layouts.json``: the layouts a recorded dataset used (episode order)."""
    path = Path(root) / LAYOUTS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "env": env,
        "split": "train",
        "train_seed_base": TRAIN_SEED_BASE,
        "seeds": [int(s) for s in seeds],  # seeds[i] is the layout of episode i
        "failed_seeds": [int(s) for s in failed_seeds],  # expert failed there: not in the dataset
    }
    if extra:
        doc.update(extra)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_used_seeds(root: str | Path) -> set[int]:
    """All layout seeds a recorded dataset touched (kept and failed); empty set if it has no layouts file."""
    path = Path(root) / LAYOUTS_FILE
    if not path.exists():
        return set()
    doc = json.loads(path.read_text())
    return {int(s) for s in doc.get("seeds", [])} | {int(s) for s in doc.get("failed_seeds", [])}
