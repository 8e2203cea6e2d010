"""Ray Serve scale-out, end to end: a local Ray instance (2 CPUs), 2 CPU replicas of the tiny model behind the HTTP
ingress, 4 sessions. Proves session affinity (every reply of a session comes from one replica, named in its
request id, and every chunk equals the in-process reference computed from that session's own frames) and
failover (killing the replica that holds sessions gives replies flagged `session_recreated` whose chunks are the
reference of a history restarted at that frame: never another session's or a stale state). One Ray instance for
the module (its start-up is the slow part)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("ray.serve")

from w2vla_client import W2VLAClient
from w2vla_client.types import Observation
from w2vla_server.config import ServerConfig
from w2vla_server.scale import ray_serve as rs
from w2vla_server.testing import make_observation, reference_chunk, tiny_checkpoint

pytestmark = pytest.mark.slow
SEED = 0


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ray") / "tiny")


@pytest.fixture(scope="module")
def reference_engine(ckpt):
    """An engine in this process over the same checkpoint (never started: only its model and config are used)."""
    from w2vla_core.checkpoint import load_checkpoint
    from w2vla_server.engine import Engine

    return Engine(load_checkpoint(ckpt), ServerConfig(seed=SEED))


@pytest.fixture(scope="module")
def cluster(ckpt):
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    dep = None
    try:
        cfg = ServerConfig(seed=SEED, max_batch=4, max_wait_ms=2.0, host="127.0.0.1")
        dep = rs.deploy(
            str(ckpt),
            2,
            server_config=cfg,
            http_port=rs.free_port(),
            num_cpus=0.5,
            torch_threads=1,
            warmup_timeout_s=300,
        )
        yield dep
    finally:
        if dep is not None:
            dep.shutdown()
        from ray import serve

        serve.shutdown()
        ray.shutdown()


class Robot:
    """One simulated robot: a W2VLAClient session over the ingress's HTTP, remembering what it sent."""

    def __init__(self, url: str, k: int) -> None:
        self.client = W2VLAClient(url, timeout_s=60.0, resize_images=False, reconnect=False)
        self.k = k
        self.sent: list[Observation] = []  # this session's frames since its (re)start, steps renumbered from 0
        self.chunks: list = []

    def act(self):
        md = self.client.metadata
        o = make_observation(md, step=0, seed=1000 * self.k + len(self.chunks))
        c = self.client.act(Observation(images=o.images, state=o.state, instruction=o.instruction))
        if c.session_recreated:
            self.sent = []
        self.sent.append(replace(o, session_id=self.client.session_id))
        self.chunks.append(c)
        return c

    def reference(self, engine) -> np.ndarray:
        """What the last chunk must be, from this session's frames since its last (re)start alone. After a
        re-creation at client step t the server's history holds frame t padded, exactly a session whose first
        step is t; the noise is derived from (seed, session id, t), so the frames are renumbered here but the
        step of the last one is the client's."""
        t = int(self.chunks[-1].start_step)
        frames = self.sent
        n = len(frames)
        pad = [replace(frames[0], step=i) for i in range(t + 1 - n)]
        obs = pad + [replace(f, step=t + 1 - n + i) for i, f in enumerate(frames)]
        return reference_chunk(engine, obs)


def _tag(chunk) -> str:
    tag = rs.replica_tag(chunk.request_id)
    assert tag, f"request id {chunk.request_id!r} does not name a replica"
    return tag


@pytest.fixture(scope="module")
def robots(cluster):
    """Four sessions, two on each replica (sessions are placed on Ray's hash ring: open robots until both
    replicas hold two)."""
    per: dict[str, list[Robot]] = {}
    spare = []
    for k in range(24):
        r = Robot(cluster.http_url, k)
        tag = _tag(r.act())
        if len(per.setdefault(tag, [])) < 2:
            per[tag].append(r)
        else:
            spare.append(r)
        if len(per) == 2 and all(len(v) == 2 for v in per.values()):
            break
    for r in spare:
        r.client.close()
    assert len(per) == 2 and all(len(v) == 2 for v in per.values()), (
        f"expected two sessions on each of 2 replicas, got { ({t: len(v) for t, v in per.items()}) }"
    )
    yield per
    for rs_ in per.values():
        for r in rs_:
            r.client.close()


def test_each_session_stays_on_one_replica_with_its_own_history(robots, reference_engine):
    everyone = [r for rs_ in robots.values() for r in rs_]
    for _ in range(4):  # interleaved steps of the four sessions
        for r in everyone:
            c = r.act()
            assert not c.session_recreated
            np.testing.assert_allclose(c.actions, r.reference(reference_engine), rtol=1e-4, atol=1e-4)
            # The check sees history: the same frame without this session's past frames gives another chunk.
            fresh = Robot.__new__(Robot)
            fresh.sent, fresh.chunks = r.sent[-1:], r.chunks[-1:]
            assert not np.allclose(c.actions, fresh.reference(reference_engine), rtol=1e-4, atol=1e-4)
    for tag, rs_ in robots.items():
        for r in rs_:
            assert {_tag(c) for c in r.chunks} == {tag}, "a session's requests reached two replicas"
            assert [c.start_step for c in r.chunks] == list(range(len(r.chunks)))


def test_killing_a_replica_recreates_its_sessions_and_says_so(robots, reference_engine, cluster):
    (dead_tag, victims), (live_tag, survivors) = sorted(robots.items())
    ray.kill(rs.replica_actor(dead_tag, cluster.app_name), no_restart=True)
    t0 = time.monotonic()
    for r in victims:
        c = r.act()
        assert c.session_recreated, "a session whose replica was killed came back without the re-created flag"
        assert _tag(c) != dead_tag
        # Restarted history: exactly the reference of a session that begins at this frame.
        assert len(r.sent) == 1
        np.testing.assert_allclose(c.actions, r.reference(reference_engine), rtol=1e-4, atol=1e-4)
    assert time.monotonic() - t0 < 60
    for _ in range(2):  # both groups go on: survivors never restarted, victims continue on their new replica
        for r in victims + survivors:
            c = r.act()
            assert not c.session_recreated
            np.testing.assert_allclose(c.actions, r.reference(reference_engine), rtol=1e-4, atol=1e-4)
    for r in survivors:
        assert {_tag(c) for c in r.chunks} == {live_tag}
        assert not any(c.session_recreated for c in r.chunks)
    for r in victims:
        after = r.chunks[-3:]
        assert len({_tag(c) for c in after}) == 1 and _tag(after[0]) != dead_tag


def test_config_bounds_and_app_builder_arguments():
    assert rs.RayServeConfig(replicas=3).bounds() == (3, 3)
    assert not rs.RayServeConfig(replicas=3).autoscaling
    auto = rs.RayServeConfig(min_replicas=1, max_replicas=4)
    assert auto.bounds() == (1, 4) and auto.autoscaling
    with pytest.raises(ValueError, match="min_replicas"):
        rs.RayServeConfig(min_replicas=5, max_replicas=2)
    with pytest.raises(ValueError, match="ingress_replicas"):
        rs.RayServeConfig(grpc_port=0, ingress_replicas=2)
    with pytest.raises(ValueError, match="unknown keys"):
        rs.app_builder({"replicas": "2", "bogus": "1"})
    assert rs.replica_tag("abc123.f00d") == "abc123" and rs.replica_tag("f00d") == ""


def test_serve_run_refuses_random_paper_size_weights_and_untyped_checkpoint_choices(monkeypatch):
    """`serve run ...:app_builder preset=w2vla-4b` (no ckpt) deployed random 4.97B weights, which w2vla-serve refuses;
    and `trust_pickle=no` reached the replicas as the string "no", which is truthy: unpickling turned on."""
    built = []
    monkeypatch.setattr(rs, "build_app", lambda *a, **kw: built.append((a, kw)) or "app")
    with pytest.raises(ValueError, match=r"random weights.*ckpt=DIR.*allow_random_init=true"):
        rs.app_builder({"preset": "w2vla-4b"})
    with pytest.raises(ValueError, match="trust_pickle: expected true or false, got 'no'"):
        rs.app_builder({"ckpt": "/runs/w2", "trust_pickle": "no"})
    with pytest.raises(ValueError, match="step: expected None or an int"):
        rs.RayServeConfig(step="5")
    assert built == []
    assert rs.app_builder({"preset": "w2vla-4b", "allow_random_init": "true"}) == "app"
    assert rs.app_builder({"ckpt": "/runs/w2", "trust_pickle": "true", "step": "5"}) == "app"
    assert built[-1][1]["ray_config"].trust_pickle is True and built[-1][1]["ray_config"].step == 5


def test_every_replica_loads_the_weights_the_flags_choose(monkeypatch):
    """`w2vla-serve --ray` dropped --step, --unnorm-key and --base-vlm: each replica loaded (ckpt, preset, seed)
    only, so an official run directory served its default step and statistics whatever the flags said. They now
    travel in RayServeConfig (also `serve run ... step=N`) to every replica's load_model."""
    from w2vla_server import launch
    from w2vla_server.args import build_parser, config_from_args

    captured = {}

    def fake_deploy(ckpt, replicas, **kw):
        captured.update(kw, ckpt=ckpt)
        raise RuntimeError("stopped by the test")

    monkeypatch.setattr(rs, "deploy", fake_deploy)
    argv = ["--ray", "--ckpt", "/runs/w2", "--step", "30000", "--unnorm-key", "libero_10", "--base-vlm", "/vlm"]
    argv += ["--vjepa", "/m/vjepa.pt", "--trust-pickle"]
    args = build_parser().parse_args(argv)
    with pytest.raises(RuntimeError, match="stopped by the test"):
        rs.serve_from_cli(args, config_from_args(args))
    choice = launch.checkpoint_choice(captured["ray_config"])
    assert captured["ckpt"] == "/runs/w2" and choice == {
        "step": 30000,
        "unnorm_key": "libero_10",
        "base_vlm": "/vlm",
        "vjepa": "/m/vjepa.pt",
        "trust_pickle": True,
    }
    assert launch.checkpoint_choice(rs.RayServeConfig(step=7))["step"] == 7

    calls = []

    def fake_load_model(*a, **kw):
        calls.append((a, kw))
        raise ValueError("stopped by the test")

    monkeypatch.setattr(launch, "load_model", fake_load_model)
    with pytest.raises(ValueError, match="stopped by the test"):
        rs._load_engine("/runs/w2", "tiny", ServerConfig(device="cpu"), 1.0, choice)
    ((a, kw),) = calls
    assert a == ("/runs/w2", "tiny") and kw["step"] == 30000 and kw["unnorm_key"] == "libero_10"
    assert kw["base_vlm"] == "/vlm" and kw["device"] == "cpu" and kw["vjepa"] == "/m/vjepa.pt" and kw["trust_pickle"]
