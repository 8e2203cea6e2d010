"""Pre-LN transformer blocks shared by the wrist predictor and the Q-Former adapter.

    python -c "import torch; from w2vla_core.layers import Block; print(Block(64, 4)(torch.zeros(1, 3, 64)).shape)"
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """Multi-head attention on SDPA; self-attention when `context` is None, else cross-attention."""

    def __init__(self, dim: int, num_heads: int, context_dim: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        assert dim % num_heads == 0, "dim must split into heads"
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, D), context (B, L, C) or None, key_mask (B, L) bool with True = attend."""
        b, n, d = x.shape
        ctx = x if context is None else context
        h = self.num_heads
        q = self.q(x).view(b, n, h, d // h).transpose(1, 2)  # (B, h, N, dh)
        k, v = self.kv(ctx).view(b, ctx.shape[1], 2, h, d // h).permute(2, 0, 3, 1, 4)  # (B, h, L, dh) each
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, L)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class MLP(nn.Sequential):
    def __init__(self, dim: int, ratio: float, dropout: float = 0.0) -> None:
        hidden = int(dim * ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim), nn.Dropout(dropout))


class Block(nn.Module):
    """Pre-LN block: (cross- or self-) attention + MLP, both residual."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, context_dim: int | None = None,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.cross = context_dim is not None
        self.norm1 = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(context_dim) if self.cross else None
        self.attn = Attention(dim, num_heads, context_dim, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                key_mask: torch.Tensor | None = None) -> torch.Tensor:
        ctx = self.norm_ctx(context) if self.cross else None
        x = x + self.attn(self.norm1(x), ctx, key_mask)
        return x + self.mlp(self.norm2(x))
