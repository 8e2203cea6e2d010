"""LIBERO (the `[libero]` extra): the adapter's conventions, the official protocol runner and the official client.

One env (`libero/libero_spatial/0`, 64 px renders to keep the CPU cost down) serves every test. A randomly
initialised tiny checkpoint shaped like LIBERO (7-D actions, 8-D state, 20 Hz; the bundled checkpoint is a 4-D
Meta-World one) is served in process on gRPC and `--starvla-port`:

* `w2vla-eval --suite`'s runner (`w2vla_sim.libero_eval.evaluate_suite`) runs fixed init state 0 for two chunks
  through `W2VLAClient` and the `RealtimeController` (and once in lockstep), writes the JSON line, the chart and
  the video, says it ran a subset, and resumes without rerunning the episode;
* the official LIBERO W2 client's logic (`benchmarks/libero_official_client.py`) runs two chunks against the
  starvla port in the same scene.

Success is measured and printed, never asserted (a random checkpoint). Skipped when LIBERO is not installed.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("libero.libero")
pytest.importorskip("robosuite")

from w2vla_sim import libero_env as le
from w2vla_sim import libero_eval as lev

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "libero_official_client.py"
SIZE = 64
STEPS = 16  # two chunks of the tiny preset's horizon 8


def _bench():
    spec = importlib.util.spec_from_file_location("w2vla_bench_libero_official", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------------------------- no simulator
def test_official_conventions():
    assert le.MAX_STEPS["libero_spatial"] == 220 and le.MAX_STEPS["libero_10"] == 520 and le.SETTLE_STEPS == 10
    np.testing.assert_allclose(le.quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0])), 0.0)
    half = math.sqrt(0.5)  # 90 degrees about z, (x, y, z, w)
    np.testing.assert_allclose(le.quat2axisangle(np.array([0.0, 0.0, half, half])), [0, 0, math.pi / 2], atol=1e-6)
    assert [le.gripper_open_to_env(v) for v in (1.0, 0.6, 0.5, 0.0)] == [-1.0, -1.0, 1.0, 1.0]
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(le.official_image(img), np.rot90(img, 2))
    assert "SUBSET" in lev.protocol_note("libero_spatial", [0], 1)
    assert lev.protocol_note("libero_spatial", list(range(10)), 50).startswith("full official protocol")


def test_registry_names():
    from w2vla_sim.envs import list_envs, make_env

    assert "libero/libero_10/9" in list_envs()
    with pytest.raises(ValueError, match="libero/<suite>/<task>"):
        make_env("libero/libero_100/0")
    with pytest.raises(ValueError, match=r"libero task: expected an index 0\.\.9 of libero_goal, got 12"):
        le.resolve_task("libero_goal", 12)
    with pytest.raises(ValueError, match="is not a task of libero_object"):
        le.resolve_task("libero_object", "pick_up_the_moon")
    names = le.task_names("libero_spatial")
    assert len(names) == 10 and le.resolve_task("libero_spatial", names[3]) == 3


# ----------------------------------------------------------------------------------------------- the env
@pytest.fixture(scope="module")
def env():
    from w2vla_sim.envs import make_env

    e = make_env("libero/libero_spatial/0", size=SIZE, render_size=SIZE)
    try:
        yield e
    finally:
        e.close()


def test_env_spec_reset_and_step(env):
    spec = env.spec
    assert spec.name == "libero/libero_spatial/0" and spec.fps == 20.0 and spec.max_episode_steps == 220
    assert spec.views == ("main", "wrist") and spec.wrist_views == ("wrist",) and spec.image_size == (SIZE, SIZE)
    assert spec.action_dim == 7 and spec.state_dim == 8
    assert spec.prompt == le.load_suite("libero_spatial").get_task(0).language
    obs = env.reset(0)
    assert env.steps == 0 and env.settle_actions == 10
    assert obs["images"]["main"].shape == (SIZE, SIZE, 3) and obs["images"]["main"].dtype == np.uint8
    assert obs["images"]["main"].std() > 5 and obs["images"]["wrist"].std() > 1  # a rendered scene, not blank
    raw = env.raw_observation
    want = np.concatenate(
        [raw["robot0_eef_pos"], le.quat2axisangle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]]
    )
    np.testing.assert_allclose(obs["state"], want.astype(np.float32))
    assert env.env_action(np.array([2, 0, 0, 0, 0, 0, 0.0]))[[0, 6]].tolist() == [1.0, 1.0]  # clipped; 0 = close
    fingers0 = raw["robot0_gripper_qpos"].copy()
    for _ in range(3):
        obs, _, _, trunc, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.0]))  # close the gripper
    assert env.steps == 3 and not trunc and isinstance(info["success"], bool) and not info["success"]
    assert abs(env.raw_observation["robot0_gripper_qpos"][0]) < abs(fingers0[0])  # the fingers closed
    with pytest.raises(ValueError, match="action: expected 7 values"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="50 fixed init states"):
        env.reset(50)


# ----------------------------------------------------------------------------------------------- through the server
@pytest.fixture(scope="module")
def served(tmp_path_factory):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two shared cores: one intra-op thread avoids OpenMP oversubscription stalls
    try:
        with _bench().self_served(tmp_path_factory.mktemp("libero_srv"), ("grpc", "starvla")) as (srv, pt):
            yield srv, pt
    finally:
        torch.set_num_threads(threads)


def test_protocol_runner_subset_video_and_resume(env, served, tmp_path):
    from w2vla_client import W2VLAClient

    srv, _ = served
    out = tmp_path / "eval"
    lines: list[str] = []
    with W2VLAClient(srv.grpc_address, timeout_s=60.0) as client:
        client.connect()
        kw = {
            "max_steps": STEPS,
            "size": SIZE,
            "video_trials": 1,
            "env_factory": lambda t: env,
            "print_fn": lines.append,
        }
        s = lev.evaluate_suite(client, "libero_spatial", [0], 1, out, **kw)
        assert s["episodes"] == 1 and s["tasks"][0]["episodes"] == 1 and not s["full_protocol"]
        assert (
            "SUBSET" in s["protocol"]
            and any("SUBSET" in ln for ln in lines)
            and any("RealtimeController" in ln for ln in lines)
        )
        (ep,) = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
        assert ep["task_id"] == 0 and ep["trial"] == 0 and ep["init_state"] == 0 and ep["chunks"] >= 2
        assert ep["steps"] == STEPS or ep["success"]
        assert Path(ep["video"]).is_file() and Path(ep["video"]).stat().st_size > 0
        assert (out / "success.png").stat().st_size > 0 and json.loads((out / "summary.json").read_text())[
            "episodes"
        ] == 1
        lo, hi = s["success_ci95"]
        assert 0.0 <= lo <= s["success_rate"] <= hi <= 1.0
        print(f"libero smoke (controller, {STEPS} steps): {json.dumps(ep)}")
        # resume: the episode is there, nothing runs again; a different mode on the same directory is refused
        again = lev.evaluate_suite(client, "libero_spatial", [0], 1, out, resume=True, **kw)
        assert again["successes"] == s["successes"] and len((out / "episodes.jsonl").read_text().splitlines()) == 1
        with pytest.raises(ValueError, match="holds a run already"):
            lev.evaluate_suite(client, "libero_spatial", [0], 1, out, **kw)
        with pytest.raises(ValueError, match="mode was 'controller' there, this run has 'lockstep'"):
            lev.evaluate_suite(client, "libero_spatial", [0], 1, out, resume=True, mode="lockstep", **kw)
        # lockstep: the official loop's timing, one chunk
        kw.update(max_steps=8, video_trials=0)
        ls = lev.evaluate_suite(client, "libero_spatial", [0], 1, tmp_path / "ls", mode="lockstep", **kw)
        (ep2,) = [json.loads(x) for x in (tmp_path / "ls" / "episodes.jsonl").read_text().splitlines()]
        assert ls["mode"] == "lockstep" and ep2["chunks"] == 1 and ep2["observe_only"] == ep2["steps"] - 1


def test_official_libero_client_in_the_scene(env, served):
    bench = _bench()
    srv, pt = served
    wire = bench.StarVLAWire("127.0.0.1", srv.handles["starvla"].port)
    gripper = env.gripper
    env.gripper = "env"  # the official client binarizes the gripper itself
    try:
        client = bench.OfficialLiberoClient(wire, pt)
        assert wire.metadata["action_chunk_size"] == client.chunk == 8 and client.uses_state and client.frames == 8
        r = bench.run_episode(env, client, trial=0, max_steps=STEPS)
    finally:
        env.gripper = gripper
        wire.close()
    assert r["chunks"] == 2 or (r["success"] and r["chunks"] >= 1)
    a = r["actions"]
    stats = client.stats
    lo, hi = np.asarray(stats["min"]), np.asarray(stats["max"])
    assert a.shape == (r["steps"], 7) and np.all(a[:, :6] >= lo[:6] - 1e-5) and np.all(a[:, :6] <= hi[:6] + 1e-5)
    assert set(a[:, 6].tolist()) <= {-1.0, 1.0}
    print(
        f"official client in libero_spatial/0: {r['chunks']} chunks, {r['steps']} steps, success {r['success']}, "
        f"round trip p50 {np.median(client.latencies_ms):.0f} ms, env step p50 {np.median(r['env_step_ms']):.0f} ms"
    )
