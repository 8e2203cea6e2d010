"""Read the official W2-VLA-CoT labels (``episode_XXXXXX.npz``, one per LeRobot episode) for training.

The release (Hugging Face ``yuuu94/W2-VLA-CoT``, see docs/official/data.md) keeps the CoT text apart from the
LeRobot action data. The official loader (``starVLA/dataloader/subtask_m2w_datasets_w2.py``) reads
``<label_dir>/<dataset folder name>/episode_{episode_index:06d}.npz`` and takes the text of frame ``t`` from the
frame-aligned array ``cot_train_text`` ("Subtask: ...\\nReasoning: ...\\nWrist: ..."); ``num_frames`` is the
episode length.

    python -c "from w2vla_core.data.cot_labels import read_episode_labels; \
print(read_episode_labels('W2-VLA-CoT/libero/libero_10_no_noops_1.0.0_lerobot/episode_000000.npz', 0)[:1])"

Differences from the official loader, on purpose: a missing episode file, a ``num_frames`` or a
``cot_train_text`` length that differs from the LeRobot episode length raise an error naming the episode (the
official LIBERO loader silently trains such frames on a placeholder text, the RoboTwin one on an empty one); an
empty ``cot_train_text`` entry falls back, in the RoboTwin loader's order, to ``cot_text`` of that frame, then to
``"Subtask: {cot_subtask}. Reasoning: {cot_reasoning}. Wrist: {cot_wrist_focus}."`` when those fields are present,
and otherwise the frame has no CoT target.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TEXT_KEY", "episode_label_path", "load_cot_labels", "read_episode_labels", "resolve_label_dir"]

# The per-frame training text of the official release.
TEXT_KEY = "cot_train_text"
LENGTH_KEY = "num_frames"
# The fallbacks for an empty `cot_train_text` entry, in the official RoboTwin loader's order
# (`subtask_m2w_robotwin_datasets.py`, `_cot_target`): `cot_text`, then the decomposed fields.
ALT_TEXT_KEY = "cot_text"
_PARTS = ("cot_subtask", "cot_reasoning", "cot_wrist_focus")


def episode_label_path(label_dir: str | os.PathLike[str], episode_index: int) -> Path:
    """``<label_dir>/episode_{episode_index:06d}.npz`` (the official file name)."""
    return Path(label_dir) / f"episode_{int(episode_index):06d}.npz"


def resolve_label_dir(label_dir: str | os.PathLike[str], dataset_root: str | os.PathLike[str]) -> Path:
    """The folder holding the episode files of ``dataset_root``.

    The official layout is ``<label_dir>/<dataset folder name>/episode_*.npz`` (e.g. ``W2-VLA-CoT/libero`` with
    ``libero_10_no_noops_1.0.0_lerobot/`` inside); a folder holding ``episode_*.npz`` directly is accepted too.
    """
    base = Path(label_dir)
    if not base.is_dir():
        raise FileNotFoundError(f"cot_labels: {base} is not a folder")
    name = Path(dataset_root).resolve().name
    nested = base / name
    if nested.is_dir():
        return nested
    if any(base.glob("episode_*.npz")):
        return base
    subdirs = sorted(p.name for p in base.iterdir() if p.is_dir())
    raise FileNotFoundError(
        f"cot_labels: expected {nested}/episode_XXXXXX.npz (the official layout: "
        f"<labels>/<dataset folder name>/) or episode_*.npz directly in {base}; found neither "
        f"(sub-folders: {subdirs[:10]}{' ...' if len(subdirs) > 10 else ''})"
    )


def _text(value: Any) -> str:
    if isinstance(value, np.ndarray):
        value = value.item() if value.shape == () else (value.reshape(-1)[0] if value.size else "")
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    return "" if value is None else str(value)


def _scalar_int(value: Any, name: str, where: str) -> int:
    arr = np.asarray(value).reshape(-1)
    if arr.size != 1:
        raise ValueError(f"{where}: expected one integer {name}, got an array of shape {np.shape(value)}")
    try:
        return int(arr[0])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: expected an integer {name}, got {arr[0]!r}") from exc


def read_episode_labels(
    path: str | os.PathLike[str], episode_index: int, length: int | None = None
) -> list[str | None]:
    """Per-frame CoT targets of one episode file: a list of ``num_frames`` strings (None = no target).

    ``length`` (the LeRobot episode length) must equal ``num_frames`` and the length of ``cot_train_text``;
    otherwise ``ValueError`` names the episode and both lengths. The file is read with ``allow_pickle=True``
    like the official loader (the text arrays may be object arrays): only read label files you trust.
    """
    p = Path(path)
    where = f"cot_labels: episode {int(episode_index)} ({p})"
    if not p.is_file():
        raise FileNotFoundError(f"{where}: the label file does not exist")
    with np.load(p, allow_pickle=True) as z:
        data = {k: z[k] for k in z.files}
    if TEXT_KEY not in data:
        raise ValueError(f"{where}: no {TEXT_KEY!r} array; the file has keys {sorted(data)}")
    texts = np.asarray(data[TEXT_KEY]).reshape(-1)
    n = _scalar_int(data[LENGTH_KEY], LENGTH_KEY, where) if LENGTH_KEY in data else texts.shape[0]
    if length is not None and n != int(length):
        raise ValueError(
            f"{where}: {LENGTH_KEY} = {n} but the LeRobot episode has {int(length)} frames; the "
            "labels belong to another episode or dataset version"
        )
    if texts.shape[0] != n:
        raise ValueError(f"{where}: {TEXT_KEY} has {texts.shape[0]} entries, {LENGTH_KEY} = {n}")
    parts = [np.asarray(data[k]).reshape(-1) if k in data else None for k in _PARTS]
    alt = np.asarray(data[ALT_TEXT_KEY]).reshape(-1) if ALT_TEXT_KEY in data else None
    out: list[str | None] = []
    for j in range(n):
        s = _text(texts[j]).strip()
        if not s and alt is not None and alt.size:  # the official RoboTwin order: cot_text, then the parts
            s = _text(alt[min(j, alt.shape[0] - 1)]).strip()
        if not s and any(a is not None for a in parts):
            sub, rea, wri = (
                _text(a[min(j, a.shape[0] - 1)]).strip() if a is not None and a.size else "" for a in parts
            )
            if sub or rea or wri:
                s = f"Subtask: {sub}. Reasoning: {rea}. Wrist: {wri}."
        out.append(s or None)
    return out


def load_cot_labels(
    label_dir: str | os.PathLike[str],
    dataset_root: str | os.PathLike[str],
    episodes: Iterable[tuple[int, Sequence[int]]],
    *,
    missing: str = "error",
) -> dict[tuple[int, int], str]:
    """{(episode_index, frame_index): text} for the given episodes of the LeRobot dataset at ``dataset_root``.

    ``episodes``: (episode_index, frame_index of each of its rows, in order) per episode; the official loader
    indexes ``cot_train_text`` by the position in the episode, so entry ``j`` labels the episode's ``j``-th row.
    ``missing``: "error" (default) raises ``FileNotFoundError`` naming the episode when its file is absent; "skip"
    trains that episode without CoT.
    """
    if missing not in ("error", "skip"):
        raise ValueError(f"missing: expected 'error' or 'skip', got {missing!r}")
    folder = resolve_label_dir(label_dir, dataset_root)
    out: dict[tuple[int, int], str] = {}
    absent: list[int] = []
    for ep, frames in episodes:
        path = episode_label_path(folder, ep)
        if not path.is_file():
            absent.append(int(ep))
            continue
        texts = read_episode_labels(path, int(ep), len(frames))
        for f, s in zip(frames, texts, strict=True):
            if s is not None:
                out[(int(ep), int(f))] = s
    if absent and missing == "error":
        shown = ", ".join(str(e) for e in absent[:10]) + (" ..." if len(absent) > 10 else "")
        raise FileNotFoundError(
            f"cot_labels: no label file for {len(absent)} episode(s) ({shown}) in {folder}; "
            f"expected e.g. {episode_label_path(folder, absent[0]).name}"
        )
    return out
