"""GR00T / starVLA-style cross-attention DiT used as the velocity network of the action head.

Structure (starVLA ``starVLA/model/modules/action_model/flow_matching_head/cross_attention_dit.py`` ``DiT``, as in
NVIDIA Isaac-GR00T N1.5), written in plain torch:

* ``timestep_encoder``: 256-d sinusoidal features of the integer timestep bucket (diffusers ``Timesteps``
  semantics: ``flip_sin_to_cos=True``, ``downscale_freq_shift=1``, max period 10000), then
  ``Linear(256 -> D) -> SiLU -> Linear(D -> D)`` giving ``temb`` of shape ``(B, D)``.
* ``transformer_blocks[i]``: one attention and one feed-forward per block.
  ``norm1`` is an AdaLayerNorm (LayerNorm without affine, eps 1e-5, modulated ``x * (1 + scale) + shift`` with
  ``(scale, shift) = Linear(D -> 2D)(SiLU(temb))``; no gate, no zero init). Even ``i``: cross-attention whose
  keys/values come from the context (K/V projections ``cross_attention_dim -> D``); odd ``i``: self-attention over
  the token sequence. Then ``norm3`` (LayerNorm without affine, no modulation) and a GELU(tanh) feed-forward
  ``D -> 4D -> D``. Both sub-layers are residual.
* Output: LayerNorm (no affine, eps 1e-6) modulated with ``(shift, scale) = proj_out_1(SiLU(temb))`` (note the
  order differs from ``norm1``), then ``proj_out_2: D -> output_dim``.

Dropout placement follows GR00T exactly (the modules carry no parameters, so this only matters in training):
the attention output goes through the attention's own output dropout *and* the block's ``final_dropout`` before
the residual (diffusers ``Attention(dropout=p)`` plus ``BasicTransformerBlock.final_dropout``); the feed-forward
has dropout after the activation and after the output projection (``final_dropout=True``). There is no dropout
on the attention probabilities.

Sub-module names mirror the diffusers/starVLA state-dict keys (``timestep_encoder.timestep_embedder.linear_1``,
``transformer_blocks.{i}.norm1.linear``, ``attn1.to_q/to_k/to_v/to_out.0``, ``ff.net.0.proj``, ``ff.net.2``,
``proj_out_1``, ``proj_out_2``), so a starVLA ``action_model.model.*`` state dict loads with ``load_state_dict``.

Per-token timesteps: ``timestep_bucket`` may be ``(B, N)``, one bucket per token, for a chunk whose first actions
are given clean (training-time action conditioning, :mod:`w2vla_core.action_head.flow_head`). The adaLN and output
modulations are then computed per token; a ``(B,)`` bucket is the GR00T / starVLA DiT exactly.

Context masking: ``context_mask`` is a bool ``(B, L)`` tensor with **True = attend**. Masked keys are excluded
from the softmax, so the result is identical to deleting those context tokens. A row with no True entry
(attention over an empty set) is defined as a zero attention read-out: the cross-attention sub-layer then adds
only the output-projection bias (``to_out.0.bias``) to the residual stream. This is finite (no NaN) and does not
depend on the masked context values. The W2-VLA model always leaves at least the adapter tokens unmasked, so
this case only guards against degenerate inputs.

With DiT-B (16 blocks, D 768, 12 heads, output 1024) and ``cross_attention_dim=2560`` the module has exactly
157,032,448 parameters (cross block 11,018,496, self block 8,265,984; checked in test_action_head.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from w2vla_core.config import ActionHeadConfig

TIMESTEP_CHANNELS = 256


def timestep_sinusoid(
    timesteps: torch.Tensor, dim: int = TIMESTEP_CHANNELS, max_period: float = 10000.0
) -> torch.Tensor:
    """Sinusoidal features of (integer) timesteps, diffusers ``Timesteps(dim, True, 1)`` semantics.

    Frequencies ``exp(-ln(max_period) * j / (dim/2 - 1))`` for ``j = 0..dim/2-1`` (``downscale_freq_shift=1``),
    output ``[cos, sin]`` (``flip_sin_to_cos=True``). Returns float32 ``(B, dim)`` (``(B, N, dim)`` for per-token
    timesteps ``(B, N)``).
    """
    half = dim // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=timesteps.device) / (half - 1)
    args = timesteps.float()[..., None] * torch.exp(exponent)  # (B, half) or (B, N, half)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (..., 2 * half)
    if dim % 2 == 1:
        emb = F.pad(emb, (0, 1))
    return emb


class _TimestepEmbedder(nn.Module):
    """``Linear(in -> D) -> SiLU -> Linear(D -> D)`` (names as diffusers ``TimestepEmbedding``)."""

    def __init__(self, in_channels: int, dim: int) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(in_channels, dim)
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_2(F.silu(self.linear_1(x)))


class TimestepEncoder(nn.Module):
    """Integer bucket ``(B,)`` -> timestep embedding ``(B, D)``; per-token buckets ``(B, N)`` -> ``(B, N, D)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.timestep_embedder = _TimestepEmbedder(TIMESTEP_CHANNELS, dim)

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        dtype = self.timestep_embedder.linear_1.weight.dtype
        feats = timestep_sinusoid(timesteps).to(dtype)  # (B, 256) or (B, N, 256)
        return self.timestep_embedder(feats)  # (B, D) or (B, N, D)


def _per_token(m: torch.Tensor) -> torch.Tensor:
    """A modulation (B, K) -> (B, 1, K), broadcast over the tokens; a per-token one (B, N, K) stays."""
    return m[:, None] if m.ndim == 2 else m


class AdaLayerNorm(nn.Module):
    """LayerNorm (no affine) modulated by the timestep embedding: ``norm(x) * (1 + scale) + shift``; ``temb`` is
    ``(B, D)`` (one timestep per sample) or ``(B, N, D)`` (one per token)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = _per_token(self.linear(F.silu(temb))).chunk(2, dim=-1)  # (B, 1 or N, D) each
        return self.norm(x) * (1 + scale) + shift  # (B, N, D)


class Attention(nn.Module):
    """Multi-head attention with biased projections; cross-attention when ``cross_attention_dim`` is set."""

    def __init__(self, dim: int, num_heads: int, dropout: float, cross_attention_dim: int | None = None) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"num_heads: width {dim} is not divisible by {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.is_cross = cross_attention_dim is not None
        kv_dim = cross_attention_dim if cross_attention_dim is not None else dim
        self.to_q = nn.Linear(dim, dim, bias=True)
        self.to_k = nn.Linear(kv_dim, dim, bias=True)
        self.to_v = nn.Linear(kv_dim, dim, bias=True)
        self.to_out = nn.ModuleList([nn.Linear(dim, dim, bias=True), nn.Dropout(dropout)])

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)  # (B, heads, n, hd)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, key_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x (B, N, D); context (B, L, C) or None (self-attention); key_mask (B, L) bool, True = attend."""
        kv = x if context is None else context
        q = self._heads(self.to_q(x))  # (B, h, N, hd)
        k = self._heads(self.to_k(kv))  # (B, h, L, hd)
        v = self._heads(self.to_v(kv))  # (B, h, L, hd)
        attn_mask = None
        empty = None
        if key_mask is not None:
            empty = ~key_mask.any(dim=-1)  # (B,) rows with nothing to attend to
            # Let empty rows attend everywhere (finite softmax), then zero their read-out below.
            safe = key_mask | empty[:, None]  # (B, L)
            attn_mask = safe[:, None, None, :]  # (B, 1, 1, L)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # (B, h, N, hd)
        out = out.transpose(1, 2).reshape(x.shape[0], x.shape[1], -1)  # (B, N, D)
        if empty is not None:
            out = out.masked_fill(empty[:, None, None], 0.0)
        out = self.to_out[0](out)
        return self.to_out[1](out)  # (B, N, D)


class _GELUTanhProj(nn.Module):
    """``Linear`` followed by tanh-approximate GELU (name ``proj`` as diffusers ``GELU``)."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    """``D -> 4D`` GELU(tanh) -> dropout -> ``4D -> D`` -> dropout (GR00T ``final_dropout=True``)."""

    def __init__(self, dim: int, dropout: float, mult: int = 4) -> None:
        super().__init__()
        inner = dim * mult
        self.net = nn.ModuleList(
            [_GELUTanhProj(dim, inner), nn.Dropout(dropout), nn.Linear(inner, dim), nn.Dropout(dropout)]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.net:
            x = layer(x)
        return x


class DiTBlock(nn.Module):
    """AdaLN -> (cross- or self-) attention -> residual; LayerNorm -> feed-forward -> residual."""

    def __init__(self, dim: int, num_heads: int, dropout: float, cross_attention_dim: int | None) -> None:
        super().__init__()
        self.norm1 = AdaLayerNorm(dim, eps=1e-5)
        self.attn1 = Attention(dim, num_heads, dropout, cross_attention_dim)
        self.final_dropout = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(dim, eps=1e-5, elementwise_affine=False)
        self.ff = FeedForward(dim, dropout)

    @property
    def is_cross(self) -> bool:
        return self.attn1.is_cross

    def forward(
        self, x: torch.Tensor, temb: torch.Tensor, context: torch.Tensor | None, context_mask: torch.Tensor | None
    ) -> torch.Tensor:
        h = self.norm1(x, temb)  # (B, N, D)
        h = self.attn1(h, context, context_mask) if self.is_cross else self.attn1(h)
        x = x + self.final_dropout(h)  # (B, N, D)
        return x + self.ff(self.norm3(x))  # (B, N, D)


class CrossAttentionDiT(nn.Module):
    """GR00T-style DiT: even blocks cross-attend to the context, odd blocks self-attend.

    Args:
        cfg: action-head config (``num_layers``, ``width``, ``num_heads``, ``dropout``, ``output_dim``).
        cross_attention_dim: width ``C`` of the context tokens.
    """

    def __init__(self, cfg: ActionHeadConfig, cross_attention_dim: int) -> None:
        super().__init__()
        if cross_attention_dim < 1:
            raise ValueError(f"cross_attention_dim: expected >= 1, got {cross_attention_dim}")
        self.cfg = cfg
        self.width = cfg.width
        self.cross_attention_dim = cross_attention_dim
        self.timestep_encoder = TimestepEncoder(cfg.width)
        self.transformer_blocks = nn.ModuleList(
            [
                DiTBlock(cfg.width, cfg.num_heads, cfg.dropout, cross_attention_dim if i % 2 == 0 else None)
                for i in range(cfg.num_layers)
            ]
        )
        self.norm_out = nn.LayerNorm(cfg.width, eps=1e-6, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(cfg.width, 2 * cfg.width)
        self.proj_out_2 = nn.Linear(cfg.width, cfg.output_dim)
        # Activation checkpointing of each block in training (W2VLA.set_gradient_checkpointing).
        self.gradient_checkpointing = False

    def _validate(
        self,
        hidden: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        timestep_bucket: torch.Tensor,
    ) -> None:
        if hidden.ndim != 3 or hidden.shape[-1] != self.width:
            raise ValueError(f"hidden: expected shape (B, N, {self.width}), got {tuple(hidden.shape)}")
        b = hidden.shape[0]
        if context.ndim != 3 or context.shape[0] != b or context.shape[-1] != self.cross_attention_dim:
            raise ValueError(
                f"context: expected shape ({b}, L, {self.cross_attention_dim}), got {tuple(context.shape)}"
            )
        if context_mask is not None:
            if context_mask.dtype != torch.bool:
                raise ValueError(f"context_mask: expected dtype torch.bool (True = attend), got {context_mask.dtype}")
            if tuple(context_mask.shape) != tuple(context.shape[:2]):
                raise ValueError(
                    f"context_mask: expected shape {tuple(context.shape[:2])}, got {tuple(context_mask.shape)}"
                )
        n = hidden.shape[1]
        if (
            tuple(timestep_bucket.shape) not in ((b,), (b, n))
            or timestep_bucket.is_floating_point()
            or timestep_bucket.is_complex()
        ):
            raise ValueError(
                f"timestep_bucket: expected an integer tensor of shape ({b},) or ({b}, {n}) (per token), "
                f"got {timestep_bucket.dtype} {tuple(timestep_bucket.shape)}"
            )

    def forward(
        self,
        hidden: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        timestep_bucket: torch.Tensor,
    ) -> torch.Tensor:
        """hidden (B, N, D), context (B, L, C), context_mask (B, L) bool or None, timestep_bucket (B,) long (or
        (B, N): one timestep per token, for a chunk with a clean prefix) -> (B, N, output_dim)."""
        self._validate(hidden, context, context_mask, timestep_bucket)
        temb = self.timestep_encoder(timestep_bucket)  # (B, D) or (B, N, D)
        x = hidden.contiguous()
        ckpt = self.gradient_checkpointing and self.training and torch.is_grad_enabled()
        for block in self.transformer_blocks:
            if ckpt:  # non-reentrant: recomputed in the backward, same dropout masks (the RNG state is restored)
                x = checkpoint(block, x, temb, context, context_mask, use_reentrant=False)
            else:
                x = block(x, temb, context, context_mask)  # (B, N, D)
        shift, scale = _per_token(self.proj_out_1(F.silu(temb))).chunk(2, dim=-1)  # (B, 1 or N, D) each
        x = self.norm_out(x) * (1 + scale) + shift  # (B, N, D)
        return self.proj_out_2(x)  # (B, N, output_dim)
