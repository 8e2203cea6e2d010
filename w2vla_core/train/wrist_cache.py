"""Disk cache of the frozen wrist encoder's outputs for training (``w2vla-train --cache-wrist-latents DIR``).

The V-JEPA 2.1 wrist encoder is frozen, so its latents of a given wrist clip never change during a run: the first
time a clip (one wrist camera, one episode, the frame indices of a history or future clip) is needed its latents are
computed and written; every later epoch, and every later run on the same dataset with the same encoder, reads them.

    DIR/<encoder key>/encoder.json                      what the key hashes (config, precision, device, weights)
    DIR/<encoder key>/<dataset key>/dataset.json        the dataset path and how many files were fingerprinted
    DIR/<encoder key>/<dataset key>/<camera>/episode_000003/f000010-000017-<hash>.pt
        one clip: frames 10..17 of episode 3 (indices within the episode; <hash> names the exact index list,
        which repeats the first frame near the start of an episode); a tensor (T', N, D_w) in the encoder's
        output dtype, written to a temporary file and renamed (never half-written)

The encoder key is a SHA-256 of the encoder config (without the checkpoint path), the training precision (autocast
dtype), the device type and every weight and buffer of the loaded encoder; the dataset key one of the dataset's
resolved path and the relative path, size and mtime of each of its files (``annotations/`` and
``meta/stats.json`` excepted: they do not change frames). Changing the encoder weights, its config, the precision
or any data/video file therefore starts a new, empty folder; old folders are not deleted (remove them by hand).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from w2vla_core.batch import Batch
from w2vla_core.config import W2VLAConfig
from w2vla_core.wrist.encoder import join_wrist_views

logger = logging.getLogger(__name__)

__all__ = ["CACHE_FORMAT", "WristLatentCache", "dataset_fingerprint", "encoder_fingerprint"]

# Bumped when what a cached clip holds changes (frame preprocessing, layout): old entries then miss.
CACHE_FORMAT = 1
_KEY_CHARS = 16
_SKIP_TOP = {"annotations"}
_SKIP_FILES = {Path("meta") / "stats.json"}


def _tensor_bytes(t: torch.Tensor) -> bytes:
    return t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


def encoder_fingerprint(
    encoder: nn.Module, cfg: W2VLAConfig, precision: str, device_type: str
) -> tuple[str, dict[str, Any]]:
    """(key, description) of the frozen encoder as the training forward runs it: its weights and buffers, its
    config (the checkpoint path aside: the weights say it), the autocast precision and the device type."""
    we = {k: v for k, v in dataclasses.asdict(cfg.wrist_encoder).items() if k != "checkpoint"}
    doc: dict[str, Any] = {
        "format": CACHE_FORMAT,
        "wrist_encoder": we,
        "history_len": cfg.history_len,
        "precision": precision,
        "device_type": device_type,
        "checkpoint": cfg.wrist_encoder.checkpoint,
    }
    h = hashlib.sha256(json.dumps({k: v for k, v in doc.items() if k != "checkpoint"}, sort_keys=True).encode())
    tensors = dict(encoder.state_dict())
    tensors.update({f"buffer:{n}": b for n, b in encoder.named_buffers()})
    n_bytes = 0
    for name in sorted(tensors):
        t = tensors[name]
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        data = _tensor_bytes(t)
        n_bytes += len(data)
        h.update(data)
    doc["weights_sha256"] = h.hexdigest()
    doc["weight_bytes"] = n_bytes
    return h.hexdigest()[:_KEY_CHARS], doc


def dataset_fingerprint(root: str | os.PathLike[str]) -> tuple[str, dict[str, Any]]:
    """(key, description) of a dataset folder's frames: its resolved path and the relative path, size and
    modification time (ns) of every file under it, ``annotations/`` and ``meta/stats.json`` excepted."""
    base = Path(root).resolve()
    h = hashlib.sha256(f"{CACHE_FORMAT}|{base}".encode())
    n = 0
    for dirpath, dirnames, filenames in os.walk(base):
        rel_dir = Path(dirpath).relative_to(base)
        if rel_dir == Path("."):
            dirnames[:] = [d for d in dirnames if d not in _SKIP_TOP]
        dirnames.sort()
        for name in sorted(filenames):
            rel = rel_dir / name
            if rel in _SKIP_FILES:
                continue
            st = os.stat(Path(dirpath) / name)
            h.update(f"{rel.as_posix()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
            n += 1
    return h.hexdigest()[:_KEY_CHARS], {"format": CACHE_FORMAT, "dataset": str(base), "files": n}


def _write_json_once(path: Path, doc: dict[str, Any]) -> None:
    if path.is_file():
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, path)


class WristLatentCache:
    """The latents of each wrist clip a training run needs, computed once and then read from disk.

    Args:
        root: the cache folder (``--cache-wrist-latents DIR``); created if missing.
        encoder: the model's frozen wrist encoder (weights as trained with: after ``--init-weights``).
        dataset: the training :class:`~w2vla_core.data.dataset.W2VLADataset` (frame indices of each sample's clips).
        precision: the run's autocast precision ("no", "bf16", "fp16"); part of the key.
        device_type: "cpu" or "cuda"; part of the key.

    Per batch, :meth:`source` gives :class:`~w2vla_core.model.W2VLA`'s forward its ``wrist_latents``: clips found
    on disk are read, the others are encoded in one encoder call (inside the model's forward, so under the same
    autocast and DDP/FSDP wrapping as without the cache) and written.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        encoder: nn.Module,
        dataset: Any,
        precision: str,
        device_type: str,
    ) -> None:
        cfg: W2VLAConfig = dataset.cfg
        self.cfg = cfg
        self.dataset = dataset
        t0 = time.perf_counter()
        self.encoder_key, enc_doc = encoder_fingerprint(encoder, cfg, precision, device_type)
        self.dataset_key, ds_doc = dataset_fingerprint(dataset.root)
        self.dir = Path(root) / self.encoder_key / self.dataset_key
        self.dir.mkdir(parents=True, exist_ok=True)
        _write_json_once(self.dir.parent / "encoder.json", enc_doc)
        _write_json_once(self.dir / "dataset.json", ds_doc)
        we = cfg.wrist_encoder
        self.clip_shape = (cfg.latent_steps, we.tokens_per_step, we.embed_dim)  # (T', N, D_w)
        self.hits = 0
        self.misses = 0
        self.encoder_calls = 0
        present = sum(1 for _ in self.dir.glob("*/episode_*/*.pt"))
        logger.info(
            "wrist latent cache %s: %d clips present (keys computed in %.1fs over %d encoder weight bytes and %d "
            "dataset files)",
            self.dir,
            present,
            time.perf_counter() - t0,
            enc_doc["weight_bytes"],
            ds_doc["files"],
        )

    # ------------------------------------------------------------------------------------------------ layout
    def clip_path(self, camera: str, episode: int, frames: Sequence[int]) -> Path:
        """The file of one clip: ``frames`` are indices within the episode (repeats allowed)."""
        frames = [int(f) for f in frames]
        digest = hashlib.sha256(",".join(map(str, frames)).encode()).hexdigest()[:10]
        name = f"f{frames[0]:06d}-{frames[-1]:06d}-{digest}.pt"
        return self.dir / camera / f"episode_{int(episode):06d}" / name

    def _clip_paths(self, sample: int, which: str) -> dict[str, Path]:
        """Wrist view -> the file of sample's history or future clip."""
        idx = self.dataset.indices(int(sample))
        frames = np.asarray(idx[which]) - int(idx["start"])
        return {
            v: self.clip_path(self.dataset.camera_map[v], int(idx["episode"]), frames.tolist())
            for v in self.cfg.wrist_views
        }

    def _load(self, path: Path) -> torch.Tensor | None:
        if not path.is_file():
            return None
        try:
            z = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - an unreadable entry is recomputed, whatever broke it
            logger.warning("wrist latent cache: %s is unreadable (%s); recomputing it", path, exc)
            return None
        if not isinstance(z, torch.Tensor) or tuple(z.shape) != self.clip_shape:
            got = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            logger.warning("wrist latent cache: %s holds %s, expected %s; recomputing it", path, got, self.clip_shape)
            return None
        return z

    @staticmethod
    def _store(path: Path, z: torch.Tensor) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
        torch.save(z.detach().to("cpu").clone(), tmp)  # clone: a view would save the whole batch's storage
        os.replace(tmp, path)

    # ------------------------------------------------------------------------------------------------ lookup
    def source(self, samples: Sequence[int], batch: Batch):
        """``wrist_latents`` for W2VLA.forward on ``batch``, whose rows are the dataset samples ``samples``."""
        samples = [int(s) for s in samples]
        if len(samples) != batch.size:
            raise ValueError(f"wrist latent cache: expected {batch.size} sample indices, got {len(samples)}")

        def latents(encoder: nn.Module, with_future: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
            sets: list[tuple[str, dict[str, torch.Tensor]]] = [("history", batch.wrist_history)]
            if with_future:
                if batch.wrist_future is None:
                    raise ValueError("wrist_future: expected future wrist clips for the wrist loss, got None")
                sets.append(("future", batch.wrist_future))
            views = self.cfg.wrist_views
            device = batch.wrist_history[views[0]].device
            found: dict[Path, torch.Tensor] = {}
            todo: dict[Path, torch.Tensor] = {}  # path -> its clip (3, h, H, W), each clip once
            layout: list[list[list[Path]]] = []  # set -> view -> row -> path
            for which, clips in sets:
                paths = [self._clip_paths(s, which) for s in samples]  # row -> view -> path
                layout.append([[p[v] for p in paths] for v in views])
                for v in views:
                    for row, p in enumerate(paths):
                        path = p[v]
                        if path in found or path in todo:
                            continue
                        z = self._load(path)
                        if z is None:
                            todo[path] = clips[v][row]
                        else:
                            found[path] = z.to(device)
            self.hits += len(found)
            self.misses += len(todo)
            if todo:
                x = torch.stack(list(todo.values())).float()  # (n, 3, h, H, W)
                z = encoder(x)  # (n, T', N, D_w), no grad
                self.encoder_calls += 1
                for path, zi in zip(todo, z, strict=True):
                    self._store(path, zi)
                    found[path] = zi
            out = [
                join_wrist_views([torch.stack([found[p] for p in rows]) for rows in per_view]) for per_view in layout
            ]  # each (B, T', V*N, D_w)
            return out[0], (out[1] if with_future else None)

        return latents

    def summary(self) -> str:
        return (
            f"wrist latent cache {self.dir}: {self.hits} clips read, {self.misses} computed "
            f"({self.encoder_calls} encoder calls)"
        )
