"""Future-wrist predictor evaluation (paper Appendix C): latent MSE and cosine vs the copy-the-current-latent baseline.

    w2vla-train --eval-wrist --ckpt runs/tiny --dataset /tmp/mw30 --eval-episodes 27,28,29

For every sample of ``dataset`` (normally held-out episodes) the frozen encoder gives the target latents
Z_fut = E(future clip) (B, T', N, D); the predictor gives Z_hat = G(E(history), S_t); the baseline copies the
current latent, i.e. the last history step Z_hist[:, -1], to every future step. Reported, over all latent
elements / tokens of all samples:

    predictor_mse, copy_mse   mean squared error to Z_fut
    predictor_cos, copy_cos   mean cosine similarity to Z_fut over the channel axis (one per token)
    mse_ratio                 copy_mse / predictor_mse (> 1: the predictor beats copying)

The paper reports 0.749 (predictor) vs 2.183 (copy) MSE.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset

from w2vla_core.data.dataset import collate

logger = logging.getLogger(__name__)

__all__ = ["evaluate_wrist"]


@torch.no_grad()
def evaluate_wrist(
    model,
    dataset,
    *,
    batch_size: int = 8,
    max_samples: int | None = 512,
    num_workers: int = 0,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """Latent MSE / cosine of the predictor and of the copy baseline on ``dataset`` (a W2VLADataset).

    ``max_samples`` evenly spaced samples are used (None = all). The model is put in eval mode and restored.
    """
    source = model.cfg.wrist_context
    if source != "predicted":
        raise ValueError(
            f"evaluate_wrist: expected a model with wrist_context 'predicted', got {source!r} (no predictor)"
        )
    n = len(dataset)
    if n == 0:
        raise ValueError("evaluate_wrist: expected a non-empty dataset")
    if max_samples is not None and n > max_samples:
        step = n / max_samples
        dataset = Subset(dataset, [int(i * step) for i in range(max_samples)])
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate)
    dev = torch.device(device) if device is not None else model.device
    was_training = model.training
    model.eval()
    sums = {"predictor_se": 0.0, "copy_se": 0.0, "predictor_cos": 0.0, "copy_cos": 0.0}
    elems = tokens = samples = 0
    try:
        for batch in loader:
            batch = batch.to(dev)
            enc = model.encode(batch, with_cot=False)
            target = model.encode_wrist(batch.wrist_future).float()  # (B, T', N, D)
            pred = enc.predicted.float()  # (B, T', N, D)
            copy = enc.wrist_hist[:, -1:].float().expand_as(target)  # (B, T', N, D) last history step, repeated
            sums["predictor_se"] += float((pred - target).pow(2).sum())
            sums["copy_se"] += float((copy - target).pow(2).sum())
            sums["predictor_cos"] += float(F.cosine_similarity(pred, target, dim=-1).sum())
            sums["copy_cos"] += float(F.cosine_similarity(copy, target, dim=-1).sum())
            elems += target.numel()
            tokens += target.numel() // target.shape[-1]
            samples += target.shape[0]
    finally:
        model.train(was_training)
    p_mse, c_mse = sums["predictor_se"] / elems, sums["copy_se"] / elems
    out = {
        "predictor_mse": p_mse,
        "copy_mse": c_mse,
        "predictor_cos": sums["predictor_cos"] / tokens,
        "copy_cos": sums["copy_cos"] / tokens,
        "mse_ratio": c_mse / p_mse if p_mse > 0 else float("inf"),
        "samples": samples,
    }
    logger.info(
        "wrist eval on %d samples: predictor MSE %.4f cos %.4f | copy-current MSE %.4f cos %.4f",
        samples,
        out["predictor_mse"],
        out["predictor_cos"],
        out["copy_mse"],
        out["copy_cos"],
    )
    return out
