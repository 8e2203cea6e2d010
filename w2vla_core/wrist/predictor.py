"""Task-conditioned future-wrist predictor G_psi (paper §3.2, Eq. 3), in the official W2-VLA layout.

    python -c "from w2vla_core.wrist.predictor import demo; demo()"

The official code uses V-JEPA 2's action-conditioned predictor (`VisionTransformerPredictorAC`, not frame-causal):
S_t (B, K, d) is repeated across the T' latent time steps and mapped by `action_encoder`; the wrist tokens are mapped
by `predictor_embed`; at each step the K interface tokens are prepended to that step's wrist tokens, and the whole
sequence of T' x (K + V*N) tokens runs through bidirectional blocks with a 3D rotary position code over
(time, height, width). The outputs at the wrist positions are the predicted future latents for the same step index of
the future clip (B, T', V*N, D_w). Several wrist views (RoboTwin: left, right) sit side by side in one wide grid of
h x (V*w) patches per step, each view's tokens offset by a learned `view_embeddings` row first.

Parameter names are the official ones (`predictor_embed`, `action_encoder`, `predictor_blocks.{i}.attn.qkv`, ...),
so an official `jepa_predictor.*` state dict loads under `predictor.*` unchanged.

3D RoPE, per attention head of width D (the official `ACRoPEAttention` + `rotate_queries_or_keys`):
    s = 2 * ((D // 3) // 2) channels per axis; channels [0, s) rotate by the time index, [s, 2s) by the row,
    [2s, 3s) by the column scaled by h / (V*w) (1 for one view), the rest are not rotated. Interface tokens rotate
    only their time channels (by their step) and leave the rest as is.
    Within one axis' s channels with position p:  omega_j = 10000^(-j / (s/2)), j < s/2;
    angle = p * [omega_0 .. omega_{s/2-1}, omega_0 .. omega_{s/2-1}] (the frequency table repeated, not interleaved);
    x' = x * cos(angle) + r(x) * sin(angle), r(x) = (-x1, x0, -x3, x2, ...) over adjacent pairs. (V-JEPA keeps this
    repeated table for compatibility with its pretrained weights; so do we, or official weights would not match.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from w2vla_core.config import PredictorConfig


def _axis_angles(pos: torch.Tensor, width: int) -> torch.Tensor:
    """(N,) positions -> (N, width) rotation angles of one axis (frequency table repeated, as V-JEPA's)."""
    omega = 1.0 / 10000 ** (torch.arange(width // 2, dtype=torch.float32, device=pos.device) / (width / 2.0))
    freq = pos.float()[:, None] * omega[None, :]  # (N, width/2)
    return torch.cat([freq, freq], dim=-1)  # (N, width)


def rope3d_angles(t: int, k: int, h: int, w: int, head_dim: int, w_scale: float, device=None) -> torch.Tensor:
    """Angles (T(K + h w), head_dim) for the sequence [step 0: K interface tokens, h*w frame tokens, step 1: ...]."""
    s = 2 * ((head_dim // 3) // 2)
    steps = torch.arange(t, device=device)
    # Frame tokens of one step in row-major order: (row, column).
    rows = torch.arange(h, device=device).repeat_interleave(w).float()
    cols = torch.arange(w, device=device).repeat(h).float() * w_scale
    frame = torch.zeros(t, h * w, head_dim, device=device)
    frame[..., 0:s] = _axis_angles(steps.repeat_interleave(h * w), s).view(t, h * w, s)
    frame[..., s : 2 * s] = _axis_angles(rows, s)
    frame[..., 2 * s : 3 * s] = _axis_angles(cols, s)
    inter = torch.zeros(t, k, head_dim, device=device)
    inter[..., 0:s] = _axis_angles(steps.repeat_interleave(k), s).view(t, k, s)
    return torch.cat([inter, frame], dim=1).flatten(0, 1)  # (T (K + h w), head_dim)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, heads, L, D) rotated pairwise: x * cos + (-x1, x0, -x3, x2, ...) * sin."""
    pairs = x.unflatten(-1, (-1, 2))
    rot = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)
    return x * cos + rot * sin


class RoPEAttention(nn.Module):
    """Multi-head self-attention with a fused qkv projection and the 3D rotary code on q and k."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)  # (B, h, N, dh)
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact (erf) GELU, as the official predictor
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class PredictorBlock(nn.Module):
    """Pre-LN block: RoPE self-attention + MLP, both residual (LayerNorm eps 1e-5, as the official)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = RoPEAttention(dim, num_heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dropout)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), cos, sin)
        return x + self.mlp(self.norm2(x))


class WristPredictor(nn.Module):
    def __init__(
        self,
        cfg: PredictorConfig,
        *,
        wrist_dim: int,
        interface_dim: int,
        num_interface: int,
        num_steps: int,
        grid_size: int,
        num_views: int = 1,
    ) -> None:
        super().__init__()
        w = cfg.width
        self.num_interface = num_interface
        self.num_steps = num_steps
        self.grid_h, self.grid_w = grid_size, grid_size * num_views  # the views side by side in one wide grid
        self.tokens_per_step = self.grid_h * self.grid_w  # V * N
        self.num_views = num_views
        self.head_dim = w // cfg.num_heads
        self.predictor_embed = nn.Linear(wrist_dim, w)
        self.action_encoder = nn.Linear(interface_dim, w)
        self.predictor_blocks = nn.ModuleList(
            PredictorBlock(w, cfg.num_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth)
        )
        self.predictor_norm = nn.LayerNorm(w)
        # Activation checkpointing of each block in training (W2VLA.set_gradient_checkpointing).
        self.gradient_checkpointing = False
        self.predictor_proj = nn.Linear(w, wrist_dim)
        if num_views > 1:
            self.view_embeddings = nn.Parameter(torch.randn(num_views, wrist_dim) * 0.02)  # (V, D_w)
        # The sequence layout is fixed by the shapes above, so the rotation angles are too: computed once.
        ang = rope3d_angles(
            num_steps, num_interface, self.grid_h, self.grid_w, self.head_dim, self.grid_h / self.grid_w
        )  # (T' (K + V*N), head_dim)
        self.register_buffer("rope_cos", ang.cos(), persistent=False)
        self.register_buffer("rope_sin", ang.sin(), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        """V-JEPA's predictor init: truncated normal (std 0.02) linears, zero biases, depth-rescaled output layers."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02, a=-2.0, b=2.0)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            for i, blk in enumerate(self.predictor_blocks, start=1):
                blk.attn.proj.weight.div_(math.sqrt(2.0 * i))
                blk.mlp.fc2.weight.div_(math.sqrt(2.0 * i))

    def forward(self, wrist_hist: torch.Tensor, interface: torch.Tensor) -> torch.Tensor:
        """wrist_hist (B, T', V*N, D_w), interface S_t (B, K, d) -> predicted future latents (B, T', V*N, D_w)."""
        b, t, n, _ = wrist_hist.shape
        k = self.num_interface
        if (t, n) != (self.num_steps, self.tokens_per_step) or interface.shape[1] != k:
            raise ValueError(
                f"wrist predictor: expected (T', V*N, K) = ({self.num_steps}, {self.tokens_per_step}, {k}),"
                f" got ({t}, {n}, {interface.shape[1]})"
            )
        z = wrist_hist
        if self.num_views > 1:  # each view's tokens (view-major within a step) get their view's row
            per_view = n // self.num_views
            z = (z.view(b, t, self.num_views, per_view, -1) + self.view_embeddings[None, None, :, None, :]).flatten(
                2, 3
            )
        x = self.predictor_embed(z)  # (B, T', V*N, W)
        a = self.action_encoder(interface).unsqueeze(1).expand(b, t, k, x.shape[-1])  # (B, T', K, W)
        x = torch.cat([a, x], dim=2).flatten(1, 2)  # (B, T' (K + V*N), W)
        cos, sin = self.rope_cos.to(x.dtype), self.rope_sin.to(x.dtype)
        ckpt = self.gradient_checkpointing and self.training and torch.is_grad_enabled()
        for blk in self.predictor_blocks:  # bidirectional: no mask
            # Non-reentrant checkpoint: the block's activations are recomputed in the backward (same dropout masks).
            x = checkpoint(blk, x, cos, sin, use_reentrant=False) if ckpt else blk(x, cos, sin)
        x = x.view(b, t, k + n, -1)[:, :, k:]  # (B, T', V*N, W) wrist positions only
        return self.predictor_proj(self.predictor_norm(x))


def demo() -> None:
    p = WristPredictor(
        PredictorConfig(depth=1, width=32, num_heads=4),
        wrist_dim=16,
        interface_dim=24,
        num_interface=4,
        num_steps=2,
        grid_size=3,
    )
    print(p(torch.zeros(1, 2, 9, 16), torch.zeros(1, 4, 24)).shape)
