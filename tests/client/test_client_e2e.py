"""W2VLAClient against a real in-process server (tiny preset) on 127.0.0.1, for every transport installed:
metadata, act with a dict and an Observation, reset, typed errors, deadlines, a server restart with reconnect,
and the real-time controller (crossfade and RTC) on top of the client."""

from __future__ import annotations

import importlib.util
import os
import threading
import time

import numpy as np
import pytest

testing = pytest.importorskip("w2vla_server.testing")

from w2vla_client import Observation, RealtimeController, W2VLAClient, errors
from w2vla_client.images import resize_uint8
from w2vla_client.types import RTCRequest

TOKEN = "s3cret"


def _available():
    out = ["grpc"]
    if importlib.util.find_spec("fastapi") and importlib.util.find_spec("uvicorn"):
        out.append("http")
    if importlib.util.find_spec("zenoh"):
        out.append("zenoh")
    return tuple(out)


TRANSPORTS = _available()


@pytest.fixture(scope="module")
def model():
    return testing.tiny_model(0)


@pytest.fixture(scope="module")
def srv(model):
    with testing.start_server(transports=TRANSPORTS, model=model, seed=0, token=TOKEN) as s:
        yield s


def address(s, transport):
    return {"grpc": s.grpc_address, "http": s.http_url, "zenoh": s.zenoh_endpoint}[transport]


def make_client(s, transport, **kw):
    kw.setdefault("token", TOKEN)
    kw.setdefault("timeout_s", 10.0)
    return W2VLAClient(address(s, transport), transport=transport, **kw)


def camera_frames(md, seed=0, scale=3):
    """Frames larger than the model's sizes (the client resizes them) and not square."""
    rng = np.random.default_rng(seed)
    return {
        v: rng.integers(0, 256, (md.image_size * scale, md.image_size * scale + 8, 3), np.uint8)
        for v in md.required_views
    }


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_metadata_act_dict_and_observation_reset(srv, transport):
    md_server = srv.metadata
    with make_client(srv, transport) as c:
        md = c.metadata
        assert md == md_server
        imgs = camera_frames(md)
        state = np.linspace(-0.5, 0.5, md.state_dim).astype(np.float32)
        ch0 = c.act({"images": imgs, "state": state, "prompt": "pick up the red cube"})
        assert ch0.actions.shape == (md.action_horizon, md.action_dim) and ch0.actions.dtype == np.float32
        assert ch0.start_step == 0 and ch0.session_id == c.session_id and ch0.request_id
        assert ch0.timings.total_ms > 0 and not ch0.session_recreated
        # The chunk is the one the server must compute for this session's step 0 from the frames the client
        # sent: main views at image_size, wrist views at max(image_size, wrist_image_size).
        sent = {
            v: resize_uint8(a, md.image_size if v in md.main_views else max(md.image_size, md.wrist_image_size))
            for v, a in imgs.items()
        }
        ref = testing.reference_chunk(
            srv.engine,
            [
                Observation(
                    images=sent, state=state, session_id=c.session_id, step=0, instruction="pick up the red cube"
                )
            ],
        )
        np.testing.assert_allclose(ch0.actions, ref, atol=1e-4)
        ch1 = c.act(Observation(images=imgs, state=state, instruction="pick up the red cube"))
        assert ch1.start_step == 1 and c.step == 2
        c.reset()
        assert c.step == 0 and c.act({"images": imgs, "state": state}).start_step == 0
        sid = c.session_id
    assert sid not in srv.engine.sessions.ids()  # close() closed the session on the server
    # Without client-side resizing the server resizes the full frames itself: its reference, exactly.
    with make_client(srv, transport, resize_images=False) as c:
        ch = c.act({"images": imgs, "state": state, "prompt": "pick up the red cube"})
        ref = testing.reference_chunk(
            srv.engine,
            [
                Observation(
                    images=imgs, state=state, session_id=c.session_id, step=0, instruction="pick up the red cube"
                )
            ],
        )
        np.testing.assert_allclose(ch.actions, ref, atol=1e-4)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_reset_with_a_session_id_runs_the_next_episode_in_that_session(srv, transport):
    """reset(session_id=...) closes the current session and opens the named one at step 0. This server has a seed
    (0): a request's noise comes from (seed, session id, step), so the same id repeats the same chunk and another id
    gives another; that is what makes a seeded evaluation repeat (w2vla-demo --seed, w2vla-eval --session-prefix)."""
    md = srv.metadata
    obs = {"images": camera_frames(md), "state": np.zeros(md.state_dim, np.float32)}
    ep_a, ep_b = f"episode-a-{transport}", f"episode-b-{transport}"
    with make_client(srv, transport) as c:
        c.act(obs)
        c.act(obs)
        first = c.session_id
        c.reset(session_id=ep_a)
        assert c.step == 0 and first not in srv.engine.sessions.ids()  # the old session was closed
        a = c.act(obs)
        assert a.session_id == c.session_id == ep_a and a.start_step == 0 and not a.session_recreated
        c.act(obs)
        c.reset(session_id=ep_b)
        b = c.act(obs)
        c.reset(session_id=ep_a)
        again = c.act(obs)
        assert again.session_id == ep_a and again.start_step == 0
        c.reset(session_id=ep_a)  # the current id: a plain reset of this session
        assert c.step == 0 and c.session_id == ep_a and c.act(obs).start_step == 0
        # an id the server would refuse fails here, naming the rule, and the client keeps its session (before, the
        # reset took "has space" and every later act failed at the server until another reset)
        for bad in ("", "has space", "x" * 65, "a/b", "trailing-newline\n"):
            with pytest.raises(ValueError, match="session_id: expected 1-64 letters, digits"):
                c.reset(session_id=bad)
        assert c.session_id == ep_a and c.act(obs).start_step == 1
    with pytest.raises(ValueError, match="session_id: expected 1-64 letters, digits"):
        make_client(srv, transport, session_id="has space")
    np.testing.assert_allclose(again.actions, a.actions, atol=1e-6)
    assert not np.allclose(b.actions, a.actions, atol=1e-3)  # the session id is in the noise


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_typed_errors(srv, transport):
    md = srv.metadata
    imgs = camera_frames(md)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, transport) as c:
        with pytest.raises(errors.InvalidObservationError) as e:
            c.act({"images": {**imgs, "top_cam": imgs[md.required_views[0]]}, "state": state})
        assert e.value.field == "images" and "top_cam" in e.value.got and e.value.request_id
        missing = {k: v for k, v in imgs.items() if k != md.required_views[-1]}
        with pytest.raises(errors.InvalidObservationError, match="missing"):
            c.act({"images": missing, "state": state})
        with pytest.raises(errors.InvalidObservationError) as e:
            c.act({"images": imgs, "state": np.zeros(md.state_dim + 3, np.float32)})
        assert e.value.field == "state"
        assert c.act({"images": imgs, "state": state}).start_step == 0  # the session is unharmed
    for bad in ("wrong", None):
        with make_client(srv, transport, token=bad, reconnect=False) as c, pytest.raises(errors.AuthError):
            _ = c.metadata


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_passed_deadline_is_typed_and_the_session_goes_on(srv, transport):
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, transport) as c:
        c.act({"images": imgs, "state": state})
        with pytest.raises(errors.DeadlineExceededError):
            c.act({"images": imgs, "state": state}, timeout_s=0.0005)
        # Whether or not the server consumed that step, the next act lands (resynchronized if needed).
        ch = c.act({"images": imgs, "state": state})
        assert ch.start_step in (1, 2)


def test_server_restart_every_transport_reconnects_with_a_recreated_session(model):
    """Stop the server, start a new one on the same ports: each client's next act succeeds, in a session
    re-created under the same id with steps from 0, and the client says so. The gRPC client's act is already
    in flight (retrying with backoff) while the server is down."""
    with testing.start_server(transports=TRANSPORTS, model=model, token=TOKEN) as s1:
        md = s1.metadata
        imgs = camera_frames(md, scale=1)
        state = np.zeros(md.state_dim, np.float32)
        ports = dict(grpc_port=s1.grpc_port)
        if "http" in TRANSPORTS:
            ports["http_port"] = int(s1.http_url.rsplit(":", 1)[1])
        if "zenoh" in TRANSPORTS:
            ports["zenoh_listen"] = (s1.zenoh_endpoint,)
        flagged = []
        clients = {
            t: make_client(s1, t, reconnect_timeout_s=60.0, on_session_recreated=flagged.append) for t in TRANSPORTS
        }
        sids = {}
        for t, c in clients.items():
            c.act({"images": imgs, "state": state})
            assert c.act({"images": imgs, "state": state}).start_step == 1
            sids[t] = c.session_id
    # The server is down now. An act issued meanwhile keeps retrying until the new server answers.
    result = {}

    def act_during_outage():
        try:
            result["chunk"] = clients["grpc"].act({"images": imgs, "state": state})
        except Exception as e:  # noqa: BLE001 - reported below
            result["error"] = e

    th = threading.Thread(target=act_during_outage)
    th.start()
    time.sleep(0.3)
    assert th.is_alive()  # still retrying: the server is gone
    try:
        with testing.start_server(transports=TRANSPORTS, model=model, token=TOKEN, **ports):
            th.join(60.0)
            assert "error" not in result, result
            chunks = {"grpc": result["chunk"]}
            for t in TRANSPORTS:
                if t != "grpc":
                    chunks[t] = clients[t].act({"images": imgs, "state": state})
            for t, ch in chunks.items():
                c = clients[t]
                assert ch.session_recreated and ch.start_step == 0, t
                assert c.session_id == sids[t] and c.sessions_recreated == 1, t
                assert not c.act({"images": imgs, "state": state}).session_recreated  # once only
            assert clients["grpc"].reconnects >= 1
            assert len(flagged) == len(TRANSPORTS)
    finally:
        for c in clients.values():
            c.close()


@pytest.mark.parametrize("blend", ["crossfade", "rtc"])
def test_controller_plays_a_real_servers_chunks(srv, blend):
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    sent = []
    with make_client(srv, "grpc") as c:
        ctrl = RealtimeController(
            c,
            control_hz=200.0,
            get_observation=lambda: {"images": imgs, "state": state},
            send_action=sent.append,
            blend=blend,
        )
        with ctrl:
            time.sleep(2.0)
        st = ctrl.stats()
    assert st.request_errors == 0, st.last_error
    assert st.chunks_received >= 3 and st.chunk_switches >= 2
    assert len(sent) > 100 and all(a.shape == (md.action_dim,) for a in sent[:5])
    assert np.all(np.isfinite(np.asarray(sent)))
    if blend == "rtc":  # the server accepted the guidance requests (a mismatch would be a StepOrderError)
        assert c.step_resyncs == 0


def test_rtc_request_through_the_client(srv):
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, "grpc") as c:
        first = c.act({"images": imgs, "state": state})
        rtc = RTCRequest(delay_steps=2, executed_steps=1, prev_chunk_start_step=first.start_step)
        ch = c.act(Observation(images=imgs, state=state, rtc=rtc))
        assert ch.start_step == 1
        # Guided toward the previous plan: the frozen prefix follows the unexecuted rest of the first chunk,
        # which an unguided chunk (another session, other noise) does not.
        with make_client(srv, "grpc") as other:
            other.act({"images": imgs, "state": state})
            free = other.act({"images": imgs, "state": state})
        guided_err = np.abs(ch.actions[:2] - first.actions[1:3]).max()
        free_err = np.abs(free.actions[:2] - first.actions[1:3]).max()
        assert guided_err < 0.1 and guided_err < 0.2 * free_err, (guided_err, free_err)


# ----------------------------------------------------------------------------------------------- gRPC stream path
def test_grpc_acts_share_one_stream_and_a_typed_error_keeps_it_open(srv):
    """The default gRPC act path is one bidirectional Stream call: successive acts reuse it, a bad observation
    comes back as its typed error without breaking it, and the session's steps go on."""
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, "grpc") as c:
        assert c.act({"images": imgs, "state": state}).start_step == 0
        stream = c.transport._stream
        assert stream is not None and not stream.broken
        with pytest.raises(errors.InvalidObservationError) as e:
            c.act({"images": imgs, "state": np.full(md.state_dim, np.nan, np.float32)})
        assert e.value.field == "state"
        assert c.act({"images": imgs, "state": state}).start_step == 1
        assert c.transport._stream is stream and not stream.broken


def test_grpc_stream_deadline_cancels_the_call_and_the_next_act_opens_a_new_one(srv):
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, "grpc") as c:
        c.act({"images": imgs, "state": state})
        first = c.transport._stream
        t0 = time.perf_counter()
        with pytest.raises(errors.DeadlineExceededError):
            c.act({"images": imgs, "state": state}, timeout_s=0.001)
        # The watchdog, woken for a deadline earlier than the one it slept toward, cancels at that deadline, not
        # after the server's own 30 s request timeout.
        assert time.perf_counter() - t0 < 2.0
        assert first.broken
        ch = c.act({"images": imgs, "state": state})
        assert ch.start_step in (1, 2)
        assert c.transport._stream is not first and not c.transport._stream.broken
        first._watchdog.join(timeout=2.0)  # the broken stream was closed: its watchdog is gone
        assert not first._watchdog.is_alive()


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux /proc")
def test_grpc_stream_watchdog_does_not_poll(srv):
    """Between steps and during one the watchdog sleeps toward a deadline (it used to wake every 20 ms)."""
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, "grpc") as c:
        c.act({"images": imgs, "state": state})
        nid = c.transport._stream._watchdog.native_id

        def switches() -> int:
            with open(f"/proc/self/task/{nid}/status") as f:
                return int(f.read().split("voluntary_ctxt_switches:")[1].split()[0])

        before = switches()
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # steps back to back, then idle
            c.act({"images": imgs, "state": state})
        time.sleep(0.3)
        assert switches() - before <= 3
        assert c.act({"images": imgs, "state": state}, timeout_s=5.0).start_step > 1


def test_grpc_unary_mode_sends_act_calls(srv):
    md = srv.metadata
    imgs = camera_frames(md, scale=1)
    state = np.zeros(md.state_dim, np.float32)
    with make_client(srv, "grpc", grpc_stream=False) as c:
        a = c.act({"images": imgs, "state": state})
        b = c.act({"images": imgs, "state": state})
        assert (a.start_step, b.start_step) == (0, 1)
        assert c.transport._stream is None  # no Stream call was opened
