"""The privileged LIBERO waypoint expert (`w2vla_sim.libero_expert`) and `w2vla-sim record --env libero/...`.

* the expert puts the butter in the basket from fixed init state 0 of `libero/libero_object/6` within the
  official step limit (MuJoCo is deterministic: same init state, same actions, same outcome), after picking it
  up (its height above the floor) and bringing it over the basket (horizontal distance);
* train layouts (seeds >= 1000) are reproducible and never copy a fixed init state;
* `record` writes two tasks into one LeRobot v3 dataset (read back with `LeRobotReader`) with each task's
  instruction per episode, 7-D actions, 8-D state, both views, at 20 Hz, and the layout seeds it used; a layout
  the env refuses is skipped, not counted as an expert failure;
* `w2vla-sim expert` prints the expert's success with a Wilson interval.

Skipped when LIBERO is not installed. Nothing is rendered (the adapter's rendering is
tested in test_libero.py), to keep the CPU cost down.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("libero.libero")
pytest.importorskip("robosuite")

from w2vla_sim import libero_env as le
from w2vla_sim.libero_expert import PHASES, LiberoPickPlaceExpert
from w2vla_sim.record import record

SUITE, TASK = "libero_object", 6  # pick up the butter and place it in the basket


@pytest.fixture(scope="module")
def env():
    e = le.LiberoEnv(SUITE, TASK, size=32, render=False)
    yield e
    e.close()


def test_expert_solves_fixed_init_state(env):
    expert = env.make_expert()
    assert isinstance(expert, LiberoPickPlaceExpert)
    assert (expert.object_name, expert.target_name, expert.relation) == ("butter_1", "basket_1", "in")
    env.reset(0)
    expert.reset()
    start = expert.object_position()
    basket = expert.target_position()
    peak_lift, success_step = 0.0, None
    for t in range(env.spec.max_episode_steps):
        _, _, done, truncated, info = env.step(expert.act())
        peak_lift = max(peak_lift, float(expert.object_position()[2] - start[2]))
        if done:
            success_step = t + 1
            break
        assert not truncated
    end = expert.object_position()
    print(f"success at step {success_step}, phases {expert.history}, peak lift {peak_lift:.3f} m")
    assert peak_lift > 0.1  # picked up, above the basket's rim (14 cm tall, the butter 1.7 cm)
    assert np.linalg.norm(end[:2] - basket[:2]) < 0.05  # in the basket's footprint
    assert success_step is not None and success_step <= env.spec.max_episode_steps
    upto_release = list(PHASES[: PHASES.index("release") + 1])
    assert info["success"] and expert.history[: len(upto_release)] == upto_release


def test_train_layouts_reproducible_and_never_an_init_state(env):
    ref = env._init_state_positions()
    env.reset(1000)
    a = env._object_positions()
    env.reset(1001)
    b = env._object_positions()
    env.reset(1000)
    np.testing.assert_allclose(env._object_positions(), a, atol=1e-9)  # one seed, one layout (soft-reset noise ~1e-14)
    assert np.abs(a - b).max() > 1e-4  # another seed, another layout
    for pos in (a, b):  # settled positions still differ from every fixed init state by more than the tolerance
        assert np.abs(ref - pos[None]).max(axis=(1, 2)).min() > le.SAME_LAYOUT_TOL_M


def test_record_writes_lerobot_dataset_with_instruction(tmp_path):
    pytest.importorskip("pyarrow")
    from w2vla_core.data.lerobot import LeRobotReader

    out = tmp_path / "ds"
    names = [f"libero/{SUITE}/{TASK}", f"libero/{SUITE}/8"]  # two tasks into one dataset
    summary = record(names, 1, out, size=32, tail=1, progress=False, env_kwargs={"render": False})
    assert summary["episodes"] == 2 and summary["env"] == names
    assert [e["episodes"] for e in summary["per_env"]] == [1, 1]
    r = LeRobotReader(out)
    assert r.num_episodes == 2 and r.num_frames == summary["frames"] and r.fps == 20
    assert r.episode_task(0) == "pick up the butter and place it in the basket"
    assert r.episode_task(1) == "pick up the chocolate pudding and place it in the basket"
    assert r.column("action").shape == (summary["frames"], 7) and r.column("observation.state").shape[1] == 8
    main = r.frames("observation.images.main", [0, r.num_frames - 1])
    assert main.shape == (2, 32, 32, 3) and main.dtype == np.uint8  # render=False: the adapter's zeros
    gripper = r.episode_column(0, "action")[:, 6]
    assert set(np.unique(gripper).tolist()) == {0.0, 1.0}  # open01: opened and closed
    layouts = json.loads((out / "meta" / "w2vla_layouts.json").read_text())
    assert len(layouts["seeds"]) == 2 and min(layouts["seeds"]) >= 1000 and layouts["episode_env"] == names
    assert layouts["prompt"] == [r.episode_task(0), r.episode_task(1)]


def test_record_skips_refused_layouts(env, tmp_path, monkeypatch):
    ref = env._init_state_positions()

    def gap(seed: int) -> float:  # what LiberoEnv.reset compares: the fresh draw before the settle steps
        env._env.seed(seed)
        env._env.reset()
        return float(np.abs(ref - env._object_positions()[None]).max(axis=(1, 2)).min())

    gaps = [gap(1000 + i) for i in range(4)]
    i = next(i for i in range(3) if gaps[i] < gaps[i + 1])
    # a tolerance between two draws' gaps: the first copies a fixed init state, the next one does not
    monkeypatch.setattr(le, "SAME_LAYOUT_TOL_M", (gaps[i] + gaps[i + 1]) / 2)
    summary = record(
        f"libero/{SUITE}/{TASK}", 1, tmp_path / "ds", size=32, seed=i, max_attempts=2, progress=False,
        env_kwargs={"render": False},
    )  # fmt: skip
    assert summary["refused_seeds"] == [1000 + i] and summary["failed_seeds"] == []
    assert summary["episodes"] == 1 and summary["attempts"] == 1  # a refused layout is not an expert failure
    layouts = json.loads((tmp_path / "ds" / "meta" / "w2vla_layouts.json").read_text())
    assert layouts["seeds"] == [1001 + i] and layouts["refused_seeds"] == [1000 + i]


def test_cli_expert_prints_success_with_interval(capsys):
    from w2vla_sim.cli import main

    assert main(["expert", "--env", f"libero/{SUITE}/{TASK}", "--episodes", "1"]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["env"] == f"libero/{SUITE}/{TASK}" and row["episodes"] == 1 and row["refused_seeds"] == []
    assert row["successes"] == 1 and row["failed_seeds"] == [] and row["mean_success_step"] <= row["max_episode_steps"]
    lo, hi = row["wilson95"]
    assert 0.0 < lo < 1.0 and hi == 1.0
