"""Task-conditioned future-wrist predictor G_psi (paper §3.2, Eq. 3).

    python -c "from w2vla_core.wrist.predictor import demo; demo()"

S_t (B, K, d) is repeated across the T' V-JEPA latent time steps; S_t and the historical wrist tokens are mapped
separately into a shared width; at each step the K interface tokens are prepended to that step's wrist tokens
(the tokens of several wrist views concatenated within the step), and the whole sequence of T' x (K + V*N) tokens
is processed by a bidirectional transformer. The outputs at the wrist positions are the predicted future latents
for the same step index of the future clip (B, T', V*N, D_w).
"""

from __future__ import annotations

import torch
from torch import nn

from w2vla_core.config import PredictorConfig
from w2vla_core.layers import Block


class WristPredictor(nn.Module):
    def __init__(self, cfg: PredictorConfig, *, wrist_dim: int, interface_dim: int, num_interface: int,
                 num_steps: int, tokens_per_step: int) -> None:
        super().__init__()
        w = cfg.width
        self.num_interface = num_interface
        self.num_steps = num_steps
        self.tokens_per_step = tokens_per_step  # V * N: all wrist views of one latent step
        self.wrist_in = nn.Linear(wrist_dim, w)
        self.interface_in = nn.Linear(interface_dim, w)
        # Learned positions: latent step, interface slot, wrist token (view x row x column).
        self.step_embed = nn.Parameter(torch.zeros(num_steps, w))
        self.interface_embed = nn.Parameter(torch.zeros(num_interface, w))
        self.token_embed = nn.Parameter(torch.zeros(tokens_per_step, w))
        for p in (self.step_embed, self.interface_embed, self.token_embed):
            nn.init.normal_(p, std=0.02)
        self.blocks = nn.ModuleList(Block(w, cfg.num_heads, cfg.mlp_ratio, dropout=cfg.dropout) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, wrist_dim)

    def forward(self, wrist_hist: torch.Tensor, interface: torch.Tensor) -> torch.Tensor:
        """wrist_hist (B, T', V*N, D_w), interface S_t (B, K, d) -> predicted future latents (B, T', V*N, D_w)."""
        b, t, n, _ = wrist_hist.shape
        k = self.num_interface
        if (t, n) != (self.num_steps, self.tokens_per_step) or interface.shape[1] != k:
            raise ValueError(f"wrist predictor: expected (T', V*N, K) = ({self.num_steps}, {self.tokens_per_step}, {k}),"
                             f" got ({t}, {n}, {interface.shape[1]})")
        s = self.interface_in(interface) + self.interface_embed  # (B, K, W)
        z = self.wrist_in(wrist_hist) + self.token_embed  # (B, T', V*N, W)
        x = torch.cat([s.unsqueeze(1).expand(b, t, k, s.shape[-1]), z], dim=2)  # (B, T', K + V*N, W)
        x = (x + self.step_embed[None, :, None, :]).flatten(1, 2)  # (B, T' (K + V*N), W)
        for blk in self.blocks:
            x = blk(x)  # bidirectional: no mask
        x = x.view(b, t, k + n, -1)[:, :, k:]  # (B, T', V*N, W) wrist positions only
        return self.out(self.norm(x))


def demo() -> None:
    p = WristPredictor(PredictorConfig(depth=1, width=32, num_heads=4), wrist_dim=16, interface_dim=24,
                       num_interface=4, num_steps=2, tokens_per_step=6)
    print(p(torch.zeros(1, 2, 6, 16), torch.zeros(1, 4, 24)).shape)
