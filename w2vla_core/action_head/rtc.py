"""Real-Time Chunking (Black, Galliker, Levine 2025, arXiv 2506.07339) in normalized action space: RTC-guided
sampling of the flow-matching action head, beside it in the core (`W2VLA.predict_chunk(guides=...)` uses it; the
server's engine builds the `Guide` of each request).

    >>> from w2vla_core.action_head.rtc import prefix_weights, guidance_weight
    >>> [round(float(w), 3) for w in prefix_weights(10, delay=2, executed=4, schedule="linear")]
    [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0]
    >>> guidance_weight(0.0, beta=5.0), guidance_weight(0.5, beta=5.0)
    (5.0, 2.0)

The new chunk is guided toward Y, the previous chunk shifted left by the executed count s and zero-padded to H,
with the soft mask W over positions (1 on the frozen prefix i < d, a decaying schedule through the overlap, 0 from
H - s on). Our flow head integrates tau: 0 (noise) -> 1 (data) with `a <- a + v / n`, the Kinetix convention, so
the guided step is exactly that of the paper's reference code
(`Physical-Intelligence/real-time-chunking-kinetix`, `src/model.py`):

    A_hat = A + (1 - tau) v(A)              (one-shot estimate of the clean chunk)
    g     = J^T [W * (Y - A_hat)]           (exact: one backward pass through `action_head.velocity`)
          =     W * (Y - A_hat)             (jacobian_free: J treated as the identity, no backward pass)
    lam   = min(beta, (1 - tau) / (tau r2)),  r2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)
    A    <- A + (v + lam g) / n

Mode "prefix" (training-time action conditioning, Black et al. 2025, arXiv 2512.05964) guides nothing: the first
d = sum(W > 0.5) actions of Y are given to the action head as clean tokens with their own timestep
(`FlowMatchingActionHead.sample_with_prefix`), and the new chunk carries them unchanged. A head trained with
`action_head.prefix_max_delay >= d` continues them; for any other head it is plain inpainting.

Only the action head runs per step; the encoded context (VLM, wrist encoder, predictor, adapter) is computed once
by the caller and reused. Mode "off" is plain `action_head.sample`. `sample_guided` takes one `Guide` (or None:
plain sampling) per sample of a batch and runs each mode's samples together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

SCHEDULES = ("exp", "linear", "ones", "zeros")
MODES = ("vjp", "jacobian_free", "prefix", "off")


@dataclass
class Guide:
    """RTC guidance of one sample: `mode` ("vjp", "jacobian_free", "prefix" or "off"), the soft mask W (H,), the target
    Y (H, A) in normalized action space (`shift_chunk` of the previous chunk) and the guidance clip beta (unused by
    "prefix", which reads the hard mask W > 0.5 as its clean prefix)."""

    mode: str
    weights: torch.Tensor  # (H,)
    target: torch.Tensor  # (H, A) normalized
    beta: float


def prefix_weights(horizon: int, delay: int, executed: int, schedule: str = "exp") -> torch.Tensor:
    """Soft mask W (horizon,) float32 for delay d and executed count s (kinetix `get_prefix_weights`).

    start = min(d, H - s), end = H - s: W = 1 before start, then the schedule decays over [start, end), 0 from end.
    "linear": c_i = (end - i) / (end - start + 1); "exp": c_i (e^c_i - 1) / (e - 1); "ones": 1 up to end;
    "zeros": the hard mask, 1 only before start.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {SCHEDULES}, got {schedule!r}")
    if not 0 <= delay <= horizon or not 0 <= executed <= horizon:
        raise ValueError(f"delay/executed: expected in [0, {horizon}], got d={delay}, s={executed}")
    end = horizon - executed
    start = min(delay, end)
    i = torch.arange(horizon, dtype=torch.float32)
    if schedule == "ones":
        w = torch.ones(horizon)
    elif schedule == "zeros":
        w = (i < start).float()
    else:
        w = ((end - i) / (end - start + 1)).clamp(0.0, 1.0)
        if schedule == "exp":
            w = w * torch.expm1(w) / (math.e - 1.0)
    return torch.where(i >= end, torch.zeros_like(w), w)


def guidance_weight(tau: float, beta: float) -> float:
    """lam = min(beta, (1 - tau) / (tau r2)) with r2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2); beta at tau = 0."""
    if tau <= 0.0:
        return float(beta)
    if tau >= 1.0:
        return 0.0
    r2 = (1.0 - tau) ** 2 / (tau**2 + (1.0 - tau) ** 2)
    return float(min(beta, (1.0 - tau) / (tau * r2)))


def shift_chunk(prev: np.ndarray | torch.Tensor, executed: int) -> torch.Tensor:
    """Y: the previous chunk (H, A) shifted left by `executed`, zero-padded back to H (W is 0 on the padding)."""
    p = torch.as_tensor(np.asarray(prev, dtype=np.float32))
    y = torch.zeros_like(p)
    rest = p.shape[0] - executed
    if rest > 0:
        y[:rest] = p[executed:]
    return y


@torch.no_grad()
def guided_sample(
    head: Any,
    context: torch.Tensor,
    context_mask: torch.Tensor | None,
    state: torch.Tensor | None,
    noise: torch.Tensor,
    weights: torch.Tensor,
    target: torch.Tensor,
    beta: torch.Tensor | Sequence[float],
    *,
    num_steps: int,
    mode: str = "vjp",
) -> torch.Tensor:
    """RTC-guided Euler integration of `head.velocity` (a FlowMatchingActionHead). Returns (B, H, A) float32.

    context (B, L, C), context_mask (B, L) bool, state (B, S) or None, noise (B, H, A) = a_0, weights (B, H) = W,
    target (B, H, A) = Y (normalized), beta (B,) guidance clips. `mode`: one of `MODES`.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if mode == "off":
        return head.sample(context, context_mask, state=state, num_steps=num_steps, noise=noise).float()
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
    device = context.device
    b, h, a_dim = noise.shape
    if tuple(weights.shape) != (b, h) or tuple(target.shape) != (b, h, a_dim):
        raise ValueError(
            f"weights/target: expected ({b}, {h}) and ({b}, {h}, {a_dim}), got "
            f"{tuple(weights.shape)} and {tuple(target.shape)}"
        )
    if mode == "prefix":
        prefix_len = (weights > 0.5).sum(dim=1).to(device=device, dtype=torch.long)  # (B,)
        return head.sample_with_prefix(
            context, context_mask, state, target.to(device), prefix_len, num_steps=num_steps, noise=noise
        ).float()
    w = weights.to(device, torch.float32)[:, :, None]  # (B, H, 1)
    y = target.to(device, torch.float32)  # (B, H, A)
    beta_t = torch.as_tensor(beta, dtype=torch.float32, device=device).reshape(b)  # (B,)
    a = noise.to(device, torch.float32)  # (B, H, A)
    nb = head.cfg.num_timestep_buckets
    dt = 1.0 / num_steps
    for i in range(num_steps):
        tau = i / num_steps
        k = int(i / num_steps * nb)  # the same bucket schedule as head.sample
        if mode == "vjp":
            with torch.enable_grad():
                x = a.detach().requires_grad_(True)
                v = head.velocity(x, k, context, context_mask, state).float()  # (B, H, A)
                a_hat = x + (1.0 - tau) * v
                err = (w * (y - a_hat)).detach()
                (g,) = torch.autograd.grad(a_hat, x, grad_outputs=err)  # J^T err, one backward pass
            v = v.detach()
        else:
            v = head.velocity(a, k, context, context_mask, state).float()
            g = w * (y - (a + (1.0 - tau) * v))
        lam = torch.clamp(beta_t, max=guidance_weight(tau, float("inf")))[:, None, None]  # (B, 1, 1)
        a = a + dt * (v + lam * g)
    return a


@torch.no_grad()
def sample_guided(
    head: Any,
    context: torch.Tensor,
    context_mask: torch.Tensor | None,
    state: torch.Tensor | None,
    guides: Sequence[Guide | None],
    *,
    num_steps: int,
    noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A batch where sample i is RTC-guided by `guides[i]` (None: plain `head.sample`). Returns (B, H, A) float32.

    The samples of each mode run together over the same encoded context (B, L, C); `noise` (B, H, A) = a_0, drawn
    from `generator` by `head.initial_chunk` when None.
    """
    b = context.shape[0]
    if len(guides) != b:
        raise ValueError(f"guides: expected one entry (Guide or None) per sample, {b}, got {len(guides)}")
    device = context.device
    h, a_dim = head.cfg.action_horizon, head.cfg.action_dim
    noise = head.initial_chunk(b, device, generator) if noise is None else noise.to(device)
    out = torch.empty((b, h, a_dim), dtype=torch.float32, device=device)
    groups: dict[str, list[int]] = {}
    for i, g in enumerate(guides):
        groups.setdefault("plain" if g is None or g.mode == "off" else g.mode, []).append(i)
    for mode, idx in groups.items():
        ix = torch.tensor(idx, device=device)
        st = None if state is None else state[ix]
        mask = None if context_mask is None else context_mask[ix]
        if mode == "plain":
            out[ix] = head.sample(context[ix], mask, state=st, num_steps=num_steps, noise=noise[ix]).float()
            continue
        sel = [g for g in (guides[i] for i in idx) if g is not None]
        w = torch.stack([g.weights for g in sel])  # (b', H)
        y = torch.stack([g.target for g in sel])  # (b', H, A)
        out[ix] = guided_sample(
            head, context[ix], mask, st, noise[ix], w, y, [g.beta for g in sel], num_steps=num_steps, mode=mode
        )
    return out


__all__ = [
    "MODES",
    "SCHEDULES",
    "Guide",
    "guidance_weight",
    "guided_sample",
    "prefix_weights",
    "sample_guided",
    "shift_chunk",
]
