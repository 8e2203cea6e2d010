"""The HTTP transport against hostile clients (the 'harden' issue), one test per hole: a PNG decompression bomb,
inputs that were 500s (with a traceback in the log) or accepted, slow peers that held connections open, a 20 MiB
JSON body that stalled /healthz, 405 replies without `Allow`. Each failed on the transport before the fix."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import logging
import socket
import threading
import time

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
Image = pytest.importorskip("PIL.Image")

from support import FakeEngine

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_server.transports.http_app import serve_http

SIZE = 32  # the FakeEngine's image size: encoded and nested-list images may be 4 x 32 = 128 px per side
JSON = {"content-type": "application/json"}
HEADER_TIMEOUT_S, BODY_TIMEOUT_S = 1.0, 1.5  # the `strict` server's


@pytest.fixture(scope="module")
def server():
    engine = FakeEngine(image_size=SIZE, max_sessions=16)
    handle = serve_http(engine, "127.0.0.1", 0, max_message_bytes=32 << 20)
    yield engine, handle
    handle.stop(5)


@pytest.fixture(scope="module")
def strict():
    """Short deadlines and small caps, to reach them quickly."""
    handle = serve_http(
        FakeEngine(image_size=SIZE, max_sessions=4),
        "127.0.0.1",
        0,
        header_timeout_s=HEADER_TIMEOUT_S,
        body_timeout_s=BODY_TIMEOUT_S,
        max_image_pixels=5000,
        max_json_items=1000,
    )
    yield handle
    handle.stop(5)


@pytest.fixture
def client(server, engine):
    with httpx.Client(base_url=server[1].url, trust_env=False, timeout=60) as c:
        yield c


def png(a: np.ndarray | None = None, *, mode: str = "RGB", size=(SIZE, SIZE)) -> str:
    im = Image.fromarray(a) if a is not None else Image.new(mode, size)
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def frame(value: int = 10) -> list:
    return np.full((SIZE, SIZE, 3), value, np.uint8).tolist()


def obs(**over) -> dict:
    d = {"images": {"main": frame(), "wrist": frame()}, "state": [0.0] * 8, "instruction": "pick", "step": 0}
    d.update(over)
    return d


def tensor(shape, data: bytes = b"", dtype: str = "uint8") -> dict:
    return {"dtype": dtype, "shape": shape, "data": base64.b64encode(data).decode()}


# ----------------------------------------------------------------------------------------------- 1. image bombs
@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # Pillow's, on reading the bomb's header
def test_png_bomb_is_refused_from_its_header_before_decoding(client, monkeypatch):
    """13000 x 13000 1-bit PNG, 20 KB (Pillow's own bomb check stops only above 2 x 89.5 M pixels): before, it was
    decoded in full on the event loop (1.8 GB, 2-7 s, /healthz blocked) and then refused for its shape. A spy on
    Pillow's pixel decoding shows a small PNG decoded on this path and the bomb never."""
    from PIL import ImageFile

    decoded: list[tuple[int, int]] = []
    load = ImageFile.ImageFile.load

    def spy(self):
        decoded.append(self.size)
        return load(self)

    monkeypatch.setattr(ImageFile.ImageFile, "load", spy)
    r = client.post("/v1/act", json=obs(images={"main": png(mode="RGB"), "wrist": frame()}, stateless=True))
    assert (SIZE, SIZE) in decoded, (r.status_code, decoded)  # the spy sees this path's decoding
    decoded.clear()
    bomb = png(mode="1", size=(13000, 13000))
    assert len(bomb) < 40_000
    r = client.post("/v1/act", json=obs(images={"main": bomb, "wrist": frame()}, stateless=True))
    d = r.json()
    assert r.status_code == 400 and d["field"] == "images['main']", r.text
    assert "at most 128 px per side" in d["expected"] and "13000 x 13000" in d["got"], d
    assert (13000, 13000) not in decoded


def test_nested_list_image_size_is_checked_before_asarray(client):
    r = client.post("/v1/act", json=obs(images={"main": np.zeros((200, 200, 3), np.uint8).tolist()}, stateless=True))
    d = r.json()
    assert r.status_code == 400 and d["field"] == "images['main']" and "128 px" in d["expected"], r.text
    assert "(200, 200, 3)" in d["got"]


def test_decoded_pixels_of_a_request_are_capped(strict):
    """max_image_pixels=5000: one 64 x 64 PNG fits, a second does not."""
    big = png(np.zeros((64, 64, 3), np.uint8))
    r = httpx.post(
        strict.url + "/v1/act", json=obs(images={"main": big, "wrist": big}, stateless=True), trust_env=False
    )
    d = r.json()
    assert r.status_code == 400 and d["field"] == "images['wrist']" and "5000 decoded pixels" in d["expected"], d


def test_image_files_are_decoded_off_the_event_loop(client, monkeypatch):
    threads = []
    convert = Image.Image.convert

    def spy(self, *a, **k):
        threads.append(threading.current_thread().name)
        return convert(self, *a, **k)

    monkeypatch.setattr(Image.Image, "convert", spy)
    r = client.post("/v1/act", json=obs(images={"main": png(), "wrist": png()}, stateless=True))
    assert r.status_code == 200, r.text
    assert threads and not any(n.startswith("w2vla-http-") for n in threads), threads  # uvicorn's loop thread


# ----------------------------------------------------------------------------------------------- 2. 400, not 500
def _proto_bomb_shape() -> bytes:
    o = pb.Observation(session_id="s", step=0)
    o.images["main"].dtype = "|u1"
    o.images["main"].shape.extend([0, 1 << 62, 1 << 62])
    return o.SerializeToString()


BAD = [
    (
        "image dim 2^64",
        json.dumps(obs(images={"main": tensor([1 << 64, 1, 3]), "wrist": frame()})),
        "images['main'].shape",
    ),
    ("state dim 2^64", json.dumps(obs(state=tensor([1 << 64], dtype="<f4"))), "state.shape"),
    ('shape "1e30"', json.dumps(obs(images={"main": tensor(["1e30", 1, 3])})), "images['main'].shape"),
    ("shape (0, 2^62, 2^62)", json.dumps(obs(images={"main": tensor([0, 1 << 62, 1 << 62])})), "images['main'].shape"),
    ("9 dims", json.dumps(obs(images={"main": tensor([1] * 9)})), "images['main'].shape"),
    ("nested 1,100 deep", "[" * 1100 + "]" * 1100, "body"),
    ("nested 100,000 deep", "[" * 100_000 + "]" * 100_000, "body"),
    ("object 5,000 deep", '{"a": ' * 5000 + "1" + "}" * 5000, "body"),
    ("unclosed 100,000 deep", "[" * 100_000, "body"),
    ("65 deep in a string-free body", json.dumps(obs(state=json.loads("[" * 65 + "]" * 65))), "body"),
    ("null body", "null", "body"),
    ("empty body", "", "body"),
    ("NaN timestamp", json.dumps(obs(timestamp=float("nan"))), "timestamp"),
    ("inf timestamp", json.dumps(obs(timestamp=float("inf"))), "timestamp"),
    ("huge int timestamp", json.dumps(obs(timestamp=10**400)), "timestamp"),
    ("huge int state", json.dumps(obs(state=[10**400] + [0] * 7)), "state"),
    ("step beyond int64", json.dumps(obs(step=1 << 64)), "step"),
    ("NaN max_guidance", json.dumps(obs(rtc={"max_guidance": "nan"})), "rtc.max_guidance"),
    (
        "dtype spec",
        json.dumps(obs(images={"main": tensor([1], dtype="(1000000000,1000000000)u1")})),
        "images['main'].dtype",
    ),
    ("65 views", json.dumps(obs(images={f"v{i}": frame() for i in range(65)})), "images"),
]


@pytest.mark.parametrize("body,field", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_is_a_400_in_our_words_logged_as_one_line(client, engine, caplog, body, field):
    sid = client.post("/v1/sessions").json()["session_id"]
    with caplog.at_level(logging.INFO, logger="w2vla_server.http"):
        r = client.post(f"/v1/sessions/{sid}/act", content=body, headers=JSON)
    d = r.json()
    assert r.status_code == 400 and d["code"] == "INVALID_ARGUMENT" and d["field"] == field, r.text
    assert d["expected"] and d["got"]
    for library_text in ("Value out of range", "array is too big", "Recursion", "Expecting", "Traceback"):
        assert library_text not in r.text
    records = [rec for rec in caplog.records if rec.name == "w2vla_server.http"]
    assert records and all(rec.exc_info is None and "\n" not in rec.getMessage() for rec in records)


def test_protobuf_shape_that_numpy_refuses_is_a_400(client, engine):
    r = client.post("/v1/act", content=_proto_bomb_shape(), headers={"content-type": "application/x-protobuf"})
    assert r.status_code == 400, r.content
    err = codec.decode_error(pb.Error.FromString(r.content))
    assert err.field == "images['main'].shape" and err.code == "INVALID_ARGUMENT"


def test_json_item_cap_and_null_create_body(strict):
    """max_json_items=1000 on `strict`; `null` is not the empty CreateSessionRequest (it created a session)."""
    with httpx.Client(base_url=strict.url, trust_env=False, timeout=10) as c:
        r = c.post("/v1/act", content=json.dumps(obs(state=[0.0] * 2000)), headers=JSON)
        assert r.status_code == 400 and r.json()["field"] == "body" and "1000" in r.json()["expected"], r.text
        r = c.post("/v1/sessions", content="null", headers=JSON)
        assert r.status_code == 400 and r.json()["got"] == "null", r.text
        assert c.post("/v1/sessions").status_code == 200  # an empty body still creates one


def test_tensor_dims_are_typed_errors_in_process():
    """Shapes straight through the JSON decoder, as a unit (no server)."""
    from w2vla_server.transports.http_app import observation_from_json

    with pytest.raises(errors.InvalidObservationError) as e:
        observation_from_json(obs(images={"main": tensor([-1, 3])}), "s")
    assert e.value.field == "images['main'].shape"
    o = observation_from_json(obs(images={"main": tensor(["2", 1, 3], b"\1" * 6)}), "s")
    assert o.images["main"].shape == (2, 1, 3)  # proto3 JSON writes int64 dims as strings


@pytest.mark.parametrize(
    "edit, field",
    [
        ({"step": 1 << 64}, "step"),
        ({"state": [10**400, 0.0]}, "state"),
        ({"instruction": 3}, "instruction"),
        ({"wrist_history": {"wrist": np.zeros((4, 300, 300, 3), np.uint8).tolist()}}, "wrist_history['wrist']"),
    ],
)
def test_a_refused_json_request_converts_no_image(monkeypatch, edit, field):
    """The cheap fields and every nested list's shape are checked before any pixels are converted, so a flood of
    bad requests with valid-looking frames costs no image work (each conversion of a 64 x 64 list is ~1 ms)."""
    from w2vla_server.transports import http_app

    converted: list[str] = []
    real = http_app.image_from_json
    monkeypatch.setattr(http_app, "image_from_json", lambda v, f, *a, **k: converted.append(f) or real(v, f, *a, **k))
    frame = np.zeros((64, 64, 3), np.uint8).tolist()
    body = {**obs(images={"main": frame, "wrist": frame}, stateless=True), **edit}
    with pytest.raises(errors.InvalidObservationError) as e:
        http_app.observation_from_json(body, "s", http_app.JsonLimits(max_image_side=128))
    assert e.value.field == field, e.value
    assert converted == []
    ok = http_app.observation_from_json(obs(images={"main": frame, "wrist": frame}, stateless=True), "s")
    assert ok.images["main"].shape == (64, 64, 3) and converted == ["images['main']", "images['wrist']"]


def test_client_error_budget_is_a_token_bucket_per_host():
    from w2vla_server.transports.edge import ClientErrorBudget

    now = [0.0]
    b = ClientErrorBudget(per_s=2.0, burst=3, max_clients=2, clock=lambda: now[0])
    for _ in range(3):
        assert b.retry_after_s("a") == 0.0
        b.charge("a")
    assert b.retry_after_s("a") == pytest.approx(0.5)  # empty: one token back after 1 / per_s
    assert b.retry_after_s("b") == 0.0  # another host has its own budget
    now[0] = 0.5
    assert b.retry_after_s("a") == 0.0
    b.charge("a")
    assert b.retry_after_s("a") > 0
    e = b.refusal(0.5)
    assert e.code == "RESOURCE_EXHAUSTED" and e.field == "client_errors" and "3" in e.expected and "2/s" in e.expected
    assert b.refused == 2
    b.charge("b"), b.charge("c")  # over max_clients: the hosts whose buckets have refilled are forgotten
    now[0] = 100.0
    b.charge("d")
    assert set(b._buckets) <= {"d"}
    off = ClientErrorBudget(per_s=0)
    for _ in range(10):
        off.charge("a")
    assert off.retry_after_s("a") == 0.0


def test_a_client_over_its_error_budget_gets_429_unread_and_others_are_served(monkeypatch):
    """burst 3 at 2/s: three bad requests are 400s, the next request of that host (a good one too) is 429 with
    Retry-After and its body is never parsed; another host is served meanwhile; the budget refills."""
    from w2vla_server.transports import http_app

    parsed: list[int] = []
    real = http_app.observation_from_json
    monkeypatch.setattr(http_app, "observation_from_json", lambda d, *a, **k: parsed.append(1) or real(d, *a, **k))
    handle = serve_http(FakeEngine(image_size=SIZE), "127.0.0.1", 0, client_errors_per_s=2.0, client_errors_burst=3)
    bad = obs(step=-1.5)
    good = obs(stateless=True, wrist_history={"wrist": [frame()] * 4})
    try:
        with httpx.Client(base_url=handle.url, trust_env=False, timeout=10) as c:
            assert [c.post("/v1/act", json=bad).status_code for _ in range(3)] == [400, 400, 400]
            n = len(parsed)
            r = c.post("/v1/act", json=good)
            d = r.json()
            assert r.status_code == 429 and d["code"] == "RESOURCE_EXHAUSTED" and d["field"] == "client_errors", d
            assert int(r.headers["retry-after"]) >= 1 and len(parsed) == n  # refused before parsing
            other = httpx.Client(
                base_url=handle.url,
                trust_env=False,
                timeout=10,
                transport=httpx.HTTPTransport(local_address="127.0.0.2"),
            )
            with other:
                assert other.post("/v1/act", json=good).status_code == 200
            time.sleep(0.6)  # one token back
        with httpx.Client(base_url=handle.url, trust_env=False, timeout=10) as c:
            assert c.post("/v1/act", json=good).status_code == 200
    finally:
        handle.stop(5)


# ----------------------------------------------------------------------------------------------- 3. slow peers
def _talk(port: int, head: bytes, trickle: bytes = b"", every_s: float = 0.2, limit_s: float = 8.0):
    """Send `head`, then `trickle` after each quiet `every_s`; -> (seconds until the server closed, or None when it
    was still open after `limit_s`; what it sent). Reads before each send, so a reply sent before the close is
    read even when a later send gets a reset."""
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(every_s)
    got, t = b"", time.perf_counter()
    try:
        with contextlib.suppress(OSError):
            s.sendall(head)
        while time.perf_counter() - t < limit_s:
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                if trickle:
                    with contextlib.suppress(OSError):
                        s.sendall(trickle)
                continue
            except OSError:  # reset: closed
                return time.perf_counter() - t, got
            if not chunk:
                return time.perf_counter() - t, got
            got += chunk
        return None, got
    finally:
        s.close()


def test_slow_headers_get_408_and_close(strict):
    dt, got = _talk(strict.port, b"POST /v1/act HTTP/1.1\r\nhost: x\r\n", b"x")
    assert dt is not None, f"still open after 8 s: {got[:80]!r}"
    assert dt < HEADER_TIMEOUT_S + 2 and got.startswith(b"HTTP/1.1 408"), (dt, got[:80])
    assert json.loads(got.split(b"\r\n\r\n", 1)[1])["field"] == "headers"


def test_slow_body_gets_408_and_close(strict):
    head = b"POST /v1/act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 100000\r\n\r\n"
    dt, got = _talk(strict.port, head, b" ")
    assert dt is not None, f"still open after 8 s: {got[:80]!r}"
    assert dt < BODY_TIMEOUT_S + 2 and got.startswith(b"HTTP/1.1 408"), (dt, got[:80])
    d = json.loads(got.split(b"\r\n\r\n", 1)[1])
    assert d["field"] == "body" and d["code"] == "DEADLINE_EXCEEDED"


def test_idle_and_trickling_connections_are_closed(strict):
    dt, got = _talk(strict.port, b"")
    assert dt is not None and dt < HEADER_TIMEOUT_S + 2 and got == b"", (dt, got)
    # a body the route never reads, trickled after its reply: it kept the connection forever
    dt, got = _talk(strict.port, b"GET /healthz HTTP/1.1\r\nhost: x\r\ncontent-length: 100000\r\n\r\n", b" ")
    assert dt is not None and dt < HEADER_TIMEOUT_S + 2 and got.startswith(b"HTTP/1.1 200"), (dt, got[:80])


def _open_from(port: int, source: str) -> socket.socket:
    """A TCP connection to the server from the loopback address `source` (Linux routes all of 127/8 to lo)."""
    return socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(source, 0))


def _refusal(s: socket.socket) -> bytes:
    s.settimeout(5)
    got = b""
    with contextlib.suppress(OSError):
        while chunk := s.recv(65536):
            got += chunk
    return got


def test_connection_caps_per_client_and_in_all_leave_room_for_others():
    """Before, any number of idle connections stayed open until the head timeout: 500 of them took every
    connection the process could serve. Now one client host has a quota and the server a total."""
    handle = serve_http(FakeEngine(image_size=SIZE), "127.0.0.1", 0, max_connections=5, max_connections_per_client=3)
    held: list[socket.socket] = []
    try:
        held += [_open_from(handle.port, "127.0.0.1") for _ in range(3)]  # the abuser's full quota, idle
        time.sleep(0.2)
        extra = _open_from(handle.port, "127.0.0.1")
        got = _refusal(extra)
        extra.close()
        assert got.startswith(b"HTTP/1.1 429"), got[:100]
        d = json.loads(got.split(b"\r\n\r\n", 1)[1])
        assert d["code"] == "RESOURCE_EXHAUSTED" and d["field"] == "connections_per_client", d
        assert d["expected"] == "<= 3 open connections per client", d
        # a fresh, well-behaved client on another host still gets a session
        with httpx.Client(
            base_url=handle.url, trust_env=False, timeout=10, transport=httpx.HTTPTransport(local_address="127.0.0.2")
        ) as c:
            r = c.post("/v1/sessions")
            assert r.status_code == 200 and r.json()["session_id"], r.text
        held.append(_open_from(handle.port, "127.0.0.3"))
        held.append(_open_from(handle.port, "127.0.0.4"))
        time.sleep(0.2)
        sixth = _open_from(handle.port, "127.0.0.5")
        got = _refusal(sixth)
        sixth.close()
        assert got.startswith(b"HTTP/1.1 429") and b'"field": "connections"' in got, got[:300]
        for s in held[:3]:  # the abuser leaves: its slots are free again
            s.close()
        held = held[3:]
        time.sleep(0.3)
        with httpx.Client(base_url=handle.url, trust_env=False, timeout=10) as c:
            assert c.get("/healthz").status_code == 200
    finally:
        for s in held:
            s.close()
        handle.stop(5)


def test_oversized_headers_get_431(strict):
    head = b"GET /healthz HTTP/1.1\r\nhost: x\r\n" + b"".join(b"x-pad-%d: %s\r\n" % (i, b"a" * 1000) for i in range(70))
    dt, got = _talk(strict.port, head)
    assert dt is not None and got.startswith(b"HTTP/1.1 431"), (dt, got[:80])


def test_keep_alive_connection_survives_a_pause_longer_than_the_head_timeout(strict):
    with httpx.Client(base_url=strict.url, trust_env=False, timeout=10) as c:
        assert c.get("/healthz").status_code == 200
        time.sleep(HEADER_TIMEOUT_S + 0.5)  # between requests: uvicorn's keep-alive (30 s), not the head deadline
        assert c.get("/healthz").status_code == 200
        assert c.post("/v1/sessions").status_code == 200


def test_healthz_answers_while_a_20_mib_json_body_is_parsed(client, engine):
    """Before: the body was parsed on a worker thread, but json.loads and np.asarray hold the GIL throughout, so
    /healthz waited 0.9-2.7 s (11.8 s on a busier machine). A worker process parses it now."""
    one = json.dumps(np.random.default_rng(0).integers(0, 256, (128, 128, 3)).tolist())
    hist = "[" + ", ".join([one] * 82) + "]"  # (82, 128, 128, 3): 1.3 M pixels, within every cap
    body = json.dumps(obs(stateless=True, wrist_history={"wrist": "HIST"})).replace('"HIST"', hist).encode()
    assert len(body) > 20 << 20
    done, result, lat = threading.Event(), {}, []

    def post():
        with httpx.Client(base_url=client.base_url, trust_env=False, timeout=120) as c:
            t = time.perf_counter()
            result["r"] = c.post("/v1/act", content=body, headers=JSON)
            result["s"] = time.perf_counter() - t
        done.set()

    with httpx.Client(base_url=client.base_url, trust_env=False, timeout=30) as probe:
        probe.get("/healthz")
        th = threading.Thread(target=post)
        th.start()
        while not done.is_set():
            t = time.perf_counter()
            assert probe.get("/healthz").status_code == 200
            lat.append(time.perf_counter() - t)
            time.sleep(0.02)
        th.join()
    r = result["r"]
    assert r.status_code == 200, r.text[:300]
    print(
        f"\n/healthz during a {len(body) / 2**20:.1f} MiB JSON act ({result['s']:.2f} s): "
        f"max {max(lat) * 1e3:.0f} ms, median {sorted(lat)[len(lat) // 2] * 1e3:.1f} ms over {len(lat)} probes"
    )
    # no probe waited for the parse: a blocked loop makes one probe last about as long as the act itself
    assert len(lat) >= 3 and max(lat) < max(0.5, result["s"] / 2), (lat, result["s"])


# ----------------------------------------------------------------------------------------------- 4. 405 + Allow
@pytest.mark.parametrize(
    "method,path,allow",
    [
        ("GET", "/v1/sessions", "POST"),
        ("DELETE", "/healthz", "GET"),
        ("GET", "/v1/sessions/x/act", "POST"),
        ("PUT", "/v1/sessions/x", "DELETE"),
        ("POST", "/docs", "GET, HEAD"),
    ],
)
def test_405_names_the_allowed_methods(client, method, path, allow):
    r = client.request(method, path)
    assert r.status_code == 405 and r.headers.get("allow") == allow, (r.headers, r.text)
    assert r.json()["field"] == "method" and allow in r.json()["expected"]
