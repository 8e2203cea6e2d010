"""StarVLA websocket dialect end to end: handshake metadata, the flat request StarVLA's LIBERO client sends,
typed `infer` / `predict_action` / `ping` / `reset` / unknown requests and their reply shapes, batches of
examples with one history each, error replies that keep the connection open, text + 1011 for undecodable frames,
the Api-Key token, health, concurrent robots."""

from __future__ import annotations

import threading
import time
import urllib.request

import numpy as np
import pytest

pytest.importorskip("websockets")
msgpack = pytest.importorskip("msgpack")

from test_http_fake_engine import FakeEngine
from w2vla_server.openpi_ws import packer, unpackb
from w2vla_server.starvla_ws import serve_starvla
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

TOKEN = "sv-token"
# StarVLA's client calls websockets' connect() without a context manager; so does our stand-in for it.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


class StarVLAStyleClient:
    """What StarVLA's `WebsocketClientPolicy` does on the wire: compression off, no size cap, `Api-Key` header,
    metadata on connect, `predict_action(dict) -> dict` with msgpack-numpy both ways."""

    def __init__(self, port: int, api_key: str | None = TOKEN) -> None:
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, proxy=None,
                          additional_headers=headers, open_timeout=5)
        self.metadata = unpackb(self.ws.recv())
        self.pk = packer()

    def predict_action(self, query: dict) -> dict:
        self.ws.send(self.pk.pack(query))
        r = self.ws.recv()
        if isinstance(r, str):
            raise RuntimeError(f"Error in inference server:\n{r}")  # noqa: TRY004 - as StarVLA's client
        return unpackb(r)

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def server():
    engine = FakeEngine(max_sessions=24)
    handle = serve_starvla(engine, "127.0.0.1", 0, token=TOKEN)
    yield engine, handle
    handle.stop(5)


@pytest.fixture
def engine(server):
    server[0].reset_all()
    yield server[0]
    server[0].reset_all()


@pytest.fixture
def client(server, engine):
    c = StarVLAStyleClient(server[1].port)
    yield c
    c.close()


def example(main=10, wrist=20, lang="put the bowl on the plate", state=True) -> dict:
    ex = {"image": [np.full((32, 32, 3), main, np.uint8), np.full((32, 32, 3), wrist, np.uint8)], "lang": lang}
    if state:
        ex["state"] = np.full((1, 8), 0.5, np.float32)
    return ex


def libero_query(*examples) -> dict:
    """The flat dict StarVLA's `model2libero_interface.ModelClient.step` sends (no type, no payload key)."""
    return {"examples": list(examples) or [example()], "unnorm_key": "libero_10", "do_sample": False,
            "use_ddim": True, "num_ddim_steps": 10}


def test_handshake_metadata(client, engine):
    md = client.metadata
    for k in ("env", "ckpt_path", "action_chunk_size", "available_unnorm_keys", "default_unnorm_key",
              "training_data_mix", "training_obs_image_size", "eval_image_contract", "action_keys", "state_keys"):
        assert k in md, k
    assert md["action_chunk_size"] == 8 and md["training_obs_image_size"] == [32, 32]
    assert md["image_views"] == ["main", "wrist"] and md["model_action_dim"] == 7


def test_flat_libero_request_and_reply_shape(client, engine):
    r = client.predict_action(libero_query(example(main=51, wrist=102, lang="abc")))
    assert r["status"] == "ok" and r["ok"] is True and r["type"] == "inference_result"
    assert r["request_id"] == "default"
    a = r["data"]["actions"]
    assert a.shape == (1, 8, 7) and a.dtype == np.float32
    np.testing.assert_allclose(a[0, 0, :6], [0.2, 0.4, 0.4, 0, 0.5, 3], rtol=1e-6)
    r = client.predict_action(libero_query(example(wrist=0)))
    assert r["data"]["start_steps"] == [1] and r["data"]["actions"][0, 0, 2] == pytest.approx(0.3)


def test_typed_requests_ping_reset_unknown(client, engine):
    r = client.predict_action({"type": "ping", "request_id": "p1"})
    assert r == {"status": "ok", "ok": True, "type": "ping", "request_id": "p1"}
    r = client.predict_action({"type": "infer", "request_id": "r1", "payload": {"examples": [example()]}})
    assert r["request_id"] == "r1" and r["data"]["start_steps"] == [0]
    r = client.predict_action({"type": "predict_action", "request_id": "r2", "payload": {"examples": [example()]}})
    assert r["data"]["start_steps"] == [1]
    assert client.predict_action({"type": "reset", "request_id": "z"})["type"] == "reset"
    r = client.predict_action({"type": "infer", "payload": {"examples": [example()]}})
    assert r["data"]["start_steps"] == [0]  # fresh history after reset
    r = client.predict_action({"type": "train", "request_id": "u"})
    assert r["status"] == "error" and r["ok"] is False and r["type"] == "unknown" and r["request_id"] == "u"
    assert "Unsupported message type 'train'" in r["error"]["message"]


def test_batch_of_examples_keeps_one_history_each(client, engine):
    r = client.predict_action(libero_query(example(wrist=51), example(wrist=102), example(wrist=153)))
    a = r["data"]["actions"]
    assert a.shape == (3, 8, 7) and r["data"]["start_steps"] == [0, 0, 0]
    np.testing.assert_allclose(a[:, 0, 2], [0.2, 0.4, 0.6], rtol=1e-6)
    r = client.predict_action(libero_query(example(wrist=0), example(wrist=0), example(wrist=0)))
    np.testing.assert_allclose(r["data"]["actions"][:, 0, 2], [0.15, 0.3, 0.45], rtol=1e-6)
    assert engine.n_sessions == 3
    client.close()
    deadline = time.monotonic() + 5
    while engine.n_sessions and time.monotonic() < deadline:
        time.sleep(0.01)
    assert engine.n_sessions == 0


def test_float_images_and_missing_state_variants(client, engine):
    ex = example()
    ex["image"] = [np.ones((32, 32, 3), np.float32), np.zeros((32, 32, 3), np.float32)]
    r = client.predict_action(libero_query(ex))
    assert r["ok"] and engine.last_obs.images["main"][0, 0, 0] == 255


@pytest.mark.parametrize("case,field", [
    ("one image", "examples[0].image"),
    ("int16 image", "examples[0].image[0]"),
    ("NaN state", "examples[0].state"),
    ("non-UTF-8 lang", "examples[0].lang"),
    ("no examples", "payload.examples"),
    ("no state", "examples[0].state"),
])
def test_bad_requests_get_error_replies_and_the_connection_stays(client, engine, case, field):
    ex = example()
    if case == "one image":
        ex["image"] = ex["image"][:1]
    elif case == "int16 image":
        ex["image"][0] = np.zeros((32, 32, 3), np.int16)
    elif case == "NaN state":
        ex["state"] = np.full((1, 8), np.nan, np.float32)
    elif case == "non-UTF-8 lang":
        ex["lang"] = b"\xffbowl"
    elif case == "no state":
        del ex["state"]
    q = {"type": "infer", "request_id": "bad", "payload": {"examples": [] if case == "no examples" else [ex]}}
    r = client.predict_action(q)
    assert r["status"] == "error" and r["ok"] is False and r["type"] == "inference_result"
    assert r["request_id"] == "bad" and r["error"]["code"] == "INVALID_ARGUMENT"
    assert r["error"]["field"].startswith(field), r["error"]
    assert r["error"]["expected"] and "Traceback" not in r["error"]["message"]
    r = client.predict_action(libero_query())  # still serving, history untouched
    assert r["ok"] and r["data"]["start_steps"] == [0]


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
            r = rc.predict_action(libero_query(example(wrist=10 * (k + 1))))
            if r["data"]["start_steps"] != [step] or abs(r["data"]["actions"][0, 0, 2] - 10 * (k + 1) / 255) > 1e-6:
                failures.append((k, step))
        rc.close()

    ts = [threading.Thread(target=robot, args=(k,)) for k in range(8)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert not failures
