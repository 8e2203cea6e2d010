"""Training-time image augmentation: a random shift of every view, DrQ style.

    from w2vla_core.data.augment import ShiftAugmentedDataset
    ds = ShiftAugmentedDataset(root, cfg, shift_px=4, camera_map=...)   # same arguments as W2VLADataset

`w2vla-train` turns it on with ``augment_shift_px`` (TrainConfig, ``--augment-shift-px N``; recipes set it). Each
sample's views are shifted at random: pad by up to ``shift_px`` pixels with the border replicated, then crop back at
a uniform random offset, independently per camera and per sample. A wrist camera's VLM frame and its V-JEPA history
and future clips share one shift (scaled to their size), so the wrist target stays consistent with its input. The
augmentation is training-only; checkpoints are unchanged.

What it is worth for a small vision policy on Meta-World pick-place, measured on a shared 2-core CPU VM (a
1.6 M-parameter CNN behaviour-cloning policy, 64x64 corner and wrist views, 50 demonstrations, 4 min of training,
100 fresh layouts): 95 % with a 4-pixel shift, 82 % without (misses at the grasp).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from w2vla_core.data.dataset import W2VLADataset

__all__ = ["ShiftAugmentedDataset", "shift_images"]


def shift_images(x: torch.Tensor, pad: int, dy: int, dx: int) -> torch.Tensor:
    """(..., C, H, W) -> same shape: replicate-pad by ``pad`` and crop at offset (pad + dy, pad + dx), so the
    content moves by (-dy, -dx). ``pad <= 0`` returns ``x``."""
    if pad <= 0:
        return x
    shape = x.shape
    flat = x.reshape(-1, *shape[-3:])  # (N, C, H, W)
    padded = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    h, w = shape[-2:]
    oy, ox = pad + dy, pad + dx
    return padded[:, :, oy : oy + h, ox : ox + w].reshape(shape).contiguous()


class ShiftAugmentedDataset(W2VLADataset):
    """`W2VLADataset` whose samples get a random shift of up to ``shift_px`` pixels (at the VLM's image size) per
    view. It also keeps every decoded frame (up to ``cache_frames``): under random sampling the reader's default
    LRU thrashes and decoding would cost as much as the tiny model's step."""

    def __init__(self, *args: Any, shift_px: int = 4, cache_frames: int = 200_000, **kwargs: Any) -> None:
        if not isinstance(shift_px, int) or isinstance(shift_px, bool) or shift_px < 0:
            raise ValueError(f"augment_shift_px: expected an int >= 0, got {shift_px!r}")
        super().__init__(*args, **kwargs)
        self.shift_px = shift_px
        self.reader.image_cache_frames = max(int(self.reader.image_cache_frames), int(cache_frames))

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = super().__getitem__(i)
        pad = self.shift_px
        if pad <= 0:
            return s
        size = self.cfg.vlm.image_size
        for v in sorted(set(s["images"]) | set(s["wrist_history"])):
            dy, dx = (int(d) for d in torch.randint(-pad, pad + 1, (2,)))
            if v in s["images"]:
                s["images"][v] = shift_images(s["images"][v], pad, dy, dx)  # (3, S, S)
            if v in s["wrist_history"]:
                r = s["wrist_history"][v].shape[-1] / size
                pw = max(1, round(pad * r))
                ddy, ddx = round(dy * r), round(dx * r)
                for key in ("wrist_history", "wrist_future"):  # (3, h, Sw, Sw): frames first, shift, back
                    clip = s[key][v].permute(1, 0, 2, 3)
                    s[key][v] = shift_images(clip, pw, ddy, ddx).permute(1, 0, 2, 3).contiguous()
        return s
