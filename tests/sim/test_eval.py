"""Closed loop through a real server and client: `w2vla-eval` / `w2vla-demo` on Meta-World with the bundled checkpoint.

A real engine and gRPC transport (`w2vla_server.testing.start_server`) serve `w2vla_sim/assets/tiny/`, and
`w2vla_sim.eval` drives `metaworld/pick-place-v3` through `W2VLAClient` and the `RealtimeController` on the
simulated clock. Most episodes are short (`max_steps` 25-60), their success reported, not asserted; one test runs 6
full-length episodes and asserts that at least half succeed (the checkpoint is trained for the task: the figure is
in docs/demo.md). Also asserted: the JSON line's keys, fresh layouts only, and that every env step's frame reached
the server exactly once and in order (the wrist history has the training spacing).
"""

from __future__ import annotations

import io
import json
import os
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("metaworld")

from w2vla_sim import eval as ev  # noqa: E402
from w2vla_sim.layouts import TRAIN_SEED_BASE, write_layouts  # noqa: E402

ASSET = Path(__file__).resolve().parents[2] / "w2vla_sim" / "assets" / "tiny"
needs_ckpt = pytest.mark.skipif(not (ASSET / "config.json").is_file(), reason="no bundled checkpoint")

SUMMARY_KEYS = {
    "success_rate",
    "episodes",
    "successes",
    "mean_steps",
    "actions_per_s",
    "starvation",
    "starved_ticks",
    "chunks",
    "chunk_latency_ms",
    "control_hz",
    "observe_only",
    "seeds",
    "sim_speed",
    "failed_seeds",
    "success_ci95",
    "latency",
    "blend",
    "stale_chunks",
    "slowed_ticks",
    "min_speed",
    "frames_skipped",
    "history_pace",
}


# ----------------------------------------------------------------------------------------------- layouts
def test_fresh_layouts_skip_recorded_ones(tmp_path):
    write_layouts(tmp_path, "metaworld/pick-place-v3", [1000, 1001, 1002], failed_seeds=[3])  # 3: a stray eval seed
    used = ev.excluded_layouts([tmp_path])
    assert used == {1000, 1001, 1002, 3}
    seeds = ev.fresh_layouts(6, 0, used)
    assert seeds == [0, 1, 2, 4, 5, 6]
    assert all(s < TRAIN_SEED_BASE for s in seeds) and not set(seeds) & used
    with pytest.raises(FileNotFoundError):
        ev.excluded_layouts([tmp_path / "nothing"])
    with pytest.raises(ValueError):
        ev.fresh_layouts(0)


def test_eval_layouts_are_not_demonstration_layouts():
    """The object/goal placements of eval seeds differ from those of the train seeds the demos use."""
    from w2vla_sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv("pick-place-v3", render=False)
    try:

        def layout(s):
            env.reset(s)
            return tuple(np.round(env.layout, 6))

        train = {layout(s) for s in range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 50)}
        fresh = [layout(s) for s in ev.fresh_layouts(20)]
        assert len(set(fresh)) == 20 and not set(fresh) & train
    finally:
        env.close()


def test_delta_actions_are_rates_and_min_speed_reaches_the_config():
    """Meta-World's dx, dy, dz are displacements per step: the controller scales them when it slows down and holds
    them at 0 when starved; the gripper is not one. --min-speed (default 0.25) reaches EvalConfig and is checked."""
    from w2vla_sim.metaworld_env import ACTION_NAMES

    assert ev._rate_dims(ACTION_NAMES) == [0, 1, 2]
    assert ev._rate_dims(("left_waist", "dummy", "gripper")) == []
    p = ev.build_parser()
    assert ev.config_from_args(p.parse_args([])).min_speed == 0.25
    assert ev.config_from_args(p.parse_args(["--min-speed", "1"])).min_speed == 1.0
    with pytest.raises(ValueError, match="min_speed"):
        ev.EvalConfig(min_speed=0.0)


def test_wilson_interval():
    lo, hi = ev.wilson(90, 100)
    assert 0.82 < lo < 0.83 and 0.94 < hi < 0.95
    assert ev.wilson(0, 0) == (0.0, 1.0)


# ----------------------------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def server():
    import torch

    from w2vla_server.testing import start_server

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two shared cores: one intra-op thread avoids OpenMP oversubscription stalls
    try:
        with start_server(ckpt=ASSET, transports=("grpc",)) as srv:
            yield srv
    finally:
        torch.set_num_threads(threads)


@needs_ckpt
def test_closed_loop_through_server_and_client(server, tmp_path):
    from w2vla_client import W2VLAClient

    video = tmp_path / "rollout.gif"
    cfg = ev.EvalConfig(episodes=2, max_steps=60, video=str(video), video_episodes=1, video_scale=2)
    lines: list[str] = []
    with W2VLAClient(server.grpc_address, timeout_s=30.0) as client:
        client.connect()
        summary = ev.evaluate(client, cfg, print_fn=lines.append)
    assert set(summary) >= SUMMARY_KEYS, SUMMARY_KEYS - set(summary)
    assert summary["episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0
    assert summary["seeds"] == [0, 1] and summary["control_hz"] == 80.0
    assert summary["chunks"] >= 2 and summary["actions_per_s"] > 0
    assert summary["observe_only"] > 0  # frames between requests went to the history without inference
    assert summary["request_errors"] == 0
    assert len([s for s in lines if s.startswith("episode")]) == 2
    assert video.is_file() and video.stat().st_size > 0
    print("closed loop (2 episodes, <= 60 steps):", json.dumps({k: summary[k] for k in sorted(SUMMARY_KEYS)}))


@needs_ckpt
def test_an_interrupted_run_resumes_from_its_results_file(server, tmp_path):
    """Episodes are written as they end; --resume runs only the layouts not in the file, and refuses another run."""
    from w2vla_client import W2VLAClient

    path = tmp_path / "run.jsonl"
    with W2VLAClient(server.grpc_address, timeout_s=30.0) as client:
        client.connect()
        first = ev.evaluate(client, ev.EvalConfig(episodes=2, max_steps=12, results=str(path)), print_fn=None)
        lines = path.read_text().splitlines()
        assert len(lines) == 3 and json.loads(lines[0])["run"]["max_steps"] == 12
        assert [json.loads(x)["seed"] for x in lines[1:]] == [0, 1]
        with path.open("a") as f:
            f.write('{"seed": 2, "resu')  # the line a killed run was writing
        with pytest.raises(ValueError, match="--resume"):
            ev.evaluate(client, ev.EvalConfig(episodes=3, max_steps=12, results=str(path)), print_fn=None)
        cfg = ev.EvalConfig(episodes=3, max_steps=12, results=str(path), resume=True)
        out = ev.evaluate(client, cfg, print_fn=None)
        with pytest.raises(ValueError, match=r"differs from this one in \['max_steps'\]"):
            ev.evaluate(client, ev.EvalConfig(episodes=3, max_steps=13, results=str(path), resume=True), print_fn=None)
    assert out["episodes"] == 3 and out["episodes_resumed"] == 2
    assert out["seeds"] == [0, 2] and out["failed_seeds"][: len(first["failed_seeds"])] == first["failed_seeds"]
    recs = [json.loads(x) for x in path.read_text().splitlines()[1:] if x.startswith('{"seed": ') and x.endswith("}")]
    assert [r["seed"] for r in recs] == [0, 1, 2]  # layout 2 ran once, after the torn line


@needs_ckpt
def test_the_bundled_checkpoint_solves_fresh_layouts(server):
    """The bundled checkpoint is trained for pick-place (docs/demo.md): 6 full-length episodes on fresh layouts, at
    least half solved. A policy that ignored its views and state would solve none: the object and the goal move with
    every layout. Each chunk is charged a fixed 40 ms of simulated time, so the result measures the policy and does
    not depend on how busy the machine is (in real time a loaded CI machine starves the controller)."""
    from w2vla_client import W2VLAClient

    cfg = ev.EvalConfig(episodes=6, seed_offset=10, latency_s=0.04)  # layouts 10-15, up to 500 steps each
    with W2VLAClient(server.grpc_address, timeout_s=30.0) as client:
        client.connect()
        summary = ev.evaluate(client, cfg, print_fn=None)
    assert summary["seeds"] == [10, 15] and summary["request_errors"] == 0
    assert summary["successes"] >= 3, (summary["successes"], summary["failed_seeds"])
    print(
        "bundled checkpoint, layouts 10-15:",
        json.dumps({k: summary[k] for k in ("successes", "failed_seeds", "mean_steps_success")}),
    )


@needs_ckpt
def test_the_bundled_checkpoint_serves_the_same_chunk_for_the_same_observation(server):
    """Its config starts the flow from the zero chunk (action_head.inference_noise_scale 0; docs/demo.md has the
    measurement): without a server seed, two sessions sent the same frames get the same chunks."""
    import dataclasses

    import numpy as np

    from w2vla_server.testing import make_observation

    eng = server.engine
    assert eng.noise_scale == 0.0 and eng.model.cfg.action_head.inference_noise_scale == 0.0
    # and in 2 Euler steps (docs/demo.md: at 80 ms of latency 2 steps solved more layouts than 4)
    assert eng.num_steps == 2 and eng.model.cfg.action_head.num_inference_steps == 2
    chunks = []
    for _ in range(2):
        sid = eng.create_session().session_id
        for t in range(2):
            obs = dataclasses.replace(make_observation(eng.metadata, sid, t, seed=40 + t), session_id=sid)
            chunk = eng.act(obs)
        chunks.append(chunk.actions)
    np.testing.assert_array_equal(chunks[0], chunks[1])


@needs_ckpt
def test_every_frame_reaches_the_server_once_in_order(server):
    """client.step counts the observations the server accepted: one per env step (request or observe_only)."""
    from w2vla_client import W2VLAClient
    from w2vla_sim.envs import make_env

    cfg = ev.EvalConfig(episodes=1, max_steps=30)
    env = make_env(cfg.env, size=64, max_episode_steps=30)
    try:
        with W2VLAClient(server.grpc_address, timeout_s=30.0) as client:
            client.connect()
            res, lats, server_ms = ev.run_episode(env, client, seed=5, cfg=cfg)
            # steps 0 .. steps-1, each at most once and in order (the server rejects a step out of order); a frame
            # is left out only while playback is slowed down (history_pace "playback")
            assert client.step == res.frames_sent == res.steps - res.frames_skipped
    finally:
        env.close()
    # every request took one tick's frame (a reply still in flight when the episode ended is not a chunk received)
    assert res.duplicates == 0 and len(lats) >= 2 and len(lats) - 1 <= res.chunks <= len(lats)
    assert res.observe_only == res.steps - len(lats) - res.frames_skipped
    assert len(server_ms) == len(lats) and all(m > 0 for m in server_ms)


class _RecordingEnv:
    """The env, with every action it was given kept (what the controller actually played)."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action):
        self.actions.append(np.array(action, np.float32))
        return self.env.step(action)


@needs_ckpt
def test_a_seeded_server_and_per_layout_sessions_repeat_an_episode_exactly():
    """Reruns of one evaluation moved by a few episodes in 100: the server drew its flow-matching noise from
    os.urandom, and even a seeded server keys the noise on the session id, which each run's client got fresh from
    the server. With a session per layout (EvalConfig.session_prefix; w2vla-demo --seed sets it and the server's
    seed), a new client (a new run) plays an episode at a fixed latency again action for action; another prefix
    changes the noise, so the equality is not an artefact of a noise-free model (the server samples from N(0, I),
    noise_scale 1: the bundled checkpoint's own config starts from the zero chunk)."""
    import torch

    from w2vla_client import W2VLAClient
    from w2vla_server.testing import start_server
    from w2vla_sim.envs import make_env

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    env = _RecordingEnv(make_env(ev.DEFAULT_ENV, size=64, max_episode_steps=40))
    played = {}
    runs = (("first", "repeat"), ("again", "repeat"), ("other", "other"), ("unnamed", ""), ("unnamed again", ""))
    try:
        with start_server(ckpt=ASSET, transports=("grpc",), seed=5, noise_scale=1.0) as srv:
            for run, prefix in runs:
                cfg = ev.EvalConfig(episodes=1, max_steps=40, latency_s=0.02, session_prefix=prefix)
                env.actions = []
                with W2VLAClient(srv.grpc_address, timeout_s=30.0) as client:
                    client.connect()
                    res, _, _ = ev.run_episode(env, client, seed=3, cfg=cfg)
                    assert res.request_errors == 0 and (not prefix or client.session_id == f"{prefix}-3")
                    assert res.step_resyncs == 0  # nobody else sent to the session
                played[run] = np.stack(env.actions)
    finally:
        env.close()
        torch.set_num_threads(threads)
    assert played["first"].shape == (40, 4)
    np.testing.assert_array_equal(played["again"], played["first"])
    assert not np.allclose(played["other"], played["first"], atol=1e-4)
    assert not np.allclose(played["unnamed again"], played["unnamed"], atol=1e-4)  # what reruns did before


class _IntrudingEnv(_RecordingEnv):
    """At env step 10 of the scored episode another client starts the same layout's session, as a second run with
    the same --session-prefix on the same server does: it re-creates the session (a reset) and sends step 0; with
    `leave`, it then moves to its next layout, which closes this one."""

    def __init__(self, env, address, cfg, leave):
        super().__init__(env)
        self.address, self.cfg, self.leave = address, cfg, leave
        self.seed, self.n, self.last, self.other = None, 0, None, None

    def reset(self, seed=None):
        self.seed, self.n = seed, 0
        self.last = self.env.reset(seed)
        return self.last

    def step(self, action):
        from w2vla_client import W2VLAClient

        self.n += 1
        if self.seed != 999 and self.n == 10:  # 999: warm_up's throw-away layout
            self.other = W2VLAClient(self.address, timeout_s=30.0, session_id=self.cfg.session_for(self.seed))
            self.other.connect()
            self.other.act(ev._observation(self.last, self.env.spec.prompt))
            if self.leave:
                self.other.reset(session_id=self.cfg.session_for(self.seed + 1))
        out = super().step(action)
        self.last = out[0]
        return out

    def close(self):
        if self.other is not None:
            self.other.close()
        self.env.close()


@needs_ckpt
@pytest.mark.parametrize("leave", [False, True], ids=["shares", "shares-then-closes"])
def test_a_session_another_client_uses_is_reported_not_silently_mixed(caplog, leave):
    """Two runs with one --session-prefix on one server share every layout's session: each one's steps moved the
    other's (the client resynchronized) or one closed it (the client re-created it), silently, and both runs'
    figures came from mixed wrist histories. The episode now counts both (summary and --results) and the run warns
    once, naming the likely cause."""
    import logging

    import torch

    from w2vla_client import W2VLAClient
    from w2vla_server.testing import start_server
    from w2vla_sim.envs import make_env

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = ev.EvalConfig(episodes=1, max_steps=30, latency_s=0.02, session_prefix="shared")
    try:
        with start_server(ckpt=ASSET, transports=("grpc",)) as srv:
            env = _IntrudingEnv(make_env(ev.DEFAULT_ENV, size=64, max_episode_steps=30), srv.grpc_address, cfg, leave)
            try:
                with W2VLAClient(srv.grpc_address, timeout_s=30.0) as client, caplog.at_level(logging.WARNING):
                    client.connect()
                    summary = ev.evaluate(client, cfg, print_fn=None, env=env)
            finally:
                env.close()
    finally:
        torch.set_num_threads(threads)
    assert env.other is not None  # the intrusion happened mid-episode
    assert (summary["sessions_recreated"] >= 1) if leave else (summary["step_resyncs"] >= 1)
    warned = [r.getMessage() for r in caplog.records if "changed under this run" in r.getMessage()]
    assert len(warned) == 1 and f"session 'shared-{env.seed}'" in warned[0] and "--session-prefix" in warned[0]


def test_session_prefix_is_checked_and_names_the_run():
    assert ev.EvalConfig(session_prefix="lab_A-1").session_for(7) == "lab_A-1-7"
    assert ev.EvalConfig().session_for(7) is None
    for bad in ("has space", "x" * 60, "a/b"):
        with pytest.raises(ValueError, match="session_prefix: expected 1-59"):
            ev.EvalConfig(session_prefix=bad)
    args = ev.build_parser().parse_args(["--session-prefix", "lab"])
    assert ev.config_from_args(args).session_prefix == "lab"


def test_eval_refuses_flag_abbreviations_so_seed_cannot_mean_seed_offset(capsys, tmp_path):
    """argparse took `w2vla-eval --seed 1` as --seed-offset 1 (demo's --seed seeds the server; eval's parser had only
    --seed-offset, which the abbreviation matched): the layouts moved and nothing was seeded."""
    from w2vla_sim import mt10

    with pytest.raises(SystemExit):
        ev.build_parser().parse_args(["--seed", "1"])
    assert "unrecognized arguments: --seed 1" in capsys.readouterr().err
    assert ev.build_parser().parse_args(["--seed-offset", "1"]).seed_offset == 1
    with pytest.raises(SystemExit):
        mt10.build_parser().parse_args(["--suite", "mt10", "--out", str(tmp_path), "--seed", "1"])


def test_mt10_checks_every_tasks_session_prefix_before_the_first_task(tmp_path):
    """A 40-character --session-prefix passed the check, then failed at the seventh task (button-press-topdown makes
    '<prefix>-<task>' longer than 59) after hours of the first six. Now refused up front, naming the flag."""
    from w2vla_sim import mt10

    cfg = ev.EvalConfig(session_prefix="p" * 40, episodes=1)
    with pytest.raises(ValueError, match=r"--session-prefix: expected at most 38 characters with --suite mt10"):
        mt10.evaluate_mt10(object(), cfg, tmp_path / "out", print_fn=None)
    assert not (tmp_path / "out").exists()


def test_demo_nice_out_of_range_is_one_line(capsys):
    from w2vla_sim import demo

    assert demo.main(["--nice", "-21", "--episodes", "1", "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == "w2vla-demo: --nice: expected an integer in -20..19, got -21"


def test_demo_seed_is_refused_with_a_running_server(capsys):
    from w2vla_sim import demo

    assert demo.main(["--seed", "1", "--server", "127.0.0.1:1", "--quiet"]) == 2
    assert "w2vla-serve --seed" in capsys.readouterr().err


@needs_ckpt
def test_demo_seed_seeds_its_server_and_names_each_episodes_session(capsys, tmp_path):
    import torch

    from w2vla_sim import demo

    threads = torch.get_num_threads()
    try:
        argv = ["--seed", "4", "--episodes", "1", "--max-steps", "10", "--latency-ms", "20", "--quiet"]
        assert demo.main(argv) == 0
    finally:
        torch.set_num_threads(threads)
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["server_seed"] == 4 and doc["session_prefix"] == "w2vla-demo" and doc["request_errors"] == 0
    # the run line records the seed: resuming a seed-4 run with --seed 5 would mix two noise streams in one file
    results = tmp_path / "r.jsonl"
    try:
        assert demo.main(argv + ["--results", str(results)]) == 0
        assert json.loads(results.read_text().splitlines()[0])["run"]["server_seed"] == 4
        capsys.readouterr()
        assert demo.main([*argv[:1], "5", *argv[2:], "--results", str(results), "--resume"]) == 2
    finally:
        torch.set_num_threads(threads)
    assert "server_seed" in capsys.readouterr().err
    # and the starting noise (the bundled checkpoint's zero chunk) and Euler steps (its 2): recorded, and resuming
    # with another value is refused; both set the in-process server's, so with --server they are refused
    run = json.loads(results.read_text().splitlines()[0])["run"]
    for key, flag, have, other in (("noise_scale", "--noise-scale", 0.0, "1"), ("num_steps", "--num-steps", 2, "4")):
        assert doc[key] == have and run[key] == have
        try:
            assert demo.main(argv + ["--results", str(results), "--resume", flag, other]) == 2
        finally:
            torch.set_num_threads(threads)
        assert key in capsys.readouterr().err
        assert demo.main([flag, other, "--server", "127.0.0.1:1", "--quiet"]) == 2
        assert f"w2vla-serve {flag}" in capsys.readouterr().err
    assert demo.main(["--num-steps", "0", "--quiet"]) == 2
    assert "--num-steps: expected >= 1, got 0" in capsys.readouterr().err


def test_the_command_lines_re_plan_every_4_actions_by_default():
    """w2vla-eval, w2vla-demo and w2vla-eval --suite mt10 without --execution-steps played as late as safe (their
    argparse default was None, not EvalConfig's 4), so the documented commands did not run what they described.
    Every flag left out must give EvalConfig's default (the episode count is each command's own)."""
    import dataclasses

    from w2vla_sim import demo, mt10

    for argv, build in (
        ([], ev.build_parser),
        ([], demo.build_parser),
        (["--suite", "mt10", "--out", "x"], mt10.build_parser),
    ):
        cfg = ev.config_from_args(build().parse_args(argv))
        assert cfg.execution_steps == 4, build.__module__
        assert dataclasses.replace(cfg, episodes=ev.EvalConfig.episodes) == ev.EvalConfig(), build.__module__
        assert ev.config_from_args(build().parse_args(argv + ["--execution-steps", "0"])).execution_steps is None
    assert ev.EvalConfig().execution_steps == 4
    with pytest.raises(ValueError, match="execution_steps: expected >= 1"):
        ev.EvalConfig(execution_steps=-1)


@needs_ckpt
def test_chunks_are_replanned_every_4_actions_by_default_not_as_late_as_safe(server):
    """The bundled checkpoint's 16-action chunk at 20 ms would be played ~10 actions open loop as late as safe (78 /
    100 on layouts 100-199 against 94 / 100 re-planning every 4; docs/demo.md): the default re-plans every 4."""
    from w2vla_client import W2VLAClient
    from w2vla_sim.envs import make_env

    env = make_env(ev.DEFAULT_ENV, size=64, max_episode_steps=48)
    played = {}
    try:
        with W2VLAClient(server.grpc_address, timeout_s=30.0) as client:
            client.connect()
            assert client.metadata.action_horizon == 16
            for name, steps in (("default", 4), ("as late as safe", None)):
                cfg = ev.EvalConfig(episodes=1, max_steps=48, latency_s=0.02, execution_steps=steps)
                res, _, _ = ev.run_episode(env, client, seed=3, cfg=cfg)
                played[name] = res.steps / res.chunks
    finally:
        env.close()
    # 20 ms is 1.6 ticks: a request every 4 actions, a chunk replacing the last after 4-6 of them
    assert played["default"] <= 6.0 < played["as late as safe"], played


@needs_ckpt
def test_cli_prints_episode_lines_then_one_json_line(server):
    out = io.StringIO()
    with redirect_stdout(out):
        rc = ev.main(
            [
                "--server",
                server.grpc_address,
                "--episodes",
                "1",
                "--max-steps",
                "25",
                "--seed-offset",
                "7",
                "--blend",
                "none",
            ]
        )
    assert rc == 0
    lines = out.getvalue().strip().splitlines()
    doc = json.loads(lines[-1])
    assert set(doc) >= SUMMARY_KEYS and doc["episodes"] == 1 and doc["seeds"] == [7, 7]
    assert any(s.startswith("episode") for s in lines[:-1])


def test_a_model_without_state_gets_no_state():
    """A checkpoint trained with --state-dim 0 (Metadata.state_dim == 0): the harness leaves the env's state out,
    which the server would refuse by name, and the episode runs without request errors."""
    import dataclasses

    import torch

    from w2vla_client import W2VLAClient
    from w2vla_core.model import W2VLA
    from w2vla_server.testing import start_server
    from w2vla_sim.envs import make_env

    base = W2VLA.from_preset("tiny").cfg
    cfg = dataclasses.replace(base, control_hz=80.0, action_head=dataclasses.replace(base.action_head, state_dim=0))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = W2VLA(cfg).eval()
    ecfg = ev.EvalConfig(episodes=1, max_steps=15)
    env = make_env(ecfg.env, size=64, max_episode_steps=15)
    try:
        with (
            start_server(model=model, transports=("grpc",)) as srv,
            W2VLAClient(srv.grpc_address, timeout_s=30.0) as client,
        ):
            assert client.metadata.state_dim == 0
            res, lats, _ = ev.run_episode(env, client, seed=3, cfg=ecfg)
    finally:
        env.close()
    assert res.request_errors == 0 and res.steps == 15 and len(lats) >= 1
    assert res.frames_sent == res.steps
