"""The 4B model's widths train in bf16 and serve in bf16, on a CPU: one layer per stack, every width of w2vla-4b.

The model is the `w2vla-4b` preset with one layer in each stack (Qwen3-VL text model, vision tower, V-JEPA 2.1,
predictor, Q-Former adapter) and two DiT blocks (one cross-attention, one self-attention), at the preset's real
widths: text 2560 (MLP 9728, 32 heads, 8 KV heads), vision 1024 (MLP 4096), V-JEPA 1024, predictor 1024, DiT 768,
the 16 latent tokens and 32 adapter queries. It is stored as the preset stores it (the VLM in bf16, the rest in
float32) and goes through the trainer's mixed-precision path (`resolve_mixed_precision`, `fp32_master_weights`,
`build_optimizer`, bf16 autocast, gradient clipping) for two AdamW steps with the CoT, wrist and action losses, then
serves one chunk through the server's `Engine` with `ServerConfig(dtype="bfloat16")`.

Reduced, and why (none of these is a width):

* vocabulary 1024 rows instead of 151,936 (the byte-level test tokenizer needs ~300; the full table would add
  389M parameters, ~6 GB of float32 masters, gradients and AdamW moments);
* 64 px frames for the VLM and the wrist encoder instead of 224 (4 visual tokens per view instead of 64, 16 V-JEPA
  tokens per latent step instead of 196), the prompt template "{instruction}", a two-letter instruction and a short
  CoT: 78 text-model tokens per sample;
* one diffusion copy per sample in the action loss instead of 8.

Measured on the 2-core VM (2 torch threads, AVX2 and no AVX-512, so no native bf16 matrix multiply), 2026-12-22:
8 min 27 s wall at load average 18-20 (other jobs running), 168 s user + 11 s system CPU time, peak RSS 5.0 GB
(`/usr/bin/time -v python -m pytest -o addopts="" -q tests/core/test_shallow_4b.py`). The backward's bf16 matrix
products at 2560 x 9728 dominate: torch's CPU fallback ran one (124 x 9728) @ (9728 x 2560) product in 26 s there,
against 0.5 s for a float32 product of the same size. Even on an idle machine that is well over a minute, so
the test is marked ``slow``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from w2vla_core.batch import random_batch
from w2vla_core.config import W2VLAConfig, get_config
from w2vla_core.model import W2VLA
from w2vla_core.train.optim import OptimConfig, build_optimizer
from w2vla_core.train.trainer import fp32_master_weights, resolve_mixed_precision

pytestmark = [pytest.mark.slow, pytest.mark.timeout(3000)]


def shallow_4b() -> W2VLAConfig:
    c = get_config("w2vla-4b")
    r = dataclasses.replace
    return r(
        c,
        name="w2vla-4b-shallow",
        vlm=r(
            c.vlm,
            num_layers=1,
            vision_depth=1,
            deepstack_visual_indexes=(0,),
            vocab_size=1024,
            image_size=64,
            min_pixels=64 * 64,
        ),
        wrist_encoder=r(c.wrist_encoder, depth=1, hierarchical_layers=(0,), img_size=64),
        predictor=r(c.predictor, depth=1),
        adapter=r(c.adapter, num_blocks=1),
        action_head=r(c.action_head, num_layers=2, repeated_diffusion_steps=1),
        prompt_template="{instruction}",
    )


def test_full_widths_match_the_preset():
    full, cfg = get_config("w2vla-4b"), shallow_4b()
    for a, b in ((full.vlm, cfg.vlm), (full.wrist_encoder, cfg.wrist_encoder), (full.predictor, cfg.predictor)):
        for f in dataclasses.fields(a):
            if "size" in f.name or "dim" in f.name or "width" in f.name or "heads" in f.name or "ratio" in f.name:
                if f.name in ("vocab_size", "patch_size", "img_size", "image_size"):
                    continue
                assert getattr(a, f.name) == getattr(b, f.name), f.name
    assert (cfg.action_head.width, cfg.action_head.num_heads) == (full.action_head.width, full.action_head.num_heads)
    assert cfg.vlm.num_latent_tokens == full.vlm.num_latent_tokens and cfg.vlm.dtype == "bfloat16"


def test_two_bf16_training_steps_then_a_bf16_served_chunk():
    from w2vla_client.types import Observation
    from w2vla_server.config import ServerConfig
    from w2vla_server.engine import Engine

    torch.manual_seed(0)
    cfg = shallow_4b()
    model = W2VLA(cfg)
    layer = model.vlm.qwen.model.language_model.layers[0]
    assert layer.mlp.gate_proj.weight.shape == (9728, 2560) and layer.self_attn.k_proj.weight.shape == (1024, 2560)
    assert all(p.dtype == torch.bfloat16 for p in model.vlm.parameters())  # stored as the preset stores it

    # The trainer's path: bf16 autocast (chosen because the VLM is stored in bf16), float32 masters, AdamW.
    assert resolve_mixed_precision("auto", cfg, use_cuda=False) == "bf16"
    n_vlm = sum(p.numel() for p in {id(p): p for p in model.vlm.parameters()}.values() if p.requires_grad)
    assert fp32_master_weights(model) == n_vlm
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert all(p.dtype == torch.float32 for p in trainable)
    assert all(p.dtype == torch.float32 and not p.requires_grad for p in model.wrist_encoder.parameters())
    optimizer, scheduler = build_optimizer(model, OptimConfig(warmup_steps=0, total_steps=2))
    before = {n: p.detach().clone() for n, p in layer.named_parameters()}

    batch = random_batch(cfg, 1)
    batch.instructions = ["go"]
    batch.cot = ["Subtask: go."]
    model.train()
    for _ in range(2):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch)
        assert all(bool(torch.isfinite(v)) for v in out.values()), out
        assert all(out[k].item() > 0 for k in ("cot", "wrist", "act")), out
        out["total"].backward()
        assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in layer.parameters())
        torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
    # float32 masters apply every update: (nearly) every weight of the 2560-wide layer moved at lr 1e-5, where bf16
    # weights would round most updates away.
    moved = sum(int((p.detach() != before[n]).sum()) for n, p in layer.named_parameters())
    assert moved / sum(v.numel() for v in before.values()) > 0.95
    del optimizer, scheduler, before

    engine = Engine(model, ServerConfig(device="cpu", dtype="bfloat16", max_batch=1, warmup=False))
    assert engine.precision.startswith("bfloat16")
    assert all(p.dtype == torch.bfloat16 for p in engine.model.parameters())
    engine.start(wait=True, timeout=600)
    try:
        md = engine.metadata
        rng = np.random.default_rng(0)
        obs = Observation(
            images={
                v: rng.integers(0, 256, (md.image_size, md.image_size, 3), dtype=np.uint8) for v in md.required_views
            },
            instruction="go",
            wrist_history={
                v: rng.integers(0, 256, (md.history_len, md.wrist_image_size, md.wrist_image_size, 3), dtype=np.uint8)
                for v in md.wrist_views
            },
            stateless=True,
        )
        chunk = engine.act(obs, timeout_s=600)
    finally:
        engine.close()
    actions = np.asarray(chunk.actions)
    assert actions.shape == (cfg.action_head.action_horizon, cfg.action_head.action_dim)
    assert actions.dtype == np.float32 and np.isfinite(actions).all()
