"""w2vla-train end to end on a tiny LeRobot dataset: the CLI's JSON line, the checkpoint the server loads (and its
predictions), CoT on/off, resume = uninterrupted run, the wrist-predictor evaluation."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("accelerate")

from w2vla_core.checkpoint import load_checkpoint
from w2vla_core.data.dataset import COT_PATH, W2VLADataset, collate
from w2vla_core.data.lerobot_writer import write_demo_dataset
from w2vla_core.train.cli import build_parser, main, merged_config
from w2vla_core.train.eval import evaluate_wrist
from w2vla_core.train.trainer import TrainConfig, train

CAMS = "main=observation.images.main,wrist=observation.images.wrist"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("train") / "ds", episodes=3, length=[12, 9, 14], fps=15)


def _tc(root, out, **kw) -> TrainConfig:
    base = {
        "dataset": str(root),
        "out": str(out),
        "steps": 4,
        "batch_size": 2,
        "warmup_steps": 2,
        "log_every": 2,
        "progress": False,
        "tensorboard": False,
        "camera_map": {"main": "observation.images.main", "wrist": "observation.images.wrist"},
    }
    return TrainConfig(**(base | kw))


def test_cli_trains_and_the_checkpoint_loads_and_predicts(root, tmp_path, capsys, caplog):
    out = tmp_path / "run"
    with caplog.at_level(logging.WARNING):
        rc = main(
            [
                "--preset",
                "tiny",
                "--dataset",
                str(root),
                "--out",
                str(out),
                "--steps",
                "3",
                "--batch-size",
                "2",
                "--warmup",
                "1",
                "--log-every",
                "2",
                "--camera-map",
                CAMS,
                "--val-episodes",
                "1",
                "--no-progress",
                "--no-tensorboard",
                "--seed",
                "1",
            ]
        )
    assert rc == 0
    assert "lambda_cot = 0" in caplog.text  # no annotations -> no CoT loss, and it says so
    last = capsys.readouterr().out.strip().splitlines()[-1]
    doc = json.loads(last)
    assert {"act", "wrist", "cot", "total", "checkpoint", "steps"} <= set(doc)
    assert doc["steps"] == 3 and doc["checkpoint"] == str(out) and doc["cot"] == 0 and doc["lambda_cot"] == 0
    assert all(np.isfinite(doc[k]) for k in ("act", "wrist", "total"))
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 3] and "lr/action_head" in rows[0] and "samples_per_s" in rows[0]
    assert (out / "trainer_state" / "progress.json").is_file()

    ck = load_checkpoint(out)
    cfg = ck.model.cfg
    assert cfg.control_hz == 15.0 and cfg.loss.lambda_cot == 0.0 and cfg.action_head.action_dim == 4
    assert set(ck.normalizers) == {"action", "state"}
    assert ck.extra["step"] == 3 and ck.extra["camera_map"]["wrist"] == "observation.images.wrist"
    assert ck.extra["fps"] == 15 and ck.extra["val_episodes"] == [2] and ck.extra["train_episodes"] == [0, 1]
    ds = W2VLADataset(root, cfg, ck.extra["camera_map"], normalizers=ck.normalizers, episodes=[2])
    batch = collate([ds[0], ds[13]])
    batch.actions = batch.action_mask = batch.wrist_future = batch.cot = None
    chunk = ck.model.predict_chunk(batch, generator=torch.Generator().manual_seed(0))  # (2, H_a, A) normalized
    assert chunk.shape == (2, 8, 4) and torch.isfinite(chunk).all()
    raw = ck.normalizers["action"].unnormalize_torch(chunk)
    assert torch.isfinite(raw).all()


def test_config_file_and_flags_merge(root, tmp_path):
    f = tmp_path / "train.json"
    f.write_text(
        json.dumps(
            {
                "dataset": str(root),
                "steps": 7,
                "batch_size": 3,
                "model": {"history_stride": 2},
                "optim": {"lr_vlm": 2e-5},
                "camera_map": CAMS,
            }
        )
    )
    ns = build_parser().parse_args(["--config", str(f), "--steps", "9", "--set", "action_head.state_dim=0"])
    tc = merged_config(ns)
    assert (tc.steps, tc.batch_size, tc.dataset) == (9, 3, str(root))
    assert tc.model == {"history_stride": 2, "action_head": {"state_dim": 0}}
    assert tc.camera_map["main"] == "observation.images.main" and tc.optim_config().lr_vlm == 2e-5
    with pytest.raises(ValueError, match="unknown fields"):
        TrainConfig.from_dict({"stepz": 3})
    help_text = build_parser().format_help()
    for flag in (
        "--batch-size",
        "--lr-scale",
        "--warmup",
        "--seed",
        "--workers",
        "--save-every",
        "--log-every",
        "--resume",
        "--camera-map",
        "--lambda-cot",
        "--lambda-wrist",
        "--device",
        "--mixed-precision",
    ):
        assert flag in help_text


def test_resume_gives_the_same_losses(root, tmp_path):
    kw = {"schedule_steps": 6, "seed": 5, "log_every": 1}
    full = train(_tc(root, tmp_path / "full", steps=6, **kw))
    half = tmp_path / "half"
    first = train(_tc(root, half, steps=3, **kw))
    rest = train(_tc(root, half, steps=6, resume="auto", **kw))
    assert [r["step"] for r in rest.history] == [4, 5, 6]
    assert [r["total"] for r in first.history] == [r["total"] for r in full.history[:3]]
    for a, b in zip(rest.history, full.history[3:], strict=True):
        for k in ("act", "wrist", "total"):
            assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-7), (a, b)
    sa, sb = rest.model.state_dict(), full.model.state_dict()
    assert all(torch.allclose(sa[k], sb[k], atol=1e-6) for k in sb)
    assert json.loads((half / "trainer_state" / "progress.json").read_text())["step"] == 6


def test_a_resumed_run_adds_the_time_its_saved_state_records(root, tmp_path, caplog):
    first = train(_tc(root, tmp_path, steps=1, seed=5))
    prog_path = tmp_path / "trainer_state" / "progress.json"
    prog = json.loads(prog_path.read_text())
    assert first.totals_complete and first.total_cpu_s > 0 and prog["cpu_s"] > 0 and prog["wall_s"] > 0
    prog.update(wall_s=5000.0, cpu_s=4000.0)  # as if the run before the interruption had taken that long
    prog_path.write_text(json.dumps(prog))
    rest = train(_tc(root, tmp_path, steps=2, seed=5, resume="auto"))
    assert rest.totals_complete
    assert 5000.0 + rest.wall_s <= rest.total_wall_s < 5000.0 + 600 and 4000.0 < rest.total_cpu_s < 4000.0 + 600
    saved = json.loads(prog_path.read_text())
    assert saved["step"] == 2 and saved["wall_s"] >= 5000.0 + rest.wall_s and saved["cpu_s"] > 4000.0

    for k in ("wall_s", "cpu_s"):  # a state saved before time was recorded: totals count from the resume
        saved.pop(k)
    prog_path.write_text(json.dumps(saved))
    with caplog.at_level(logging.WARNING, logger="w2vla_core.train.trainer"):
        again = train(_tc(root, tmp_path, steps=3, seed=5, resume="auto"))
    assert not again.totals_complete and again.total_wall_s < 5000.0
    assert any("records no wall/CPU seconds" in r.getMessage() for r in caplog.records)


def test_init_weights_fine_tunes_a_stateless_checkpoint_with_state(root, tmp_path):
    src = train(_tc(root, tmp_path / "src", steps=2, state_dim=0, seed=3))
    assert src.model_config.action_head.state_dim == 0
    tiny_lr = {"lr_scale": 1e-9, "warmup_steps": 0, "min_lr": 0.0, "min_lr_mode": "absolute", "grad_clip": 0.0}
    ft = train(_tc(root, tmp_path / "ft", steps=1, state_dim=4, seed=4, init_weights=str(tmp_path / "src"), **tiny_lr))
    fresh = train(_tc(root, tmp_path / "fresh", steps=1, state_dim=4, seed=4, **tiny_lr))
    s_src, s_ft, s_fresh = src.model.state_dict(), ft.model.state_dict(), fresh.model.state_dict()
    shared = [k for k in s_src if not k.startswith("action_head.state_encoder.")]
    assert shared and all(k in s_ft for k in shared)
    # Every tensor of the source carried over (one step at a vanishing LR moves nothing measurable) ...
    assert all(torch.allclose(s_ft[k], s_src[k], atol=1e-6) for k in shared)
    assert not all(torch.allclose(s_fresh[k], s_src[k], atol=1e-6) for k in shared)  # ... which a fresh init does not
    # ... and the state encoder, which the stateless source lacks, is new.
    assert any(k.startswith("action_head.state_encoder.") for k in s_ft)
    assert json.loads((tmp_path / "ft" / "config.json").read_text())["extra"]["train_config"]["init_weights"] == str(
        tmp_path / "src"
    )


def test_init_weights_reports_and_refuses(root, tmp_path):
    from safetensors.torch import save_file

    from w2vla_core.checkpoint import init_weights
    from w2vla_core.model import W2VLA

    train(_tc(root, tmp_path / "src", steps=1, state_dim=0))
    model = W2VLA.from_preset("tiny")  # state_dim 4: one state encoder more than the source
    rep = init_weights(model, tmp_path / "src")
    assert rep.loaded and not rep.unexpected
    assert rep.missing and all(k.startswith("action_head.state_encoder.") for k in rep.missing)
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        init_weights(model, tmp_path / "nowhere")
    save_file({"not.a.w2vla.tensor": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="no tensor"):
        init_weights(model, tmp_path / "other.safetensors")


def test_cot_annotations_turn_the_cot_loss_on(root, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    ann = tmp_path / "ann"
    shutil.copytree(root, ann)
    (ann / COT_PATH).parent.mkdir(parents=True)
    n = 12 + 9 + 14
    eps = [0] * 12 + [1] * 9 + [2] * 14
    frames = list(range(12)) + list(range(9)) + list(range(14))
    pq.write_table(
        pa.table(
            {
                "episode_index": eps,
                "frame_index": frames,
                "cot": ["Subtask: reach the cube. Reasoning: it is ahead. Wrist: open, approaching."] * n,
            }
        ),
        str(ann / COT_PATH),
    )
    res = train(_tc(ann, tmp_path / "cot", steps=2, log_every=1))
    assert res.model_config.loss.lambda_cot == pytest.approx(0.1)
    assert all(r["cot"] > 0 for r in res.history)


def test_cli_trains_on_official_cot_labels(root, tmp_path, capsys):
    """w2vla-train --cot-labels DIR: the official W2-VLA-CoT npz files (DIR/<dataset folder>/episode_XXXXXX.npz)."""
    labels = tmp_path / "W2-VLA-CoT"
    (labels / root.name).mkdir(parents=True)
    for ep, n in enumerate([12, 9, 14]):
        np.savez(
            labels / root.name / f"episode_{ep:06d}.npz",
            num_frames=np.int64(n),
            episode_index=np.int64(ep),
            cot_train_text=np.array([f"Subtask: reach {j}.\nReasoning: ahead.\nWrist: open." for j in range(n)]),
        )
    out = tmp_path / "official_cot"
    rc = main(
        [
            "--preset",
            "tiny",
            "--dataset",
            str(root),
            "--out",
            str(out),
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--warmup",
            "1",
            "--log-every",
            "1",
            "--camera-map",
            CAMS,
            "--cot-labels",
            str(labels),
            "--no-progress",
            "--no-tensorboard",
        ]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["steps"] == 2 and doc["lambda_cot"] == pytest.approx(0.1) and doc["cot"] > 0
    assert load_checkpoint(out).extra["train_config"]["cot_labels"] == str(labels)
    np.savez(
        labels / root.name / "episode_000001.npz",
        num_frames=np.int64(8),
        cot_train_text=np.array(["Subtask: x.\nReasoning: y.\nWrist: z."] * 8),
    )
    with pytest.raises(ValueError, match="episode 1 .*num_frames = 8 but the LeRobot episode has 9 frames"):
        train(_tc(root, tmp_path / "bad", steps=1, cot_labels=str(labels)))


def test_evaluate_wrist_against_copy_baseline(tmp_path):
    from w2vla_core.config import get_config
    from w2vla_core.model import W2VLA

    cfg = get_config("tiny")
    static = write_demo_dataset(tmp_path / "static", episodes=1, length=10, static_cameras=("wrist",))
    torch.manual_seed(0)
    model = W2VLA(cfg)
    ds = W2VLADataset(static, cfg, {"main": "observation.images.main", "wrist": "observation.images.wrist"})
    ev = evaluate_wrist(model, ds, batch_size=4, max_samples=6)
    assert ev["samples"] == 6 and ev["copy_mse"] == pytest.approx(0.0, abs=1e-10)  # a still wrist: copying is exact
    assert ev["copy_cos"] == pytest.approx(1.0, abs=1e-5) and ev["predictor_mse"] > 0
    assert set(ev) >= {"predictor_mse", "predictor_cos", "copy_mse", "copy_cos", "mse_ratio"}
