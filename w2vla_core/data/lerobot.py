"""Read LeRobot v3 dataset folders with pyarrow and PyAV (no lerobot, datasets or torchvision needed).

    python -c "from w2vla_core.data.lerobot import LeRobotReader; r = LeRobotReader('/tmp/w2vla-demo-ds'); \
print(r.num_episodes, r.num_frames, r.camera_keys, r.tasks); print(r.frames(r.camera_keys[0], [0, 1]).shape)"

What it exposes:

* ``info`` (meta/info.json), ``fps``, ``robot_type``, ``features``, ``camera_keys`` / ``video_keys`` /
  ``image_keys``; ``data_columns``: the column names of the data files (declared features or not);
* ``episodes``: one :class:`EpisodeInfo` per episode (row range ``[start, stop)`` in this reader's row order,
  tasks, data and video file locations);
* ``tasks``: task_index -> instruction; ``stats``: meta/stats.json as nested lists (``None`` when absent);
* ``column(key)``: a numeric feature for every row as one numpy array (N, ...), loaded once;
  ``episode_column(episode_index, key)``: its rows of one episode;
* ``values(key)``: any data-file column (strings too, e.g. a per-frame phase label) as one Python list, loaded once;
* ``row(i)``: one frame's numeric values, task and indices; ``episode_task(episode_index)``: an episode's instruction;
* ``frames(key, rows)``: uint8 (n, H, W, 3) images of any camera, image mode (PNG/JPEG bytes, or a path) or
  video mode (PyAV decode by timestamp); ``encoded_frame(key, row)``: one frame as encoded image bytes (image
  mode: the stored PNG/JPEG as it is; video mode: the decoded frame as PNG).

Rows are ordered as the data files are (chunk, file, row) and addressed by position; ``index_of(i)`` gives the
dataset-wide ``index`` column value of row ``i``. Video frames are found by timestamp: ``from_timestamp`` of the
episode in its mp4 + the row's ``timestamp``, matched to the nearest decoded frame within ``tolerance_s``.
Decoding keeps, per process (so per DataLoader worker), the open containers and an LRU cache of decoded frames,
and decodes ahead of a miss, so reading consecutive clips costs O(frames), not O(frames x clip length).
The reader pickles without its tables, containers or caches (they reopen lazily in each worker). Frame and value
reads hold a per-reader lock, so threads may share one reader (the annotator's concurrent requests do).
"""

from __future__ import annotations

import io
import json
import logging
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["DatasetError", "EpisodeInfo", "LeRobotReader", "VideoFrameCache"]


class DatasetError(ValueError):
    """The dataset and the options given for it do not fit (a camera map, a stats source): the user's input, not
    our fault, so the CLIs print its one-line message and exit with status 2 instead of a traceback."""


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode: its rows in the reader and where its data and videos live."""

    # episode_index column value.
    index: int
    # Number of frames.
    length: int
    # First row (position in this reader; inclusive).
    start: int
    # One past the last row (exclusive).
    stop: int
    # Task strings of the episode (meta/episodes `tasks`).
    tasks: tuple[str, ...] = ()
    # Video location per camera key: (chunk_index, file_index, from_timestamp, to_timestamp).
    videos: dict[str, tuple[int, int, float, float]] = field(default_factory=dict)

    @property
    def last(self) -> int:
        """Last row (inclusive): the ``episode_end`` that :mod:`w2vla_core.data.history` takes."""
        return self.stop - 1


class VideoFrameCache:
    """Per-process PyAV decoding with open containers and an LRU of decoded frames.

    Args:
        max_frames: decoded frames kept (all files together).
        readahead: frames decoded past the last requested one on a miss (sequential reads then hit the cache).
        max_containers: open mp4 files kept.
    """

    def __init__(self, max_frames: int = 512, readahead: int = 16, max_containers: int = 16) -> None:
        self.max_frames = max_frames
        self.readahead = readahead
        self.max_containers = max_containers
        self._frames: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._containers: OrderedDict[str, Any] = OrderedDict()
        self.decoded = 0  # frames decoded so far (for tests and profiling)

    def _container(self, path: str):
        import av

        c = self._containers.get(path)
        if c is None:
            if not os.path.isfile(path):
                raise FileNotFoundError(f"video: expected {path}, it does not exist")
            c = av.open(path)
            self._containers[path] = c
            while len(self._containers) > self.max_containers:
                _, old = self._containers.popitem(last=False)
                old.close()
        else:
            self._containers.move_to_end(path)
        return c

    def _put(self, key: tuple[str, int], frame: np.ndarray) -> None:
        self._frames[key] = frame
        self._frames.move_to_end(key)
        while len(self._frames) > self.max_frames:
            self._frames.popitem(last=False)

    def get(self, path: str, timestamps: Sequence[float], fps: float, tolerance_s: float) -> np.ndarray:
        """uint8 (n, H, W, 3) frames of ``path`` at ``timestamps`` (seconds in the file)."""
        want = [round(float(ts) * fps) for ts in timestamps]
        for ts, n in zip(timestamps, want, strict=True):
            if abs(n / fps - float(ts)) > tolerance_s:
                raise ValueError(
                    f"video {path}: timestamp {ts:.6f}s is not on the {fps} fps frame grid "
                    f"(nearest frame {n} at {n / fps:.6f}s, tolerance {tolerance_s}s)"
                )
        missing = sorted({n for n in want if (path, n) not in self._frames})
        # The frames this call decodes are also kept here: a call wanting more frames than the LRU holds would
        # otherwise find its first ones evicted by its last ones.
        got = self._decode(path, missing, fps, tolerance_s) if missing else {}
        out = []
        for n in want:
            f = self._frames.get((path, n))
            if f is not None:
                self._frames.move_to_end((path, n))
            else:
                f = got.get(n)
            if f is None:
                raise ValueError(
                    f"video {path}: no frame at {n / fps:.6f}s (frame {n}) within {tolerance_s}s; "
                    "the file is shorter than its episode metadata says"
                )
            out.append(f)
        return np.stack(out)

    def _decode(self, path: str, missing: list[int], fps: float, tolerance_s: float) -> dict[int, np.ndarray]:
        """Decode the ``missing`` frame numbers (sorted) plus the read-ahead; returns the missing ones.

        Seeks to the keyframe before the first missing frame and decodes forward. With B-frames (HEVC, h264 with
        B-frames) a frame shown just before a keyframe can come after it in decode order, and a decoder that starts
        at that keyframe drops it (HEVC's leading pictures); when the first frame decoded lies past a frame still
        needed, the seek goes back further (1, 2, 4, ... frames) and decodes forward again, down to the start."""
        c = self._container(path)
        stream = c.streams.video[0]
        first, last = missing[0], missing[-1] + self.readahead
        need = set(missing)
        got: dict[int, np.ndarray] = {}
        tb = stream.time_base
        back = 0
        while True:
            start = max(0, first - back)
            # The keyframe at or before `start` (PTS in the stream's time base).
            c.seek(int(start / fps / tb), stream=stream, backward=True, any_frame=False)
            lowest = None
            for frame in c.decode(stream):
                if frame.pts is None:
                    continue
                n = round(float(frame.pts * tb) * fps)
                if abs(n / fps - float(frame.pts * tb)) > tolerance_s:
                    continue
                lowest = n if lowest is None else min(lowest, n)
                if n >= first and (n in need or (path, n) not in self._frames):
                    img = frame.to_ndarray(format="rgb24")
                    self._put((path, n), img)
                    self.decoded += 1
                    if n in need:
                        got[n] = img
                        need.discard(n)
                if n >= last and not need:
                    break
            if not need or start == 0 or lowest is None or lowest <= min(need):
                return got
            back = max(1, 2 * back)

    def close(self) -> None:
        for c in self._containers.values():
            c.close()
        self._containers.clear()
        self._frames.clear()


class LeRobotReader:
    """Random access to a local LeRobot v3 dataset.

    Args:
        root: the dataset folder (holding ``meta/info.json``).
        tolerance_s: how far a video frame's timestamp may be from the requested one.
        image_cache_frames: decoded image-mode frames kept per process (LRU).
        video_cache_frames: decoded video frames kept per process (LRU).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        tolerance_s: float = 1e-4,
        image_cache_frames: int = 512,
        video_cache_frames: int = 512,
    ) -> None:
        self.root = Path(root)
        self.tolerance_s = tolerance_s
        self.image_cache_frames = image_cache_frames
        self.video_cache_frames = video_cache_frames
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            hint = " (a v2.x dataset? it has meta/info.json too)" if (self.root / "meta").is_dir() else ""
            raise FileNotFoundError(
                f"LeRobot dataset {self.root}: missing {info_path}; expected a LeRobot v3 folder "
                f"with meta/info.json, meta/episodes/, data/{hint}"
            )
        self.info: dict[str, Any] = json.loads(info_path.read_text())
        version = str(self.info.get("codebase_version", "?"))
        if not version.startswith("v3"):
            raise ValueError(
                f"LeRobot dataset {self.root}: expected codebase_version v3.x, got {version!r} "
                "(convert v2.1 datasets with lerobot's convert_dataset_v21_to_v30)"
            )
        self.fps: float = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.camera_keys = [k for k, f in self.features.items() if f.get("dtype") in ("image", "video")]
        self.video_keys = [k for k in self.camera_keys if self.features[k]["dtype"] == "video"]
        self.image_keys = [k for k in self.camera_keys if self.features[k]["dtype"] == "image"]
        self.tasks = self._load_tasks()
        stats_path = self.root / "meta" / "stats.json"
        self.stats: dict[str, Any] | None = json.loads(stats_path.read_text()) if stats_path.is_file() else None
        self._data_files = self._find_data_files()
        self._load_numeric()
        self.episodes = self._load_episodes()
        self._ep_map = {e.index: e for e in self.episodes}
        self._table = None
        self._image_cache: OrderedDict[tuple[str, int], np.ndarray] | None = None
        self._video: VideoFrameCache | None = None
        self._values: dict[str, list[Any]] = {}
        self._lock = threading.RLock()

    # ------------------------------------------------------------------------------------------------ metadata
    def _load_tasks(self) -> dict[int, str]:
        import pyarrow.parquet as pq

        path = self.root / "meta" / "tasks.parquet"
        if not path.is_file():
            raise FileNotFoundError(f"LeRobot dataset {self.root}: missing {path} (task_index -> instruction)")
        t = pq.read_table(str(path))
        names = t.column_names
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None or "task_index" not in names:
            raise ValueError(f"{path}: expected columns 'task' (or the pandas index) and 'task_index', got {names}")
        return {
            int(i): str(s)
            for i, s in zip(t.column("task_index").to_pylist(), t.column(text_col).to_pylist(), strict=True)
        }

    def _find_data_files(self) -> list[Path]:
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"LeRobot dataset {self.root}: no data/chunk-*/file-*.parquet files")
        return files

    def _load_numeric(self) -> None:
        import pyarrow.parquet as pq

        numeric = [k for k, f in self.features.items() if f.get("dtype") not in ("image", "video", "string")]
        cols: dict[str, list[np.ndarray]] = {k: [] for k in numeric}
        for path in self._data_files:
            pf = pq.ParquetFile(str(path))
            present = set(pf.schema_arrow.names)
            missing = [k for k in numeric if k not in present]
            if missing:
                raise KeyError(f"{path}: missing columns {missing}; it has {sorted(present)}")
            t = pf.read(columns=numeric)
            for k in numeric:
                cols[k].append(_to_numpy(t.column(k), self.features[k]))
        self._numeric: dict[str, np.ndarray] = {k: np.concatenate(v) for k, v in cols.items()}
        self.num_frames = int(self._numeric["index"].shape[0])
        idx = self._numeric["index"]
        self._identity_index = bool(np.array_equal(idx, np.arange(self.num_frames)))
        self._index_order = None if self._identity_index else np.argsort(idx, kind="stable")

    def _row_of_index(self, value: int) -> int:
        """Row position of a dataset-wide ``index`` value."""
        if self._identity_index:
            return int(value)
        assert self._index_order is not None
        idx = self._numeric["index"]
        pos = int(np.searchsorted(idx[self._index_order], value))
        if pos >= len(idx) or idx[self._index_order[pos]] != value:
            raise KeyError(f"LeRobot dataset {self.root}: no row with index {value}")
        return int(self._index_order[pos])

    def _load_episodes(self) -> list[EpisodeInfo]:
        import pyarrow.parquet as pq

        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"LeRobot dataset {self.root}: no meta/episodes/chunk-*/file-*.parquet files")
        cols_needed = ["episode_index", "length", "dataset_from_index", "dataset_to_index"]
        out: list[EpisodeInfo] = []
        for path in files:
            pf = pq.ParquetFile(str(path))
            names = [n for n in pf.schema_arrow.names if not n.startswith("stats/")]
            missing = [c for c in cols_needed if c not in names]
            if missing:
                raise KeyError(f"{path}: missing columns {missing}; it has {names}")
            vid_cols = [
                f"videos/{k}/{s}"
                for k in self.video_keys
                for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
            ]
            lacking = [c for c in vid_cols if c not in names]
            if lacking:
                raise KeyError(f"{path}: missing video columns {lacking}")
            d = pf.read(columns=names).to_pydict()
            for i in range(len(d["episode_index"])):
                start = self._row_of_index(int(d["dataset_from_index"][i]))
                length = int(d["length"][i])
                stop = start + length
                if int(d["dataset_to_index"][i]) - int(d["dataset_from_index"][i]) != length:
                    raise ValueError(
                        f"{path}: episode {d['episode_index'][i]}: dataset_to_index - "
                        f"dataset_from_index != length ({length})"
                    )
                videos = {
                    k: (
                        int(d[f"videos/{k}/chunk_index"][i]),
                        int(d[f"videos/{k}/file_index"][i]),
                        float(d[f"videos/{k}/from_timestamp"][i]),
                        float(d[f"videos/{k}/to_timestamp"][i]),
                    )
                    for k in self.video_keys
                }
                tasks = tuple(d["tasks"][i]) if "tasks" in d and d["tasks"][i] is not None else ()
                out.append(EpisodeInfo(int(d["episode_index"][i]), length, start, stop, tasks, videos))
        out.sort(key=lambda e: e.index)
        ep_col = self._numeric["episode_index"]
        for e in out:
            if not (ep_col[e.start : e.stop] == e.index).all():
                raise ValueError(
                    f"LeRobot dataset {self.root}: rows [{e.start}, {e.stop}) of episode {e.index} "
                    "do not all carry that episode_index (meta/episodes and data disagree)"
                )
        return out

    # ------------------------------------------------------------------------------------------------ access
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def robot_type(self) -> str | None:
        """``robot_type`` of meta/info.json (None when absent)."""
        value = self.info.get("robot_type")
        return None if value is None else str(value)

    @property
    def data_columns(self) -> tuple[str, ...]:
        """Column names of the data files (v3 files share one schema: the first file's)."""
        import pyarrow.parquet as pq

        return tuple(pq.read_schema(str(self._data_files[0])).names)

    def episode(self, episode_index: int) -> EpisodeInfo:
        """The episode with this episode_index."""
        for e in self.episodes:
            if e.index == episode_index:
                return e
        raise KeyError(
            f"LeRobot dataset {self.root}: no episode {episode_index}; it has "
            f"{[e.index for e in self.episodes][:20]}{'...' if self.num_episodes > 20 else ''}"
        )

    def column(self, key: str) -> np.ndarray:
        """All rows of a numeric feature: (N,) for shape (1,) features, (N, *shape) otherwise (read-only view)."""
        if key not in self._numeric:
            raise KeyError(f"LeRobot dataset {self.root}: no numeric feature {key!r}; it has {sorted(self._numeric)}")
        arr = self._numeric[key]
        arr.setflags(write=False)
        return arr

    def episode_column(self, episode_index: int, key: str) -> np.ndarray:
        """The rows of one episode of a numeric feature (a read-only view of :meth:`column`)."""
        e = self.episode(episode_index)
        return self.column(key)[e.start : e.stop]

    def values(self, key: str) -> list[Any]:
        """Every row's value of data-file column ``key`` as Python objects (strings, numbers, lists), in row order.

        Unlike :meth:`column` the column need not be a numeric feature, nor be declared in info.json; it is read
        once and kept (not pickled).
        """
        import pyarrow.parquet as pq

        with self._lock:
            if key not in self._values:
                out: list[Any] = []
                for path in self._data_files:
                    pf = pq.ParquetFile(str(path))
                    if key not in pf.schema_arrow.names:
                        raise KeyError(f"{path}: no column {key!r}; it has {sorted(pf.schema_arrow.names)}")
                    out.extend(pf.read(columns=[key]).column(key).to_pylist())
                self._values[key] = out
            return self._values[key]

    def has(self, key: str) -> bool:
        return key in self.features

    def index_of(self, row: int) -> int:
        return int(self._numeric["index"][row])

    def task_of(self, row: int) -> str:
        ti = int(self._numeric["task_index"][row])
        if ti not in self.tasks:
            raise KeyError(f"LeRobot dataset {self.root}: row {row} has task_index {ti}, not in meta/tasks.parquet")
        return self.tasks[ti]

    def episode_task(self, episode_index: int) -> str:
        """The instruction of an episode: the task of its first row, else the first of its meta/episodes ``tasks``,
        else ""."""
        e = self.episode(episode_index)
        if e.length and "task_index" in self._numeric:
            ti = int(self._numeric["task_index"][e.start])
            if ti in self.tasks:
                return self.tasks[ti]
        return str(e.tasks[0]) if e.tasks else ""

    def row(self, row: int) -> dict[str, Any]:
        """Numeric values of one row, plus ``task``."""
        if not 0 <= row < self.num_frames:
            raise IndexError(f"row: expected in [0, {self.num_frames}), got {row}")
        out: dict[str, Any] = {k: v[row] for k, v in self._numeric.items()}
        out["task"] = self.task_of(row)
        return out

    def _episode_of_row(self, row: int) -> EpisodeInfo:
        ep = int(self._numeric["episode_index"][row])
        e = self._ep_map.get(ep)
        if e is None:
            raise KeyError(f"LeRobot dataset {self.root}: row {row} has episode_index {ep}, not in meta/episodes")
        return e

    # ------------------------------------------------------------------------------------------------ images
    def _check_frames(self, key: str, rows: Sequence[int] | np.ndarray) -> list[int]:
        if key not in self.camera_keys:
            raise KeyError(f"LeRobot dataset {self.root}: no camera {key!r}; cameras are {self.camera_keys}")
        out = [int(r) for r in np.asarray(rows).reshape(-1)]
        for r in out:
            if not 0 <= r < self.num_frames:
                raise IndexError(f"rows: expected in [0, {self.num_frames}), got {r}")
        return out

    def frames(self, key: str, rows: Sequence[int] | np.ndarray) -> np.ndarray:
        """uint8 (n, H, W, 3) images of camera ``key`` at reader rows ``rows``."""
        rows = self._check_frames(key, rows)
        with self._lock:
            if key in self.video_keys:
                return self._video_frames(key, rows)
            return self._image_frames(key, rows)

    def encoded_frame(self, key: str, row: int) -> bytes:
        """The image of camera ``key`` at reader row ``row``, encoded: image mode gives the stored bytes as they are
        (PNG or JPEG, or the file a ``path`` cell names), video mode the decoded frame as PNG."""
        (row,) = self._check_frames(key, [row])
        with self._lock:
            if key in self.video_keys:
                from PIL import Image

                buf = io.BytesIO()
                Image.fromarray(self._video_frames(key, [row])[0]).save(buf, format="PNG")
                return buf.getvalue()
            return self._image_cell_bytes(key, row, self._image_table().column(key)[row].as_py())

    def _image_frames(self, key: str, rows: list[int]) -> np.ndarray:
        if self._image_cache is None:
            self._image_cache = OrderedDict()
        cache = self._image_cache
        out: dict[int, np.ndarray] = {}
        for r in rows:  # hits first, so that this call's own decodes cannot evict a frame it is about to return
            f = cache.get((key, r))
            if f is not None:
                cache.move_to_end((key, r))
                out[r] = f
        todo = sorted({r for r in rows if r not in out})
        if todo:
            col = self._image_table().column(key)
            # one cell at a time: ChunkedArray.take concatenates every chunk of the column first, a copy of all
            # the images of the dataset (53 MB for 200 pick-place episodes) for each request
            for r in todo:
                out[r] = cache[(key, r)] = self._decode_image_cell(key, r, col[r].as_py())
                while len(cache) > self.image_cache_frames:
                    cache.popitem(last=False)
        return np.stack([out[r] for r in rows])

    def _decode_image_cell(self, key: str, row: int, cell: Any) -> np.ndarray:
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(self._image_cell_bytes(key, row, cell))).convert("RGB"))

    def _image_cell_bytes(self, key: str, row: int, cell: Any) -> bytes:
        """The encoded image of an image-mode cell: its ``bytes``, else the file its ``path`` names."""
        data = None
        if isinstance(cell, dict):
            data = cell.get("bytes")
            if data is None and cell.get("path"):
                p = Path(cell["path"])
                p = p if p.is_absolute() else self.root / p
                if not p.is_file():
                    raise FileNotFoundError(
                        f"LeRobot dataset {self.root}: row {row} of {key!r} points at {p}, which does not exist"
                    )
                data = p.read_bytes()
        elif isinstance(cell, (bytes, bytearray)):
            data = cell
        if data is None:
            raise ValueError(f"LeRobot dataset {self.root}: row {row} of {key!r} has no image bytes or path")
        return bytes(data)

    def _image_table(self):
        """The image columns of all data files, memory-mapped, concatenated in row order (opened lazily)."""
        if self._table is None:
            import pyarrow as pa
            import pyarrow.parquet as pq

            tables = [pq.read_table(str(p), columns=self.image_keys, memory_map=True) for p in self._data_files]
            self._table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
        return self._table

    def video_path(self, key: str, chunk_index: int, file_index: int) -> Path:
        pattern = self.info.get("video_path") or "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        return self.root / pattern.format(video_key=key, chunk_index=chunk_index, file_index=file_index)

    def _video_frames(self, key: str, rows: list[int]) -> np.ndarray:
        if self._video is None:
            self._video = VideoFrameCache(max_frames=self.video_cache_frames)
        ts_col = self._numeric["timestamp"]
        by_file: dict[str, list[tuple[int, float]]] = {}
        for pos, r in enumerate(rows):
            e = self._episode_of_row(r)
            if key not in e.videos:
                raise KeyError(f"LeRobot dataset {self.root}: episode {e.index} has no video entry for {key!r}")
            chunk, file, from_ts, _ = e.videos[key]
            path = str(self.video_path(key, chunk, file))
            by_file.setdefault(path, []).append((pos, from_ts + float(ts_col[r])))
        out: list[np.ndarray | None] = [None] * len(rows)
        for path, items in by_file.items():
            imgs = self._video.get(path, [ts for _, ts in items], self.fps, self.tolerance_s)
            for (pos, _), img in zip(items, imgs, strict=True):
                out[pos] = img
        return np.stack(out)  # type: ignore[arg-type]

    # ------------------------------------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_table"] = None
        state["_image_cache"] = None
        state["_video"] = None
        state["_values"] = {}
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()

    def close(self) -> None:
        if self._video is not None:
            self._video.close()
            self._video = None
        self._table = None
        self._image_cache = None
        self._values = {}

    def __repr__(self) -> str:
        return (
            f"LeRobotReader({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"fps={self.fps:g}, cameras={self.camera_keys})"
        )


def _to_numpy(col: Any, ft: dict[str, Any]) -> np.ndarray:
    """A pyarrow column of scalars or (nested) fixed-size / variable lists -> numpy (N, *shape)."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    shape = [int(s) for s in ft.get("shape", [1])]
    dtype = np.dtype(ft["dtype"]) if ft.get("dtype") not in (None, "string") else None
    n = len(arr)
    values = arr
    depth = 0
    while (
        pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type) or pa.types.is_large_list(values.type)
    ):
        values = values.flatten()
        depth += 1
    flat = values.to_numpy(zero_copy_only=False)
    if dtype is not None:
        flat = flat.astype(dtype, copy=False)
    if depth == 0:
        return flat.reshape(n) if shape == [1] else flat.reshape(n, *shape)
    return flat.reshape(n, *shape)
