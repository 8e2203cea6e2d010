"""`w2vla-train --recipe`: stages chained through init_weights, a finished run is not retrained, a changed run is
refused, the last stage is installed as a servable checkpoint with the recipe's record; the built-in recipe loads;
bad recipes name what is wrong; the random-shift augmentation moves content and keeps clips aligned."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

pytest.importorskip("pyarrow")
pytest.importorskip("accelerate")

from w2vla_core.checkpoint import load_checkpoint
from w2vla_core.config import get_config
from w2vla_core.data.augment import ShiftAugmentedDataset, shift_images
from w2vla_core.data.lerobot_writer import LeRobotWriter, demo_features, write_demo_dataset
from w2vla_core.train import recipe as rc
from w2vla_core.train.cli import main
from w2vla_core.train.trainer import TrainConfig, check_weights_source, train


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("recipe") / "ds", episodes=3, length=[10, 9, 11], fps=15)


def _recipe_file(tmp_path, **base):
    doc = {
        "name": "two-stage",
        "description": "test",
        "base": {"preset": "tiny", "batch_size": 2, "warmup_steps": 1, "log_every": 1, "tensorboard": False, **base},
        "stages": [
            {"name": "first", "first_episodes": 2, "steps": 2, "state_dim": 0},
            {"name": "second", "steps": 2, "lr_scale": 0.5},
        ],
    }
    p = tmp_path / "two.json"
    p.write_text(json.dumps(doc))
    return p


def test_a_recipe_chains_its_stages_installs_the_last_and_does_not_retrain(root, tmp_path):
    recipe = rc.load_recipe(_recipe_file(tmp_path, augment_shift_px=2))
    out = tmp_path / "run"
    cfgs = rc.stage_configs(recipe, root, out, seed=5)
    assert [c.seed for c in cfgs] == [5, 6]
    assert cfgs[0].episodes == [0, 1] and cfgs[1].episodes is None
    assert cfgs[1].init_weights == cfgs[0].out and cfgs[0].init_weights is None
    assert cfgs[1].lr_scale == 0.5 and cfgs[0].state_dim == 0

    lines: list[str] = []
    summary = rc.run_recipe(recipe, root, out, seed=5, overrides={"progress": False}, say=lines.append)
    assert [r["stage"] for r in summary["stages"]] == ["first", "second"]
    assert all(r["cpu_s"] > 0 and r["steps"] == 2 for r in summary["stages"])
    assert "ETA" in lines[1]  # the second stage's line estimates from the first's seconds per step
    ck = load_checkpoint(out)  # the installed checkpoint is servable
    last = load_checkpoint(cfgs[1].out)
    for (k, a), (_, b) in zip(ck.model.state_dict().items(), last.model.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    assert json.loads((out / "recipe.json").read_text())["seed"] == 5

    before = [(p, p.stat().st_mtime_ns) for p in sorted((out / "stages").rglob("model.safetensors"))]
    lines.clear()
    rc.run_recipe(recipe, root, out, seed=5, overrides={"progress": False}, say=lines.append)
    assert sum("done, skipped" in line for line in lines) == 2
    assert before == [(p, p.stat().st_mtime_ns) for p in sorted((out / "stages").rglob("model.safetensors"))]

    with pytest.raises(ValueError, match="another config .*seed"):
        rc.run_recipe(recipe, root, out, seed=6, overrides={"progress": False}, say=lines.append)


def test_a_resumed_stage_counts_its_earlier_runs_and_the_eta_uses_every_stage_done(root, tmp_path):
    recipe = rc.load_recipe(_recipe_file(tmp_path))
    out = tmp_path / "run"
    cfgs = rc.stage_configs(recipe, root, out, seed=5, overrides={"progress": False})
    train(dataclasses.replace(cfgs[0], steps=1))  # the first stage, interrupted after 1 of its 2 steps
    prog_path = Path(cfgs[0].out) / "trainer_state" / "progress.json"
    prog = json.loads(prog_path.read_text())
    prog.update(wall_s=1000.0, cpu_s=900.0)  # as if that run had taken 1,000 s
    prog_path.write_text(json.dumps(prog))

    lines: list[str] = []
    summary = rc.run_recipe(recipe, root, out, seed=5, overrides={"progress": False}, say=lines.append)
    first, second = summary["stages"]
    # the resumed stage's saved step is done, and its recorded 1,000 s price the 3 steps left
    assert "(1 of 4 done, 3 left, ETA 50m00s) resuming at step 1" in lines[0], lines[0]
    assert 1000.0 < first["wall_s"] < 1600.0 and 900.0 < first["cpu_s"] < 1500.0 and first["times_complete"]
    assert summary["cpu_s"] == pytest.approx(first["cpu_s"] + second["cpu_s"], abs=0.2)
    # 2 steps left at the first stage's ~500 s per step, its earlier run included: ETA about 16-20 minutes
    assert re.search(r"ETA 1[6-9]m\d\ds", lines[1]), lines[1]

    shutil.rmtree(cfgs[1].out)  # retrain only the second stage: the skipped first one still gives the ETA
    lines.clear()
    rc.run_recipe(recipe, root, out, seed=5, overrides={"progress": False}, say=lines.append)
    assert "done, skipped" in lines[0] and re.search(r"ETA 1[6-9]m\d\ds", lines[1]), lines


def test_the_cli_runs_a_recipe_and_prints_its_summary(root, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["--recipe", str(_recipe_file(tmp_path)), "--dataset", str(root), "--out", str(out), "--no-progress"])
    assert code == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["recipe"] == "two-stage" and doc["checkpoint"] == str(out)
    assert (out / "model.safetensors").is_file()


def test_the_built_in_recipe_loads_and_bad_recipes_name_the_problem(tmp_path):
    assert "metaworld-pick-place" in rc.list_recipes()
    r = rc.load_recipe("metaworld-pick-place")
    assert [s.name for s in r.stages] == ["vision", "state", "all-data"] and r.total_steps == 27000
    assert r.base["augment_shift_px"] == 4
    # 16-action chunks in every stage (200 ms at 80 Hz: the horizon measured against latency in docs/demo.md)
    cfgs = rc.stage_configs(r, tmp_path / "d", tmp_path / "o")
    assert [c.model["action_head"]["action_horizon"] for c in cfgs] == [16, 16, 16]
    with pytest.raises(ValueError, match="built-in recipe name .*metaworld-pick-place"):
        rc.load_recipe("nope")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"stages": [{"name": "a", "stepz": 3}]}))
    with pytest.raises(ValueError, match=r"stages\[0\].*unknown fields \['stepz'\]"):
        rc.load_recipe(bad)
    bad.write_text(json.dumps({"stages": [{"name": "a", "dataset": "/x"}]}))
    with pytest.raises(ValueError, match="set by the runner"):
        rc.load_recipe(bad)


def test_every_seed_trains_against_the_shipped_frozen_wrist_encoder_and_its_checkpoints_store_it(root, tmp_path):
    # The tiny preset's wrist encoder is random and frozen: without a shipped file each seed drew its own, where the
    # paper-size model loads the same V-JEPA 2.1 weights in every run.
    from safetensors.torch import load_file

    shipped = (rc.RECIPE_DIR / "tiny-wrist-encoder.pt").resolve()
    r = rc.load_recipe("metaworld-pick-place")
    for seed in (1, 2):
        cfgs = rc.stage_configs(r, tmp_path / "d", tmp_path / "o", seed=seed)
        assert {c.wrist_init for c in cfgs} == {str(shipped)} and {c.wrist_checkpoint for c in cfgs} == {None}
    # an explicit wrist source replaces the recipe's
    replaced = rc.stage_configs(r, tmp_path / "d", tmp_path / "o", overrides={"wrist_checkpoint": "x"})
    assert {(c.wrist_init, c.wrist_checkpoint) for c in replaced} == {(None, "x")}
    # the file is the bundled checkpoint's encoder (the recipe's seed 0 drew it), so seed 0 trains as before
    prefix = "wrist_encoder.encoder."
    bundled = load_file(str(Path(__file__).resolve().parents[2] / "w2vla_sim/assets/tiny/model.safetensors"))
    file_sd = torch.load(shipped, weights_only=True)["ema_encoder"]
    assert file_sd.keys() == {k[len(prefix) :] for k in bundled if k.startswith(prefix)}
    for k, v in file_sd.items():
        assert torch.equal(v, bundled[prefix + k]), k

    # two seeds of a recipe naming the file: the same encoder, stored in every checkpoint, which then loads
    # without the file (the shipped one would not be on a robot's server)
    enc = tmp_path / "enc.pt"
    shutil.copyfile(shipped, enc)
    recipe = rc.load_recipe(_recipe_file(tmp_path, wrist_init=str(enc)))
    for seed in (1, 2):
        out = tmp_path / f"run{seed}"
        rc.run_recipe(recipe, root, out, seed=seed, overrides={"progress": False}, say=lambda _line: None)
        for folder in (out / "stages" / "1-first", out):
            saved = load_file(str(folder / "model.safetensors"))
            for k, v in file_sd.items():
                assert torch.equal(saved[prefix + k], v), (folder, k)
    enc.unlink()
    ck = load_checkpoint(tmp_path / "run2")
    assert ck.model.cfg.wrist_encoder.checkpoint is None
    for k, v in ck.model.wrist_encoder.encoder.state_dict().items():
        assert torch.equal(v, file_sd[k]), k


def test_a_finished_stage_is_matched_by_its_input_files_content_and_its_place_in_the_run(root, tmp_path):
    # Its marker used to compare absolute paths: a run folder that moved, or the package's encoder file installed
    # elsewhere, was refused as "another config" though it trains the same.
    enc = tmp_path / "a" / "enc.pt"
    enc.parent.mkdir()
    shutil.copyfile(rc.RECIPE_DIR / "tiny-wrist-encoder.pt", enc)
    quiet = {"progress": False}
    rc.run_recipe(rc.load_recipe(_recipe_file(tmp_path, wrist_init=str(enc))), root, tmp_path / "run", overrides=quiet)
    shutil.move(tmp_path / "run", tmp_path / "moved")
    moved_enc = tmp_path / "b" / "enc.pt"
    moved_enc.parent.mkdir()
    shutil.move(enc, moved_enc)
    recipe = rc.load_recipe(_recipe_file(tmp_path, wrist_init=str(moved_enc)))
    lines: list[str] = []
    rc.run_recipe(recipe, root, tmp_path / "moved", overrides=quiet, say=lines.append)
    assert sum("done, skipped" in line for line in lines) == 2, lines

    sd = torch.load(moved_enc, weights_only=True)
    k = next(iter(sd["ema_encoder"]))
    sd["ema_encoder"][k] = sd["ema_encoder"][k] + 1.0  # same path, other weights: not the stage that was trained
    torch.save(sd, moved_enc)
    with pytest.raises(ValueError, match=r"another config \(fields \['wrist_init'\] differ\)"):
        rc.run_recipe(recipe, root, tmp_path / "moved", overrides=quiet, say=lines.append)


def test_wrist_init_names_its_problems():
    with pytest.raises(ValueError, match="train.wrist_init: .*one source"):
        TrainConfig(dataset="d", wrist_init="a.pt", wrist_checkpoint="b.pt")
    with pytest.raises(FileNotFoundError, match="train.wrist_init: .*does not exist"):
        check_weights_source(TrainConfig(dataset="d", wrist_init="/nonexistent/enc.pt"))
    shipped = str(rc.RECIPE_DIR / "tiny-wrist-encoder.pt")
    other = {"wrist_encoder": {"checkpoint": shipped}}  # e.g. from a --model-config that records one
    with pytest.raises(ValueError, match="train.wrist_init: expected no wrist_encoder.checkpoint"):
        check_weights_source(TrainConfig(dataset="d", wrist_init=shipped, model=other))


def test_a_recipe_files_relative_input_paths_are_relative_to_its_folder(tmp_path, monkeypatch):
    folder = tmp_path / "recipes"
    folder.mkdir()
    doc = {
        "name": "paths",
        "base": {"preset": "tiny", "wrist_checkpoint": "enc.pt", "cot_labels": "/abs/labels"},
        "stages": [{"name": "a", "steps": 1, "vlm_path": "../qwen", "model_config": "~/cfg.json"}],
    }
    (folder / "r.json").write_text(json.dumps(doc))
    monkeypatch.chdir(tmp_path)  # not the recipe's folder: the paths must not follow the working directory
    (cfg,) = rc.stage_configs(rc.load_recipe(folder / "r.json"), tmp_path / "d", tmp_path / "o")
    assert cfg.wrist_checkpoint == str((folder / "enc.pt").resolve())
    assert cfg.vlm_path == str((tmp_path / "qwen").resolve())
    assert cfg.cot_labels == "/abs/labels"
    assert cfg.model_config == str(Path("~/cfg.json").expanduser())


def test_shift_moves_content_and_keeps_clip_frames_aligned():
    x = torch.zeros(1, 3, 8, 8)
    x[0, :, 3, 4] = 1.0
    x[0, :, :, 0] = 0.5
    y = shift_images(x, 2, 1, -2)  # content moves by (-1, +2)
    assert y[0, 0, 2, 6] == 1.0 and y[0, 0, 3, 4] == 0.0
    assert torch.all(y[0, 0, :, 0:3] == 0.5)  # the border replicated into the gap
    assert torch.equal(shift_images(x, 2, 0, 0), x)
    clip = torch.rand(3, 4, 3, 8, 8)
    z = shift_images(clip, 2, 1, 1)
    for f in range(4):
        assert torch.equal(z[:, f], shift_images(clip[:, f], 2, 1, 1))


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    """Two episodes of random images (the demo dataset's frames are uniform, which a shift leaves unchanged)."""
    rng = np.random.default_rng(0)
    w = LeRobotWriter(
        tmp_path_factory.mktemp("tex") / "ds", fps=10.0, features=demo_features(32, 32, 4, 4, ("main", "wrist"), False)
    )
    for _ in range(2):
        t = 8
        frames = {
            f"observation.images.{c}": rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8) for c in ("main", "wrist")
        }
        frames["observation.state"] = rng.normal(size=(t, 4)).astype(np.float32)
        frames["action"] = rng.normal(size=(t, 4)).astype(np.float32)
        w.add_episode(frames, "pick up the red cube")
    return w.finalize()


def test_the_augmented_dataset_shifts_views_and_wrist_clips_together(textured):
    root = textured
    cfg = get_config("tiny")
    cams = {"main": "observation.images.main", "wrist": "observation.images.wrist"}
    plain = ShiftAugmentedDataset(root, cfg, camera_map=cams, shift_px=0)
    torch.manual_seed(0)
    aug = ShiftAugmentedDataset(root, cfg, camera_map=cams, shift_px=3)
    changed = 0
    for i in range(4):
        a, b = aug[i], plain[i]
        for key in ("wrist_history", "wrist_future"):
            assert a[key]["wrist"].shape == b[key]["wrist"].shape
        changed += int(not torch.equal(a["images"]["main"], b["images"]["main"]))
    assert changed >= 2  # a zero shift (1 in 49 per view) cannot explain unchanged samples
    with pytest.raises(ValueError, match="augment_shift_px: expected an int >= 0"):
        ShiftAugmentedDataset(root, cfg, camera_map=cams, shift_px=-1)


@pytest.mark.parametrize(
    "flags",
    [
        ["--set", "action_head.action_horizon=8"],
        ["--config", "train.json"],
        ["--ckpt", "runs/x"],
        ["--eval-episodes", "1-2"],
        ["--print-config"],
    ],
)
def test_flags_a_recipe_would_drop_are_refused_by_name(flags, tmp_path, capsys):
    """--recipe left --set and --config out of its overrides (they are CLI-only keys) without a word, so a stage ran
    with another model than the command line asked for. They are refused, naming the flag, before anything runs."""
    argv = ["--recipe", "metaworld-pick-place", "--dataset", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]
    assert main(argv + flags) == 2
    err = capsys.readouterr().err
    assert f"--recipe: {flags[0]} do not apply to a recipe" in err
    assert not (tmp_path / "o").exists()


def test_the_pick_place_recipe_ends_with_a_checkpoint_that_samples_from_the_zero_chunk_in_2_steps(tmp_path):
    cfgs = rc.stage_configs(rc.load_recipe("metaworld-pick-place"), tmp_path / "d", tmp_path / "o")
    scales = [c.model.get("action_head", {}).get("inference_noise_scale", 1.0) for c in cfgs]
    assert scales == [1.0, 1.0, 0.0]  # inference only: the stages train the same; the last one's config ships
    steps = [c.model.get("action_head", {}).get("num_inference_steps") for c in cfgs]
    assert steps == [None, None, 2]  # 2 Euler steps from the zero chunk (docs/demo.md has the measurement)
    assert [c.model["action_head"]["action_horizon"] for c in cfgs] == [16, 16, 16]


def test_the_mt10_recipe_starts_from_the_bundled_checkpoint_and_init_weights_replaces_it(tmp_path):
    r = rc.load_recipe("metaworld-mt10")
    bundled = Path(rc.__file__).resolve().parents[2] / "w2vla_sim" / "assets" / "tiny"
    assert r.init == str(bundled) and (bundled / "model.safetensors").is_file()
    (cfg,) = rc.stage_configs(r, tmp_path / "d", tmp_path / "o")
    assert cfg.init_weights == str(bundled) and cfg.state_dim == 4 and cfg.lr_scale == 0.5
    assert cfg.model["action_head"]["action_horizon"] == 16  # the bundled checkpoint's horizon
    (cfg,) = rc.stage_configs(r, tmp_path / "d", tmp_path / "o", overrides={"init_weights": "/elsewhere"})
    assert cfg.init_weights == "/elsewhere"
    assert "starts from: " + str(bundled) in rc.describe(["metaworld-mt10"])

    doc = json.loads(_recipe_file(tmp_path).read_text())
    folder = tmp_path / "recipes"
    folder.mkdir()
    (folder / "r.json").write_text(json.dumps({**doc, "init": "../start"}))
    cfgs = rc.stage_configs(rc.load_recipe(folder / "r.json"), tmp_path / "d", tmp_path / "o")
    # relative to the recipe's folder; only the first stage starts from it, the second from the first
    assert cfgs[0].init_weights == str((tmp_path / "start").resolve()) and cfgs[1].init_weights == cfgs[0].out
    (folder / "r.json").write_text(json.dumps({**doc, "init": 3}))
    with pytest.raises(ValueError, match="init: expected a checkpoint folder path, got 3"):
        rc.load_recipe(folder / "r.json")


def test_a_recipes_first_stage_trains_from_its_init_weights(root, tmp_path):
    bundled = Path(rc.__file__).resolve().parents[2] / "w2vla_sim" / "assets" / "tiny"
    doc = json.loads(_recipe_file(tmp_path).read_text())
    doc["stages"] = [{"name": "only", "steps": 1}]
    runs = {}
    for name, init in [("from-bundled", str(bundled)), ("random", None)]:
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps({**doc, **({"init": init} if init else {})}))
        rc.run_recipe(rc.load_recipe(p), root, tmp_path / name, overrides={"progress": False}, say=lambda _: None)
        runs[name] = load_checkpoint(tmp_path / name).model.state_dict()
    start = load_checkpoint(bundled).model.state_dict()
    # a trained tensor of the language model: one AdamW step moves it by about the learning rate from where it began
    names = [k for k in start if k.startswith("vlm.") and k.endswith("weight") and start[k].ndim == 2]
    assert names
    for k in names[:5]:
        assert (runs["from-bundled"][k] - start[k]).abs().max() < 5e-3, k
        assert (runs["random"][k] - start[k]).abs().max() > 5e-2, k

    # The finished stage is matched by the init checkpoint's weights, not its path: a copy elsewhere (another
    # install of the package) is the same start; changed weights at that path are another start.
    copy = tmp_path / "copy"
    shutil.copytree(bundled, copy)
    p = tmp_path / "from-copy.json"
    p.write_text(json.dumps({**doc, "init": str(copy)}))
    lines: list[str] = []
    rc.run_recipe(rc.load_recipe(p), root, tmp_path / "from-bundled", overrides={"progress": False}, say=lines.append)
    assert any("done, skipped" in line for line in lines)
    tensors = load_file(copy / "model.safetensors")
    tensors[names[0]] = tensors[names[0]] + 1.0
    save_file(tensors, copy / "model.safetensors")
    with pytest.raises(ValueError, match=r"another config \(fields \['init_weights'\] differ"):
        rc.run_recipe(rc.load_recipe(p), root, tmp_path / "from-bundled", overrides={"progress": False}, say=print)
