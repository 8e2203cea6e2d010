"""Frozen wrist encoder E_phi: V-JEPA 2.1 (our port) or transformers' V-JEPA 2.0, behind one contract.

    >>> from w2vla_core.config import get_config
    >>> enc = build_wrist_encoder(get_config("tiny").wrist_encoder)
    >>> enc(torch.rand(2, 3, 8, 32, 32)).shape          # [B, 3, T, H, W] in [0, 1] -> [B, T_lat, N, D]
    torch.Size([2, 4, 16, 64])

Both encoders take a clip ``[B, 3, T, H, W]`` (channels before time) with values in [0, 1], apply the
ImageNet normalization of the config themselves, and return ``[B, T_lat, H/p * W/p, D]``: T_lat = T / tubelet
for videos, 1 for a single frame (T = 1). Nothing here downloads: weights come from local paths only.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn as nn

from w2vla_core.config import WristEncoderConfig
from w2vla_core.wrist.vjepa21 import VJEPA21Encoder, check_clip_layout

logger = logging.getLogger(__name__)


class FrozenWristEncoder(nn.Module):
    """Wraps an encoder so it never trains: no grads, always eval mode, outputs detached."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.encoder.requires_grad_(False)
        self.encoder.eval()
        self.out_dim: int = int(encoder.out_dim)

    def train(self, mode: bool = True) -> FrozenWristEncoder:
        super().train(mode)
        self.encoder.eval()  # frozen: dropout/droppath never active, whatever the parent asks
        return self

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        """clip (B, 3, T, H, W) in [0, 1] -> (B, T_lat, N, D), detached."""
        with torch.no_grad():
            out = self.encoder(clip)  # (B, T_lat, N, D)
        return out.detach()


class HFVJEPA2Encoder(nn.Module):
    """transformers `VJEPA2Model` (V-JEPA 2.0) encoder with the wrist-encoder contract.

    Built from a local transformers folder (``cfg.checkpoint``) or, when it is None, from a random
    `VJEPA2Config` made of the cfg fields. Only the encoder is kept (the predictor is dropped); the output is
    the encoder's ``last_hidden_state`` (after its final LayerNorm), the same tensor as
    ``VJEPA2Model.get_vision_features``. transformers lays positions out on a fixed ``crop_size`` grid, so
    H = W = crop_size is required.
    """

    def __init__(self, cfg: WristEncoderConfig) -> None:
        super().__init__()
        from transformers import VJEPA2Config, VJEPA2Model

        if cfg.checkpoint is not None:
            if not os.path.isdir(cfg.checkpoint):
                raise FileNotFoundError(
                    f"wrist_encoder.checkpoint: expected a local transformers VJEPA2 folder "
                    f"for kind 'hf-vjepa2', got {cfg.checkpoint!r}"
                )
            logger.info("loading transformers VJEPA2Model from %s", cfg.checkpoint)
            model = VJEPA2Model.from_pretrained(cfg.checkpoint, local_files_only=True)
        else:
            hf_cfg = VJEPA2Config(
                crop_size=cfg.img_size,
                patch_size=cfg.patch_size,
                tubelet_size=cfg.tubelet_size,
                hidden_size=cfg.embed_dim,
                num_hidden_layers=cfg.depth,
                num_attention_heads=cfg.num_heads,
                mlp_ratio=cfg.mlp_ratio,
                qkv_bias=cfg.qkv_bias,
                layer_norm_eps=cfg.norm_eps,
                # The predictor is discarded below; keep it as small as the config allows.
                pred_hidden_size=32,
                pred_num_attention_heads=2,
                pred_num_hidden_layers=1,
                num_pooler_layers=1,
            )
            model = VJEPA2Model(hf_cfg)
        hf = model.config
        self._check_matches(cfg, hf)
        self.encoder = model.encoder  # keeps embeddings, layers and the final layernorm
        self.crop_size: int = int(hf.crop_size)
        self.patch_size: int = int(hf.patch_size)
        self.tubelet_size: int = int(hf.tubelet_size)
        self.out_dim: int = int(hf.hidden_size)
        self.register_buffer("pixel_mean", torch.tensor(cfg.pixel_mean).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg.pixel_std).view(1, 3, 1, 1, 1), persistent=False)

    @staticmethod
    def _check_matches(cfg: WristEncoderConfig, hf: Any) -> None:
        """The loaded model must agree with the fields other modules size themselves from."""
        for field_name, ours, theirs in (
            ("img_size", cfg.img_size, hf.crop_size),
            ("patch_size", cfg.patch_size, hf.patch_size),
            ("tubelet_size", cfg.tubelet_size, hf.tubelet_size),
            ("embed_dim", cfg.embed_dim, hf.hidden_size),
        ):
            if ours != theirs:
                raise ValueError(
                    f"wrist_encoder.{field_name}: expected the checkpoint's value {theirs!r}, got {ours!r}"
                )
        if (cfg.depth, cfg.num_heads) != (hf.num_hidden_layers, hf.num_attention_heads):
            logger.warning(
                "wrist_encoder depth/num_heads %s differ from the checkpoint's %s; using the checkpoint",
                (cfg.depth, cfg.num_heads),
                (hf.num_hidden_layers, hf.num_attention_heads),
            )

    def _check_clip(self, clip: Any) -> None:
        _, _, _, h, w = check_clip_layout(clip, self.tubelet_size)
        if h != self.crop_size or w != self.crop_size:
            raise ValueError(
                f"wrist clip H x W (dims 3, 4): expected {self.crop_size} x {self.crop_size} "
                f"(transformers VJEPA2 crop_size), got {h} x {w}"
            )

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        """clip (B, 3, T, H, W) in [0, 1] -> (B, T_lat, N, D); T = 1 is repeated to one tubelet by transformers."""
        self._check_clip(clip)
        b, _, t, h, w = clip.shape
        dtype = self.encoder.embeddings.patch_embeddings.proj.weight.dtype
        x = ((clip - self.pixel_mean) / self.pixel_std).to(dtype)  # (B, 3, T, H, W)
        x = x.permute(0, 2, 1, 3, 4)  # (B, T, 3, H, W): transformers' pixel_values_videos layout
        hidden = self.encoder(pixel_values_videos=x).last_hidden_state  # (B, T_lat * N, D)
        t_lat = 1 if t == 1 else t // self.tubelet_size
        n_step = (h // self.patch_size) * (w // self.patch_size)
        return hidden.view(b, t_lat, n_step, self.out_dim)  # (B, T_lat, N, D)


def join_wrist_views(per_view: Sequence[torch.Tensor]) -> torch.Tensor:
    """Encoder outputs of each wrist view, each (B, T_lat, N, D), in the config's view order -> (B, T_lat, V*N, D):
    the tokens of every view side by side within one latent step (the layout the predictor and adapter read)."""
    if len(per_view) == 1:
        return per_view[0]
    return torch.stack(list(per_view), dim=2).flatten(2, 3)  # (B, T_lat, V, N, D) -> (B, T_lat, V*N, D)


def build_wrist_encoder(cfg: WristEncoderConfig) -> FrozenWristEncoder:
    """Build the encoder named by ``cfg.kind``, load ``cfg.checkpoint`` (local only) if set, and freeze it."""
    encoder: nn.Module
    if cfg.kind == "vjepa2.1":
        encoder = VJEPA21Encoder(cfg)
        if cfg.checkpoint is not None:
            encoder.load_official_checkpoint(cfg.checkpoint)
    elif cfg.kind == "hf-vjepa2":
        encoder = HFVJEPA2Encoder(cfg)
    else:  # unreachable: WristEncoderConfig validates kind
        raise ValueError(f"wrist_encoder.kind: expected 'vjepa2.1' or 'hf-vjepa2', got {cfg.kind!r}")
    if cfg.checkpoint is None:
        logger.info("wrist encoder %r has random weights (wrist_encoder.checkpoint is None)", cfg.kind)
    return FrozenWristEncoder(encoder)
