"""StarVLA websocket dialect (the official W2-VLA server's) end to end against the fake engine: handshake, the flat
request the official clients send and the official reply (`normalized_actions`, `generated_cot`), `--starvla-actions
robot`, typed `infer` / `predict_action` / `ping` / `reset` / unknown requests, stateless `wrist_views` vs the
session history, new episodes (lang change, `_eval_metadata.step` back to 0), batches of examples with one history
each, error replies naming the field that keep the connection open, text + 1011 for undecodable frames, the Api-Key
token, health, concurrent robots."""

from __future__ import annotations

import time
import urllib.request
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("websockets")
msgpack = pytest.importorskip("msgpack")

from support import STARVLA_TOKEN, FakeEngine, StarVLAStyleClient, run_robots
from websockets.exceptions import ConnectionClosedError, InvalidStatus

from w2vla_server.transports.starvla_ws import serve_starvla

TOKEN = STARVLA_TOKEN
# The official client calls websockets' connect() without a context manager; so does our stand-in for it.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


class StarVLAFakeEngine(FakeEngine):
    """The fake engine plus what the StarVLA transport uses beyond `act_async(obs)`: `normalized=True` returns the
    fake's columns as they are ("normalized"); robot units are `2 x + 1` (`unnormalize_actions`), so a test sees
    which of the two came back."""

    async def act_async(self, obs, timeout_s=None, *, normalized=False):
        c = await super().act_async(obs, timeout_s)
        return c if normalized else replace(c, actions=self.unnormalize_actions(c.actions))

    @staticmethod
    def unnormalize_actions(a):
        return np.asarray(a, np.float32) * 2 + 1


def _start(actions="normalized"):
    engine = StarVLAFakeEngine(max_sessions=24)
    return engine, serve_starvla(engine, "127.0.0.1", 0, token=TOKEN, actions=actions, unnorm_keys=("libero_10",))


@pytest.fixture(scope="module")
def server():
    engine, handle = _start()
    yield engine, handle
    handle.stop(5)


@pytest.fixture
def client(server, engine):
    c = StarVLAStyleClient(server[1].port)
    yield c
    c.close()


def example(main=10, wrist=20, lang="put the bowl on the plate", state=True, clip=None) -> dict:
    ex = {"image": [np.full((32, 32, 3), main, np.uint8), np.full((32, 32, 3), wrist, np.uint8)], "lang": lang}
    if state:
        ex["state"] = np.full((1, 8), 0.5, np.float32)
    if clip is not None:  # wrist_views: one clip of 4 frames (the fake's history_len) with these values
        ex["wrist_views"] = [[np.full((32, 32, 3), v, np.uint8) for v in clip]]
    return ex


def libero_query(*examples, step=None) -> dict:
    """The flat dict the official LIBERO interface sends (no type, no payload key)."""
    q = {"examples": list(examples) or [example()], "do_sample": False, "use_ddim": True, "num_ddim_steps": 10}
    if step is not None:
        q["_eval_metadata"] = {"task_description": q["examples"][0]["lang"], "step": step, "chunk": step // 8}
    return q


def test_handshake_metadata(client, engine):
    md = client.metadata
    assert md["env"] == "simpler_env" and md["action_chunk_size"] == 8 and md["actions"] == "normalized"
    assert md["image_views"] == ["main", "wrist"] and md["model_action_dim"] == 7 and md["wrist_history_frames"] == 4
    assert md["available_unnorm_keys"] == ["fake-engine", "libero_10"] and md["default_unnorm_key"] == "fake-engine"


def test_flat_libero_request_and_the_official_reply(client, engine):
    r = client.predict_action(libero_query(example(main=51, wrist=102, lang="abc")))
    assert set(r) == {"status", "ok", "type", "request_id", "data"}
    assert r["status"] == "ok" and r["ok"] is True and r["type"] == "inference_result"
    assert r["request_id"] == "default"
    assert set(r["data"]) == {"normalized_actions", "generated_cot"} and r["data"]["generated_cot"] == [""]
    a = r["data"]["normalized_actions"]
    assert a.shape == (1, 8, 7) and a.dtype == np.float32
    np.testing.assert_allclose(a[0, 0, :6], [0.2, 0.4, 0.4, 0, 0.5, 3], rtol=1e-6)  # the engine's, not 2x+1
    r = client.predict_action(libero_query(example(wrist=0, lang="abc")))
    assert r["data"]["normalized_actions"][0, 0, 3] == 1 and r["data"]["normalized_actions"][0, 0, 2] == pytest.approx(
        0.3
    )


def test_robot_mode_adds_robot_unit_actions():
    engine, handle = _start("robot")
    c = StarVLAStyleClient(handle.port)
    try:
        assert c.metadata["actions"] == "robot"
        d = c.predict_action(libero_query(example(main=51)))["data"]
        assert set(d) == {"normalized_actions", "actions", "generated_cot"}
        assert d["actions"].dtype == np.float32 and d["actions"].shape == (1, 8, 7)
        np.testing.assert_allclose(d["actions"], d["normalized_actions"] * 2 + 1, rtol=1e-6)
    finally:
        c.close()
        handle.stop(5)
    with pytest.raises(ValueError, match="actions"):
        serve_starvla(engine, "127.0.0.1", 0, actions="raw")


def test_typed_requests_ping_reset_unknown(client, engine):
    def step(r):
        return int(r["data"]["normalized_actions"][0, 0, 3])

    r = client.predict_action({"type": "ping", "request_id": "p1"})
    assert r == {"status": "ok", "ok": True, "type": "ping", "request_id": "p1"}
    r = client.predict_action({"type": "infer", "request_id": "r1", "payload": {"examples": [example()]}})
    assert r["request_id"] == "r1" and step(r) == 0
    r = client.predict_action({"type": "predict_action", "request_id": "r2", "examples": [example()]})
    assert r["request_id"] == "r2" and step(r) == 1  # the official server reads a flat typed message too
    assert client.predict_action({"type": "reset", "request_id": "z"})["type"] == "reset"
    r = client.predict_action({"type": "infer", "payload": {"examples": [example()]}})
    assert step(r) == 0  # fresh history after reset
    r = client.predict_action({"type": "train", "request_id": "u"})
    assert r["status"] == "error" and r["ok"] is False and r["type"] == "unknown" and r["request_id"] == "u"
    assert "Unsupported message type 'train'" in r["error"]["message"]


def test_wrist_views_are_stateless_and_leave_the_session_alone(client, engine):
    r = client.predict_action(libero_query(example(wrist=102, clip=[0, 0, 51, 102])))
    a = r["data"]["normalized_actions"][0, 0]
    assert a[1] == pytest.approx(0.4) and a[2] == pytest.approx((0.2 + 0.4) / 4)  # the client's clip
    assert engine.n_sessions == 0 and engine.last_obs.stateless and engine.last_obs.session_id == ""
    r = client.predict_action(libero_query(example(wrist=51)))  # now without: the session starts from scratch
    assert r["data"]["normalized_actions"][0, 0, 2] == pytest.approx(0.2) and engine.n_sessions == 1
    r = client.predict_action(libero_query(example(wrist=0, clip=[0, 0, 0, 0])))
    assert r["data"]["normalized_actions"][0, 0, 2] == 0.0
    r = client.predict_action(libero_query(example(wrist=0)))  # the session saw only the session-mode frames
    assert r["data"]["normalized_actions"][0, 0, 2] == pytest.approx(0.2 * 3 / 4)
    # `image` may hold the main view only when the clip is there: the current wrist frame is the clip's last
    ex = example(clip=[0, 0, 0, 153])
    ex["image"] = ex["image"][:1]
    r = client.predict_action(libero_query(ex))
    assert r["data"]["normalized_actions"][0, 0, 1] == pytest.approx(0.6)


def test_a_new_episode_never_inherits_the_history(client, engine):
    def hist_and_step(r):
        a = r["data"]["normalized_actions"][0, 0]
        return round(float(a[2]), 6), int(a[3])

    client.predict_action(libero_query(example(wrist=255, lang="task a")))
    client.predict_action(libero_query(example(wrist=255, lang="task a")))
    r = client.predict_action(libero_query(example(wrist=51, lang="task b")))  # lang changed: new episode
    assert hist_and_step(r) == (0.2, 0)
    client.predict_action(libero_query(example(wrist=255, lang="task b"), step=8))
    r = client.predict_action(libero_query(example(wrist=51, lang="task b"), step=0))  # same task, env step 0
    assert hist_and_step(r) == (0.2, 0)
    client.predict_action(libero_query(example(wrist=255, lang="task b"), step=8))
    r = client.predict_action(libero_query(example(wrist=51, lang="task b"), step=8))  # step went back: restart
    assert hist_and_step(r) == (0.2, 0)
    r = client.predict_action(libero_query(example(wrist=51, lang="task b"), step=16))
    assert hist_and_step(r) == (0.2, 1)
    assert engine.n_sessions == 1  # one robot, one session, reset in place


def test_batch_of_examples_keeps_one_history_each(client, engine):
    r = client.predict_action(libero_query(example(wrist=51), example(wrist=102), example(wrist=153)))
    a = r["data"]["normalized_actions"]
    assert a.shape == (3, 8, 7) and r["data"]["generated_cot"] == ["", "", ""]
    np.testing.assert_allclose(a[:, 0, 2], [0.2, 0.4, 0.6], rtol=1e-6)
    r = client.predict_action(libero_query(example(wrist=0), example(wrist=0), example(wrist=0)))
    np.testing.assert_allclose(r["data"]["normalized_actions"][:, 0, 2], [0.15, 0.3, 0.45], rtol=1e-6)
    assert engine.n_sessions == 3
    client.close()
    deadline = time.monotonic() + 5
    while engine.n_sessions and time.monotonic() < deadline:
        time.sleep(0.01)
    assert engine.n_sessions == 0


def test_float_images(client, engine):
    ex = example()
    ex["image"] = [np.ones((32, 32, 3), np.float32), np.zeros((32, 32, 3), np.float32)]
    r = client.predict_action(libero_query(ex))
    assert r["ok"] and engine.last_obs.images["main"][0, 0, 0] == 255


def _bad_query(case: str) -> dict:
    ex = example()
    q = libero_query(ex)
    if case == "one image":
        ex["image"] = ex["image"][:1]
    elif case == "int16 image":
        ex["image"][0] = np.zeros((32, 32, 3), np.int16)
    elif case == "NaN state":
        ex["state"] = np.full((1, 8), np.nan, np.float32)
    elif case == "non-UTF-8 lang":
        ex["lang"] = b"\xffbowl"
    elif case == "no lang":
        del ex["lang"]
    elif case == "no state":
        del ex["state"]
    elif case == "no examples":
        q["examples"] = []
    elif case == "unknown key":
        q["temperature"] = 0.5
    elif case == "unknown example key":
        ex["qwen_images"] = ex["image"]
    elif case == "unknown envelope key":
        q = {"type": "infer", "payload": q, "extra": 1}
    elif case == "bad unnorm_key":
        q["unnorm_key"] = "bridge_orig"
    elif case == "bad num_ddim_steps":
        q["num_ddim_steps"] = 0
    elif case == "bad use_ddim":
        q["use_ddim"] = "yes"
    elif case == "bad eval step":
        q["_eval_metadata"] = {"step": -1}
    elif case == "two wrist clips":
        ex.update(example(clip=[0, 0, 0, 0]))
        ex["wrist_views"] = ex["wrist_views"] * 2
    elif case == "short wrist clip":
        ex.update(example(clip=[0, 0, 0]))
    elif case == "wrist clip not a list":
        ex["wrist_views"] = np.zeros((32, 32, 3), np.uint8)
    elif case == "wrist frame not HxWx3":
        ex.update(example(clip=[0, 0, 0, 0]))
        ex["wrist_views"][0][2] = np.zeros((32, 32), np.uint8)
    elif case == "wrist frames of two sizes":
        ex.update(example(clip=[0, 0, 0, 0]))
        ex["wrist_views"][0][3] = np.zeros((16, 16, 3), np.uint8)
    return q


@pytest.mark.parametrize(
    "case,field,expected,got",
    [
        ("one image", "examples[0].image", "2 images", "1 images"),
        ("int16 image", "examples[0].image[0]", "uint8", "int16"),
        ("NaN state", "examples[0].state", "finite", "nan"),
        ("non-UTF-8 lang", "examples[0].lang", "UTF-8", "invalid"),
        ("no lang", "examples[0].lang", "instruction", "nothing"),
        ("no state", "examples[0].state", "float", "missing"),
        ("no examples", "examples", "non-empty", "a list of 0"),
        ("unknown key", "temperature", "_eval_metadata", "unknown key"),
        ("unknown example key", "examples[0].qwen_images", "wrist_views", "unknown key"),
        ("unknown envelope key", "extra", "payload", "unknown key"),
        ("bad unnorm_key", "unnorm_key", "['fake-engine', 'libero_10']", "'bridge_orig'"),
        ("bad num_ddim_steps", "num_ddim_steps", "int >= 1", "0"),
        ("bad use_ddim", "use_ddim", "bool", "str"),
        ("bad eval step", "_eval_metadata.step", "int >= 0", "-1"),
        ("two wrist clips", "examples[0].wrist_views", "1 clip(s)", "2 clips"),
        ("short wrist clip", "examples[0].wrist_views[0]", "4 frames", "3 frames"),
        ("wrist clip not a list", "examples[0].wrist_views", "a list of 1 clip(s)", "an array of shape (32, 32, 3)"),
        ("wrist frame not HxWx3", "examples[0].wrist_views[0][2]", "HxWx3", "(32, 32)"),
        ("wrist frames of two sizes", "examples[0].wrist_views[0][3]", "(32, 32, 3)", "(16, 16, 3)"),
    ],
)
def test_bad_requests_get_error_replies_naming_the_field(client, engine, case, field, expected, got):
    r = client.predict_action({"request_id": "bad", **_bad_query(case)})
    assert r["status"] == "error" and r["ok"] is False and r["type"] == "inference_result"
    e = r["error"]
    assert r["request_id"] == "bad" and e["code"] == "INVALID_ARGUMENT"
    assert e["field"].startswith(field), e
    assert expected in e["expected"] and got in e["got"], e
    assert field.split(".")[-1].split("[")[0] in e["message"] and "Traceback" not in e["message"]
    if case == "bad unnorm_key":
        assert "known keys: ['fake-engine', 'libero_10']" in e["message"]
    r = client.predict_action(libero_query())  # still serving, history untouched
    assert r["ok"] and r["data"]["normalized_actions"][0, 0, 3] == 0


def test_accepted_unnorm_keys(client, engine):
    for key in (None, "fake-engine", "libero_10"):
        assert client.predict_action({**libero_query(), "unnorm_key": key})["ok"], key


def test_state_is_dropped_for_a_model_without_one():
    engine = StarVLAFakeEngine(state_dim=0)
    handle = serve_starvla(engine, "127.0.0.1", 0)
    c = StarVLAStyleClient(handle.port, api_key=None)
    try:
        r = c.predict_action(libero_query(example(state=True)))
        assert r["ok"] and engine.last_obs.state is None
    finally:
        c.close()
        handle.stop(5)


def test_undecodable_frame_gets_text_then_1011(client, engine):
    client.ws.send(b"\xc1\xc1")
    text = client.ws.recv()
    assert isinstance(text, str) and text.startswith("INVALID_ARGUMENT: message")
    with pytest.raises(ConnectionClosedError) as e:
        client.ws.recv()
    assert e.value.rcvd.code == 1011


def test_engine_errors_and_warmup(client, engine):
    engine.set_ready(False)
    r = client.predict_action(libero_query())
    assert r["error"]["code"] == "UNAVAILABLE"
    engine.set_ready(True)
    engine.fail_with = RuntimeError("cuda exploded")
    r = client.predict_action(libero_query())
    assert r["error"]["code"] == "INTERNAL" and "cuda" not in r["error"]["message"] and r["error"]["request_id"]


def test_token_and_probes(server, engine):
    with pytest.raises(InvalidStatus) as e:
        StarVLAStyleClient(server[1].port, api_key=None)
    assert e.value.response.status_code == 401
    with pytest.raises(InvalidStatus):
        StarVLAStyleClient(server[1].port, api_key="nope")
    assert urllib.request.urlopen(f"http://127.0.0.1:{server[1].port}/healthz", timeout=5).read() == b"OK\n"


def test_client_leaving_mid_request_and_concurrent_robots(server, engine):
    engine.delay_s = 0.3
    c = StarVLAStyleClient(server[1].port)
    c.ws.send(c.pk.pack(libero_query()))
    while engine.acts_started == 0:
        time.sleep(0.005)
    c.ws.close()
    engine.delay_s = 0.002
    failures = []

    def robot(k):
        rc = StarVLAStyleClient(server[1].port)
        for step in range(4):
            a = rc.predict_action(libero_query(example(wrist=10 * (k + 1))))["data"]["normalized_actions"]
            if a[0, 0, 3] != step or abs(a[0, 0, 2] - 10 * (k + 1) / 255) > 1e-6:
                failures.append((k, step))
        rc.close()

    run_robots(robot, 8)
    assert not failures
