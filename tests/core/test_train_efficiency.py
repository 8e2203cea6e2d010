"""Training-side efficiency on the tiny preset: gradient checkpointing (same loss and gradients, blocks really
recomputed), one frozen-encoder call per training step for history and future, and the wrist latent cache (reused by
a second run, invalidated by new encoder weights or changed dataset files)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil

import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("accelerate")

from w2vla_core.batch import random_batch
from w2vla_core.config import get_config
from w2vla_core.data.dataset import W2VLADataset, collate
from w2vla_core.data.lerobot_writer import write_demo_dataset
from w2vla_core.model import W2VLA
from w2vla_core.train.cli import build_parser, merged_config
from w2vla_core.train.trainer import TrainConfig, train
from w2vla_core.train.wrist_cache import WristLatentCache
from w2vla_core.wrist.encoder import FrozenWristEncoder

CAMERAS = {"main": "observation.images.main", "wrist": "observation.images.wrist"}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("eff") / "ds", episodes=3, length=[12, 9, 14], fps=15)


class _EncoderCalls:
    """Counts forward calls of every FrozenWristEncoder (a global torch module hook), also inside train()."""

    def __enter__(self) -> _EncoderCalls:
        self.n = 0

        def hook(mod, args, out):
            if isinstance(mod, FrozenWristEncoder):
                self.n += 1

        self.handle = torch.nn.modules.module.register_module_forward_hook(hook)
        return self

    def __exit__(self, *exc) -> None:
        self.handle.remove()


def _loss_and_grads(model: W2VLA, batch) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    model.zero_grad(set_to_none=True)
    torch.manual_seed(1)  # the same dropout masks
    out = model(batch, generator=torch.Generator().manual_seed(3))
    out["total"].backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}
    return {k: float(v.detach()) for k, v in out.items()}, grads


# ----------------------------------------------------------------------------------------------- checkpointing
def test_gradient_checkpointing_keeps_loss_and_gradients_and_recomputes_blocks():
    torch.manual_seed(0)
    model = W2VLA.from_preset("tiny")
    model.train()
    batch = random_batch(model.cfg, 2)
    qwen = model.vlm.qwen.model
    # Pre-hooks fire when a block (ours: the checkpointed module; Qwen's: a child of the checkpointed layer)
    # starts running: once in the forward, and once more in the backward when its activations are recomputed.
    watched = {
        "qwen_text": qwen.language_model.layers[0].self_attn,
        "qwen_vision": qwen.visual.blocks[0].attn,
        "predictor": model.predictor.predictor_blocks[0],
        "dit": model.action_head.model.transformer_blocks[-1],
    }
    counts = dict.fromkeys(watched, 0)
    for name, mod in watched.items():
        mod.register_forward_pre_hook(lambda m, a, name=name: counts.__setitem__(name, counts[name] + 1))

    loss0, grads0 = _loss_and_grads(model, batch)
    assert counts == dict.fromkeys(watched, 1)  # no recompute without the flag

    model.set_gradient_checkpointing(True)
    counts.update(dict.fromkeys(watched, 0))
    loss1, grads1 = _loss_and_grads(model, batch)
    assert counts == dict.fromkeys(watched, 2), counts  # every watched block ran again during the backward
    assert loss1 == pytest.approx(loss0, rel=1e-5, abs=1e-6)
    assert set(grads1) == set(grads0) and len(grads0) > 100
    for name, g in grads0.items():
        torch.testing.assert_close(grads1[name], g, rtol=1e-5, atol=1e-6, msg=lambda m, name=name: f"{name}: {m}")

    # Inference (eval, no grad) never recomputes; switching the flag off restores the plain backward.
    model.eval()
    counts.update(dict.fromkeys(watched, 0))
    model.predict_chunk(dataclasses.replace(batch, wrist_future=None, actions=None, cot=None), num_steps=1)
    assert counts["predictor"] == 1 and counts["qwen_text"] == 1
    model.train()
    model.set_gradient_checkpointing(False)
    counts.update(dict.fromkeys(watched, 0))
    _loss_and_grads(model, batch)
    assert counts == dict.fromkeys(watched, 1)


# ----------------------------------------------------------------------------------------------- one encoder call
def test_training_forward_encodes_history_and_future_in_one_call():
    torch.manual_seed(0)
    model = W2VLA.from_preset("tiny")
    model.train()
    batch = random_batch(model.cfg, 3, cot=False)
    batch.wrist_weight = torch.tensor([1.0, 0.0, 1.0])
    with _EncoderCalls() as calls:
        torch.manual_seed(1)
        out = model(batch, generator=torch.Generator().manual_seed(3))
    assert calls.n == 1

    # The two-call version: encode() for the history, wrist_loss() encoding the future again.
    with _EncoderCalls() as calls:
        torch.manual_seed(1)
        enc = model.encode(batch)
        act = model.action_head.loss(
            enc.context, enc.context_mask, batch.actions, state=batch.state, generator=torch.Generator().manual_seed(3)
        )
        wrist = model.wrist_loss(enc.predicted, batch.wrist_future, batch.wrist_weight)
    assert calls.n == 2
    lam = model.cfg.loss.lambda_wrist
    assert out["act"].item() == pytest.approx(act.item(), rel=1e-6)
    assert out["wrist"].item() == pytest.approx(wrist.item(), rel=1e-6)
    assert out["total"].item() == pytest.approx((act + lam * wrist).item(), rel=1e-6)

    # With the wrist loss off the future is not encoded at all.
    off = W2VLA(dataclasses.replace(model.cfg, loss=dataclasses.replace(model.cfg.loss, lambda_wrist=0.0)))
    with _EncoderCalls() as calls:
        assert off(batch)["wrist"].item() == 0.0
    assert calls.n == 1


def test_encode_wrist_clips_keeps_each_set_and_view_in_place():
    cfg = dataclasses.replace(get_config("tiny"), wrist_views=("left_wrist", "right_wrist"))
    torch.manual_seed(0)
    model = W2VLA(cfg).eval()
    a, b = random_batch(cfg, 2, seed=1), random_batch(cfg, 3, seed=2)
    joint = model.encode_wrist_clips(a.wrist_history, b.wrist_future)
    for got, clips in zip(joint, (a.wrist_history, b.wrist_future), strict=True):
        torch.testing.assert_close(got, model.encode_wrist(clips), rtol=1e-5, atol=1e-6)
    n = cfg.wrist_encoder.tokens_per_step
    alone = model.wrist_encoder(b.wrist_future["right_wrist"])  # (B, T', N, D)
    torch.testing.assert_close(joint[1][:, :, n:], alone, rtol=1e-5, atol=1e-6)  # right view = second half
    assert joint[1].shape == (3, cfg.latent_steps, 2 * n, cfg.wrist_encoder.embed_dim)


# ----------------------------------------------------------------------------------------------- trainer
def _tc(root, out, **kw) -> TrainConfig:
    base = dict(
        dataset=str(root),
        out=str(out),
        steps=3,
        batch_size=2,
        warmup_steps=1,
        log_every=1,
        progress=False,
        tensorboard=False,
        camera_map=CAMERAS,
    )
    return TrainConfig(**(base | kw))


def test_train_with_cache_reuses_it_and_checkpointing_trains_the_same(root, tmp_path, caplog):
    cache = tmp_path / "cache"
    with _EncoderCalls() as calls:
        plain = train(_tc(root, tmp_path / "plain"))
    assert calls.n == 3  # one call per step (3 steps, 1 micro-batch each)
    with _EncoderCalls() as calls, caplog.at_level(logging.INFO, logger="w2vla_core"):
        first = train(_tc(root, tmp_path / "c1", cache_wrist_latents=str(cache)))
    assert 0 < calls.n <= 3
    files = sorted(cache.glob("*/*/observation.images.wrist/episode_*/f*.pt"))
    assert len(files) >= 6  # history + future of several samples
    assert json.loads(next(cache.glob("*/encoder.json")).read_text())["precision"] == "no"
    with _EncoderCalls() as calls, caplog.at_level(logging.INFO, logger="w2vla_core"):
        second = train(_tc(root, tmp_path / "c2", cache_wrist_latents=str(cache)))
    assert calls.n == 0  # every clip read from the cache
    assert "0 computed (0 encoder calls)" in caplog.text
    with _EncoderCalls() as calls:
        ckpt = train(_tc(root, tmp_path / "gc", gradient_checkpointing=True))
    assert calls.n == 3
    layer = ckpt.model.vlm.qwen.model.language_model.layers[0]
    assert layer.gradient_checkpointing and ckpt.model.predictor.gradient_checkpointing
    assert ckpt.model.action_head.model.gradient_checkpointing
    for run in (first, second, ckpt):
        for got, want in zip(run.history, plain.history, strict=True):
            for k in ("act", "wrist", "total"):
                assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-6), (k, got, want)


def test_cache_is_invalidated_by_new_encoder_weights_and_changed_dataset_files(root, tmp_path, caplog):
    ds_root = tmp_path / "ds"
    shutil.copytree(root, ds_root)
    torch.manual_seed(0)
    model = W2VLA.from_preset("tiny").train()
    ds = W2VLADataset(ds_root, model.cfg, CAMERAS)
    samples = [0, 7]
    batch = collate([ds[i] for i in samples])

    def losses(cache: WristLatentCache | None) -> tuple[float, int]:
        with _EncoderCalls() as calls:
            torch.manual_seed(1)
            src = None if cache is None else cache.source(samples, batch)
            out = model(batch, generator=torch.Generator().manual_seed(3), wrist_latents=src)
        return float(out["total"].detach()), calls.n

    def cache() -> WristLatentCache:
        return WristLatentCache(
            tmp_path / "cache", encoder=model.wrist_encoder, dataset=ds, precision="no", device_type="cpu"
        )

    uncached, _ = losses(None)
    c1 = cache()
    assert losses(c1) == (pytest.approx(uncached, rel=1e-6), 1) and c1.misses == 4  # 2 samples x (history, future)
    c2 = cache()
    assert c2.dir == c1.dir and losses(c2) == (pytest.approx(uncached, rel=1e-6), 0) and c2.hits == 4

    # New encoder weights: a new key, the encoder runs again and the loss follows the new weights.
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in model.wrist_encoder.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    new_uncached, _ = losses(None)
    assert new_uncached != pytest.approx(uncached, rel=1e-6)
    c3 = cache()
    assert c3.dir.parent != c1.dir.parent
    assert losses(c3) == (pytest.approx(new_uncached, rel=1e-6), 1)

    # A dataset file rewritten (its mtime moves): a new dataset key, the clips are encoded again.
    data_file = next(p for p in sorted(ds_root.rglob("*")) if p.is_file() and p.parts[-3:-2] != ("meta",))
    st = data_file.stat()
    os.utime(data_file, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    c4 = cache()
    assert c4.dir.parent == c3.dir.parent and c4.dir != c3.dir
    assert losses(c4) == (pytest.approx(new_uncached, rel=1e-6), 1)
    # CoT annotations and stats do not touch frames: the key stays.
    (ds_root / "annotations").mkdir(exist_ok=True)
    (ds_root / "annotations" / "w2cot.parquet").write_bytes(b"not read here")
    assert cache().dir == c4.dir

    # A damaged entry is recomputed, not trusted.
    victim = sorted(c4.dir.rglob("*.pt"))[0]
    victim.write_bytes(b"truncated")
    c5 = cache()
    with caplog.at_level(logging.WARNING, logger="w2vla_core"):
        assert losses(c5) == (pytest.approx(new_uncached, rel=1e-6), 1)
    assert "unreadable" in caplog.text and c5.misses == 1
    assert torch.load(victim, weights_only=True).shape == c5.clip_shape


def test_cli_flags_reach_the_train_config(tmp_path):
    ns = build_parser().parse_args(
        ["--dataset", "D", "--gradient-checkpointing", "--cache-wrist-latents", str(tmp_path / "wc")]
    )
    tc = merged_config(ns)
    assert tc.gradient_checkpointing is True and tc.cache_wrist_latents == str(tmp_path / "wc")
    cfg = tmp_path / "train.json"
    cfg.write_text(json.dumps({"dataset": "D", "gradient_checkpointing": True, "cache_wrist_latents": "C"}))
    tc = merged_config(build_parser().parse_args(["--config", str(cfg)]))
    assert tc.gradient_checkpointing is True and tc.cache_wrist_latents == "C"
    assert TrainConfig().gradient_checkpointing is False and TrainConfig().cache_wrist_latents is None
