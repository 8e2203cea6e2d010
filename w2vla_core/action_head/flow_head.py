"""Flow-matching action head Pi_eta (starVLA ``FlowmatchingActionHead`` semantics, GR00T N1.5 flow matching).

Token sequence fed to the DiT (per sample)::

    [state token (only if a state is passed), num_future_tokens learned tokens, H action tokens]

* Action tokens: ``action_encoder`` embeds the noisy chunk ``x`` (B, H, A) with the integer timestep bucket
  ``k`` (``layer1: A -> D``; concat with a D-dim sinusoid of ``k``; ``layer2: 2D -> D`` + swish;
  ``layer3: D -> D``), plus a learned position table (positions ``0..H-1``).
* The DiT (:class:`~w2vla_core.action_head.dit.CrossAttentionDiT`) cross-attends to the context (B, L, C) with a
  bool mask (True = attend); ``action_decoder`` (``output_dim -> hidden_size -> A``, ReLU) decodes the last H
  outputs into a velocity.

Flow matching (tau = 1 is data, tau = 0 is noise)::

    u ~ Beta(alpha, beta), u <- min(u, s), tau = (s - u) / s          (starVLA clamps u <= s, so tau in [0, 1])
    X_tau = (1 - tau) * eps + tau * A,  target v = A - eps,  k = clamp(floor(tau * buckets), 0, buckets - 1)
    loss = mean((v_hat(X_tau, k) - v)^2)                               (over valid entries if action_mask is given)
    sampling: a_0 = eps; a <- a + (1/N) * v_hat(a, int(i / N * buckets)) for i = 0..N-1

With ``prefix_max_delay = D > 0`` (training-time action conditioning) each copy also draws d ~ U{0..D}: X_tau's
first d actions are the clean A, their tokens carry the last bucket, and the loss covers the other H - d actions;
`sample_with_prefix` is the matching sampler. D = 0 is the starVLA head and loss exactly. ``prefix_zero_prob = p``
sets d = 0 for a fraction p of the copies, and ``prefix_noise_std = s`` gives the prefix as A + s * N(0, I).

Compiling: :meth:`FlowMatchingActionHead.compile_sampler` puts the whole N-step Euler loop (N DiT passes) under one
``torch.compile``; with ``mode="reduce-overhead"`` or ``"max-autotune"`` on CUDA inductor replays it as CUDA graphs
(one graph launch per chunk instead of hundreds of kernel launches). ``sample`` then calls the compiled loop except
where gradients are wanted (RTC's VJP guidance stays eager); :meth:`~FlowMatchingActionHead.eager_sampling` switches it
off for a block (to compare). The integration state stays float32 whatever the head's weights are (each velocity is
computed in the weights' dtype, or under the caller's autocast, and added in float32).

Random numbers: every draw (tau, eps, sampler noise) can come from a caller-supplied ``torch.Generator``.
``torch.distributions.Beta`` and ``torch._standard_gamma`` take no generator, so :func:`sample_beta` draws from
uniforms/normals of the generator: the exact inverse CDF when ``beta == 1`` (``u = U**(1/alpha)``, the default
Beta(1.5, 1)) or ``alpha == 1`` (``u = 1 - U**(1/beta)``), and otherwise ``X / (X + Y)`` with Gamma variates from
Marsaglia-Tsang rejection sampling (with the ``U**(1/a)`` boost for concentrations below 1), computed in float64.

Sub-module names mirror starVLA (``action_encoder.layer1..3``, ``state_encoder.layer1/2``,
``action_decoder.layer1/2``, ``future_tokens``, ``position_embedding``, ``model``), so a starVLA
``action_model.*`` state dict loads directly.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from w2vla_core.action_head.dit import CrossAttentionDiT
from w2vla_core.config import COMPILE_MODES, CUDA_GRAPH_MODES, ActionHeadConfig


def _draw_device(generator: torch.Generator | None, device: torch.device | str | None) -> torch.device:
    if generator is not None:
        return generator.device
    return torch.device(device) if device is not None else torch.device("cpu")


def _sample_gamma(
    concentration: float, n: int, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    """``n`` Gamma(concentration, 1) variates (float64) from ``generator`` (Marsaglia-Tsang, 2000)."""
    if concentration < 1.0:
        # Gamma(a) = Gamma(a + 1) * U^(1/a).
        g = _sample_gamma(concentration + 1.0, n, generator, device)
        u = torch.rand(n, generator=generator, device=device, dtype=torch.float64)
        return g * u.pow(1.0 / concentration)
    d = concentration - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    out = torch.empty(n, dtype=torch.float64, device=device)
    pending = torch.arange(n, device=device)
    while pending.numel() > 0:
        m = pending.numel()
        x = torch.randn(m, generator=generator, device=device, dtype=torch.float64)
        u = torch.rand(m, generator=generator, device=device, dtype=torch.float64)
        v = (1.0 + c * x) ** 3
        pos = v > 0
        log_v = torch.log(torch.where(pos, v, torch.ones_like(v)))
        accept = pos & (torch.log(u) < 0.5 * x * x + d - d * v + d * log_v)
        out[pending[accept]] = d * v[accept]
        pending = pending[~accept]
    return out


def sample_beta(
    alpha: float,
    beta: float,
    n: int,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``n`` Beta(alpha, beta) variates (float64, on ``device``) that use only ``generator``'s random stream."""
    if alpha <= 0 or beta <= 0:
        raise ValueError(f"alpha/beta: expected > 0, got alpha={alpha!r}, beta={beta!r}")
    gdev = _draw_device(generator, device)
    if beta == 1.0:
        u = torch.rand(n, generator=generator, device=gdev, dtype=torch.float64).pow(1.0 / alpha)
    elif alpha == 1.0:
        u = 1.0 - torch.rand(n, generator=generator, device=gdev, dtype=torch.float64).pow(1.0 / beta)
    else:
        x = _sample_gamma(alpha, n, generator, gdev)
        y = _sample_gamma(beta, n, generator, gdev)
        u = x / (x + y)
    return u.to(device) if device is not None else u


def bucket_sinusoid(buckets: torch.Tensor, dim: int) -> torch.Tensor:
    """GR00T action-encoder sinusoid: ``[sin(k w_j), cos(k w_j)]``, ``w_j = 10000^(-j / (dim/2))``. (B,) -> (B, dim);
    (B, H) -> (B, H, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=buckets.device) / half)
    args = buckets.float()[..., None] * freqs  # (B, half) or (B, H, half)
    enc = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)  # (..., 2 * half)
    if dim % 2 == 1:
        enc = F.pad(enc, (0, 1))
    return enc


class MLP(nn.Module):
    """``Linear -> ReLU -> Linear`` (starVLA ``MLP``)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.layer1 = nn.Linear(input_dim, hidden_dim)
        self.layer2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer2(F.relu(self.layer1(x)))


class ActionEncoder(nn.Module):
    """Noisy actions (B, H, A) + integer bucket (B,) or one per action (B, H) -> action tokens (B, H, D)."""

    def __init__(self, action_dim: int, width: int) -> None:
        super().__init__()
        self.width = width
        self.layer1 = nn.Linear(action_dim, width)
        self.layer2 = nn.Linear(2 * width, width)
        self.layer3 = nn.Linear(width, width)

    def forward(self, actions: torch.Tensor, buckets: torch.Tensor) -> torch.Tensor:
        a = self.layer1(actions)  # (B, H, D)
        t = bucket_sinusoid(buckets, self.width).to(a.dtype)  # (B, D) or (B, H, D)
        if t.ndim == 2:
            t = t[:, None, :].expand(-1, actions.shape[1], -1)  # (B, H, D)
        x = F.silu(self.layer2(torch.cat([a, t], dim=-1)))  # (B, H, D); swish == SiLU
        return self.layer3(x)  # (B, H, D)


class FlowMatchingActionHead(nn.Module):
    """DiT flow-matching action head.

    Args:
        cfg: action-head config.
        context_dim: width ``C`` of the context tokens (the DiT's cross-attention dim; 2560 for Qwen3-VL-4B).
    """

    def __init__(self, cfg: ActionHeadConfig, context_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.context_dim = context_dim
        d = cfg.width
        self.action_encoder = ActionEncoder(cfg.action_dim, d)
        self.state_encoder = MLP(cfg.state_dim, cfg.hidden_size, d) if cfg.state_dim > 0 else None
        self.future_tokens = nn.Embedding(cfg.num_future_tokens, d)
        nn.init.normal_(self.future_tokens.weight, mean=0.0, std=0.02)
        self.position_embedding = nn.Embedding(cfg.max_seq_len, d)
        nn.init.normal_(self.position_embedding.weight, mean=0.0, std=0.02)
        self.model = CrossAttentionDiT(cfg, context_dim)
        self.action_decoder = MLP(cfg.output_dim, cfg.hidden_size, cfg.action_dim)
        # The compiled Euler loop (compile_sampler) and how it was made; None = eager.
        self._sampler: Any = None
        self._sampler_cudagraphs = False
        self._sampler_off = 0
        self.compile_info: dict[str, Any] | None = None

    # ------------------------------------------------------------------ time

    def sample_tau(
        self, n: int, device: torch.device | str | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` flow times ``tau = (s - min(u, s)) / s``, ``u ~ Beta(alpha, beta)``; float32 (n,) in [0, 1]."""
        s = self.cfg.noise_s
        u = sample_beta(self.cfg.noise_beta_alpha, self.cfg.noise_beta_beta, n, generator=generator, device=device)
        u = u.clamp(max=s)
        return ((s - u) / s).to(torch.float32)

    def bucket(self, tau: torch.Tensor) -> torch.Tensor:
        """``floor(tau * num_timestep_buckets)`` clamped to ``[0, buckets - 1]``, as long."""
        nb = self.cfg.num_timestep_buckets
        return torch.floor(tau.float() * nb).long().clamp(0, nb - 1)

    # ------------------------------------------------------------ validation

    @property
    def _dtype(self) -> torch.dtype:
        return self.future_tokens.weight.dtype

    def _check_context(self, context: torch.Tensor, context_mask: torch.Tensor | None) -> int:
        if not isinstance(context, torch.Tensor) or context.ndim != 3 or context.shape[-1] != self.context_dim:
            shape = tuple(context.shape) if isinstance(context, torch.Tensor) else type(context).__name__
            raise ValueError(f"context: expected shape (B, L, {self.context_dim}), got {shape}")
        if context.shape[1] < 1:
            raise ValueError(f"context: expected at least one token, got shape {tuple(context.shape)}")
        if context_mask is not None:
            if not isinstance(context_mask, torch.Tensor) or context_mask.dtype != torch.bool:
                kind = context_mask.dtype if isinstance(context_mask, torch.Tensor) else type(context_mask).__name__
                raise ValueError(f"context_mask: expected a torch.bool tensor (True = attend), got {kind}")
            if tuple(context_mask.shape) != tuple(context.shape[:2]):
                raise ValueError(
                    f"context_mask: expected shape {tuple(context.shape[:2])} to match context, "
                    f"got {tuple(context_mask.shape)}"
                )
        return context.shape[0]

    def _check_chunk(self, name: str, x: torch.Tensor, b: int) -> None:
        expected = (b, self.cfg.action_horizon, self.cfg.action_dim)
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != expected:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name}: expected shape (B, H, A) = {expected}, got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point tensor, got {x.dtype}")

    def _check_state(self, state: torch.Tensor, b: int) -> torch.Tensor:
        """Validate a state (B, S) or (B, 1, S) and return it as (B, 1, S)."""
        if self.state_encoder is None:
            raise ValueError("state: a state was given but action_head.state_dim == 0 (no state encoder)")
        s = self.cfg.state_dim
        if not isinstance(state, torch.Tensor) or not state.is_floating_point():
            raise ValueError(f"state: expected a floating-point tensor of shape ({b}, {s}), got {state!r}")
        if state.ndim == 2 and tuple(state.shape) == (b, s):
            state = state[:, None, :]  # (B, 1, S)
        if tuple(state.shape) != (b, 1, s):
            raise ValueError(f"state: expected shape ({b}, {s}) or ({b}, 1, {s}), got {tuple(state.shape)}")
        return state

    def _encode_state(self, state: torch.Tensor | None, b: int) -> torch.Tensor | None:
        if state is None:
            return None
        state = self._check_state(state, b)  # (B, 1, S)
        return self.state_encoder(state.to(self._dtype))  # (B, 1, D)

    def _as_bucket(self, bucket: int | torch.Tensor, b: int, device: torch.device) -> torch.Tensor:
        nb = self.cfg.num_timestep_buckets
        if isinstance(bucket, int):
            if not 0 <= bucket < nb:
                raise ValueError(f"bucket: expected an int in [0, {nb - 1}], got {bucket}")
            return torch.full((b,), bucket, dtype=torch.long, device=device)
        if (
            not isinstance(bucket, torch.Tensor)
            or bucket.is_floating_point()
            or bucket.is_complex()
            or bucket.dtype == torch.bool
        ):
            raise ValueError(f"bucket: expected an int or an integer tensor of shape ({b},), got {bucket!r}")
        if bucket.ndim == 0:
            bucket = bucket.expand(b)
        if tuple(bucket.shape) != (b,):
            raise ValueError(f"bucket: expected shape ({b},), got {tuple(bucket.shape)}")
        return bucket.to(device=device, dtype=torch.long)

    # --------------------------------------------------------------- network

    def velocity(
        self,
        x: torch.Tensor,
        bucket: int | torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        state: torch.Tensor | None = None,
        prefix_len: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted velocity ``A - eps`` at noisy actions ``x`` (B, H, A) and bucket ``k`` (int or (B,)).

        Differentiable w.r.t. ``x`` (used by RTC guidance). ``context`` (B, L, C), ``context_mask`` (B, L) bool
        with True = attend (None: attend everywhere), ``state`` (B, S) or (B, 1, S) or None. Returns (B, H, A).
        ``prefix_len`` (B,) long: the first ``prefix_len[b]`` actions of ``x`` are clean (given, not noisy); their
        tokens carry the last bucket (tau = 1) in the action encoder and the DiT's modulation, every other token
        carries ``k`` (training-time action conditioning). None: every token carries ``k``, the starVLA head.
        """
        b = self._check_context(context, context_mask)
        self._check_chunk("x", x, b)
        h = self.cfg.action_horizon
        dtype = self._dtype
        k = self._as_bucket(bucket, b, x.device)  # (B,)
        state_tok = self._encode_state(state, b)  # (B, 1, D) or None
        fut = self.future_tokens.weight[None].expand(b, -1, -1)  # (B, F, D)
        front = fut.shape[1] + (0 if state_tok is None else 1)
        k_act: torch.Tensor = k  # (B,)
        k_seq: torch.Tensor = k  # (B,)
        if prefix_len is not None:
            clean = self.prefix_mask(prefix_len, b, x.device)  # (B, H)
            k_act = torch.where(clean, self.cfg.num_timestep_buckets - 1, k[:, None])  # (B, H)
            k_seq = torch.cat([k[:, None].expand(b, front), k_act], dim=1)  # (B, [1] + F + H)
        act = self.action_encoder(x.to(dtype), k_act)  # (B, H, D)
        pos = torch.arange(h, device=x.device)
        act = act + self.position_embedding(pos)[None]  # (B, H, D)
        parts = [fut, act] if state_tok is None else [state_tok, fut, act]
        seq = torch.cat(parts, dim=1)  # (B, [1] + F + H, D)
        out = self.model(seq, context.to(dtype), context_mask, k_seq)  # (B, [1] + F + H, output_dim)
        return self.action_decoder(out[:, -h:])  # (B, H, A)

    def prefix_mask(self, prefix_len: torch.Tensor, b: int, device: torch.device) -> torch.Tensor:
        """(B, H) bool, True on the first ``prefix_len[b]`` positions of each chunk (the clean prefix)."""
        h = self.cfg.action_horizon
        if (
            not isinstance(prefix_len, torch.Tensor)
            or prefix_len.is_floating_point()
            or prefix_len.dtype == torch.bool
            or tuple(prefix_len.shape) != (b,)
        ):
            raise ValueError(f"prefix_len: expected an integer tensor of shape ({b},), got {prefix_len!r}")
        if bool(((prefix_len < 0) | (prefix_len > h)).any()):
            raise ValueError(f"prefix_len: expected values in [0, {h}], got {prefix_len.tolist()}")
        return torch.arange(h, device=device)[None, :] < prefix_len.to(device)[:, None]

    # ------------------------------------------------------------------ loss

    def loss(
        self,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        actions: torch.Tensor,
        state: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Flow-matching MSE on the velocity, each sample repeated ``cfg.repeated_diffusion_steps`` times.

        ``actions`` (B, H, A); ``action_mask`` (B, H, A) or (B, H) bool with True = valid entry (the loss is the
        mean over valid entries; with no valid entry the loss is an exact 0 that still has a graph).
        Returns a scalar.
        """
        b = self._check_context(context, context_mask)
        self._check_chunk("actions", actions, b)
        h, a = self.cfg.action_horizon, self.cfg.action_dim
        if action_mask is not None:
            if not isinstance(action_mask, torch.Tensor) or action_mask.dtype != torch.bool:
                raise ValueError("action_mask: expected a torch.bool tensor (True = valid)")
            if tuple(action_mask.shape) == (b, h):
                action_mask = action_mask[:, :, None].expand(b, h, a)
            if tuple(action_mask.shape) != (b, h, a):
                raise ValueError(
                    f"action_mask: expected shape ({b}, {h}, {a}) or ({b}, {h}), got {tuple(action_mask.shape)}"
                )
        if state is not None:
            state = self._check_state(state, b)  # (B, 1, S)

        r = self.cfg.repeated_diffusion_steps
        dtype = self._dtype
        device = actions.device
        context = context.repeat(r, 1, 1)  # (R*B, L, C)
        if context_mask is not None:
            context_mask = context_mask.repeat(r, 1)  # (R*B, L)
        target_actions = actions.to(dtype).repeat(r, 1, 1)  # (R*B, H, A)
        if state is not None:
            state = state.repeat(r, 1, 1)  # (R*B, 1, S)
        n = r * b

        tau = self.sample_tau(n, device=device, generator=generator)  # (R*B,) float32
        k = self.bucket(tau)  # (R*B,)
        gdev = _draw_device(generator, device)
        eps = torch.randn((n, h, a), generator=generator, device=gdev, dtype=torch.float32).to(device, dtype)
        t = tau.to(dtype)[:, None, None]  # (R*B, 1, 1)
        x_tau = (1 - t) * eps + t * target_actions  # (R*B, H, A)
        target = target_actions - eps  # (R*B, H, A)
        prefix_len = None
        keep = None if action_mask is None else action_mask.repeat(r, 1, 1)  # (R*B, H, A) bool
        if self.cfg.prefix_max_delay > 0:
            # Training-time action conditioning: d ~ U{0..prefix_max_delay} clean actions lead the chunk (as the
            # actions a robot commits to while the next chunk is computed); they are inputs, not targets.
            d_max, p0, noise_std = self.cfg.prefix_max_delay, self.cfg.prefix_zero_prob, self.cfg.prefix_noise_std
            prefix_len = torch.randint(0, d_max + 1, (n,), generator=generator, device=gdev)
            if p0 > 0:  # no prefix for a fraction p0 of the chunks (drawn only when set: D-only runs are unchanged)
                prefix_len = prefix_len.masked_fill(torch.rand((n,), generator=generator, device=gdev) < p0, 0)
            prefix_len = prefix_len.to(device)
            clean = self.prefix_mask(prefix_len, n, device)[:, :, None]  # (R*B, H, 1)
            given = target_actions
            if noise_std > 0:  # an approximate prefix, as the head's own earlier plan is at inference
                z = torch.randn((n, h, a), generator=generator, device=gdev, dtype=torch.float32).to(device, dtype)
                given = target_actions + noise_std * z
            x_tau = torch.where(clean, given, x_tau)
            keep = ~clean.expand(n, h, a) if keep is None else keep & ~clean
        pred = self.velocity(x_tau, k, context, context_mask, state, prefix_len=prefix_len)  # (R*B, H, A)
        sq = (pred.float() - target.float()) ** 2  # (R*B, H, A)
        if keep is None:
            return sq.mean()
        m = keep.to(sq.dtype)  # (R*B, H, A)
        return (sq * m).sum() / m.sum().clamp(min=1.0)

    # -------------------------------------------------------------- sampling

    def sample(
        self,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        state: torch.Tensor | None = None,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        enable_grad: bool = False,
    ) -> torch.Tensor:
        """Euler integration of the learned velocity from tau = 0 (noise) to tau = 1 (data). Returns (B, H, A).

        ``a_0 = noise`` (B, H, A) or ``cfg.inference_noise_scale`` * N(0, I) from ``generator``;
        ``a <- a + (1/N) v(a, int(i/N * buckets))`` for ``i = 0..N-1``, ``N = num_steps`` (default
        ``cfg.num_inference_steps``), accumulated in float32 (the result is float32). Runs under ``torch.no_grad``
        unless ``enable_grad=True``; the compiled loop (`compile_sampler`) without. Dropout follows the module's
        train/eval mode (call ``eval()`` first).
        """
        b = self._check_context(context, context_mask)
        n, a = self._start(b, context.device, num_steps, noise, generator)
        if self._sampler is not None and not enable_grad and not self._sampler_off:
            if self._sampler_cudagraphs:
                torch.compiler.cudagraph_mark_step_begin()  # a new graph generation: the last output was consumed
                return self._sampler(a, context, context_mask, state, n).clone()  # graph outputs are reused
            return self._sampler(a, context, context_mask, state, n)
        with torch.set_grad_enabled(enable_grad):
            return self._euler(a, context, context_mask, state, n)

    def _start(
        self,
        b: int,
        device: torch.device,
        num_steps: int | None,
        noise: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> tuple[int, torch.Tensor]:
        """The Euler step count (``num_steps`` checked, default ``cfg.num_inference_steps``) and the chunk at tau = 0:
        ``noise`` (checked, as given) or ``cfg.inference_noise_scale`` * N(0, I) from ``generator``, (b, H, A)
        float32 whatever the weights' dtype (the integration state keeps float32 precision)."""
        n = self.cfg.num_inference_steps if num_steps is None else num_steps
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
        if noise is not None:
            self._check_chunk("noise", noise, b)
            return n, noise.to(device=device, dtype=torch.float32)
        return n, self.initial_chunk(b, device, generator)

    def initial_chunk(
        self, b: int, device: torch.device | str | None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """a_0 for ``b`` samples when no noise is given: ``cfg.inference_noise_scale`` * N(0, I) drawn from
        ``generator`` (on its device), (b, H, A) float32 on ``device``. Plain and RTC-guided sampling both start here."""
        gdev = _draw_device(generator, device)
        shape = (b, self.cfg.action_horizon, self.cfg.action_dim)
        a = torch.randn(shape, generator=generator, device=gdev, dtype=torch.float32).to(device)
        scale = self.cfg.inference_noise_scale
        return a if scale == 1.0 else a * scale

    def _euler(
        self,
        a: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        state: torch.Tensor | None,
        num_steps: int,
    ) -> torch.Tensor:
        """The Euler loop of `sample` from ``a`` (B, H, A) float32: what `compile_sampler` compiles."""
        nb = self.cfg.num_timestep_buckets
        dt = 1.0 / num_steps
        for i in range(num_steps):
            k = int(i / num_steps * nb)
            a = a + dt * self.velocity(a, k, context, context_mask, state).float()  # (B, H, A)
        return a

    @torch.no_grad()
    def sample_with_prefix(
        self,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        state: torch.Tensor | None,
        prefix: torch.Tensor,
        prefix_len: torch.Tensor,
        *,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """`sample` with the first ``prefix_len[b]`` actions of each chunk given: ``prefix`` (B, H, A) normalized
        (only its first ``prefix_len[b]`` rows are read). Every Euler step sees them clean (`velocity`'s
        ``prefix_len``) and the result carries them unchanged. A head trained with ``prefix_max_delay >= d``
        continues a committed prefix of ``d`` actions; an untrained one does plain inpainting. Eager. (B, H, A).
        """
        b = self._check_context(context, context_mask)
        self._check_chunk("prefix", prefix, b)
        device = context.device
        n, a = self._start(b, device, num_steps, noise, generator)
        clean = self.prefix_mask(prefix_len, b, device)[:, :, None]  # (B, H, 1)
        y = prefix.to(device=device, dtype=torch.float32)
        nb = self.cfg.num_timestep_buckets
        plen = prefix_len.to(device)
        for i in range(n):
            a = torch.where(clean, y, a)
            v = self.velocity(a, int(i / n * nb), context, context_mask, state, prefix_len=plen).float()
            a = a + (1.0 / n) * v  # (B, H, A)
        return torch.where(clean, y, a)

    # ------------------------------------------------------------- compiling

    def compile_sampler(self, mode: str = "default", *, backend: str = "inductor", dynamic: bool | None = None) -> None:
        """``torch.compile`` the Euler loop `sample` runs (all N steps in one graph; nothing compiles until the first
        call, and each new batch size / step count / dtype may compile again).

        ``mode``: one of :data:`COMPILE_MODES` (inductor's); ``"reduce-overhead"`` and ``"max-autotune"`` record CUDA
        graphs and need the head on a CUDA device. ``backend``: torch.compile's (``"inductor"``; ``"aot_eager"`` or
        ``"eager"`` trace without generating code, for tests); ``mode`` is passed to inductor only. ``dynamic``:
        torch.compile's (None: static first, dynamic batch after the first recompilation).
        """
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile mode: expected one of {COMPILE_MODES}, got {mode!r}")
        cudagraphs = backend == "inductor" and mode in CUDA_GRAPH_MODES
        dev = self.future_tokens.weight.device
        if cudagraphs and dev.type != "cuda":
            raise ValueError(f"compile mode: {mode!r} records CUDA graphs and needs a CUDA device, got {dev}")
        kwargs: dict[str, Any] = {"backend": backend, "dynamic": dynamic}
        if backend == "inductor" and mode != "default":
            kwargs["mode"] = mode
        self._sampler = torch.compile(self._euler, **kwargs)
        self._sampler_cudagraphs = cudagraphs
        self.compile_info = {"mode": mode, "backend": backend, "cuda_graphs": cudagraphs}

    @property
    def compiled(self) -> bool:
        """True when `sample` runs the compiled loop (`compile_sampler`)."""
        return self._sampler is not None

    @contextlib.contextmanager
    def eager_sampling(self) -> Iterator[None]:
        """Inside the block `sample` runs the eager loop even when compiled (for comparisons)."""
        self._sampler_off += 1
        try:
            yield
        finally:
            self._sampler_off -= 1
