"""W2-VLA training samples from a LeRobot v3 dataset: views, wrist clips, action chunk, state, instruction, CoT.

    python -c "from w2vla_core.config import get_config; from w2vla_core.data.dataset import W2VLADataset, collate; \
ds = W2VLADataset('/tmp/w2vla-demo-ds', get_config('tiny'), {'main': 'observation.images.main', \
'wrist': 'observation.images.wrist'}); print(len(ds), collate([ds[0], ds[1]]).actions.shape)"

(``/tmp/w2vla-demo-ds`` from ``python -c "from w2vla_core.data.lerobot_writer import write_demo_dataset; \
write_demo_dataset('/tmp/w2vla-demo-ds')"``.)

Sample ``i`` is frame ``t`` (the i-th row of the selected episodes) of its episode ``[s, e]`` (rows, end inclusive):

    images[v]        (3, S, S) float [0, 1]     frame t of every VLM view (cfg.vlm_views), S = cfg.vlm.image_size
    wrist_history[w] (3, h, Sw, Sw)             frames clip_indices(t, h, stride, s, e, "past")   (ends at t)
    wrist_future[w]  (3, h, Sw, Sw)             frames future_clip_indices(t, h, stride, s, e) (the target)
    wrist_weight     float                      wrist_loss_weight(t, h, stride, s, e): the official per-sample
                                                jepa_loss_weight (0 where the future clip runs past e)
    actions          (H_a, A) float32           normalized action rows chunk_indices(t, H_a, e)
    action_mask      (H_a,) bool                chunk_valid_mask(t, H_a, e): False where the chunk pads past e
    state            (state_dim,) float32       normalized observation.state[t][:state_dim] (zero-padded); None if 0
    instruction      str                        the row's task string
    cot              str | None                 the W2-CoT string of (episode_index, frame_index), when annotated

All boundary padding comes from :mod:`w2vla_core.data.history` (the server pads a fresh session with the same
functions). Images are resized to a square with antialiased bilinear interpolation (no aspect-preserving crop,
like starVLA's 224x224 packer). ``camera_map`` maps each view name of the config (``main``, ``wrist``,
``left_wrist``...) to a camera key of the dataset. W2-CoT annotations are read from
``<root>/annotations/w2cot.parquet`` (columns ``episode_index``, ``frame_index``, ``cot``; ``w2vla-annotate``'s
output) when it exists, or, with ``cot_labels=DIR``, from the official W2-VLA-CoT release
(``DIR/<dataset folder name>/episode_XXXXXX.npz``, :mod:`w2vla_core.data.cot_labels`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from w2vla_core.batch import Batch
from w2vla_core.config import W2VLAConfig
from w2vla_core.data.cot_labels import load_cot_labels
from w2vla_core.data.history import (
    chunk_indices,
    chunk_valid_mask,
    clip_indices,
    future_clip_indices,
    wrist_loss_weight,
)
from w2vla_core.data.lerobot import DatasetError, LeRobotReader
from w2vla_core.data.normalization import FeatureStats, Normalizer, load_lerobot_stats

logger = logging.getLogger(__name__)

__all__ = [
    "COT_PATH",
    "DatasetError",
    "W2VLADataset",
    "collate",
    "compute_normalizers",
    "infer_camera_map",
    "load_cot",
    "parse_camera_map",
    "resize_images",
]

# Where w2vla-annotate writes the W2-CoT strings, relative to the dataset root.
COT_PATH = Path("annotations") / "w2cot.parquet"
ACTION_KEY = "action"
STATE_KEY = "observation.state"
_WRIST_WORDS = ("wrist", "gripper", "hand", "eye_in_hand", "pov")


def resize_images(frames: np.ndarray, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, size, size) in [0, 1] (antialiased bilinear when resizing)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, H, W)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)
    return x


def parse_camera_map(text: str | Mapping[str, str] | None) -> dict[str, str] | None:
    """``"main=observation.images.corner,wrist=observation.images.gripperPOV"`` (or a mapping) -> dict."""
    if text is None or isinstance(text, Mapping):
        return None if text is None else dict(text)
    out: dict[str, str] = {}
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"camera_map: expected VIEW=CAMERA_KEY pairs separated by commas, got {part!r}")
        view, key = (s.strip() for s in part.split("=", 1))
        out[view] = key if key.startswith("observation.") else f"observation.images.{key}"
    return out


def infer_camera_map(camera_keys: Sequence[str], cfg: W2VLAConfig) -> dict[str, str]:
    """Map the config's views to camera keys when it is unambiguous, else raise asking for ``camera_map``.

    A view whose name matches a camera's short name (``observation.images.<name>``) takes it; then wrist views
    take the cameras whose names contain wrist/gripper/hand/pov, main views the others, in order.
    """
    views = list(cfg.main_views) + list(cfg.wrist_views)
    short = {k.rsplit(".", 1)[-1]: k for k in camera_keys}
    out: dict[str, str] = {v: short[v] for v in views if v in short}
    free = [k for k in camera_keys if k not in out.values()]
    wristy = [k for k in free if any(w in k.rsplit(".", 1)[-1].lower() for w in _WRIST_WORDS)]
    worldy = [k for k in free if k not in wristy]
    for names, pool in ((cfg.wrist_views, wristy), (cfg.main_views, worldy)):
        todo = [v for v in names if v not in out]
        if todo and len(pool) != len(todo):
            raise DatasetError(
                f"camera_map: cannot tell which of the cameras {list(camera_keys)} are the views "
                f"{todo}; pass camera_map (--camera-map), e.g. {_camera_map_hint(camera_keys, views, out)}"
            )
        out.update(zip(todo, pool, strict=False))
    return out


def load_cot(path: str | os.PathLike[str]) -> dict[tuple[int, int], str]:
    """W2-CoT strings from a parquet with columns episode_index, frame_index, cot -> {(episode, frame): cot}."""
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"cot: expected an annotation parquet at {p}, it does not exist")
    t = pq.read_table(str(p))
    need = ("episode_index", "frame_index", "cot")
    missing = [c for c in need if c not in t.column_names]
    if missing:
        raise ValueError(f"{p}: missing columns {missing}; expected {list(need)}, got {t.column_names}")
    eps = t.column("episode_index").to_numpy()
    frames = t.column("frame_index").to_numpy()
    texts = t.column("cot").to_pylist()
    return {(int(e), int(f)): s for e, f, s in zip(eps, frames, texts, strict=True) if s}


def _stats_slice(stats: FeatureStats, dim: int) -> FeatureStats:
    """First ``dim`` dimensions of ``stats``, zero-padded (constant 0) past its own dimension."""

    def fit(v: np.ndarray) -> np.ndarray:
        out = np.zeros(dim, dtype=np.float64)
        n = min(dim, v.shape[0])
        out[:n] = v[:n]
        return out

    return FeatureStats(
        mean=fit(stats.mean),
        std=fit(stats.std),
        min=fit(stats.min),
        max=fit(stats.max),
        q01=fit(stats.q01),
        q99=fit(stats.q99),
        count=stats.count,
    )


def _camera_map_hint(camera_keys: Sequence[str], views: Sequence[str], known: Mapping[str, str]) -> str:
    """An example VIEW=CAMERA list: the views already matched keep their camera, the others take distinct unused
    cameras in order (a camera is repeated only when there are fewer cameras than views)."""
    free = [k for k in camera_keys if k not in known.values()] or list(camera_keys)
    parts, i = [], 0
    for v in views:
        if v in known:
            key = known[v]
        else:
            key = free[i % len(free)]
            i += 1
        parts.append(f"{v}={key.rsplit('.', 1)[-1] if key.startswith('observation.images.') else key}")
    return ",".join(parts)


def compute_normalizers(
    reader: LeRobotReader, cfg: W2VLAConfig, *, rows: np.ndarray | None = None, source: str = "auto"
) -> dict[str, Normalizer]:
    """Action (and state, when ``state_dim > 0``) normalizers with the modes of ``cfg.action_norm``/``state_norm``.

    ``source``: "meta" = meta/stats.json (LeRobot's whole-dataset statistics), "compute" = from the rows
    (``rows``: a subset, e.g. the training episodes), "auto" = meta when it has the feature, else compute.
    """
    if source not in ("auto", "meta", "compute"):
        raise ValueError(f"source: expected 'auto', 'meta' or 'compute', got {source!r}")
    out: dict[str, Normalizer] = {}
    wanted = [(ACTION_KEY, "action", cfg.action_head.action_dim, cfg.action_norm)]
    if cfg.action_head.state_dim > 0:
        wanted.append((STATE_KEY, "state", cfg.action_head.state_dim, cfg.state_norm))
    for key, name, dim, modes in wanted:
        if not reader.has(key):
            if name == "action":
                raise KeyError(f"LeRobot dataset {reader.root}: no {key!r} feature; it has {sorted(reader.features)}")
            stats = FeatureStats.from_array(np.zeros((1, dim)))
        else:
            has_meta = reader.stats is not None and key in reader.stats
            if source == "meta" and not has_meta:
                what = "does not exist" if reader.stats is None else f"has no {key!r} entry"
                raise DatasetError(
                    f"stats_source 'meta' (--stats-source meta): expected LeRobot statistics in "
                    f"{Path(reader.root) / 'meta' / 'stats.json'}, it {what}; use 'compute' (from the training rows) "
                    "or 'auto'"
                )
            if source == "meta" or (source == "auto" and has_meta):
                stats = load_lerobot_stats(reader.root, keys=(key,))[key]
            else:
                if source == "auto":
                    why = "does not exist" if reader.stats is None else f"has no {key!r} entry"
                    logger.warning(
                        "normalization: %s %s; computing the %s statistics from the %s rows instead",
                        Path(reader.root) / "meta" / "stats.json",
                        why,
                        key,
                        "selected" if rows is not None else "dataset's",
                    )
                x = reader.column(key)
                x = x if rows is None else x[rows]
                stats = FeatureStats.from_array(x.reshape(x.shape[0], -1))
        if name == "action" and stats.dim != dim:
            raise ValueError(
                f"action: the dataset has {stats.dim} action dims, the model "
                f"(action_head.action_dim) {dim}; set action_dim={stats.dim} in the config"
            )
        out[name] = Normalizer(_stats_slice(stats, dim) if stats.dim != dim else stats, modes=modes)
    return out


class W2VLADataset(torch.utils.data.Dataset):
    """Torch dataset of W2-VLA training samples (one per frame of the selected episodes).

    Args:
        root: LeRobot v3 dataset folder.
        cfg: the model config (views, image sizes, history length/stride, horizon, dims, norm modes).
        camera_map: view name -> camera key; None infers it (:func:`infer_camera_map`).
        normalizers: {"action": ..., "state": ...}; None computes them (:func:`compute_normalizers`).
        cot: None = read ``<root>/annotations/w2cot.parquet`` when it exists; False = no CoT; a path = that
            parquet; a mapping {(episode_index, frame_index): str}.
        episodes: episode indices to use (None = all), e.g. a held-out split.
        reader: an already-open :class:`LeRobotReader` of ``root`` (shared between splits).
        stats_source: see :func:`compute_normalizers`.
        cot_labels: a folder of the official W2-VLA-CoT labels (``<dir>/<root folder name>/episode_XXXXXX.npz``
            or ``<dir>/episode_XXXXXX.npz``); replaces ``cot``. Every selected episode needs its file, with
            ``num_frames`` equal to the episode length (else an error naming the episode), unless
            ``cot_labels_missing="skip"``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        cfg: W2VLAConfig,
        camera_map: Mapping[str, str] | None = None,
        normalizers: Mapping[str, Normalizer] | None = None,
        cot: str | os.PathLike[str] | Mapping[tuple[int, int], str] | bool | None = None,
        episodes: Sequence[int] | None = None,
        *,
        reader: LeRobotReader | None = None,
        stats_source: str = "auto",
        cot_labels: str | os.PathLike[str] | None = None,
        cot_labels_missing: str = "error",
    ) -> None:
        self.root = Path(root)
        self.cfg = cfg
        self.reader = reader if reader is not None else LeRobotReader(root)
        r = self.reader
        cams = r.camera_keys
        self.camera_map = dict(camera_map) if camera_map is not None else infer_camera_map(cams, cfg)
        all_views = list(dict.fromkeys(cfg.vlm_views + cfg.wrist_views))
        unknown = [v for v in self.camera_map if v not in all_views]
        if unknown:
            raise DatasetError(
                f"camera_map (--camera-map): unknown views {unknown}; expected exactly the views {all_views}, "
                f"got {self.camera_map}"
            )
        for view in all_views:
            if view not in self.camera_map:
                raise DatasetError(
                    f"camera_map (--camera-map): expected an entry for view {view!r} (views {list(cfg.vlm_views)} + "
                    f"wrist {list(cfg.wrist_views)}), got {self.camera_map}"
                )
            if self.camera_map[view] not in cams:
                raise DatasetError(
                    f"camera_map[{view!r}] (--camera-map): expected one of the dataset's cameras {cams}, "
                    f"got {self.camera_map[view]!r}"
                )
        if not r.has(ACTION_KEY):
            raise KeyError(f"LeRobot dataset {r.root}: no {ACTION_KEY!r} feature; it has {sorted(r.features)}")
        a_dim = int(np.prod(r.features[ACTION_KEY]["shape"]))
        if a_dim != cfg.action_head.action_dim:
            raise ValueError(
                f"action: the dataset has {a_dim} action dims, the model (action_head.action_dim) "
                f"{cfg.action_head.action_dim}; set action_dim={a_dim} in the config"
            )

        # Episodes and rows.
        if episodes is None:
            self.episodes = list(r.episodes)
        else:
            self.episodes = [r.episode(int(e)) for e in episodes]
        if not self.episodes:
            raise ValueError("episodes: expected at least one episode, got none")
        self._rows = np.concatenate([np.arange(e.start, e.stop, dtype=np.int64) for e in self.episodes])  # (N,)
        self._ep_of_sample = np.concatenate([np.full(e.length, k, dtype=np.int64) for k, e in enumerate(self.episodes)])

        # Numeric columns, once.
        self._actions = r.column(ACTION_KEY).reshape(r.num_frames, -1).astype(np.float32)  # (N_all, A)
        sd = cfg.action_head.state_dim
        self._state: np.ndarray | None = None
        if sd > 0:
            if r.has(STATE_KEY):
                raw = r.column(STATE_KEY).reshape(r.num_frames, -1).astype(np.float32)
                if raw.shape[1] < sd:
                    logger.info(
                        "state: the dataset has %d dims, the model state_dim %d; padding with zeros", raw.shape[1], sd
                    )
                    raw = np.concatenate([raw, np.zeros((raw.shape[0], sd - raw.shape[1]), np.float32)], axis=1)
                elif raw.shape[1] > sd:
                    logger.info("state: using the first %d of the dataset's %d state dims", sd, raw.shape[1])
                self._state = np.ascontiguousarray(raw[:, :sd])
            else:
                logger.info("state: the dataset has no %r; feeding zeros as the %d-dim state", STATE_KEY, sd)
                self._state = np.zeros((r.num_frames, sd), np.float32)
        self.normalizers = (
            dict(normalizers)
            if normalizers is not None
            else compute_normalizers(r, cfg, rows=self._rows, source=stats_source)
        )
        if self.normalizers["action"].dim != cfg.action_head.action_dim:
            raise ValueError(
                f"normalizers['action']: expected {cfg.action_head.action_dim} dims, "
                f"got {self.normalizers['action'].dim}"
            )
        if sd > 0 and ("state" not in self.normalizers or self.normalizers["state"].dim != sd):
            got = self.normalizers["state"].dim if "state" in self.normalizers else None
            raise ValueError(f"normalizers['state']: expected {sd} dims, got {got}")
        self._actions_norm = self.normalizers["action"].normalize(self._actions)  # (N_all, A)
        self._state_norm = None if self._state is None else self.normalizers["state"].normalize(self._state)

        # W2-CoT.
        self._frame_index = r.column("frame_index").reshape(-1)
        self._episode_index = r.column("episode_index").reshape(-1)
        self.cot: dict[tuple[int, int], str] = {}
        if cot_labels is not None:
            if cot not in (None, False):
                raise ValueError(
                    "cot: expected None when cot_labels is given (the official labels replace the "
                    f"annotation parquet), got {cot!r}"
                )
            self.cot = load_cot_labels(
                cot_labels,
                self.root,
                ((e.index, self._frame_index[e.start : e.stop].tolist()) for e in self.episodes),
                missing=cot_labels_missing,
            )
        elif cot is None:
            path = self.root / COT_PATH
            if path.is_file():
                self.cot = load_cot(path)
        elif cot is False:
            pass
        elif isinstance(cot, Mapping):
            self.cot = {(int(e), int(f)): str(s) for (e, f), s in cot.items()}
        elif cot is True:
            self.cot = load_cot(self.root / COT_PATH)
        else:
            self.cot = load_cot(cot)
        logger.info(
            "W2VLADataset %s: %d episodes, %d samples, views %s, CoT for %d frames",
            self.root,
            len(self.episodes),
            len(self),
            self.camera_map,
            len(self.cot),
        )

    # ------------------------------------------------------------------------------------------------ properties
    @property
    def fps(self) -> float:
        return self.reader.fps

    @property
    def has_cot(self) -> bool:
        """True when at least one selected frame has a W2-CoT string."""
        if not self.cot:
            return False
        return any((int(self._episode_index[r]), int(self._frame_index[r])) in self.cot for r in self._rows)

    def __len__(self) -> int:
        return int(self._rows.shape[0])

    # ------------------------------------------------------------------------------------------------ samples
    def indices(self, i: int) -> dict[str, Any]:
        """Reader rows of sample ``i``: current row, history/future clip rows, chunk rows and mask, bounds."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample: expected in [0, {len(self)}), got {i}")
        cfg = self.cfg
        t = int(self._rows[i])
        ep = self.episodes[int(self._ep_of_sample[i])]
        s, e = ep.start, ep.last
        return {
            "row": t,
            "episode": ep.index,
            "start": s,
            "end": e,
            "history": clip_indices(t, cfg.history_len, cfg.history_stride, s, e, "past"),  # (h,)
            "future": future_clip_indices(t, cfg.history_len, cfg.history_stride, s, e),  # (h,)
            "wrist_weight": wrist_loss_weight(t, cfg.history_len, cfg.history_stride, s, e),
            "chunk": chunk_indices(t, cfg.action_head.action_horizon, e),  # (H_a,)
            "chunk_mask": chunk_valid_mask(t, cfg.action_head.action_horizon, e),  # (H_a,)
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        cfg = self.cfg
        idx = self.indices(int(i))
        t = idx["row"]
        s_vlm, s_w = cfg.vlm.image_size, cfg.wrist_encoder.img_size
        h = cfg.history_len
        # One decode per camera for everything this sample needs from it.
        need: dict[str, set[int]] = {}
        for v in cfg.vlm_views:
            need.setdefault(self.camera_map[v], set()).add(t)
        for w in cfg.wrist_views:
            need.setdefault(self.camera_map[w], set()).update(idx["history"].tolist() + idx["future"].tolist())
        decoded: dict[str, dict[int, np.ndarray]] = {}
        for key, rows in need.items():
            order = sorted(rows)
            imgs = self.reader.frames(key, order)  # (n, H, W, 3) uint8
            decoded[key] = dict(zip(order, imgs, strict=True))

        images = {v: resize_images(decoded[self.camera_map[v]][t][None], s_vlm)[0] for v in cfg.vlm_views}  # (3,S,S)
        hist, fut = {}, {}
        for w in cfg.wrist_views:
            d = decoded[self.camera_map[w]]
            both = np.stack([d[r] for r in idx["history"].tolist() + idx["future"].tolist()])  # (2h, H, W, 3)
            clip = resize_images(both, s_w).permute(1, 0, 2, 3)  # (3, 2h, Sw, Sw)
            hist[w] = clip[:, :h].contiguous()  # (3, h, Sw, Sw)
            fut[w] = clip[:, h:].contiguous()
        actions = torch.from_numpy(self._actions_norm[idx["chunk"]])  # (H_a, A)
        state = None if self._state_norm is None else torch.from_numpy(self._state_norm[t].copy())  # (S,)
        key = (int(self._episode_index[t]), int(self._frame_index[t]))
        return {
            "images": images,
            "wrist_history": hist,
            "wrist_future": fut,
            "actions": actions,
            "action_mask": torch.from_numpy(idx["chunk_mask"].copy()),
            "state": state,
            "instruction": self.reader.task_of(t),
            "cot": self.cot.get(key),
            "wrist_weight": idx["wrist_weight"],
            "index": int(i),
            "episode_index": key[0],
            "frame_index": key[1],
        }


def collate(samples: Sequence[Mapping[str, Any]]) -> Batch:
    """Stack samples of :class:`W2VLADataset` into the model's :class:`~w2vla_core.batch.Batch`."""
    if not samples:
        raise ValueError("collate: expected at least one sample, got 0")
    first = samples[0]

    def views(name: str) -> dict[str, torch.Tensor]:
        return {v: torch.stack([s[name][v] for s in samples]) for v in first[name]}

    cot = [s.get("cot") for s in samples]
    return Batch(
        images=views("images"),  # (B, 3, S, S)
        wrist_history=views("wrist_history"),  # (B, 3, h, Sw, Sw)
        instructions=[s["instruction"] for s in samples],
        wrist_future=views("wrist_future") if first.get("wrist_future") is not None else None,
        cot=cot if any(c is not None for c in cot) else None,
        actions=torch.stack([s["actions"] for s in samples]),  # (B, H_a, A)
        action_mask=torch.stack([s["action_mask"] for s in samples]),  # (B, H_a)
        state=torch.stack([s["state"] for s in samples]) if first.get("state") is not None else None,  # (B, S)
        wrist_weight=torch.tensor([float(s["wrist_weight"]) for s in samples], dtype=torch.float32)  # (B,)
        if all(s.get("wrist_weight") is not None for s in samples)
        else None,
    )
