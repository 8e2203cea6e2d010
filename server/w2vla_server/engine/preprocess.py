"""Observation (contract dataclass) -> validated, resized arrays -> the model's `Batch`.

    >>> import numpy as np
    >>> from w2vla_core.config import get_config
    >>> from w2vla_client.types import Observation
    >>> from w2vla_server.engine.preprocess import Preprocessor
    >>> cfg = get_config("tiny")
    >>> pre = Preprocessor(cfg)
    >>> obs = Observation(images={v: np.zeros((48, 64, 3), np.uint8) for v in ("main", "wrist")},
    ...                   state=np.zeros(4, np.float32), instruction="pick the cube")
    >>> p = pre.prepare(obs)
    >>> p.vlm_images["main"].shape, p.wrist_frames["wrist"].shape
    ((64, 64, 3), (32, 32, 3))

Two halves:

* `Preprocessor.prepare` runs on the transport's thread, before any session state is touched: it checks every
  field (views: required = the VLM views plus every wrist view, none unknown; images (H, W, 3) uint8 within
  `max_image_side`; state (S,) float and finite; instruction a str of valid UTF-8 within `max_instruction_bytes`;
  stateless history (history_len, H, W, 3) uint8; the RTC request) and raises `InvalidObservationError(field=,
  expected=, got=)` on the first problem. Frames are resized to the VLM's `image_size` and the wrist encoder's
  `img_size` (torch, bilinear with antialias, then rounded back to uint8 so stateful and stateless clients see the
  same pixels; frames already at the size pass through untouched). Non-square frames are squashed, not cropped.
  The state is normalized with the checkpoint's state Normalizer.
* `collate` runs on the engine's worker: stacks the prepared requests into a `Batch` on the device
  (uint8 -> float in [0, 1] after the copy, so the host-to-device transfer moves bytes, not floats).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from w2vla_client.errors import invalid
from w2vla_client.types import RTC_MODES, Observation, RTCRequest
from w2vla_core.batch import Batch
from w2vla_core.config import W2VLAConfig
from w2vla_core.data.normalization import Normalizer


def resize_uint8(frames: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) or (N, H, W, 3) uint8 -> the same at (size, size), bilinear with antialias; identity at size."""
    h, w = frames.shape[-3:-1]
    if h == size and w == size:
        return frames
    single = frames.ndim == 3
    # dtype conversions in numpy (single-threaded): this runs on transport threads, where torch's intra-op
    # parallelism on small tensors only adds thread wake-ups; the interpolation itself is torch's.
    x = torch.from_numpy((frames[None] if single else frames).astype(np.float32))  # (N, H, W, 3)
    x = F.interpolate(
        x.permute(0, 3, 1, 2), size=(size, size), mode="bilinear", antialias=True, align_corners=False
    )  # (N, 3, S, S)
    out = np.clip(np.rint(x.permute(0, 2, 3, 1).numpy()), 0, 255).astype(np.uint8)  # (N, S, S, 3)
    return out[0] if single else out


@dataclass(frozen=True)
class Prepared:
    """One validated request, ready for the session store and the worker."""

    # VLM views at (image_size, image_size, 3) uint8, in `cfg.vlm_views` order.
    vlm_images: dict[str, np.ndarray]
    # Current frame of every wrist view at (img_size, img_size, 3) uint8 (what the history ring stores).
    wrist_frames: dict[str, np.ndarray]
    # Normalized state (S,) float32, or None.
    state: np.ndarray | None
    instruction: str
    # Stateless mode: the client's clip per wrist view (history_len, S, S, 3) uint8; None in session mode.
    wrist_history: dict[str, np.ndarray] | None
    # Validated RTC request, or None (mode "off" is dropped here).
    rtc: RTCRequest | None


class Preprocessor:
    """Validates and resizes observations for one model config (thread-safe: holds no mutable state)."""

    def __init__(
        self,
        cfg: W2VLAConfig,
        normalizers: Mapping[str, Normalizer] | None = None,
        *,
        max_instruction_bytes: int = 2048,
        max_image_side: int = 4096,
    ) -> None:
        self.cfg = cfg
        self.image_size = cfg.vlm.image_size
        self.wrist_size = cfg.wrist_encoder.img_size
        self.vlm_views = tuple(cfg.vlm_views)
        self.wrist_views = tuple(cfg.wrist_views)
        self.required_views = tuple(dict.fromkeys(cfg.main_views + cfg.wrist_views + self.vlm_views))
        self.state_dim = cfg.action_head.state_dim
        self.horizon = cfg.action_head.action_horizon
        self.max_instruction_bytes = int(max_instruction_bytes)
        self.max_image_side = int(max_image_side)
        norms = dict(normalizers or {})
        self.state_norm = norms.get("state")
        if self.state_norm is not None and self.state_norm.dim != self.state_dim:
            raise ValueError(
                f"normalizers['state']: expected dim {self.state_dim} (model state_dim), got {self.state_norm.dim}"
            )

    # ------------------------------------------------------------------------------------------- checks
    def _image(self, name: str, a: object) -> np.ndarray:
        if not isinstance(a, np.ndarray):
            raise invalid(name, "a (H, W, 3) uint8 numpy array", type(a).__name__)
        if a.dtype != np.uint8:
            raise invalid(name, "dtype uint8", str(a.dtype))
        if a.ndim != 3 or a.shape[2] != 3:
            raise invalid(name, "shape (H, W, 3)", str(tuple(a.shape)))
        h, w = a.shape[:2]
        if not (1 <= h <= self.max_image_side and 1 <= w <= self.max_image_side):
            raise invalid(name, f"1 <= H, W <= {self.max_image_side}", str(tuple(a.shape)))
        return a

    def _views(self, name: str, d: object, wanted: Sequence[str]) -> Mapping[str, object]:
        if not isinstance(d, Mapping):
            raise invalid(name, f"a dict view name -> array with views {list(wanted)}", type(d).__name__)
        unknown = sorted(str(k) for k in d if k not in wanted)
        if unknown:
            raise invalid(
                name,
                f"views {list(wanted)}",
                f"unknown {unknown}",
                f"{name}: expected views {list(wanted)}, got unknown view(s) {unknown}",
            )
        missing = [v for v in wanted if v not in d]
        if missing:
            raise invalid(
                name,
                f"views {list(wanted)}",
                f"missing {missing}",
                f"{name}: expected views {list(wanted)}, missing {missing}",
            )
        return d

    def _instruction(self, ins: object) -> str:
        if isinstance(ins, (bytes, bytearray)):
            try:
                ins = bytes(ins).decode("utf-8")
            except UnicodeDecodeError as e:
                raise invalid(
                    "instruction", "valid UTF-8", f"invalid byte 0x{bytes(ins)[e.start]:02x} at offset {e.start}"
                ) from None
        if not isinstance(ins, str):
            raise invalid("instruction", "a UTF-8 string", type(ins).__name__)
        try:
            n = len(ins.encode("utf-8"))
        except UnicodeEncodeError as e:
            raise invalid(
                "instruction", "valid UTF-8", f"unencodable code point U+{ord(ins[e.start]):04X} at index {e.start}"
            ) from None
        if n > self.max_instruction_bytes:
            raise invalid("instruction", f"<= {self.max_instruction_bytes} UTF-8 bytes", f"{n} bytes")
        return ins

    def _state(self, s: object) -> np.ndarray | None:
        if self.state_dim == 0:
            if s is not None:
                raise invalid("state", "no state (this model has state_dim = 0)", "a state array")
            return None
        if s is None:
            raise invalid("state", f"a ({self.state_dim},) float array", "None")
        if not isinstance(s, np.ndarray):
            raise invalid("state", f"a ({self.state_dim},) float numpy array", type(s).__name__)
        if s.dtype.kind != "f":
            raise invalid("state", "a float dtype (float16/32/64)", str(s.dtype))
        if s.shape != (self.state_dim,):
            raise invalid("state", f"shape ({self.state_dim},)", str(tuple(s.shape)))
        x = s.astype(np.float32)
        if not np.isfinite(x).all():
            bad = [i for i, v in enumerate(x.tolist()) if not math.isfinite(v)]
            raise invalid("state", "finite values", f"NaN/Inf at index {bad[:8]}")
        return self.state_norm.normalize(x) if self.state_norm is not None else x

    def _rtc(self, r: object, stateless: bool) -> RTCRequest | None:
        if r is None:
            return None
        if not isinstance(r, RTCRequest):
            raise invalid("rtc", "an RTCRequest", type(r).__name__)
        mode = r.mode or "vjp"
        if mode not in RTC_MODES:
            raise invalid("rtc.mode", f"one of {list(RTC_MODES)}", repr(r.mode))
        if mode == "off":
            return None
        h = self.horizon
        for name, v in (("rtc.delay_steps", r.delay_steps), ("rtc.executed_steps", r.executed_steps)):
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= h:
                raise invalid(name, f"an int in [0, {h}] (the action horizon)", repr(v))
        g = r.max_guidance
        if not isinstance(g, (int, float)) or not math.isfinite(g) or g < 0:
            raise invalid("rtc.max_guidance", "a finite value >= 0 (0 = the server default)", repr(g))
        if stateless:
            raise invalid("rtc", "a session (RTC guides toward the session's previous chunk)", "a stateless request")
        return RTCRequest(
            delay_steps=r.delay_steps,
            executed_steps=r.executed_steps,
            prev_chunk_start_step=int(r.prev_chunk_start_step),
            mode=mode,
            max_guidance=float(g),
        )

    # ------------------------------------------------------------------------------------------- prepare
    def prepare(self, obs: Observation) -> Prepared:
        """Validate and resize one observation; raises InvalidObservationError naming the field."""
        if not isinstance(obs, Observation):
            raise invalid("observation", "a w2vla_client.types.Observation", type(obs).__name__)
        instruction = self._instruction(obs.instruction)
        images = self._views("images", obs.images, self.required_views)
        checked = {v: self._image(f"images[{v!r}]", images[v]) for v in self.required_views}
        state = self._state(obs.state)
        stateless = bool(obs.stateless) or bool(obs.wrist_history)
        history = None
        if stateless:
            hist = self._views("wrist_history", obs.wrist_history, self.wrist_views)
            history = {}
            n = self.cfg.history_len
            for v in self.wrist_views:
                a = hist[v]
                name = f"wrist_history[{v!r}]"
                if not isinstance(a, np.ndarray):
                    raise invalid(name, f"a ({n}, H, W, 3) uint8 numpy array", type(a).__name__)
                if a.dtype != np.uint8:
                    raise invalid(name, "dtype uint8", str(a.dtype))
                if a.ndim != 4 or a.shape[0] != n or a.shape[3] != 3:
                    raise invalid(name, f"shape ({n}, H, W, 3) (history_len frames, oldest first)", str(tuple(a.shape)))
                if not (1 <= a.shape[1] <= self.max_image_side and 1 <= a.shape[2] <= self.max_image_side):
                    raise invalid(name, f"1 <= H, W <= {self.max_image_side}", str(tuple(a.shape)))
                history[v] = resize_uint8(a, self.wrist_size)
        rtc = self._rtc(obs.rtc, stateless)
        vlm_images = {v: resize_uint8(checked[v], self.image_size) for v in self.vlm_views}
        wrist_frames = {v: resize_uint8(checked[v], self.wrist_size) for v in self.wrist_views}
        return Prepared(
            vlm_images=vlm_images,
            wrist_frames=wrist_frames,
            state=state,
            instruction=instruction,
            wrist_history=history,
            rtc=rtc,
        )

    # ------------------------------------------------------------------------------------------- collate
    def collate(self, items: Sequence[tuple[Prepared, Mapping[str, np.ndarray]]], device: torch.device | str) -> Batch:
        """[(prepared, clips per wrist view (h, S, S, 3))] -> Batch on `device` (floats in [0, 1])."""

        def to_float(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a).to(device, non_blocking=True).float().div_(255.0)

        images = {
            v: to_float(np.stack([p.vlm_images[v] for p, _ in items])).permute(0, 3, 1, 2)  # (B, 3, H, W)
            for v in self.vlm_views
        }
        wrist = {
            v: to_float(np.stack([c[v] for _, c in items])).permute(0, 4, 1, 2, 3)  # (B, 3, h, H, W)
            for v in self.wrist_views
        }
        state = None
        if self.state_dim:
            state = torch.from_numpy(np.stack([p.state for p, _ in items])).to(device)  # (B, S)
        return Batch(images=images, wrist_history=wrist, instructions=[p.instruction for p, _ in items], state=state)
