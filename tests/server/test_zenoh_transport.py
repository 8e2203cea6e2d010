"""Zenoh transport end to end on loopback (explicit tcp/127.0.0.1 endpoints, no scouting) against the fake
engine: every key, typed `reply_err` payloads for each bad input, the token attachment, health, metrics, shared
memory, a querier that vanishes mid-request, concurrent sessions and draining."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from support import FakeEngine, make_obs, run_robots

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.types import Observation
from w2vla_server.transports.zenoh_service import serve_zenoh, zenoh_config

TOKEN = "z-token"
PREFIX = "test/w2vla"
AUTH = f"Bearer {TOKEN}".encode()


@pytest.fixture(scope="module")
def server():
    engine = FakeEngine(max_sessions=16)
    handle = serve_zenoh(engine, ["tcp/127.0.0.1:0"], PREFIX, token=TOKEN, max_message_bytes=1 << 20)
    yield engine, handle
    handle.stop(5)


@pytest.fixture(scope="module")
def zsession(server):
    s = zenoh.open(zenoh_config("client", [], server[1].endpoints))
    yield s
    s.close()


def query(s, key: str, payload: bytes = b"", attachment: bytes | None = AUTH, timeout: float = 5.0):
    """-> (True, payload bytes) or (False, the decoded typed error)."""
    replies = list(s.get(f"{PREFIX}/{key}", payload=payload, attachment=attachment, timeout=timeout))
    assert len(replies) == 1, replies
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_bytes()
    return False, codec.decode_error(pb.Error.FromString(r.err.payload.to_bytes()))


def create(s, sid: str = "") -> str:
    ok, b = query(s, "sessions/create", pb.CreateSessionRequest(session_id=sid).SerializeToString())
    assert ok, b
    return pb.Session.FromString(b).session_id


def act(s, obs: Observation):
    ok, b = query(s, "act", codec.encode_observation(obs).SerializeToString())
    return (ok, codec.decode_chunk(pb.ActionChunk.FromString(b)) if ok else b)


# ----------------------------------------------------------------------------------------------- round trips
def test_metadata_sessions_and_act(zsession, engine):
    ok, b = query(zsession, "metadata")
    assert ok and codec.decode_metadata(pb.Metadata.FromString(b)) == engine.metadata
    sid = create(zsession, "arm-1")
    assert sid == "arm-1"
    ok, c = act(zsession, make_obs(engine, sid, 0, main=51, wrist=102, instruction="abc"))
    assert ok and c.start_step == 0 and c.actions.shape == (8, 7)
    np.testing.assert_allclose(c.actions[0, :6], [0.2, 0.4, 0.4, 0, 0.5, 3], rtol=1e-6)
    ok, c = act(zsession, make_obs(engine, sid, 1, wrist=0))
    assert ok and c.actions[0, 2] == pytest.approx(0.3)
    ok, b = query(zsession, "sessions/reset", pb.SessionRequest(session_id=sid).SerializeToString())
    assert ok and pb.Session.FromString(b).next_step == 0 and engine.session_next_step(sid) == 0
    ok, b = query(zsession, "sessions/close", pb.SessionRequest(session_id=sid).SerializeToString())
    assert ok and b == b"" and not engine.has_session(sid)
    ok, err = act(zsession, make_obs(engine, sid, 0))
    assert not ok and err.code == "NOT_FOUND" and err.session_id == sid


def test_querier_with_no_consolidation_and_timeout_parameter(zsession, engine):
    sid = create(zsession)
    q = zsession.declare_querier(f"{PREFIX}/act", timeout=5, consolidation=zenoh.ConsolidationMode.NONE)
    for step in range(3):
        r = q.get(
            payload=codec.encode_observation(make_obs(engine, sid, step)).SerializeToString(), attachment=AUTH
        ).recv()
        assert codec.decode_chunk(pb.ActionChunk.FromString(r.ok.payload.to_bytes())).start_step == step
    q.undeclare()
    ok, err = query(
        zsession, "act?timeout_s=soon", codec.encode_observation(make_obs(engine, sid, 3)).SerializeToString()
    )
    assert not ok and err.field == "timeout_s"


def test_observations_travel_through_shared_memory(server, zsession, engine):
    """zenoh 1.10.2's default SHM transport: a 224x224 observation from a same-host session arrives SHM-backed."""
    big = FakeEngine(image_size=224)
    with serve_zenoh(big, ["tcp/127.0.0.1:0"], "shm/w2vla") as h:
        s = zenoh.open(zenoh_config("client", [], h.endpoints))
        try:
            sid = big.create_session().session_id
            for step in range(5):
                obs = codec.encode_observation(make_obs(big, sid, step)).SerializeToString()
                r = next(iter(s.get("shm/w2vla/act", payload=obs, timeout=5)))
                assert r.ok is not None
            assert h.stats["queries"] == 5 and h.stats["errors"] == 0, h.stats
            if h.stats["shm_payloads"] == 0:
                # Zenoh negotiates SHM per link and falls back to the network buffer silently (seen on a fresh
                # virtual environment); the round trips above still passed, so report rather than fail.
                pytest.skip(f"zenoh did not negotiate shared memory on this host: {h.stats}")
        finally:
            s.close()


# ----------------------------------------------------------------------------------------------- bad input
def _obs(engine, sid, **images):
    base = make_obs(engine, sid, 0)
    imgs = dict(base.images)
    for k, v in images.items():
        if v is None:
            imgs.pop(k)
        else:
            imgs[k] = v
    return Observation(images=imgs, state=base.state, session_id=sid, instruction="pick")


@pytest.mark.parametrize(
    "case,field,code",
    [
        ("wrong dtype", "images['main']", "INVALID_ARGUMENT"),
        ("wrong shape", "images['main']", "INVALID_ARGUMENT"),
        ("missing view", "images['wrist']", "INVALID_ARGUMENT"),
        ("NaN state", "state", "INVALID_ARGUMENT"),
        ("gapped step", "step", "FAILED_PRECONDITION"),
    ],
)
def test_bad_observations_reply_err_with_the_typed_error(zsession, engine, case, field, code):
    sid = create(zsession)
    obs = {
        "wrong dtype": lambda: _obs(engine, sid, main=np.zeros((32, 32, 3), np.int16)),
        "wrong shape": lambda: _obs(engine, sid, main=np.zeros((32, 31, 3), np.uint8)),
        "missing view": lambda: _obs(engine, sid, wrist=None),
        "NaN state": lambda: Observation(
            images=make_obs(engine).images, state=np.full(8, np.inf, np.float32), session_id=sid
        ),
        "gapped step": lambda: make_obs(engine, sid, 2),
    }[case]()
    ok, err = act(zsession, obs)
    assert not ok and err.code == code and err.field == field and err.expected and err.request_id
    assert engine.session_next_step(sid) == 0
    assert act(zsession, make_obs(engine, sid, 0))[0]


def test_malformed_payloads(zsession, engine):
    sid = create(zsession)
    ok, err = query(zsession, "act", b"\x0a\xff\xff")
    assert not ok and err.field == "payload" and err.code == "INVALID_ARGUMENT"
    m = codec.encode_observation(make_obs(engine, sid, 0))
    m.instruction = ""
    ok, err = query(zsession, "act", m.SerializeToString() + b"\x32\x02\xc3\x28")
    assert not ok and err.field == "instruction" and err.expected == "UTF-8 text"
    m = codec.encode_observation(make_obs(engine, sid, 0))
    m.images["wrist"].dtype = "<U4"
    ok, err = query(zsession, "act", m.SerializeToString())
    assert not ok and err.field == "images['wrist']" and "'<U4'" in err.got
    ok, err = query(zsession, "sessions/reset", b"")
    assert not ok and err.field == "session_id"


def test_oversized_payload(zsession, engine):
    ok, err = query(zsession, "act", b"\0" * ((1 << 20) + 10))
    assert not ok and err.field == "payload" and err.expected == f"<= {1 << 20} bytes"


def test_unknown_session_too_many_sessions_unknown_key(zsession, engine):
    ok, err = act(zsession, make_obs(engine, "ghost", 0))
    assert not ok and err.code == "NOT_FOUND"
    for _ in range(16):
        create(zsession)
    ok, err = query(zsession, "sessions/create")
    assert not ok and err.code == "RESOURCE_EXHAUSTED"
    ok, err = query(zsession, "sessions/list")
    assert not ok and err.field == "key_expr"


def test_token_attachment(zsession, engine):
    ok, err = query(zsession, "metadata", attachment=None)
    assert not ok and err.code == "UNAUTHENTICATED" and err.got == "nothing"
    ok, err = query(zsession, "metadata", attachment=b"Bearer wrong")
    assert not ok and isinstance(err, errors.AuthError) and err.message == "wrong bearer token"
    assert query(zsession, "metadata", attachment=TOKEN.encode())[0]  # the bare token works too


def test_health_warmup_internal_error_and_metrics(zsession, engine):
    assert query(zsession, "health") == (True, b"SERVING")
    sid = create(zsession)
    engine.set_ready(False)
    ok, err = query(zsession, "health")
    assert not ok and err.code == "UNAVAILABLE"
    ok, err = act(zsession, make_obs(engine, sid, 0))
    assert not ok and err.code == "UNAVAILABLE"
    engine.set_ready(True)
    engine.fail_with = ValueError("secret internals")
    ok, err = act(zsession, make_obs(engine, sid, 0))
    assert not ok and err.code == "INTERNAL" and "secret" not in err.message and err.request_id in err.message
    engine.fail_with = None
    ok, text = query(zsession, "metrics")
    assert ok and b"w2vla_fake_requests_total" in text and b"w2vla_zenoh_errors_total" in text


def test_config_is_loopback_only():
    c = zenoh_config("peer", ["tcp/127.0.0.1:7447"], [])
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


# ----------------------------------------------------------------------------------------------- faults, load
def test_querier_that_vanishes_mid_request(server, engine):
    sid = engine.create_session().session_id
    engine.delay_s = 0.3
    gone = zenoh.open(zenoh_config("client", [], server[1].endpoints))
    gone.get(
        f"{PREFIX}/act",
        payload=codec.encode_observation(make_obs(engine, sid, 0)).SerializeToString(),
        attachment=AUTH,
        timeout=5,
    )
    while engine.acts_started == 0:
        time.sleep(0.005)
    gone.close()  # before the reply
    engine.delay_s = 0.0
    deadline = time.monotonic() + 5
    while engine.session_next_step(sid) != 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    s = zenoh.open(zenoh_config("client", [], server[1].endpoints))
    try:
        ok, c = act(s, make_obs(engine, sid, 1))
        assert ok and c.start_step == 1
    finally:
        s.close()


def test_eight_concurrent_sessions(zsession, engine):
    engine.delay_s = 0.002
    failures = []

    def robot(k: int):
        sid = create(zsession)
        for step in range(5):
            ok, c = act(zsession, make_obs(engine, sid, step, wrist=10 * (k + 1)))
            if not ok or c.start_step != step or abs(c.actions[0, 2] - 10 * (k + 1) / 255) > 1e-6:
                failures.append((k, step))

    run_robots(robot, 8)
    assert not failures


def test_stop_finishes_in_flight_queries():
    engine = FakeEngine(delay_s=0.3)
    h = serve_zenoh(engine, ["tcp/127.0.0.1:0"], "drain/w2vla")
    s = zenoh.open(zenoh_config("client", [], h.endpoints))
    try:
        sid = engine.create_session().session_id
        replies = s.get(
            "drain/w2vla/act", payload=codec.encode_observation(make_obs(engine, sid, 0)).SerializeToString(), timeout=5
        )
        while engine.acts_started == 0:
            time.sleep(0.005)
        h.stop(5)
        r = list(replies)
        assert len(r) == 1 and r[0].ok is not None
    finally:
        s.close()


def test_a_service_never_stopped_does_not_keep_the_process_alive(tmp_path):
    """Python joins non-daemon threads before atexit handlers run: the service must start none (a test server that
    is stopped at exit hung the suite when a zenoh callback queryable, which runs callbacks on a non-daemon thread
    of zenoh's, replaced the FIFO channel for a while). Nor may it abort the exit: a daemon worker still blocked in
    zenoh's native recv() when finalization closes the session is killed inside zenoh's frames ("FATAL: exception
    not rethrown", rc -6, under CPU load), so the service stops itself from atexit, before finalization. The
    child's own atexit hook, registered first and so run last, sees the workers finished."""
    script = tmp_path / "leak.py"
    script.write_text(
        "import atexit\n"
        "from support import FakeEngine\n"
        "from w2vla_server.transports.zenoh_service import serve_zenoh\n"
        "atexit.register(lambda: print('workers alive at exit:', sum(t.is_alive() for t in h._workers), flush=True))\n"
        "h = serve_zenoh(FakeEngine(), ['tcp/127.0.0.1:0'], 'leak/w2vla')\n"
        "print('serving', flush=True)\n"
    )
    tests_dir = str(Path(__file__).parent)
    r = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": tests_dir},
    )
    assert r.returncode == 0 and "serving" in r.stdout, r.stderr[-2000:]
    assert "workers alive at exit: 0" in r.stdout, r.stdout
