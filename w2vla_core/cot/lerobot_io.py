"""A small LeRobot v3 reader for the annotator: meta files, per-episode state/action, lazy keyframes.

It reads ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/**/*.parquet`` and the
``data/**/*.parquet`` files directly with pyarrow (only the numeric columns the segmenter needs),
and decodes images only when asked: embedded ``{"bytes", "path"}`` structs (image mode) are
passed through as encoded bytes; mp4 frames (video mode) are decoded with PyAV when it is
installed. It is deliberately independent of the training data loader.

    >>> import tempfile
    >>> from w2vla_core.cot import lerobot_io, synthetic
    >>> root = synthetic.write_lerobot_dataset(tempfile.mkdtemp() + "/ds", [synthetic.pick_place(seed=0)])
    >>> ds = lerobot_io.LeRobotDataset(root)
    >>> ds.episode_indices, ds.meta.fps
    ((0,), 20.0)
    >>> ep = ds.episode(0)
    >>> ep.state.shape[1], ep.instruction
    (4, 'pick up the puck and place it at the goal')
"""

from __future__ import annotations

import base64
import io
import json
import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "DatasetMeta",
    "EpisodeData",
    "ImageSource",
    "LeRobotDataset",
    "encode_data_url",
]

logger = logging.getLogger(__name__)

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."


def _pq() -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("w2vla-annotate needs pyarrow: pip install pyarrow") from err
    return pq


@dataclass(frozen=True)
class DatasetMeta:
    """What the annotator needs from ``meta/``."""

    # dataset root folder
    root: Path
    # frames per second
    fps: float
    # robot type from info.json (may be None)
    robot_type: str | None
    # the features dict of info.json
    features: dict[str, Any]
    # camera feature keys ("observation.images.<cam>"), image or video
    camera_keys: tuple[str, ...]
    # the camera keys stored as video
    video_keys: tuple[str, ...]
    # task_index -> task string
    tasks: dict[int, str]
    # episode_index -> the row of meta/episodes
    episodes: dict[int, dict[str, Any]]
    # the data parquet files, sorted
    data_files: tuple[Path, ...]
    # video path template of info.json (None in image mode)
    video_path: str | None

    @property
    def views(self) -> tuple[str, ...]:
        """Camera names without the ``observation.images.`` prefix."""
        return tuple(k.removeprefix(IMAGE_PREFIX) for k in self.camera_keys)


def _read_tasks(root: Path) -> dict[int, str]:
    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        jsonl = root / "meta" / "tasks.jsonl"  # v2.x layout
        if jsonl.exists():
            out = {}
            for line in jsonl.read_text().splitlines():
                if line.strip():
                    row = json.loads(line)
                    out[int(row["task_index"])] = str(row["task"])
            return out
        return {}
    table = _pq().read_table(path)
    cols = table.column_names
    if "task_index" not in cols:
        return {}
    idx = table.column("task_index").to_pylist()
    name_col = next(
        (c for c in ("task", "__index_level_0__") if c in cols),
        next((c for c in cols if c != "task_index"), None),
    )
    if name_col is None:
        return {}
    names = table.column(name_col).to_pylist()
    return {int(i): str(t) for i, t in zip(idx, names, strict=True)}


def _read_episodes(root: Path) -> dict[int, dict[str, Any]]:
    files = sorted((root / "meta" / "episodes").glob("**/*.parquet"))
    out: dict[int, dict[str, Any]] = {}
    for path in files:
        for row in _pq().read_table(path).to_pylist():
            if "episode_index" in row:
                out[int(row["episode_index"])] = row
    return out


def _to_matrix(column: Any) -> npt.NDArray[np.float64]:
    """A (fixed-size) list column of floats as an (N, D) array."""
    import pyarrow as pa

    arr = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    if len(arr) == 0:
        return np.zeros((0, 0))
    if pa.types.is_fixed_size_list(arr.type):
        flat = np.asarray(arr.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        return flat.reshape(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        return np.asarray(arr.to_pylist(), dtype=np.float64)
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)[:, None]


@dataclass(frozen=True)
class EpisodeData:
    """One episode's frames, sorted by frame_index."""

    # the episode index
    episode_index: int
    # (T,) int64 frame_index values
    frame_index: npt.NDArray[np.int64]
    # (T, S) states, or None when the dataset has no observation.state
    state: npt.NDArray[np.float64] | None
    # (T, A) actions, or None when the dataset has no action
    action: npt.NDArray[np.float64] | None
    # the task instruction ("" when unknown)
    instruction: str
    # (T,) timestamps in seconds
    timestamp: npt.NDArray[np.float64]
    # other requested per-frame columns (e.g. an expert phase column)
    extra: dict[str, list[Any]] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """Number of frames."""
        return len(self.frame_index)


def encode_data_url(data: bytes, max_side: int | None = None) -> str:
    """Encoded image bytes as a ``data:`` URL (PNG/JPEG kept as they are unless downscaled)."""
    mime = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg" if data[:2] == b"\xff\xd8" else None
    if mime is None or max_side is not None:
        from PIL import Image

        img = Image.open(io.BytesIO(data))
        if mime is None or max(img.size) > (max_side or 10**9):
            img = img.convert("RGB")
            if max_side is not None and max(img.size) > max_side:
                img.thumbnail((max_side, max_side))
            buf = io.BytesIO()
            img.save(buf, format="PNG")
            data, mime = buf.getvalue(), "image/png"
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


class ImageSource:
    """Lazily loads one episode's camera frames as encoded image bytes (PNG/JPEG).

    Image mode reads the camera column of the episode's rows on first use; video mode decodes
    the frame at ``from_timestamp + timestamp`` from the episode's mp4 with PyAV.
    """

    def __init__(self, dataset: LeRobotDataset, episode: EpisodeData) -> None:
        self._ds = dataset
        self._ep = episode
        self._cache: dict[str, list[bytes | None]] = {}
        self._lock = threading.Lock()

    @property
    def views(self) -> tuple[str, ...]:
        """Camera names."""
        return self._ds.meta.views

    def get(self, view: str, position: int) -> bytes | None:
        """Encoded image of ``view`` at frame ``position`` of the episode, or None when unavailable."""
        key = IMAGE_PREFIX + view
        if key not in self._ds.meta.camera_keys:
            return None
        if key in self._ds.meta.video_keys:
            return self._video_frame(key, position)
        with self._lock:
            if key not in self._cache:
                self._cache[key] = self._ds._read_image_column(key, self._ep)
            frames = self._cache[key]
        return frames[position] if 0 <= position < len(frames) else None

    def _video_frame(self, key: str, position: int) -> bytes | None:
        try:
            import av
        except ImportError:
            logger.warning("video frames need PyAV (pip install av); sending no image for %s", key)
            return None
        meta = self._ds.meta
        row = meta.episodes.get(self._ep.episode_index, {})
        chunk = int(row.get(f"videos/{key}/chunk_index", 0))
        file = int(row.get(f"videos/{key}/file_index", 0))
        t0 = float(row.get(f"videos/{key}/from_timestamp", 0.0))
        template = meta.video_path or "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        path = meta.root / template.format(video_key=key, chunk_index=chunk, file_index=file)
        target = t0 + float(self._ep.timestamp[position])
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                time_base = float(stream.time_base or 1.0 / max(meta.fps, 1.0))
                container.seek(max(0, int((target - 0.5) / time_base)), stream=stream, backward=True)
                chosen = None
                for frame in container.decode(stream):
                    chosen = frame
                    if frame.time is not None and frame.time >= target - 0.5 / max(meta.fps, 1.0):
                        break
                if chosen is None:
                    return None
                buf = io.BytesIO()
                chosen.to_image().save(buf, format="PNG")
                return buf.getvalue()
        except (OSError, av.error.FFmpegError) as err:  # type: ignore[attr-defined]
            logger.warning("cannot decode %s at %.3fs: %s", path, target, err)
            return None


class LeRobotDataset:
    """Read-only access to a local LeRobot v3 dataset for annotation.

    Args:
        root: the dataset folder (holding ``meta/`` and ``data/``).
        extra_columns: additional per-frame columns to load when present (e.g. an expert phase).

    Raises:
        FileNotFoundError: when ``meta/info.json`` or the data files are missing.
    """

    def __init__(self, root: str | Path, extra_columns: Sequence[str] = ()) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise FileNotFoundError(f"{info_path} not found: is {self.root} a LeRobot v3 dataset?")
        info = json.loads(info_path.read_text())
        features = dict(info.get("features", {}))
        cams = tuple(k for k, v in features.items() if isinstance(v, dict) and v.get("dtype") in ("image", "video"))
        videos = tuple(k for k in cams if features[k].get("dtype") == "video")
        data_files = tuple(sorted((self.root / "data").glob("**/*.parquet")))
        if not data_files:
            raise FileNotFoundError(f"no data parquet files under {self.root / 'data'}")
        self.meta = DatasetMeta(
            root=self.root,
            fps=float(info.get("fps", 30)),
            robot_type=info.get("robot_type"),
            features=features,
            camera_keys=cams,
            video_keys=videos,
            tasks=_read_tasks(self.root),
            episodes=_read_episodes(self.root),
            data_files=data_files,
            video_path=info.get("video_path"),
        )
        self._extra = tuple(extra_columns)
        self._frames: dict[int, dict[str, Any]] | None = None
        self._file_of: dict[int, set[Path]] = {}

    def _load(self) -> dict[int, dict[str, Any]]:
        if self._frames is not None:
            return self._frames
        pq = _pq()
        wanted = ["episode_index", "frame_index", "timestamp", "task_index", STATE_KEY, ACTION_KEY, *self._extra]
        parts: dict[int, list[dict[str, Any]]] = {}
        for path in self.meta.data_files:
            names = set(pq.read_schema(path).names)
            cols = [c for c in wanted if c in names]
            if "episode_index" not in cols:
                raise ValueError(f"{path} has no episode_index column")
            table = pq.read_table(path, columns=cols)
            ep = np.asarray(table.column("episode_index").to_numpy(), dtype=np.int64)
            data = {}
            for c in cols:
                if c in (STATE_KEY, ACTION_KEY):
                    data[c] = _to_matrix(table.column(c))
                elif c in self._extra:
                    data[c] = table.column(c).to_pylist()
                else:
                    data[c] = np.asarray(table.column(c).to_numpy(), dtype=np.float64)
            order = np.argsort(ep, kind="stable")
            values, starts = np.unique(ep[order], return_index=True)
            for e, rows in zip(values, np.split(order, starts[1:]), strict=True):
                parts.setdefault(int(e), []).append(
                    {c: (v[rows] if isinstance(v, np.ndarray) else [v[i] for i in rows]) for c, v in data.items()}
                )
                self._file_of.setdefault(int(e), set()).add(path)
        frames: dict[int, dict[str, Any]] = {}
        for e, chunks in parts.items():
            merged: dict[str, Any] = {}
            for c in chunks[0]:
                vals = [ch[c] for ch in chunks if c in ch]
                merged[c] = (
                    np.concatenate(vals) if isinstance(vals[0], np.ndarray) else [v for part in vals for v in part]
                )
            n = len(merged["episode_index"])
            fi = merged.get("frame_index", np.arange(n, dtype=np.float64))
            order = np.argsort(fi, kind="stable")
            frames[e] = {
                c: (v[order] if isinstance(v, np.ndarray) else [v[i] for i in order]) for c, v in merged.items()
            }
        self._frames = frames
        return frames

    def load(self) -> None:
        """Read the data files now (otherwise the first :meth:`episode` call does)."""
        self._load()

    @property
    def episode_indices(self) -> tuple[int, ...]:
        """Episode indices: from meta/episodes when it lists any (no data read), else from the data files."""
        if self.meta.episodes and self._frames is None:
            return tuple(sorted(self.meta.episodes))
        return tuple(sorted(self._load()))

    def instruction_of(self, episode_index: int, task_index: int | None) -> str:
        """The task string of an episode (tasks.parquet via task_index, then meta/episodes ``tasks``)."""
        if task_index is not None and task_index in self.meta.tasks:
            return self.meta.tasks[task_index]
        row = self.meta.episodes.get(episode_index, {})
        tasks = row.get("tasks")
        if isinstance(tasks, (list, tuple)) and tasks:
            return str(tasks[0])
        if isinstance(tasks, str):
            return tasks
        return ""

    def episode(self, episode_index: int) -> EpisodeData:
        """Load one episode's frames.

        Raises:
            KeyError: when the episode has no frames in the data files.
        """
        frames = self._load()
        if episode_index not in frames:
            raise KeyError(f"episode {episode_index} not in {self.root} (have {len(frames)} episodes)")
        f = frames[episode_index]
        n = len(f["episode_index"])
        task_index = int(f["task_index"][0]) if "task_index" in f and n else None
        fps = self.meta.fps
        return EpisodeData(
            episode_index=episode_index,
            frame_index=np.asarray(f.get("frame_index", np.arange(n)), dtype=np.int64),
            state=f.get(STATE_KEY),
            action=f.get(ACTION_KEY),
            instruction=self.instruction_of(episode_index, task_index),
            timestamp=np.asarray(f.get("timestamp", np.arange(n) / fps), dtype=np.float64),
            extra={c: f[c] for c in self._extra if c in f},
        )

    def image_source(self, episode: EpisodeData) -> ImageSource:
        """A lazy image loader for ``episode``."""
        return ImageSource(self, episode)

    def _read_image_column(self, key: str, episode: EpisodeData) -> list[bytes | None]:
        pq = _pq()
        out: dict[int, bytes | None] = {}
        for path in sorted(self._file_of.get(episode.episode_index, set())):
            if key not in pq.read_schema(path).names:
                continue
            table = pq.read_table(
                path,
                columns=["episode_index", "frame_index", key],
                filters=[("episode_index", "=", episode.episode_index)],
            )
            for fi, cell in zip(table.column("frame_index").to_pylist(), table.column(key).to_pylist(), strict=True):
                if isinstance(cell, dict):
                    out[int(fi)] = cell.get("bytes")
                elif isinstance(cell, (bytes, bytearray)):
                    out[int(fi)] = bytes(cell)
                else:
                    out[int(fi)] = None
        return [out.get(int(fi)) for fi in episode.frame_index]
