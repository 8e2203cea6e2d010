"""Future-wrist context adapter A_omega: a Q-Former (paper §3.2, Eq. 5).

    python -c "from w2vla_core.adapter.qformer import demo; demo()"

M learnable queries cross-attend to stop-grad(predicted future wrist latents) and are projected to the VLM width,
giving the future-aware wrist context C_t^w (B, M, d). The stop-gradient lives here, in `forward`, so the action
loss can never reach the predictor through this path whoever calls the adapter.
"""

from __future__ import annotations

import torch
from torch import nn

from w2vla_core.config import AdapterConfig
from w2vla_core.layers import Block


class WristContextAdapter(nn.Module):
    def __init__(self, cfg: AdapterConfig, *, in_dim: int, out_dim: int) -> None:
        super().__init__()
        w = cfg.width
        self.in_proj = nn.Linear(in_dim, w)
        self.queries = nn.Parameter(torch.randn(cfg.num_queries, w) * 0.02)
        # Pre-LN cross-attention blocks (the keys are already width w after in_proj).
        self.blocks = nn.ModuleList(Block(w, cfg.num_heads, cfg.mlp_ratio, context_dim=w, dropout=cfg.dropout)
                                    for _ in range(cfg.num_blocks))
        self.norm = nn.LayerNorm(w)
        self.out_proj = nn.Linear(w, out_dim)

    def forward(self, predicted: torch.Tensor) -> torch.Tensor:
        """predicted latents (B, T', V*N, D_w) or (B, L, D_w) -> wrist context (B, M, d)."""
        z = predicted.detach()  # sg(Z_hat): the action loss stops here (paper Eq. 5)
        if z.dim() == 4:
            z = z.flatten(1, 2)  # (B, T' V*N, D_w)
        kv = self.in_proj(z)  # (B, L, W)
        q = self.queries.unsqueeze(0).expand(z.shape[0], -1, -1)  # (B, M, W)
        for blk in self.blocks:
            q = blk(q, kv)
        return self.out_proj(self.norm(q))  # (B, M, d)


def demo() -> None:
    a = WristContextAdapter(AdapterConfig(num_queries=4, width=32, num_heads=4), in_dim=16, out_dim=24)
    print(a(torch.zeros(2, 3, 5, 16)).shape)
