"""Optimizer groups and their learning rates, the warmup/cosine/floor schedule (both floor modes), the sampler."""

from __future__ import annotations

import math

import pytest
import torch

from w2vla_core.model import W2VLA
from w2vla_core.train.optim import OptimConfig, WarmupCosine, build_optimizer, param_groups
from w2vla_core.train.sampler import ShardedBatchSampler


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return W2VLA.from_preset("tiny")


def _lrs(opt) -> dict[str, float]:
    return {g["name"]: g["lr"] for g in opt.param_groups}


def test_groups_have_the_papers_learning_rates(model):
    opt, _ = build_optimizer(model, OptimConfig(warmup_steps=0, total_steps=10))
    assert {g["name"]: g["initial_lr"] for g in opt.param_groups} == {
        "vlm": 1e-5,
        "predictor": 5e-5,
        "adapter": 5e-5,
        "action_head": 1e-4,
    }
    assert opt.defaults["betas"] == (0.9, 0.95) and opt.defaults["eps"] == 1e-8
    assert all(g["weight_decay"] == 1e-8 for g in opt.param_groups)
    # Every trainable parameter is in exactly one group; the frozen wrist encoder in none.
    in_opt = [p for g in opt.param_groups for p in g["params"]]
    assert len(in_opt) == len({id(p) for p in in_opt})
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    assert {id(p) for p in in_opt} == trainable
    assert not any(id(p) in trainable for p in model.wrist_encoder.parameters())
    groups = {g["name"]: {id(p) for p in g["params"]} for g in opt.param_groups}
    assert {id(p) for p in model.vlm.qwen.parameters()} == groups["vlm"]
    assert {id(p) for p in model.action_head.parameters()} == groups["action_head"]
    # The latent tokens are embedding rows, so they train with the VLM; a global scale.
    assert model.vlm.qwen.get_input_embeddings().weight.shape[0] > int(model.vlm.latent_cot_query_ids.max())
    g2 = {g["name"]: g["lr"] for g in param_groups(model, OptimConfig(lr_scale=2.0))}
    assert g2["vlm"] == 2e-5 and g2["action_head"] == 2e-4


@pytest.mark.parametrize("mode", ["ratio", "absolute"])
def test_schedule_warmup_cosine_floor(model, mode):
    cfg = OptimConfig(warmup_steps=10, total_steps=110, min_lr=1e-6, min_lr_mode=mode)
    opt, sched = build_optimizer(model, cfg)
    peaks = cfg.peak_lrs()
    seen: dict[int, dict[str, float]] = {}
    for step in range(131):
        seen[step] = _lrs(opt)
        opt.step()
        sched.step()
    for name, peak in ((n, peaks[n]) for n in ("vlm", "predictor", "action_head")):
        floor = peak * 1e-6 / 2.5e-5 if mode == "ratio" else 1e-6
        assert seen[0][name] == 0.0  # linear warmup starts at 0 (transformers semantics)
        assert seen[5][name] == pytest.approx(peak / 2)
        assert seen[10][name] == pytest.approx(peak)
        assert seen[60][name] == pytest.approx((peak + floor) / 2)  # half-way down the cosine
        mid = floor + (peak - floor) * 0.5 * (1 + math.cos(math.pi * 0.25))
        assert seen[35][name] == pytest.approx(mid)
        assert seen[110][name] == pytest.approx(floor)
        assert seen[130][name] == pytest.approx(floor)  # stays at the floor past the end
    if mode == "ratio":  # starVLA: VLM ends at 4e-7, the head at 4e-6
        assert seen[110]["vlm"] == pytest.approx(4e-7) and seen[110]["action_head"] == pytest.approx(4e-6)
    else:
        assert seen[110]["vlm"] == pytest.approx(1e-6) and seen[110]["action_head"] == pytest.approx(1e-6)


def test_scheduler_state_round_trips(model):
    cfg = OptimConfig(warmup_steps=3, total_steps=20)
    opt, sched = build_optimizer(model, cfg)
    for _ in range(7):
        opt.step()
        sched.step()
    state = sched.state_dict()
    opt2, sched2 = build_optimizer(model, OptimConfig(warmup_steps=99, total_steps=999))
    opt2.load_state_dict(opt.state_dict())
    sched2.load_state_dict(state)
    assert isinstance(sched2.lr_lambdas[0], WarmupCosine) and sched2.lr_lambdas[0].total_steps == 20
    opt.step(), sched.step(), opt2.step(), sched2.step()
    assert _lrs(opt) == _lrs(opt2)


def test_config_validation():
    with pytest.raises(ValueError, match="min_lr_mode"):
        OptimConfig(min_lr_mode="relative")
    with pytest.raises(ValueError, match="lr_vlm"):
        OptimConfig(lr_vlm=0)


def test_sampler_shards_are_disjoint_and_resumable():
    a = ShardedBatchSampler(25, 4, rank=0, world_size=2, seed=3)
    b = ShardedBatchSampler(25, 4, rank=1, world_size=2, seed=3)
    first = [a.batch(k) for k in range(3)] + [b.batch(k) for k in range(3)]
    flat = [i for batch in first for i in batch]
    assert len(flat) == 24 == len(set(flat))  # 24 of 25 samples, none twice, within the first epoch
    again = ShardedBatchSampler(25, 4, rank=1, world_size=2, seed=3, start_batch=2, num_batches=3)
    assert next(iter(again)) == b.batch(2) and len(again) == 3
    assert ShardedBatchSampler(25, 4, seed=4).batch(0) != ShardedBatchSampler(25, 4, seed=3).batch(0)
    assert sorted(ShardedBatchSampler(5, 5, shuffle=True, seed=1).batch(1)) == list(range(5))  # epoch 2


def test_default_schedule_ends_at_the_papers_floor(model):
    """The paper's recipe (App. B.3): cosine to a minimum learning rate of 1e-6, in every group."""
    from w2vla_core.train.trainer import TrainConfig

    cfg = TrainConfig(steps=40, warmup_steps=4).optim_config()
    assert cfg == OptimConfig(total_steps=40, warmup_steps=4)  # the trainer's defaults are the optimizer's
    opt, sched = build_optimizer(model, cfg)
    for _ in range(40):
        opt.step()
        sched.step()
    last = _lrs(opt)
    assert set(last) >= {"vlm", "predictor", "adapter", "action_head"}
    assert all(v == pytest.approx(1e-6, rel=1e-9) for v in last.values()), last
