"""The paper's wrist ablations as model configs (`W2VLAConfig.wrist_context`): what reaches the action head in each,
and the refusals around them."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from w2vla_core.batch import random_batch
from w2vla_core.config import LossConfig, get_config
from w2vla_core.model import W2VLA


def _model(wrist_context: str, **over) -> W2VLA:
    base = get_config("tiny")
    loss = dataclasses.replace(base.loss, lambda_wrist=0.0 if wrist_context != "predicted" else 0.2)
    torch.manual_seed(0)
    return W2VLA(dataclasses.replace(base, wrist_context=wrist_context, loss=loss, **over))


def _chunk(model: W2VLA, batch) -> torch.Tensor:
    return model.predict_chunk(batch, generator=torch.Generator().manual_seed(3))


def test_unknown_wrist_context_and_a_wrist_loss_without_predictor_are_refused_by_name():
    base = get_config("tiny")
    with pytest.raises(ValueError, match=r"wrist_context: expected one of .*got 'future'"):
        dataclasses.replace(base, wrist_context="future")
    # The copy-current and no-wrist ablations have no predicted latents to supervise.
    with pytest.raises(ValueError, match=r"loss.lambda_wrist: expected 0 with wrist_context='current'.*got 0.2"):
        dataclasses.replace(base, wrist_context="current")
    ok = dataclasses.replace(base, wrist_context="none", loss=LossConfig(lambda_wrist=0.0))
    assert ok.wrist_context == "none"


def test_copy_current_feeds_the_adapter_the_current_latents_and_never_runs_the_predictor():
    model = _model("current").eval()
    batch = random_batch(model.cfg, 2, training=False)
    calls = []
    model.predictor.register_forward_hook(lambda *a: calls.append("predictor"))
    seen = []
    model.adapter.register_forward_hook(lambda m, args, out: seen.append(args[0]))
    enc = model.encode(batch)
    assert calls == [] and enc.predicted is None
    assert torch.equal(seen[0], enc.wrist_hist)  # the adapter's input is E(history) itself
    assert enc.wrist_context.shape[1] == model.cfg.adapter.num_queries
    # The wrist history still drives the chunk; the predictor's weights do not.
    a = _chunk(model, batch)
    hist = dataclasses.replace(batch, wrist_history={k: torch.rand_like(v) for k, v in batch.wrist_history.items()})
    assert not torch.equal(a, _chunk(model, hist))
    with torch.no_grad():
        for p in model.predictor.parameters():
            p.add_(1.0)
    assert torch.equal(a, _chunk(model, batch))


def test_no_wrist_context_puts_no_wrist_tokens_in_the_action_context_and_skips_the_encoder():
    model = _model("none", vlm_sees_wrist=False).eval()
    assert model.cfg.vlm_views == ("main",)
    batch = random_batch(model.cfg, 2, training=False)
    calls = []
    model.wrist_encoder.register_forward_hook(lambda *a: calls.append("encoder"))
    enc = model.encode(batch)
    assert calls == [] and enc.wrist_hist is None and enc.predicted is None
    assert enc.wrist_context.shape[1] == 0
    assert enc.context.shape[1] == enc.h_act.shape[1] and torch.equal(enc.context_mask, enc.h_act_mask)
    # Nothing of the wrist camera changes the chunk.
    hist = dataclasses.replace(batch, wrist_history={k: torch.rand_like(v) for k, v in batch.wrist_history.items()})
    assert torch.equal(_chunk(model, batch), _chunk(model, hist))
    # The full model's chunk does depend on the wrist history (the test above is not vacuous).
    full = _model("predicted").eval()
    fb = random_batch(full.cfg, 2, training=False)
    fh = dataclasses.replace(fb, wrist_history={k: torch.rand_like(v) for k, v in fb.wrist_history.items()})
    assert not torch.equal(_chunk(full, fb), _chunk(full, fh))


@pytest.mark.parametrize("source", ["current", "none"])
def test_ablations_train_with_the_action_and_cot_losses_only(source):
    model = _model(source, vlm_sees_wrist=source != "none").train()
    out = model(random_batch(model.cfg, 2))
    assert out["wrist"].item() == 0.0 and out["act"].item() > 0 and out["cot"].item() > 0
    out["total"].backward()
    assert all(p.grad is None for p in model.predictor.parameters())
    adapter_grads = [p.grad for p in model.adapter.parameters()]
    if source == "current":
        assert any(g is not None and bool(g.abs().sum() > 0) for g in adapter_grads)
    else:
        assert all(g is None for g in adapter_grads)


def test_ablations_are_refused_by_the_official_export_and_the_wrist_evaluation():
    from w2vla_core.official.config_map import OfficialConfigError, official_from_config
    from w2vla_core.train.eval import evaluate_wrist

    model = _model("current")
    with pytest.raises(OfficialConfigError, match="wrist_context"):
        official_from_config(model.cfg, base_vlm="Qwen/Qwen3-VL-4B-Instruct")
    with pytest.raises(ValueError, match="wrist_context 'predicted', got 'current'"):
        evaluate_wrist(model, [object()])


def test_an_ablation_checkpoint_loads_back_as_the_same_arm(tmp_path):
    from w2vla_core.checkpoint import load_checkpoint, save_checkpoint

    model = _model("none", vlm_sees_wrist=False).eval()
    batch = random_batch(model.cfg, 2, training=False)
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt").model
    assert loaded.cfg.wrist_context == "none" and loaded.cfg.vlm_views == ("main",)
    assert torch.equal(_chunk(model, batch), _chunk(loaded, batch))
