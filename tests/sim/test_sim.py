"""Meta-World adapter, layouts, registry and ``w2vla-sim record`` (CPU, EGL offscreen, a few seconds).

MUJOCO_GL=egl python -m pytest tests/sim/test_sim.py -q
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("metaworld")
mujoco = pytest.importorskip("mujoco")

from w2vla_sim.envs import list_envs, make_env
from w2vla_sim.layouts import TRAIN_SEED_BASE, eval_seeds, layout_seed, layout_seeds, load_used_seeds, split_of_seed
from w2vla_sim.metaworld_env import MetaWorldEnv, fixed_layouts, instruction_for
from w2vla_sim.record import record, run_expert_episode

SIZE = 48


class StandInWriter:
    """Minimal stand-in with the LeRobotWriter API (root, fps, features, robot_type, use_videos)."""

    instances: ClassVar[list[StandInWriter]] = []

    def __init__(self, root, *, fps, features, robot_type="unknown", use_videos=False):
        self.root, self.fps, self.features = root, fps, features
        self.robot_type, self.use_videos = robot_type, use_videos
        self.episodes: list[tuple[dict[str, np.ndarray], str]] = []
        self.finalized = False
        StandInWriter.instances.append(self)

    def add_episode(self, frames, task):
        assert not self.finalized
        assert set(frames) == set(self.features), (sorted(frames), sorted(self.features))
        self.episodes.append((frames, task))
        return len(self.episodes) - 1

    def finalize(self):
        self.finalized = True
        return self.root


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv("pick-place-v3", size=SIZE)
    yield e
    e.close()


# ---------------------------------------------------------------- adapter


def test_reset_step_shapes_and_dtypes(env):
    obs = env.reset(layout_seed("train", 0))
    assert set(obs) == {"images", "state", "prompt"}
    assert set(obs["images"]) == {"main", "wrist"}
    for img in obs["images"].values():
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.flags["C_CONTIGUOUS"]
        assert img.std() > 1.0  # a real picture, not a blank buffer
    assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
    np.testing.assert_allclose(obs["state"], env.raw_obs[:4].astype(np.float32))
    assert obs["prompt"] == "pick up the puck and place it at the goal"
    out = env.step(np.array([0.5, 0.0, 0.0, -1.0]))
    obs2, reward, terminated, truncated, info = out
    assert isinstance(reward, float) and isinstance(info["success"], bool)
    assert terminated is False and truncated is False and env.steps == 1
    assert obs2["state"][0] > obs["state"][0]  # +x moved the hand
    with pytest.raises(ValueError, match="4 values"):
        env.step(np.zeros(3))


def test_spec(env):
    s = env.spec
    assert s.name == "metaworld/pick-place-v3" and s.fps == pytest.approx(80.0)
    assert s.views == ("main", "wrist") and s.wrist_views == ("wrist",) and s.image_size == (SIZE, SIZE)
    assert s.state_dim == 4 and s.action_dim == 4 and s.robot_type == "sawyer" and s.max_episode_steps == 500
    feats = s.lerobot_features()
    assert feats["observation.images.main"] == {
        "dtype": "image",
        "shape": [SIZE, SIZE, 3],
        "names": ["height", "width", "channels"],
    }
    assert feats["observation.state"]["shape"] == [4] and feats["action"]["dtype"] == "float32"


def test_main_view_upright_and_wrist_unflipped(env):
    obs = env.reset(layout_seed("train", 1))
    data = env.unwrapped.data
    raw_corner = env.renderer.render(data, "corner", flip=False)
    raw_wrist = env.renderer.render(data, "gripperPOV", flip=False)
    np.testing.assert_array_equal(obs["images"]["main"], np.flipud(raw_corner))
    np.testing.assert_array_equal(obs["images"]["wrist"], raw_wrist)
    assert not np.array_equal(raw_corner, np.flipud(raw_corner))
    # Why the flip: the `corner` camera is mounted upside-down (its image-up axis points down in the world),
    # while `gripperPOV`'s points up, so only the main view needs flipping for world-up to be image-up.
    model = env.unwrapped.model
    up_z = {
        c: data.cam_xmat[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c)].reshape(3, 3)[2, 1]
        for c in ("corner", "gripperPOV")
    }
    assert up_z["corner"] < -0.5 and up_z["gripperPOV"] > 0.0
    assert env.flip_main is True


def test_fast_render_settings_applied(env):
    env.reset(layout_seed("train", 0))
    model = env.unwrapped.model
    assert model.nlight > 0 and int(np.sum(model.light_castshadow)) == 0
    assert model.vis.quality.offsamples == 0
    flags = env.renderer.scene.flags
    assert flags[mujoco.mjtRndFlag.mjRND_SHADOW] == 0 and flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0


def test_no_render_mode(env):
    e = MetaWorldEnv("reach-v3", render=False)
    try:
        obs = e.reset(layout_seed("train", 0))
        assert obs["images"] == {} and obs["prompt"] == "reach the goal position"
    finally:
        e.close()


def test_expert_solves_pick_place_on_train_layout():
    e = MetaWorldEnv("pick-place-v3", render=False)
    try:
        res = run_expert_episode(e, e.make_expert(), layout_seed("train", 0), tail=3, keep_frames=False)
    finally:
        e.close()
    assert res.success and res.success_step is not None and res.success_step < 200  # ~53 steps
    assert res.steps == res.success_step + 3


# ---------------------------------------------------------------- layouts


def test_train_and_eval_seeds_disjoint():
    train, ev = set(layout_seeds("train", 5000)), set(layout_seeds("eval", TRAIN_SEED_BASE))
    assert not train & ev and min(train) == TRAIN_SEED_BASE and max(ev) == TRAIN_SEED_BASE - 1
    assert split_of_seed(0) == "eval" and split_of_seed(TRAIN_SEED_BASE) == "train"
    with pytest.raises(ValueError, match="eval layout index"):
        layout_seed("eval", TRAIN_SEED_BASE)
    assert eval_seeds(3, exclude=[1]) == [0, 2, 3]


def test_eval_layouts_fresh_and_disjoint_from_train(env):
    def layouts(seeds):
        out = []
        for s in seeds:
            env.reset(s)
            out.append(env.layout)
        return np.stack(out)

    ev = layouts(layout_seeds("eval", 20))
    tr = layouts(layout_seeds("train", 20))
    fixed = fixed_layouts("pick-place-v3", seed=0)  # what gym.make("Meta-World/MT1", seed=0) cycles through
    assert fixed.shape == (50, 6)

    def min_dist(a, b):
        return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))

    assert min_dist(ev, fixed) > 1e-4 and min_dist(tr, fixed) > 1e-4 and min_dist(ev, tr) > 1e-4
    assert len(np.unique(ev.round(6), axis=0)) == 20  # every seed a different layout
    np.testing.assert_array_equal(layouts([7]), layouts([7]))  # a seed always gives the same layout
    # Layouts stay inside Meta-World's ranges for pick-place (object x,y; goal x,y,z).
    assert np.all((ev[:, 0] >= -0.1) & (ev[:, 0] <= 0.1) & (ev[:, 1] >= 0.6) & (ev[:, 1] <= 0.7))
    assert np.all((ev[:, 5] >= 0.05) & (ev[:, 5] <= 0.3))


# ---------------------------------------------------------------- registry, instructions


def test_make_env_and_did_you_mean():
    assert "metaworld/pick-place-v3" in list_envs() and "aloha/transfer-cube" in list_envs()
    with pytest.raises(ValueError, match="did you mean 'metaworld/pick-place-v3'"):
        make_env("metaworld/pick-plce-v3")
    with pytest.raises(ValueError, match="did you mean 'metaworld/pick-place-v3'"):
        make_env("pick-place-v3")
    with pytest.raises(ValueError, match="did you mean 'aloha/transfer-cube'"):
        make_env("aloha/transfer_cube")
    with pytest.raises(ValueError, match="unknown name"):
        make_env("zzz")
    e = make_env("metaworld/push-v3", size=32)
    try:
        assert isinstance(e, MetaWorldEnv) and e.spec.image_size == (32, 32)
    finally:
        e.close()


def test_instructions():
    from metaworld import env_dict

    for task in env_dict.MT10_V3:
        text = instruction_for(task)
        assert text and "-v3" not in text
    assert instruction_for("pick-place-v3") == "pick up the puck and place it at the goal"


# ---------------------------------------------------------------- record


def test_record_two_episodes_with_stand_in_writer(tmp_path):
    StandInWriter.instances.clear()
    out = tmp_path / "ds"
    summary = record(
        "metaworld/pick-place-v3", 2, out, size=32, seed=0, tail=2, progress=False, writer_factory=StandInWriter
    )
    (w,) = StandInWriter.instances
    assert w.finalized and w.fps == pytest.approx(80.0) and w.robot_type == "sawyer" and w.use_videos is False
    assert set(w.features) == {"observation.images.main", "observation.images.wrist", "observation.state", "action"}
    assert len(w.episodes) == 2
    doc = json.loads((out / "meta" / "w2vla_layouts.json").read_text())
    assert doc["seeds"] == [TRAIN_SEED_BASE, TRAIN_SEED_BASE + 1] and doc["failed_seeds"] == []
    assert doc["env"] == "metaworld/pick-place-v3" and doc["size"] == [32, 32]
    total = 0
    for (frames, task), n, step in zip(w.episodes, doc["frames"], doc["success_step"], strict=False):
        assert task == "pick up the puck and place it at the goal"
        assert n == step + 2
        for view in ("main", "wrist"):
            img = frames[f"observation.images.{view}"]
            assert img.shape == (n, 32, 32, 3) and img.dtype == np.uint8
        assert frames["observation.state"].shape == (n, 4) and frames["observation.state"].dtype == np.float32
        assert frames["action"].shape == (n, 4) and frames["action"].dtype == np.float32
        assert np.all(np.abs(frames["action"]) <= 1.0)
        total += n
    assert summary["episodes"] == 2 and summary["successes"] == 2 and summary["attempts"] == 2
    assert summary["frames"] == total and summary["out"] == str(out) and summary["seconds"] > 0
    assert load_used_seeds(out) == {TRAIN_SEED_BASE, TRAIN_SEED_BASE + 1}
    assert not load_used_seeds(out) & set(eval_seeds(100))


def test_record_refuses_non_empty_out(tmp_path):
    (tmp_path / "x").write_text("keep me")
    with pytest.raises(FileExistsError, match="not empty"):
        record("metaworld/pick-place-v3", 1, tmp_path, size=32, progress=False, writer_factory=StandInWriter)
    assert (tmp_path / "x").read_text() == "keep me"


def test_an_interrupted_recording_resumes_without_simulating_its_finished_layouts_again(tmp_path, monkeypatch):
    """A 50-minute recording killed near its end had to start over. Every rollout is now kept in OUT.partial/ as it
    finishes; --resume replays those layouts and simulates only the rest, and the dataset is the one an
    uninterrupted run writes."""
    import w2vla_sim.record as rec

    env_name, kw = "metaworld/pick-place-v3", {"size": 32, "seed": 0, "tail": 1, "progress": False}
    StandInWriter.instances.clear()
    record(env_name, 3, tmp_path / "whole", writer_factory=StandInWriter, **kw)
    whole = StandInWriter.instances[-1].episodes
    assert not (tmp_path / "whole.partial").exists()  # removed once the dataset is complete

    real, calls = rec.run_expert_episode, []

    def interrupted(*a, **k):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the machine stops during the third rollout
        calls.append(a[2])
        return real(*a, **k)

    monkeypatch.setattr(rec, "run_expert_episode", interrupted)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        record(env_name, 3, out, writer_factory=StandInWriter, **kw)
    partial = tmp_path / "ds.partial"
    assert sorted(p.name for p in partial.rglob("*.npz")) == [f"{s}.npz" for s in sorted(calls)]
    with pytest.raises(FileExistsError, match="--resume to continue it or --overwrite"):
        record(env_name, 3, out, writer_factory=StandInWriter, **kw)
    with pytest.raises(ValueError, match=r"other size \(size=32; asked for size=48\)"):
        record(env_name, 3, out, writer_factory=StandInWriter, resume=True, **{**kw, "size": 48})
    assert len(list(partial.rglob("*.npz"))) == 2  # a refused resume deletes nothing

    calls.clear()
    monkeypatch.setattr(rec, "run_expert_episode", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    summary = record(env_name, 3, out, writer_factory=StandInWriter, resume=True, **kw)
    assert calls == [TRAIN_SEED_BASE + 2] and summary["replayed"] == 2 and summary["episodes"] == 3
    resumed = StandInWriter.instances[-1].episodes
    for (a, ta), (b, tb) in zip(whole, resumed, strict=True):
        assert ta == tb and set(a) == set(b)
        for k in a:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    assert json.loads((out / "meta" / "w2vla_layouts.json").read_text())["seeds"] == [
        TRAIN_SEED_BASE + i for i in range(3)
    ]
    assert not partial.exists()
    with pytest.raises(FileExistsError, match="no interrupted recording to continue"):
        record(env_name, 3, out, writer_factory=StandInWriter, resume=True, **kw)

    # the same with worker processes: replayed layouts are taken in seed order between the workers' results
    calls.clear()
    monkeypatch.setattr(rec, "run_expert_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        record(env_name, 3, tmp_path / "w2", writer_factory=StandInWriter, **kw)
    (tmp_path / "w2.partial" / env_name.replace("/", "__") / f"{TRAIN_SEED_BASE}.npz").unlink()  # a gap first
    summary = record(env_name, 3, tmp_path / "w2", writer_factory=StandInWriter, resume=True, workers=2, **kw)
    assert summary["replayed"] == 1 and summary["episodes"] == 3 and not (tmp_path / "w2.partial").exists()
    for (a, _), (b, _) in zip(whole, StandInWriter.instances[-1].episodes, strict=True):
        assert all(np.array_equal(a[k], b[k]) for k in a)

    # A recording that falls short keeps its rollouts (a failed layout too), so more attempts go on from them.
    def second_fails(*a, **k):
        res = real(*a, **k)
        return dataclasses.replace(res, success=False) if a[2] == TRAIN_SEED_BASE + 1 else res

    monkeypatch.setattr(rec, "run_expert_episode", second_fails)
    short = record(env_name, 2, tmp_path / "s", writer_factory=StandInWriter, max_attempts=2, **kw)
    assert short["episodes"] == 1 and short["failed_seeds"] == [TRAIN_SEED_BASE + 1]
    assert (tmp_path / "s.partial").is_dir()
    calls.clear()
    monkeypatch.setattr(rec, "run_expert_episode", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    more = record(env_name, 2, tmp_path / "s", writer_factory=StandInWriter, max_attempts=3, resume=True, **kw)
    assert calls == [TRAIN_SEED_BASE + 2] and more["replayed"] == 2
    assert more["episodes"] == 2 and more["failed_seeds"] == [TRAIN_SEED_BASE + 1] and more["attempts"] == 3
    assert not (tmp_path / "s.partial").exists()


def test_cli_record_prints_json_last(tmp_path, monkeypatch, capsys):
    import w2vla_sim.record as rec
    from w2vla_sim.cli import main

    monkeypatch.setattr(rec, "default_writer_factory", lambda: StandInWriter)
    out = tmp_path / "cli-ds"
    rc = main(
        [
            "record",
            "--env",
            "metaworld/pick-place-v3",
            "--episodes",
            "1",
            "--out",
            str(out),
            "--size",
            "32",
            "--no-progress",
        ]
    )
    assert rc == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    summary = json.loads(last)
    assert {"episodes", "successes", "frames", "seconds", "out"} <= set(summary) and summary["episodes"] == 1
    assert main(["record", "--env", "metaworld/nope-v3", "--episodes", "1", "--out", str(tmp_path / "z")]) == 2


def test_record_through_real_lerobot_writer(tmp_path):
    """Integration with w2vla_core's LeRobot v3 writer, where it exists."""
    pytest.importorskip("pyarrow")
    lw = pytest.importorskip("w2vla_core.data.lerobot_writer")
    out = tmp_path / "real"
    summary = record(
        "metaworld/pick-place-v3", 1, out, size=32, tail=1, progress=False, writer_factory=lw.LeRobotWriter
    )
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 80 and info["robot_type"] == "sawyer"
    assert info["features"]["observation.images.wrist"]["shape"] == [32, 32, 3]
    assert summary["frames"] == info["total_frames"] and (out / "meta" / "w2vla_layouts.json").exists()


def test_perturbed_execution_records_the_experts_action_for_the_state_it_reached():
    """--exec-delay-max / --exec-noise: the env executes the expert's action of d ticks earlier (rates held at 0 for
    the first d ticks) plus noise on dx, dy, dz, and the dataset keeps the expert's own action for each recorded
    state. Replaying the executed actions (rebuilt from the labels, d and the layout's noise draws) from the same
    reset reproduces every recorded state, and the (stateless) expert asked at each replayed state gives the
    recorded label; the unperturbed expert reaches other states on the same layout."""
    from types import SimpleNamespace

    from w2vla_sim.record import Perturbation

    pert = Perturbation(delay_max=4, noise_std=0.1)
    e = MetaWorldEnv("pick-place-v3", size=16)
    try:
        expert = e.make_expert()
        for seed in range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 12):
            res = run_expert_episode(e, expert, seed, tail=0, perturbation=pert)
            if res.success and res.delay > 0:
                break
        assert res.success and res.delay > 0, "no layout with a delay the expert still solves"
        labels, states = res.frames["action"], res.frames["observation.state"]
        rng = pert.rng(seed, e.spec.name)
        assert int(rng.integers(0, pert.delay_max + 1)) == res.delay
        obs = e.reset(seed)
        expert.reset()
        for t in range(len(labels)):
            np.testing.assert_allclose(obs["state"], states[t], atol=1e-5, err_msg=f"step {t}")
            np.testing.assert_allclose(expert.act(), labels[t], atol=1e-5, err_msg=f"label {t}")
            executed = labels[max(0, t - res.delay)].copy()
            if t < res.delay:
                executed[:3] = 0.0  # dx, dy, dz: nothing has arrived yet
            executed[:3] = np.clip(executed[:3] + rng.normal(0.0, pert.noise_std, 3).astype(np.float32), -1, 1)
            obs, *_ = e.step(executed.astype(np.float32))
        plain = run_expert_episode(e, expert, seed, tail=0)
        # options that cannot apply are refused by name before anything is recorded
        with pytest.raises(ValueError, match="exec_delay_max: expected fewer ticks than the episode limit"):
            Perturbation(delay_max=e.spec.max_episode_steps).check(e)
        with pytest.raises(ValueError, match="replays a plan made at reset"):
            pert.check(SimpleNamespace(spec=e.spec, expert_closed_loop=False))
        joints = dataclasses.replace(e.spec, action_names=("j0", "j1", "j2", "grip"))
        with pytest.raises(ValueError, match="exec_noise: .* has no dx, dy, dz"):
            Perturbation(noise_std=0.1).check(SimpleNamespace(spec=joints, expert_closed_loop=True))
    finally:
        e.close()
    n = min(len(states), len(plain.frames["observation.state"]))
    assert not np.allclose(plain.frames["observation.state"][:n], states[:n], atol=1e-3)
    for bad in ({"delay_max": -1}, {"delay_max": 2.5}, {"noise_std": float("inf")}, {"noise_std": -0.1}):
        with pytest.raises(ValueError, match="exec_delay_max|exec_noise"):
            Perturbation(**bad)
    # the tasks of one recording draw differently for the same layout
    a, b = (Perturbation(8, 0.1).rng(seed, n).normal(size=4) for n in ("metaworld/reach-v3", "metaworld/push-v3"))
    assert not np.allclose(a, b)


def test_record_cli_names_a_bad_perturbation_flag(tmp_path, capsys):
    from w2vla_sim.cli import main

    rc = main(["record", "--episodes", "1", "--out", str(tmp_path / "d"), "--exec-delay-max", "-1", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "exec_delay_max" in err and "-1" in err and "Traceback" not in err


def test_first_frame_draws_the_goal_where_the_layout_puts_it():
    # Meta-World sets the goal site after its last forward pass: the reset frame showed the marker at an earlier
    # layout's goal (pick-place layout 0: (-0.10, 0.88, 0.28) against its goal (0.09, 0.88, 0.05)).
    e = MetaWorldEnv("pick-place-v3", size=SIZE)
    try:
        model, data = e.unwrapped.model, e.unwrapped.data
        goal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        for seed in [*eval_seeds(2), layout_seed("train", 0)]:
            first = e.reset(seed)
            np.testing.assert_allclose(data.site_xpos[goal], e.unwrapped._target_pos, atol=1e-9)
            mujoco.mj_forward(model, data)  # every derived quantity recomputed, the state unchanged: the same frame
            np.testing.assert_array_equal(first["images"]["main"], e.render()["main"])
    finally:
        e.close()
