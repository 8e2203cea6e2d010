"""Optimizer and learning-rate schedule of the paper (Appendix B.3): AdamW with per-module learning rates, linear
warmup, cosine decay to a floor.

    python -c "from w2vla_core.model import W2VLA; from w2vla_core.train.optim import OptimConfig, build_optimizer; \
opt, sched = build_optimizer(W2VLA.from_preset('tiny'), OptimConfig(total_steps=100, warmup_steps=10)); \
print([(g['name'], g['lr'], g['initial_lr']) for g in opt.param_groups])"

Parameter groups (attribute paths on :class:`~w2vla_core.model.W2VLA`):

    group          params                      peak LR      note
    vlm            vlm.qwen.*                  1e-5
    predictor      predictor.*                 5e-5
    adapter        adapter.*                   5e-5
    action_head    action_head.*               1e-4
    other          anything else trainable     2.5e-5       starVLA's `base`; none in the current model
    (frozen)       wrist_encoder.*             -            requires_grad False, not in the optimizer

Latent tokens: the K `<|m2w_cot_query_i|>` tokens are rows of the VLM's embedding matrix, as in the official code,
so they train with the VLM at its rate (the paper gives them no rate of their own).

Schedule, per group with peak ``lr_g`` (``step`` = optimizer steps taken so far):

    step < W:   lr_g * step / W                                           (linear from 0, as transformers)
    step >= W:  lr_g * (r_g + (1 - r_g) * 0.5 * (1 + cos(pi * p)))      p = (step - W) / (T - W), clamped to 1

The floor ratio ``r_g`` has two modes:

* ``"absolute"`` (default, the paper's recipe, App. B.3: "a cosine learning-rate schedule with a minimum learning
  rate 1e-6"): r_g = min(1, min_lr / lr_g), so every group ends at exactly min_lr (1e-6);
* ``"ratio"`` (transformers ``cosine_with_min_lr`` semantics, which starVLA's trainer
  ``starVLA/training/trainer_utils/trainer_tools.py`` uses: ``min_lr`` becomes ``min_lr / optimizer.defaults["lr"]``):
  r_g = min_lr / base_lr for every group, base_lr = 2.5e-5 (starVLA's `base`), so the VLM ends at 4e-7 and the
  action head at 4e-6.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
from torch import nn

logger = logging.getLogger(__name__)

__all__ = ["GROUP_PREFIXES", "OptimConfig", "WarmupCosine", "build_optimizer", "param_groups"]

# group name -> parameter-name prefixes, matched in this order.
GROUP_PREFIXES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("vlm", ("vlm.",)),
    ("predictor", ("predictor.",)),
    ("adapter", ("adapter.",)),
    ("action_head", ("action_head.",)),
)
MIN_LR_MODES = ("ratio", "absolute")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW, clipping and schedule; defaults are the paper's (B.3)."""

    # Peak LR of the Qwen3-VL backbone.
    lr_vlm: float = 1e-5
    # Peak LR of the future-wrist predictor.
    lr_predictor: float = 5e-5
    # Peak LR of the Q-Former adapter.
    lr_adapter: float = 5e-5
    # Peak LR of the DiT action head.
    lr_action_head: float = 1e-4
    # Peak LR of trainable parameters outside the named modules (starVLA `base`).
    lr_other: float = 2.5e-5
    # Multiplies every peak LR (not min_lr): for short runs or other batch sizes.
    lr_scale: float = 1.0
    # AdamW betas.
    betas: tuple[float, float] = (0.9, 0.95)
    # AdamW epsilon.
    eps: float = 1e-8
    # AdamW decoupled weight decay (every group).
    weight_decay: float = 1e-8
    # Max global grad norm (0 = no clipping).
    grad_clip: float = 1.0
    # Linear warmup steps (from LR 0).
    warmup_steps: int = 5000
    # Total optimizer steps (end of the cosine).
    total_steps: int = 100_000
    # LR floor at the end of the cosine.
    min_lr: float = 1e-6
    # "absolute": every group ends at min_lr (the paper, B.3); "ratio": floor = peak * min_lr / base_lr (starVLA).
    min_lr_mode: str = "absolute"
    # Base LR the "ratio" mode divides by (starVLA's learning_rate.base).
    base_lr: float = 2.5e-5

    def __post_init__(self) -> None:
        for name in ("lr_vlm", "lr_predictor", "lr_adapter", "lr_action_head", "lr_other", "base_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"optim.{name}: expected > 0, got {getattr(self, name)!r}")
        if not self.lr_scale > 0:
            raise ValueError(f"optim.lr_scale: expected > 0, got {self.lr_scale!r}")
        if self.min_lr < 0:
            raise ValueError(f"optim.min_lr: expected >= 0, got {self.min_lr!r}")
        if self.min_lr_mode not in MIN_LR_MODES:
            raise ValueError(f"optim.min_lr_mode: expected one of {MIN_LR_MODES}, got {self.min_lr_mode!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"optim.warmup_steps: expected >= 0, got {self.warmup_steps!r}")
        if self.total_steps < 1:
            raise ValueError(f"optim.total_steps: expected >= 1, got {self.total_steps!r}")
        if self.grad_clip < 0:
            raise ValueError(f"optim.grad_clip: expected >= 0, got {self.grad_clip!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optim.betas: expected two values in [0, 1), got {self.betas!r}")

    def peak_lrs(self) -> dict[str, float]:
        """Peak LR of every group, lr_scale applied."""
        s = self.lr_scale
        return {
            "vlm": self.lr_vlm * s,
            "predictor": self.lr_predictor * s,
            "adapter": self.lr_adapter * s,
            "action_head": self.lr_action_head * s,
            "other": self.lr_other * s,
        }

    def floor_ratio(self, peak: float) -> float:
        """r_g of a group with this peak LR (see the module docstring)."""
        if self.min_lr_mode == "ratio":
            return min(1.0, self.min_lr / self.base_lr)
        return min(1.0, self.min_lr / peak)


class WarmupCosine:
    """LR multiplier of one group: linear warmup from 0, then cosine to ``floor`` (picklable, for LambdaLR)."""

    def __init__(self, warmup_steps: int, total_steps: int, floor: float) -> None:
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)
        self.floor = float(floor)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return step / max(1, self.warmup_steps)
        span = max(1, self.total_steps - self.warmup_steps)
        p = min(1.0, (step - self.warmup_steps) / span)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * p))


def param_groups(model: nn.Module, cfg: OptimConfig) -> list[dict]:
    """AdamW parameter groups ({name, params, lr}) of the trainable parameters; empty groups are dropped."""
    peaks = cfg.peak_lrs()
    buckets: dict[str, list[nn.Parameter]] = {name: [] for name in peaks}
    names: dict[str, list[str]] = {name: [] for name in peaks}
    for pname, p in model.named_parameters():  # shared (tied) parameters appear once
        if not p.requires_grad:
            continue
        group = next((g for g, prefixes in GROUP_PREFIXES if pname.startswith(prefixes)), "other")
        buckets[group].append(p)
        names[group].append(pname)
    if names["other"]:
        logger.warning(
            "optimizer: %d trainable parameters outside the named modules get lr_other=%g: %s",
            len(names["other"]),
            peaks["other"],
            names["other"][:10],
        )
    groups = []
    for name, params in buckets.items():
        if params:
            groups.append({"name": name, "params": params, "lr": peaks[name], "weight_decay": cfg.weight_decay})
            logger.debug(
                "optimizer group %s: %d tensors, %d params, lr %g",
                name,
                len(params),
                sum(p.numel() for p in params),
                peaks[name],
            )
    if not groups:
        raise ValueError("optimizer: the model has no trainable parameters")
    return groups


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over :func:`param_groups` and its per-group warmup + cosine :class:`LambdaLR`."""
    groups = param_groups(model, cfg)
    params = [p for g in groups for p in g["params"]]
    fused = bool(params) and all(p.is_cuda for p in params)
    opt = torch.optim.AdamW(
        groups,
        lr=cfg.peak_lrs()["other"],
        betas=tuple(cfg.betas),
        eps=cfg.eps,
        weight_decay=cfg.weight_decay,
        fused=fused or None,
    )
    lambdas = [WarmupCosine(cfg.warmup_steps, cfg.total_steps, cfg.floor_ratio(g["lr"])) for g in opt.param_groups]
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda=lambdas)
    return opt, sched
