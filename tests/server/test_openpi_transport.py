"""openpi websocket transport end to end: the UNMODIFIED PyPI `openpi-client` (`WebsocketClientPolicy`, its
`ActionChunkBroker`) gets metadata and chunks with LIBERO observations; ALOHA/DROID key tables; the wire bytes
(binary frames, bytes-keyed `__ndarray__` maps); text frame + 1011 for every bad input; token; /healthz on the same
port; one session per connection; episodes (openpi's `reset()` sends nothing: a new prompt, a pause, an
`episode_start` flag or openpi PR #919's control frames start a fresh history; the same prompt keeps it); a client
that vanishes mid-request; concurrent robots; draining."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("websockets")
msgpack = pytest.importorskip("msgpack")
openpi_client = pytest.importorskip("openpi_client")

from openpi_client import msgpack_numpy as openpi_msgpack
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.runtime.agents.policy_agent import PolicyAgent
from openpi_client.runtime.environment import Environment
from openpi_client.runtime.runtime import Runtime
from openpi_client.runtime.subscriber import Subscriber
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from support import FakeEngine, run_robots
from websockets.exceptions import ConnectionClosed, ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from w2vla_server.transports.openpi_ws import DEFAULT_KEY_MAP, serve_openpi

TOKEN = "pi-token"
# openpi-client 0.1.2 calls websockets' connect() without a context manager (its code, not ours).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def server():
    engine = FakeEngine(max_sessions=12)
    handle = serve_openpi(engine, "127.0.0.1", 0, token=TOKEN, max_message_bytes=1 << 20)
    yield engine, handle
    handle.stop(5)


@pytest.fixture
def port(server, engine):
    return server[1].port


def libero(main=10, wrist=20, state0=0.5, prompt="pick up the black bowl", size=32) -> dict:
    state = np.zeros(8, np.float32)
    state[0] = state0
    return {
        "observation/image": np.full((size, size, 3), main, np.uint8),
        "observation/wrist_image": np.full((size, size, 3), wrist, np.uint8),
        "observation/state": state,
        "prompt": prompt,
    }


def raw_connect(port, token=TOKEN):
    return connect(
        f"ws://127.0.0.1:{port}",
        compression=None,
        max_size=None,
        proxy=None,
        open_timeout=5,
        additional_headers={"Authorization": f"Bearer {token}"} if token else None,
    )


def wait_sessions(engine, n, timeout=5.0):
    deadline = time.monotonic() + timeout
    while engine.n_sessions != n and time.monotonic() < deadline:
        time.sleep(0.01)
    return engine.n_sessions


# ----------------------------------------------------------------------------------------------- openpi-client
def test_unmodified_openpi_client_gets_metadata_and_chunks(port, engine):
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    md = policy.get_server_metadata()
    assert md["action_horizon"] == 8 and md["action_dim"] == 7 and md["protocol"] == "openpi"
    assert md["required_views"] == ["main", "wrist"] and engine.has_session(md["session_id"])
    out = policy.infer(libero(main=51, wrist=102, prompt="abc"))
    a = out["actions"]
    assert a.shape == (8, 7) and a.dtype == np.float32
    np.testing.assert_allclose(a[0, :6], [0.2, 0.4, 0.4, 0, 0.5, 3], rtol=1e-6)
    assert set(out["server_timing"]) == {"infer_ms"} and "infer_ms" in out["policy_timing"]
    out = policy.infer(libero(wrist=0, prompt="abc"))
    assert out["start_step"] == 1 and out["actions"][0, 2] == pytest.approx(0.3)  # this connection's history
    assert "prev_total_ms" in out["server_timing"]
    assert engine.last_obs.instruction == "abc"
    policy.reset()  # a no-op on the wire, as in openpi
    policy._ws.close()
    assert wait_sessions(engine, 0) == 0  # the session ends with the connection


def test_action_chunk_broker_slices_our_reply(port, engine):
    broker = ActionChunkBroker(WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN), action_horizon=4)
    before = engine.requests
    rows = [broker.infer(libero())["actions"] for _ in range(6)]
    assert all(r.shape == (7,) for r in rows) and [int(r[6]) for r in rows] == [0, 1, 2, 3, 0, 1]
    assert engine.requests - before == 2


def test_aloha_and_droid_keys_are_mapped(port, engine):
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)

    def chw(v: int) -> np.ndarray:
        return np.full((3, 32, 32), v, np.uint8)

    policy.infer(
        {
            "images": {"cam_high": chw(51), "cam_left_wrist": chw(102), "cam_right_wrist": chw(1), "cam_low": chw(2)},
            "state": np.arange(8, dtype=np.float64),
            "prompt": "fold",
        }
    )
    o = engine.last_obs
    assert o.images["main"].shape == (32, 32, 3) and o.images["main"][0, 0, 0] == 51
    assert set(o.images) == {"main", "wrist"} and o.state.dtype == np.float32 and o.instruction == "fold"
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    policy.infer(
        {
            "observation/exterior_image_1_left": np.full((32, 32, 3), 1.0, np.float32),  # float [0, 1]
            "observation/wrist_image_left": np.zeros((32, 32, 3), np.uint8),
            "observation/gripper_position": np.array([7.0]),
            "observation/joint_position": np.arange(7, dtype=np.float32),
            "prompt": "x",
        }
    )
    o = engine.last_obs
    assert o.images["main"][0, 0, 0] == 255
    np.testing.assert_array_equal(o.state, [0, 1, 2, 3, 4, 5, 6, 7])  # joints then gripper, in table order


def test_custom_key_map():
    engine = FakeEngine()
    with serve_openpi(
        engine, "127.0.0.1", 0, key_map={"cam": "main", "hand": "wrist", "q": "state", "task": "instruction"}
    ) as h:
        out = WebsocketClientPolicy("127.0.0.1", h.port).infer(
            {
                "cam": np.zeros((32, 32, 3), np.uint8),
                "hand": np.zeros((32, 32, 3), np.uint8),
                "q": np.zeros(8, np.float32),
                "task": "t",
            }
        )
        assert out["actions"].shape == (8, 7)
    with pytest.raises(ValueError, match="targets"):
        serve_openpi(engine, "127.0.0.1", 0, key_map={"cam": "no_such_view"})


# ----------------------------------------------------------------------------------------------- the wire
def test_wire_bytes_match_openpi(port, engine):
    with raw_connect(port) as ws:
        first = ws.recv()
        assert isinstance(first, bytes)  # metadata is a binary frame
        assert msgpack.unpackb(first)["session_id"]
        ws.send(openpi_msgpack.Packer().pack(libero()))
        reply = ws.recv()
    assert isinstance(reply, bytes)
    raw = msgpack.unpackb(reply)  # no hook: the array maps must carry bytes keys
    a = raw["actions"]
    assert a[b"__ndarray__"] is True and a[b"dtype"] == "<f4" and a[b"shape"] == [8, 7]
    assert len(a[b"data"]) == 8 * 7 * 4
    assert isinstance(raw["server_timing"]["infer_ms"], float) and isinstance(raw["request_id"], str)


def _send_and_expect_1011(port, payload) -> str:
    with raw_connect(port) as ws:
        ws.recv()
        ws.send(payload)  # bytes: a binary frame, str: a text frame
        msg = ws.recv()
        assert isinstance(msg, str), msg
        with pytest.raises(ConnectionClosedError) as e:
            ws.recv()
        assert e.value.rcvd.code == 1011
    return msg


BAD = {
    "wrong dtype": ({"observation/image": np.zeros((32, 32, 3), np.int16)}, "observation/image", "uint8"),
    "wrong shape": ({"observation/image": np.zeros((32, 30, 3), np.uint8)}, "observation/image", "(32, 32, 3)"),
    "missing view": ({"observation/wrist_image": None}, "images['wrist']", "observation/wrist_image"),
    "unknown key": ({"observation/depth": np.zeros(3, np.uint8)}, "observation/depth", "an openpi key"),
    "NaN state": ({"observation/state": np.full(8, np.nan, np.float32)}, "observation/state", "finite"),
    "non-UTF-8 prompt": ({"prompt": b"\xffpick"}, "prompt", "UTF-8"),
    "object array": ({"observation/state": "OBJ"}, "observation/state", "numeric"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_gets_a_text_frame_then_1011(port, engine, case):
    change, field, expected = BAD[case]
    obs = libero()
    for k, v in change.items():
        if v is None:
            obs.pop(k)
        else:
            obs[k] = v
    if case == "object array":  # what a peer with a bad packer could send: dtype "|O"
        obs["observation/state"] = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    text = _send_and_expect_1011(port, msgpack.packb(obs, default=openpi_msgpack.pack_array))
    head, _, js = text.partition("\n")
    err = json.loads(js)
    assert head.startswith("INVALID_ARGUMENT: ")
    assert err["code"] == "INVALID_ARGUMENT" and field in err["field"], err
    assert expected in err["expected"] + err["message"] and err["request_id"] and "Traceback" not in text
    assert wait_sessions(engine, 0) == 0


def test_openpi_client_raises_runtime_error_with_our_text(port, engine):
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    obs = libero()
    obs["observation/state"] = np.full(8, np.inf, np.float32)
    with pytest.raises(RuntimeError, match=r"Error in inference server:\nINVALID_ARGUMENT: observation/state"):
        policy.infer(obs)


def test_garbage_and_text_frames(port, engine):
    assert "msgpack" in _send_and_expect_1011(port, b"\xc1\xc1\xc1")
    assert "text frame" in _send_and_expect_1011(port, "hello")


def test_oversized_frame_is_refused_with_1009(port, engine):
    with raw_connect(port) as ws:
        ws.recv()
        ws.send(b"\0" * ((1 << 20) + 1))
        with pytest.raises(ConnectionClosedError) as e:
            ws.recv()
    assert e.value.rcvd.code == 1009 and "exceeds limit of 1048576 bytes" in e.value.rcvd.reason
    assert wait_sessions(engine, 0) == 0


def test_token_unknown_and_wrong(port, engine):
    with pytest.raises(InvalidStatus) as e:
        WebsocketClientPolicy("127.0.0.1", port)
    assert e.value.response.status_code == 401 and b"UNAUTHENTICATED" in e.value.response.body
    with pytest.raises(InvalidStatus):
        WebsocketClientPolicy("127.0.0.1", port, api_key="wrong")
    assert engine.n_sessions == 0


def test_too_many_sessions_and_warming_up_refuse_the_handshake(port, engine):
    clients = [WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN) for _ in range(12)]
    with pytest.raises(InvalidStatus) as e:
        WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    assert e.value.response.status_code == 429 and b"RESOURCE_EXHAUSTED" in e.value.response.body
    for c in clients:
        c._ws.close()
    assert wait_sessions(engine, 0) == 0
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    engine.set_ready(False)
    with pytest.raises(RuntimeError, match="UNAVAILABLE"):
        policy.infer(libero())


def test_health_ready_and_metrics_on_the_same_port(port, engine):
    base = f"http://127.0.0.1:{port}"
    assert urllib.request.urlopen(f"{base}/healthz", timeout=5).read() == b"OK\n"
    assert urllib.request.urlopen(f"{base}/readyz", timeout=5).status == 200
    engine.set_ready(False)
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{base}/readyz", timeout=5)
    assert e.value.code == 503
    engine.set_ready(True)
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{base}/metrics", timeout=5)
    assert e.value.code == 401
    req = urllib.request.Request(f"{base}/metrics", headers={"Authorization": f"Bearer {TOKEN}"})
    assert b"w2vla_fake_requests_total" in urllib.request.urlopen(req, timeout=5).read()
    assert engine.n_sessions == 0  # plain HTTP requests make no session


def test_default_key_map_covers_libero_and_aloha():
    assert DEFAULT_KEY_MAP["observation/image"] == "main" and DEFAULT_KEY_MAP["prompt"] == "instruction"
    assert DEFAULT_KEY_MAP["images/cam_high"] == "main" and DEFAULT_KEY_MAP["images/cam_left_wrist"] == "wrist"


# ----------------------------------------------------------------------------------------------- episodes
# The fake's column 2 is the mean of the session's wrist history (history_len 4, front-padded with the first frame)
# over 255, column 3 the step: `history(out) == 20` means the history holds only frames of wrist value 20.
def history(out) -> float:
    return round(float(out["actions"][0, 2]) * 255, 3)


def test_reset_then_a_new_prompt_starts_a_fresh_history(port, engine):
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    sid = policy.get_server_metadata()["session_id"]
    for _ in range(3):
        out = policy.infer(libero(wrist=200, prompt="put the bowl on the plate"))
    assert out["start_step"] == 2 and history(out) == 200
    policy.reset()  # openpi-client 0.1.2: `pass`, nothing on the wire
    out = policy.infer(libero(wrist=20, prompt="open the top drawer"))  # LIBERO's next task
    assert out["start_step"] == 0 and history(out) == 20  # no episode-1 frame in it
    out = policy.infer(libero(wrist=40, prompt="open the top drawer"))
    assert out["start_step"] == 1 and history(out) == 25  # (20 + 20 + 20 + 40) / 4: episode 2 only
    assert engine.has_session(sid)  # the same connection and session all along


class _Env(Environment):
    """4 steps per episode, wrist frames 100 + 100 * episode, the same prompt every episode, and a reset that takes
    `reset_s` from the second episode on (a simulator rebuilding its scene, a robot going home)."""

    def __init__(self, reset_s: float) -> None:
        self.reset_s, self.episode, self.t = reset_s, -1, 0

    def reset(self) -> None:
        if self.episode >= 0:
            time.sleep(self.reset_s)
        self.episode, self.t = self.episode + 1, 0

    def is_episode_complete(self) -> bool:
        return self.t >= 4

    def get_observation(self) -> dict:
        return libero(wrist=100 + 100 * self.episode, prompt="stack the blocks")

    def apply_action(self, action: dict) -> None:
        self.t += 1


class _Played(Subscriber):
    """(episode, chunk start step, history) of each action the robot played."""

    def __init__(self, env: _Env) -> None:
        self.env, self.rows = env, []

    def on_episode_start(self) -> None:
        pass

    def on_step(self, observation: dict, action: dict) -> None:
        a = action["actions"]
        self.rows.append((self.env.episode, int(a[3]), round(float(a[2]) * 255, 3)))

    def on_episode_end(self) -> None:
        pass


def test_same_prompt_after_a_pause_starts_a_fresh_history():
    engine = FakeEngine()
    with serve_openpi(engine, "127.0.0.1", 0, episode_gap_s=0.5) as h:
        policy = WebsocketClientPolicy("127.0.0.1", h.port)
        assert policy.get_server_metadata()["openpi_episode_gap_s"] == 0.5
        env = _Env(reset_s=1.2)
        played = _Played(env)
        agent = PolicyAgent(ActionChunkBroker(policy, action_horizon=2))  # one infer per 2 env steps
        Runtime(env, agent, [played], num_episodes=2).run()  # calls agent.reset() before each episode: a no-op
        # Episode 0: chunks of steps 0 and 1 (history 100); episode 1, after the 1.2 s reset: a fresh history.
        rows = [(0, 0, 100), (0, 0, 100), (0, 1, 100), (0, 1, 100), (1, 0, 200), (1, 0, 200), (1, 1, 200)]
        assert played.rows == [*rows, (1, 1, 200)]
        # A session that expired while the robot was away is created afresh under the same id.
        sid = policy.get_server_metadata()["session_id"]
        engine.close_session(sid)
        time.sleep(0.7)
        out = policy.infer(libero(wrist=30, prompt="stack the blocks"))
        assert out["start_step"] == 0 and history(out) == 30 and engine.has_session(sid)


def test_same_prompt_within_an_episode_keeps_the_history(port, engine):
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    md = policy.get_server_metadata()
    assert md["openpi_episode_gap_s"] == 3.0  # max(3 s, 2 x 8 actions / 10 Hz)
    assert md["openpi_episode_start_key"] == "episode_start" and "reset() sends nothing" in md["openpi_episode_rules"]
    outs = [policy.infer({**libero(wrist=200), "episode_start": k == 0}) for k in range(3)]
    policy.reset()  # invisible to the server: the same prompt with no pause is the same episode
    outs.append(policy.infer(libero(wrist=20)))
    assert [o["start_step"] for o in outs] == [0, 1, 2, 3] and history(outs[-1]) == 155  # (3 x 200 + 20) / 4
    out = policy.infer({**libero(wrist=20), "episode_start": np.bool_(True)})  # the client marks the new episode
    assert out["start_step"] == 0 and history(out) == 20
    msg = _send_and_expect_1011(port, openpi_msgpack.Packer().pack({**libero(), "episode_start": "yes"}))
    assert msg.startswith("INVALID_ARGUMENT: episode_start: expected true or false")


def test_episode_control_frames_of_openpi_pull_request_919(port, engine):
    """openpi PR #919's `WebsocketClientPolicy.episode_start()` / `episode_end()` send these frames on the same
    socket and read one msgpack reply each; sent here through openpi-client's own socket and packer."""
    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    sid = policy.get_server_metadata()["session_id"]

    def ctrl(**frame) -> dict:
        policy._ws.send(policy._packer.pack(frame))
        return openpi_msgpack.unpackb(policy._ws.recv())

    start = {"__ctrl__": "episode_start", "__experiment__": "libero_spatial", "__task__": "stack", "__episode_id__": 0}
    assert ctrl(**start) == {"__ack__": "episode_start", "session_id": sid}
    for _ in range(2):
        out = policy.infer(libero(wrist=200, prompt="stack"))
    assert out["start_step"] == 1 and history(out) == 200
    assert ctrl(__ctrl__="episode_end", __success__=True) == {"__ack__": "episode_end", "session_id": sid}
    assert ctrl(**{**start, "__episode_id__": 1})["__ack__"] == "episode_start"
    out = policy.infer(libero(wrist=20, prompt="stack"))
    assert out["start_step"] == 0 and history(out) == 20
    text = _send_and_expect_1011(port, openpi_msgpack.Packer().pack({"__ctrl__": "pause"}))
    assert text.startswith("INVALID_ARGUMENT: __ctrl__: expected one of ['episode_start', 'episode_end']")
    text = _send_and_expect_1011(port, openpi_msgpack.Packer().pack({"__ctrl__": "episode_end", "x": 1}))
    assert text.startswith("INVALID_ARGUMENT: x: expected a control frame key")


def test_episode_gap_option():
    engine = FakeEngine()
    with serve_openpi(engine, "127.0.0.1", 0, episode_gap_s=0) as h:
        md = WebsocketClientPolicy("127.0.0.1", h.port).get_server_metadata()
        assert md["openpi_episode_gap_s"] is None and "a pause (off)" in md["openpi_episode_rules"]
    with pytest.raises(ValueError, match="episode_gap_s"):
        serve_openpi(engine, "127.0.0.1", 0, episode_gap_s=-1.0)
    slow = FakeEngine(horizon=50)  # 50 actions at 10 Hz: 5 s a chunk, so the default pause is 10 s
    with serve_openpi(slow, "127.0.0.1", 0) as h:
        assert WebsocketClientPolicy("127.0.0.1", h.port).get_server_metadata()["openpi_episode_gap_s"] == 10.0


# ----------------------------------------------------------------------------------------------- faults, load
def test_client_that_leaves_mid_request(port, engine):
    engine.delay_s = 0.3
    ws = raw_connect(port)
    ws.recv()
    ws.send(openpi_msgpack.Packer().pack(libero()))
    while engine.acts_started == 0:
        time.sleep(0.005)
    ws.close()
    engine.delay_s = 0.0
    assert wait_sessions(engine, 0) == 0
    out = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN).infer(libero())
    assert out["start_step"] == 0


def test_eight_concurrent_robots_keep_their_own_history(port, engine):
    engine.delay_s = 0.002
    failures = []

    def robot(k):
        policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
        for step in range(5):
            out = policy.infer(libero(wrist=10 * (k + 1)))
            if out["start_step"] != step or abs(out["actions"][0, 2] - 10 * (k + 1) / 255) > 1e-6:
                failures.append((k, step))
        policy._ws.close()

    run_robots(robot, 8)
    assert not failures


def test_stop_drains_then_closes_with_1001():
    engine = FakeEngine(delay_s=0.3)
    h = serve_openpi(engine, "127.0.0.1", 0)
    policy = WebsocketClientPolicy("127.0.0.1", h.port)
    out = {}
    t = threading.Thread(target=lambda: out.update(policy.infer(libero())))
    t.start()
    while engine.acts_started == 0:
        time.sleep(0.005)
    h.stop(5)
    t.join()
    assert out["actions"].shape == (8, 7)
    with pytest.raises(ConnectionClosed) as e:  # closed with 1001 going away
        policy.infer(libero())
    assert e.value.rcvd.code == 1001
