"""HTTP transport end to end on 127.0.0.1 (port 0) against the fake engine: protobuf and JSON round trips,
sessions, every bad input with its typed error and status, the token, health/readiness/metrics, OpenAPI, a client
that vanishes mid-request, concurrent sessions, draining, and the TCP_NODELAY pitfall."""

from __future__ import annotations

import base64
import io
import json
import re
import socket
import threading
import time

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from support import FakeEngine, make_obs, run_robots

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_server.transports.http_app import serve_http

TOKEN = "t0ken"
PROTO = {"content-type": "application/x-protobuf"}


@pytest.fixture(scope="module")
def server():
    engine = FakeEngine(max_sessions=16)
    handle = serve_http(engine, "127.0.0.1", 0, token=TOKEN, max_message_bytes=1 << 20)
    yield engine, handle
    handle.stop(5)


@pytest.fixture
def client(server, engine):
    with httpx.Client(
        base_url=server[1].url, trust_env=False, timeout=10, headers={"authorization": f"Bearer {TOKEN}"}
    ) as c:
        yield c


def new_session(client) -> str:
    r = client.post("/v1/sessions")
    assert r.status_code == 200, r.text
    return r.json()["session_id"]


def act_pb(client, sid, obs, **kw):
    return client.post(
        f"/v1/sessions/{sid}/act", content=codec.encode_observation(obs).SerializeToString(), headers=PROTO, **kw
    )


def pb_error(r) -> errors.W2VLAError:
    assert r.headers["content-type"] == "application/x-protobuf"
    return codec.decode_error(pb.Error.FromString(r.content))


def json_obs(engine, step=0, main=10, wrist=20, **over):
    s = engine.metadata.image_size
    d = {
        "images": {
            "main": np.full((s, s, 3), main, np.uint8).tolist(),
            "wrist": np.full((s, s, 3), wrist, np.uint8).tolist(),
        },
        "state": [0.5] + [0.0] * 7,
        "instruction": "pick",
        "step": step,
    }
    d.update(over)
    return d


def png_b64(a: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def tensor_json(a: np.ndarray) -> dict:
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}


# ----------------------------------------------------------------------------------------------- round trips
def test_protobuf_round_trip_and_session_history(client, engine):
    sid = new_session(client)
    r = act_pb(client, sid, make_obs(engine, sid, 0, main=51, wrist=102, instruction="abc"))
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-protobuf"
    c = codec.decode_chunk(pb.ActionChunk.FromString(r.content))
    assert c.actions.shape == (8, 7) and c.start_step == 0 and r.headers["x-request-id"] == c.request_id
    np.testing.assert_allclose(c.actions[0, :6], [0.2, 0.4, 0.4, 0, 0.5, 3], rtol=1e-6)
    c = codec.decode_chunk(pb.ActionChunk.FromString(act_pb(client, sid, make_obs(engine, sid, 1, wrist=0)).content))
    assert c.start_step == 1 and c.actions[0, 2] == pytest.approx(0.3)  # its own history: [.4 .4 .4 0]


def test_json_round_trip_with_every_image_form(client, engine):
    sid = new_session(client)
    s = engine.metadata.image_size
    main = np.full((s, s, 3), 51, np.uint8)
    body = {
        "images": {"main": png_b64(main), "wrist": tensor_json(np.full((s, s, 3), 102, np.uint8))},
        "state": tensor_json(np.full(8, 0.25, np.float32)),
        "prompt": "abcd",
        "step": 0,
    }
    r = client.post(f"/v1/sessions/{sid}/act", json=body)
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["horizon"] == 8 and d["action_dim"] == 7 and d["start_step"] == 0 and d["session_id"] == sid
    np.testing.assert_allclose(d["actions"][0][:6], [0.2, 0.4, 0.4, 0, 0.25, 4], rtol=1e-6)
    assert set(d["timings"]) >= {"total_ms", "batch_size", "vlm_ms"}
    r = client.post(f"/v1/sessions/{sid}/act", json=json_obs(engine, step=1))  # nested lists
    assert r.status_code == 200 and r.json()["start_step"] == 1
    assert engine.last_obs.images["main"].dtype == np.uint8


def test_protobuf_reply_to_json_request_when_accepted(client, engine):
    sid = new_session(client)
    r = client.post(f"/v1/sessions/{sid}/act", json=json_obs(engine), headers={"accept": "application/x-protobuf"})
    assert codec.decode_chunk(pb.ActionChunk.FromString(r.content)).start_step == 0


def test_stateless_act_and_body_session(client, engine):
    obs = make_obs(engine, "", 0, stateless=True, wrist_history={"wrist": np.full((4, 32, 32, 3), 102, np.uint8)})
    r = client.post("/v1/act", content=codec.encode_observation(obs).SerializeToString(), headers=PROTO)
    assert r.status_code == 200
    assert codec.decode_chunk(pb.ActionChunk.FromString(r.content)).actions[0, 2] == pytest.approx(0.4)
    sid = new_session(client)
    r = client.post("/v1/act", json={**json_obs(engine), "session_id": sid})
    assert r.status_code == 200 and r.json()["session_id"] == sid


def test_sessions_create_reset_close(client, engine):
    r = client.post("/v1/sessions", json={"session_id": "robot-1"})
    assert r.json() == {"session_id": "robot-1", "next_step": 0, "ttl_s": 60.0}
    r = client.post(
        "/v1/sessions", content=pb.CreateSessionRequest(session_id="robot-2").SerializeToString(), headers=PROTO
    )
    assert pb.Session.FromString(r.content).session_id == "robot-2"
    assert act_pb(client, "robot-1", make_obs(engine, "robot-1", 0)).status_code == 200
    assert engine.session_next_step("robot-1") == 1
    r = client.post("/v1/sessions/robot-1/reset")
    assert r.status_code == 200 and r.json()["next_step"] == 0 and engine.session_next_step("robot-1") == 0
    assert client.delete("/v1/sessions/robot-1").status_code == 204
    r = act_pb(client, "robot-1", make_obs(engine, "robot-1", 0))
    assert r.status_code == 404 and pb_error(r).code == "NOT_FOUND"
    r = client.delete("/v1/sessions/robot-1")
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND" and r.json()["field"] == "session_id"


def test_metadata_json_and_protobuf(client, engine):
    d = client.get("/v1/metadata").json()
    assert d["action_horizon"] == 8 and d["required_views"] == ["main", "wrist"] and d["state_dim"] == 8
    r = client.get("/v1/metadata", headers={"accept": "application/x-protobuf"})
    assert codec.decode_metadata(pb.Metadata.FromString(r.content)) == engine.metadata


# ----------------------------------------------------------------------------------------------- bad input
def _pb_with_instruction_bytes(obs, raw: bytes) -> bytes:
    m = codec.encode_observation(obs)
    m.instruction = ""
    return m.SerializeToString() + b"\x32" + bytes([len(raw)]) + raw  # field 6 (instruction), length-delimited


BAD_PB = {
    "wrong dtype": (
        lambda e, sid: make_obs(e, sid, 0).__class__(
            images={"main": np.zeros((32, 32, 3), np.float32), "wrist": np.zeros((32, 32, 3), np.uint8)},
            state=np.zeros(8, np.float32),
            session_id=sid,
        ),
        400,
        "images['main']",
        "uint8",
    ),
    "wrong shape": (
        lambda e, sid: make_obs(e, sid, 0).__class__(
            images={"main": np.zeros((16, 32, 3), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8)},
            state=np.zeros(8, np.float32),
            session_id=sid,
        ),
        400,
        "images['main']",
        "(32, 32, 3)",
    ),
    "missing view": (
        lambda e, sid: make_obs(e, sid, 0).__class__(
            images={"main": np.zeros((32, 32, 3), np.uint8)}, state=np.zeros(8, np.float32), session_id=sid
        ),
        400,
        "images['wrist']",
        "uint8",
    ),
    "unknown view": (
        lambda e, sid: make_obs(e, sid, 0).__class__(
            images={
                "main": np.zeros((32, 32, 3), np.uint8),
                "wrist": np.zeros((32, 32, 3), np.uint8),
                "top": np.zeros((32, 32, 3), np.uint8),
            },
            state=np.zeros(8, np.float32),
            session_id=sid,
        ),
        400,
        "images['top']",
        "main",
    ),
    "NaN state": (
        lambda e, sid: make_obs(e, sid, 0).__class__(
            images=make_obs(e).images, state=np.array([0, np.nan, 0, 0, 0, 0, 0, 0], np.float32), session_id=sid
        ),
        400,
        "state",
        "finite",
    ),
    "gapped step": (lambda e, sid: make_obs(e, sid, 5), 409, "step", "0"),
}


@pytest.mark.parametrize("case", sorted(BAD_PB))
def test_bad_protobuf_observations_get_typed_errors(client, engine, case):
    build, status, field, expected = BAD_PB[case]
    sid = new_session(client)
    r = act_pb(client, sid, build(engine, sid))
    assert r.status_code == status
    err = pb_error(r)
    assert err.field == field and expected in err.expected and err.request_id and "Traceback" not in err.message
    assert engine.session_next_step(sid) == 0  # nothing was mixed into the history
    assert act_pb(client, sid, make_obs(engine, sid, 0)).status_code == 200  # and it still serves


def test_protobuf_tensor_dtype_and_bytes_checked_at_the_edge(client, engine):
    sid = new_session(client)
    m = codec.encode_observation(make_obs(engine, sid, 0))
    m.images["main"].dtype = "|O"
    err = pb_error(client.post(f"/v1/sessions/{sid}/act", content=m.SerializeToString(), headers=PROTO))
    assert err.code == "INVALID_ARGUMENT" and err.field == "images['main']" and "'|O'" in err.got
    m = codec.encode_observation(make_obs(engine, sid, 0))
    m.state.data = m.state.data[:-4]
    err = pb_error(client.post(f"/v1/sessions/{sid}/act", content=m.SerializeToString(), headers=PROTO))
    assert err.field == "state" and err.expected == "32 bytes" and err.got == "28 bytes"


def test_non_utf8_instruction_is_named(client, engine):
    sid = new_session(client)
    r = client.post(
        f"/v1/sessions/{sid}/act",
        headers=PROTO,
        content=_pb_with_instruction_bytes(make_obs(engine, sid, 0), b"\xffpick\xfe"),
    )
    assert r.status_code == 400 and pb_error(r).field == "instruction" and pb_error(r).expected == "UTF-8 text"
    raw = json.dumps(json_obs(engine, instruction="PLACEHOLDER")).encode().replace(b"PLACEHOLDER", b"\xff\xfe")
    r = client.post(f"/v1/sessions/{sid}/act", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["field"] == "instruction", r.text


@pytest.mark.parametrize(
    "body,field",
    [
        (b"\x0a\xff\xff\xff", "body"),  # truncated protobuf
    ],
)
def test_malformed_protobuf(client, engine, body, field):
    r = client.post("/v1/sessions/x/act", content=body, headers=PROTO)
    assert r.status_code == 400 and pb_error(r).field == field


@pytest.mark.parametrize(
    "body,field,got",
    [
        ("{not json", "body", "invalid JSON"),
        ('{"images": {}, "colour": 1}', "body", "colour"),
        ('{"images": {"main": [[[1, 2, 300]]]}}', "images['main']", "300"),
        ('{"images": {"main": [[1, 2], [3]]}}', "images['main']", "ragged"),
        ('{"images": {"main": "bm90IGFuIGltYWdl"}}', "images['main']", "PIL"),
        ('{"images": {"main": {"dtype": "uint8", "shape": [2], "data": "!!"}}}', "images['main'].data", "base64"),
        ('{"images": {}, "state": [1, "a"]}', "state", "non-numbers"),
        ('{"images": {}, "step": "3"}', "step", "str"),
        ('{"images": {}, "rtc": {"delay": 1}}', "rtc", "delay"),
        ("[1, 2]", "body", "list"),
    ],
)
def test_bad_json_bodies(client, engine, body, field, got):
    sid = new_session(client)
    r = client.post(f"/v1/sessions/{sid}/act", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    d = r.json()
    assert d["code"] == "INVALID_ARGUMENT" and d["field"] == field and got in d["got"] and d["request_id"]


def test_json_nan_state_and_missing_view(client, engine):
    sid = new_session(client)
    raw = json.dumps(json_obs(engine)).replace('"state": [0.5,', '"state": [NaN,')
    r = client.post(f"/v1/sessions/{sid}/act", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["field"] == "state" and r.json()["expected"] == "finite values"
    d = json_obs(engine)
    del d["images"]["wrist"]
    r = client.post(f"/v1/sessions/{sid}/act", json=d)
    assert r.status_code == 400 and r.json()["field"] == "images['wrist']" and r.json()["got"] == "missing"


def test_path_and_body_session_must_agree(client, engine):
    sid = new_session(client)
    r = act_pb(client, sid, make_obs(engine, "other", 0))
    assert r.status_code == 400 and pb_error(r).field == "session_id"


def test_unknown_session_and_too_many_sessions(client, engine):
    r = client.post("/v1/sessions/ghost/act", json=json_obs(engine))
    assert r.status_code == 404 and r.json()["session_id"] == "ghost"
    for _ in range(16):
        new_session(client)
    r = client.post("/v1/sessions")
    assert r.status_code == 429 and r.json()["code"] == "RESOURCE_EXHAUSTED"


def test_oversized_bodies_get_413(client, engine):
    sid = new_session(client)
    big = b"\0" * ((1 << 20) + 1)
    r = client.post(f"/v1/sessions/{sid}/act", content=big, headers=PROTO)
    assert r.status_code == 413 and pb_error(r).field == "body" and pb_error(r).expected == f"<= {1 << 20} bytes"

    def chunks():  # no content-length: the limit is enforced while reading
        for _ in range(5):
            yield b"\0" * (300 * 1024)

    r = client.post(f"/v1/sessions/{sid}/act", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "INVALID_ARGUMENT"
    assert client.get("/v1/metadata").status_code == 200


def test_warming_up_gives_503_and_readyz(client, engine):
    sid = new_session(client)
    engine.set_ready(False)
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["code"] == "UNAVAILABLE" and r.headers["retry-after"] == "1"
    r = act_pb(client, sid, make_obs(engine, sid, 0))
    assert r.status_code == 503 and pb_error(r).code == "UNAVAILABLE"
    assert client.get("/healthz").status_code == 200  # alive while warming
    engine.set_ready(True)
    assert client.get("/readyz").json() == {"status": "ready"}


def test_engine_bug_is_500_with_request_id_and_no_traceback(client, engine, caplog):
    sid = new_session(client)
    engine.fail_with = RuntimeError("boom in the model")
    with caplog.at_level("ERROR", logger="w2vla_server.http"):
        r = client.post(f"/v1/sessions/{sid}/act", json=json_obs(engine))
    d = r.json()
    assert r.status_code == 500 and d["code"] == "INTERNAL" and d["request_id"]
    assert "boom" not in r.text and "Traceback" not in r.text
    assert d["request_id"] in caplog.text and "boom in the model" in caplog.text  # the log has it


def test_unknown_route_is_typed(client):
    r = client.get("/v2/nothing")
    assert r.status_code == 404 and r.json()["field"] == "path"
    r = client.get("/v1/sessions")  # POST only
    assert r.status_code == 405 and r.json()["code"] == "INVALID_ARGUMENT"


# ----------------------------------------------------------------------------------------------- token, probes
def test_token_required_except_on_probes(server, engine):
    with httpx.Client(base_url=server[1].url, trust_env=False, timeout=10) as anon:
        for path in ("/healthz", "/readyz", "/openapi.json", "/docs"):
            assert anon.get(path).status_code == 200, path
        r = anon.get("/v1/metadata")
        assert r.status_code == 401 and r.json()["code"] == "UNAUTHENTICATED"
        assert r.headers["www-authenticate"] == "Bearer"
        assert anon.get("/metrics").status_code == 401
        r = anon.post("/v1/sessions/x/act", content=b"", headers={**PROTO, "authorization": "Bearer nope"})
        assert r.status_code == 401 and pb_error(r).message == "wrong bearer token"
        assert anon.get("/v1/metadata", headers={"authorization": f"Api-Key {TOKEN}"}).status_code == 200


def test_metrics_is_prometheus_text(client, engine):
    sid = new_session(client)
    n0 = engine.requests  # the module's engine: earlier tests counted too
    act_pb(client, sid, make_obs(engine, sid, 0))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert re.search(rf"^w2vla_fake_requests_total {n0 + 1}$", r.text, re.M), r.text
    assert 'w2vla_http_replies_total{route="act",code="OK"}' in r.text


def test_openapi_documents_the_json_schema(client):
    spec = client.get("/openapi.json").json()
    act = spec["paths"]["/v1/sessions/{session_id}/act"]["post"]
    content = act["requestBody"]["content"]
    assert set(content) == {"application/json", "application/x-protobuf"}
    schemas = spec["components"]["schemas"]
    assert {"Observation", "ActionChunk", "Error", "Tensor", "Metadata"} <= set(schemas)
    assert "images" in schemas["Observation"]["properties"]
    assert set(act["responses"]) >= {"200", "400", "401", "404", "409", "413", "429", "503"}


# ----------------------------------------------------------------------------------------------- faults, load
def test_client_disconnect_mid_body_leaves_the_session_intact(server, client, engine):
    sid = new_session(client)
    body = codec.encode_observation(make_obs(engine, sid, 0)).SerializeToString()
    with socket.create_connection(("127.0.0.1", server[1].port)) as s:
        s.sendall(
            (
                f"POST /v1/sessions/{sid}/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                f"Content-Type: application/x-protobuf\r\nContent-Length: {len(body)}\r\n\r\n"
            ).encode()
            + body[: len(body) // 2]
        )
    time.sleep(0.1)
    assert engine.session_next_step(sid) == 0
    assert act_pb(client, sid, make_obs(engine, sid, 0)).status_code == 200


def test_client_disconnect_mid_inference_keeps_serving(server, client, engine):
    sid = new_session(client)
    engine.delay_s = 0.3
    body = codec.encode_observation(make_obs(engine, sid, 0)).SerializeToString()
    with socket.create_connection(("127.0.0.1", server[1].port)) as s:
        s.sendall(
            (
                f"POST /v1/sessions/{sid}/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                f"Content-Type: application/x-protobuf\r\nContent-Length: {len(body)}\r\n\r\n"
            ).encode()
            + body
        )
        time.sleep(0.05)
    engine.delay_s = 0.0
    deadline = time.monotonic() + 5
    while engine.session_next_step(sid) != 1 and time.monotonic() < deadline:  # the running request finishes
        time.sleep(0.01)
    r = act_pb(client, sid, make_obs(engine, sid, 1))
    assert r.status_code == 200 and codec.decode_chunk(pb.ActionChunk.FromString(r.content)).start_step == 1


def test_event_loop_is_free_while_inference_runs(server, client, engine):
    sid = new_session(client)
    engine.delay_s = 0.5
    done = threading.Event()

    def slow():
        act_pb(client, sid, make_obs(engine, sid, 0))
        done.set()

    t = threading.Thread(target=slow)
    t.start()
    while engine.acts_started == 0:
        time.sleep(0.005)
    assert client.get("/healthz").status_code == 200 and not done.is_set()
    t.join()


def test_eight_concurrent_sessions_each_see_their_own_history(server, engine):
    engine.delay_s = 0.002
    failures = []

    def robot(k: int):
        with httpx.Client(
            base_url=server[1].url, trust_env=False, timeout=10, headers={"authorization": f"Bearer {TOKEN}"}
        ) as c:
            sid = new_session(c)
            for step in range(5):
                obs = make_obs(engine, sid, step, wrist=10 * (k + 1))
                ch = codec.decode_chunk(pb.ActionChunk.FromString(act_pb(c, sid, obs).content))
                if ch.start_step != step or abs(ch.actions[0, 2] - 10 * (k + 1) / 255) > 1e-6:
                    failures.append((k, step, ch.actions[0, 2]))

    run_robots(robot, 8)
    assert not failures


def test_listening_socket_avoids_the_nodelay_pitfall():
    """uvicorn on the stock asyncio loop + h11 (the configuration that stalls ~44 ms per response through Nagle +
    delayed ACK when given a proto-0 socket) stays fast with our IPPROTO_TCP socket."""
    engine = FakeEngine()
    with serve_http(engine, "127.0.0.1", 0, loop="asyncio", http="h11") as h:
        assert h._sock.proto == socket.IPPROTO_TCP
        with httpx.Client(base_url=h.url, trust_env=False, timeout=10) as c:
            sid = c.post("/v1/sessions").json()["session_id"]
            times = []
            for step in range(15):
                t = time.perf_counter()
                assert act_pb(c, sid, make_obs(engine, sid, step)).status_code == 200
                times.append(time.perf_counter() - t)
    # the pitfall costs >= 40 ms on every request after the first few (Linux ACKs a new connection's first segments
    # at once), so the fastest of the later ones shows it; load only slows some of them
    assert min(times[3:]) < 0.030, times


def test_stop_drains_in_flight_requests():
    engine = FakeEngine(delay_s=0.3)
    h = serve_http(engine, "127.0.0.1", 0)
    sid = engine.create_session().session_id
    out = {}

    def call():
        with httpx.Client(base_url=h.url, trust_env=False, timeout=10) as c:
            out["r"] = act_pb(c, sid, make_obs(engine, sid, 0))

    t = threading.Thread(target=call)
    t.start()
    while engine.acts_started == 0:
        time.sleep(0.005)
    h.stop(5)
    t.join()
    assert out["r"].status_code == 200


def test_large_json_bodies_decode_off_the_loop(monkeypatch):
    """A curl-style body with nested-list images (> JSON_OFFLOAD_BYTES) is parsed by the worker process
    (ParseWorkers.parse, spied on here), not on the event loop; the reply is the same as parsed in-process."""
    from w2vla_server.transports.offload import ParseWorkers

    offloaded: list[int] = []
    parse = ParseWorkers.parse

    async def spy(self, raw, *rest):
        offloaded.append(len(raw))
        return await parse(self, raw, *rest)

    monkeypatch.setattr(ParseWorkers, "parse", spy)
    engine = FakeEngine(image_size=96)
    with serve_http(engine, "127.0.0.1", 0) as h, httpx.Client(base_url=h.url, trust_env=False, timeout=10) as c:
        sid = c.post("/v1/sessions").json()["session_id"]
        body = json.dumps(json_obs(engine, main=51, wrist=102))
        assert len(body) > 64 * 1024
        r = c.post(f"/v1/sessions/{sid}/act", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["actions"][0][:2], [0.2, 0.4], rtol=1e-6)
        assert offloaded == [len(body)]
        bad = body.replace('"state": [0.5,', '"state": [NaN,')
        r = c.post(f"/v1/sessions/{sid}/act", content=bad, headers={"content-type": "application/json"})
        assert r.status_code == 400 and r.json()["field"] == "state"
