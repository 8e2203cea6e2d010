"""Zenoh fan-out: two in-process servers under distinct prefixes behind an in-process Zenoh router (loopback,
explicit endpoints, no scouting); a robot discovers both through the router, picks one by its metadata, and its
chunks are exactly what that server computes for that session (the other server is never involved)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

pytest.importorskip("zenoh")

from w2vla_client import discovery
from w2vla_client.types import Observation
from w2vla_server.scale import zenoh_fanout as zf
from w2vla_server.testing import make_observation, reference_chunk, start_server, tiny_model


@pytest.fixture(scope="module")
def fleet():
    with contextlib.ExitStack() as stack:
        router = stack.enter_context(zf.start_router(["tcp/127.0.0.1:0"]))
        servers = {}
        for name, seed in (("a", 0), ("b", 1)):
            srv = stack.enter_context(
                start_server(
                    transports=("zenoh",),
                    model=tiny_model(seed),
                    seed=seed,
                    model_id=f"tiny-{name}",
                    zenoh_prefix=discovery.server_prefix("w2vla", name),
                    zenoh_connect=(router.endpoint,),
                    max_batch=2,
                    warmup=False,
                )
            )
            stack.enter_context(zf.announce(srv.engine, [router.endpoint], name))
            servers[name] = srv
        yield router, servers


def _obs(md, step: int, seed: int) -> Observation:
    return make_observation(md, step=step, seed=seed)


def test_discover_lists_both_servers_with_their_metadata(fleet):
    router, servers = fleet
    entries = discovery.discover([router.endpoint], timeout_s=3.0)
    assert [e.name for e in entries] == ["a", "b"]
    for e in entries:
        assert e.prefix == f"w2vla/servers/{e.name}"
        assert e.metadata.model_id == f"tiny-{e.name}"
        assert e.metadata.action_dim == servers[e.name].metadata.action_dim
        assert e.ready and e.max_sessions == servers[e.name].metadata.max_sessions
    with pytest.raises(ValueError, match="model_id='nope'"):
        discovery.pick(entries, model_id="nope")


def test_robot_picks_by_metadata_and_gets_that_servers_chunks(fleet):
    router, servers = fleet
    for want in ("b", "a"):
        client = discovery.connect([router.endpoint], model_id=f"tiny-{want}", timeout_s=30.0, resize_images=False)
        try:
            assert client.fleet_entry.name == want
            md = client.metadata
            assert md.model_id == f"tiny-{want}"
            sent, chunks = [], []
            for t in range(3):
                o = _obs(md, t, seed=10 + t)
                c = client.act(Observation(images=o.images, state=o.state, instruction=o.instruction))
                sent.append(o)
                chunks.append(c)
            sid = client.session_id
            eng = servers[want].engine
            assert sid in eng.sessions.ids()
            other = servers["b" if want == "a" else "a"].engine
            assert sid not in other.sessions.ids()
            # History continuity on the chosen server: each chunk is what that server computes from this session's
            # own frames (steps 0..t) in process.
            from dataclasses import replace

            for t, c in enumerate(chunks):
                obs_t = [replace(o, session_id=sid, step=i) for i, o in enumerate(sent[: t + 1])]
                np.testing.assert_allclose(c.actions, reference_chunk(eng, obs_t), rtol=1e-4, atol=1e-4)
                assert not c.session_recreated
        finally:
            client.close()


def test_least_loaded_server_wins_when_both_match(fleet):
    router, servers = fleet
    held = [servers["a"].engine.create_session() for _ in range(3)]
    try:
        entries = discovery.discover([router.endpoint], timeout_s=3.0)
        by = {e.name: e for e in entries}
        assert by["a"].sessions >= by["b"].sessions + 3
        assert discovery.pick(entries, action_dim=servers["a"].metadata.action_dim).name == "b"
    finally:
        for s in held:
            servers["a"].engine.close_session(s.session_id)


def test_serve_loads_the_model_with_every_w2vla_serve_model_flag(monkeypatch, capsys):
    """`zenoh_fanout serve` said its other flags were w2vla-serve's, but it loaded with (ckpt, preset, seed) only:
    --step, --unnorm-key, --base-vlm, --device and --dtype were dropped, and a paper-size preset without --ckpt got
    random weights where w2vla-serve refuses it. Both now go through launch.load_model_from_args."""
    from w2vla_server import launch

    calls = []

    def fake_load_model(*args, **kwargs):
        calls.append((args, kwargs))
        raise ValueError("stopped here by the test")

    monkeypatch.setattr(launch, "load_model", fake_load_model)
    base = ["serve", "--router", "tcp/127.0.0.1:1", "--name", "gpu0", "--no-grpc", "--no-http"]
    flags = ["--ckpt", "/runs/w2vla", "--step", "30000", "--unnorm-key", "libero_10", "--base-vlm", "/vlm"]
    flags += ["--vjepa", "/m/vjepa.pt", "--trust-pickle"]
    assert zf.main(base + flags + ["--device", "cpu", "--dtype", "bfloat16", "--seed", "3"]) == 2
    assert "stopped here by the test" in capsys.readouterr().err
    ((args, kwargs),) = calls
    assert args == ("/runs/w2vla", "tiny") and kwargs["seed"] == 3
    assert (kwargs["step"], kwargs["unnorm_key"], kwargs["base_vlm"]) == (30000, "libero_10", "/vlm")
    assert (kwargs["device"], kwargs["dtype"]) == ("cpu", "bfloat16")
    assert (kwargs["vjepa"], kwargs["trust_pickle"]) == ("/m/vjepa.pt", True)
    calls.clear()
    assert zf.main(base + ["--preset", "w2vla-4b"]) == 2  # no --ckpt: refused before anything is built
    assert "--allow-random-init" in capsys.readouterr().err and calls == []


def test_serve_exits_1_without_announcing_when_the_warm_up_fails(monkeypatch, capsys):
    """`zenoh_fanout serve` announced a server whose warm-up had failed and ran forever (w2vla-serve exits 1)."""
    import w2vla_server.engine as engine_pkg
    from w2vla_server import launch

    closed, announced = [], []

    class FailedEngine:
        state = "failed"

        def __init__(self, model, cfg):
            pass

        def start(self, wait=False):
            return self

        def close(self, timeout=None):
            closed.append(timeout)

    monkeypatch.setattr(launch, "load_model", lambda *a, **kw: (object(), "a test model"))
    monkeypatch.setattr(engine_pkg, "Engine", FailedEngine, raising=False)
    monkeypatch.setattr(zf, "announce", lambda *a, **kw: announced.append(a))
    base = ["serve", "--router", "tcp/127.0.0.1:1", "--name", "gpu0", "--no-grpc", "--no-http"]
    assert zf.main(base) == 1
    assert "warm-up failed" in capsys.readouterr().err and closed == [0] and announced == []
