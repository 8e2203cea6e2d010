"""The websocket transports (openpi, StarVLA) against large frames: a frame above `WsHandle.offload_bytes` is
decoded in a worker process, so /healthz and every other connection keep being served meanwhile. Before, a 20 MiB
frame of nested lists was decoded on the transport's event loop (msgpack then np.asarray, ~4 s holding the GIL):
/healthz on the same port waited for all of it."""

from __future__ import annotations

import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest

pytest.importorskip("websockets")
from support import STARVLA_TOKEN, FakeEngine, StarVLAStyleClient
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from w2vla_server.transports.openpi_ws import arrays_from_lists, packer, serve_openpi, unpack_frame, unpackb
from w2vla_server.transports.starvla_ws import serve_starvla


@pytest.fixture(scope="module")
def openpi():
    engine = FakeEngine(max_sessions=8)
    handle = serve_openpi(engine, "127.0.0.1", 0, max_message_bytes=32 << 20)
    yield engine, handle
    handle.stop(5)


def libero(size: int = 32) -> dict:
    return {
        "observation/image": np.full((size, size, 3), 10, np.uint8),
        "observation/wrist_image": np.full((size, size, 3), 20, np.uint8),
        "observation/state": np.zeros(8, np.float32),
        "prompt": "pick up the black bowl",
    }


def ws(port: int):
    return connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, proxy=None, open_timeout=10)


ROW = list(range(1000, 1100))  # 3 bytes each in msgpack: a 20 MiB frame is 7 M numbers, within MAX_LIST_ITEMS


def nested_frame(mib: float, row: list = ROW) -> bytes:
    """A frame of `mib` MiB whose image is nested lists of ints (json-like; what costs most to decode)."""
    d = libero()
    d["observation/image"] = [row] * int(mib * 2**20 / len(msgpack.packb(row)))
    return packer().pack(d)


def probe_healthz_while(port: int, work) -> tuple[list[float], float]:
    """Run `work()` on a thread and GET /healthz every 20 ms until it is done: (probe latencies, work's duration)."""
    done, took = threading.Event(), []

    def run():
        t = time.perf_counter()
        try:
            work()
        finally:
            took.append(time.perf_counter() - t)
            done.set()

    lat = []
    urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10).read()
    th = threading.Thread(target=run)
    th.start()
    while not done.is_set():
        t = time.perf_counter()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as r:
            assert r.status == 200
        lat.append(time.perf_counter() - t)
        time.sleep(0.02)
    th.join()
    return lat, took[0]


def test_healthz_answers_while_a_20_mib_openpi_frame_is_decoded(openpi):
    engine, handle = openpi
    body = nested_frame(20)
    assert len(body) > 20 << 20
    replies: list = []

    def send_big():
        with ws(handle.port) as c:
            unpackb(c.recv())  # metadata
            c.send(body)
            try:
                replies.append(c.recv(timeout=60))
            except ConnectionClosed as e:  # the image is not HxWx3: a text frame, then close 1011
                replies.append(e)

    lat, took = probe_healthz_while(handle.port, send_big)
    print(f"\n/healthz during a {len(body) / 2**20:.1f} MiB openpi frame ({took:.2f} s): max {max(lat) * 1e3:.0f} ms")
    assert replies and isinstance(replies[0], str) and "observation/image" in replies[0], replies
    # no probe waited for the decode: a blocked loop makes one probe last about as long as the frame's request
    assert len(lat) >= 3 and max(lat) < max(0.5, took / 2), (lat, took)


def test_more_numbers_in_nested_lists_than_the_cap_is_refused_by_name(openpi):
    engine, handle = openpi
    body = nested_frame(10, list(range(100)))  # 1 byte each: 10 M numbers
    with ws(handle.port) as c:
        unpackb(c.recv())
        c.send(body)
        text = c.recv(timeout=60)
    assert text.startswith("INVALID_ARGUMENT: message: expected at most 8388608 numbers as nested lists"), text


def test_a_frame_decoded_by_the_worker_gives_the_same_chunk(openpi):
    engine, handle = openpi
    pk = packer()
    got = []
    for offload in (None, 0):  # inline, then everything through the worker process
        handle.offload_bytes = offload
        try:
            with ws(handle.port) as c:
                unpackb(c.recv())
                c.send(pk.pack(libero()))
                got.append(unpackb(c.recv(timeout=30))["actions"])
                # nested lists as well as arrays: the same either way
                d = libero()
                d["observation/state"] = [0.0] * 8
                c.send(pk.pack(d))
                got.append(unpackb(c.recv(timeout=30))["actions"])
        finally:
            handle.offload_bytes = 512 * 1024
    np.testing.assert_array_equal(got[0], got[2])
    np.testing.assert_array_equal(got[1], got[3])


def test_a_bad_frame_decoded_by_the_worker_is_the_same_typed_error(openpi):
    engine, handle = openpi
    handle.offload_bytes = 0
    try:
        with ws(handle.port) as c:
            unpackb(c.recv())
            c.send(b"\xc1" + b"\0" * 10)  # 0xc1 is never used in msgpack
            with pytest.raises(ConnectionClosed) as e:
                c.recv(timeout=30)
                c.recv(timeout=30)
        assert e.value.rcvd is not None and e.value.rcvd.code == 1011
    finally:
        handle.offload_bytes = 512 * 1024


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_starvla_decodes_large_frames_off_its_loop():
    engine = FakeEngine(max_sessions=8)
    handle = serve_starvla(engine, "127.0.0.1", 0, token=STARVLA_TOKEN, max_message_bytes=32 << 20)
    try:
        big = {"type": "infer", "request_id": "big", "examples": [{"image": [[ROW] * int(20 * 2**20 / 301)]}]}
        body = msgpack.packb(big)
        replies = []

        def send_big():
            c = StarVLAStyleClient(handle.port)
            try:
                c.ws.send(body)
                replies.append(c._unpackb(c.ws.recv(timeout=60)))
            finally:
                c.close()

        lat, took = probe_healthz_while(handle.port, send_big)
    finally:
        handle.stop(5)
    assert replies and replies[0]["ok"] is False and "examples[0]" in replies[0]["error"]["field"], replies
    # no probe waited for the decode: a blocked loop makes one probe last about as long as the frame's request
    assert len(lat) >= 3 and max(lat) < max(0.5, took / 2), (lat, took)


def test_arrays_from_lists_converts_numbers_only():
    d = {
        "a": [[1, 2], [3, 4]],
        "ragged": [[1], [2, 3]],
        "text": ["x", "y"],
        "mixed": [1, "x"],
        "arrays": [np.zeros(2), np.ones(2)],
        "empty": [],
        "nested": {"b": [0.5, 1.5]},
        "examples": [{"image": [[[1, 2, 3]]]}],
    }
    out = arrays_from_lists(d)
    assert isinstance(out["a"], np.ndarray) and out["a"].shape == (2, 2)
    assert out["ragged"] == [[1], [2, 3]] and out["text"] == ["x", "y"] and out["mixed"] == [1, "x"]
    assert isinstance(out["arrays"], list) and len(out["arrays"]) == 2  # arrays stay a list (views are not stacked)
    assert out["empty"] == []
    assert isinstance(out["nested"]["b"], np.ndarray)
    assert isinstance(out["examples"][0]["image"], np.ndarray) and out["examples"][0]["image"].shape == (1, 1, 3)
    frame = unpack_frame(msgpack.packb({"x": [[1, 2], [3, 4]], "s": "y"}))  # what a worker runs: decode + convert
    assert isinstance(frame["x"], np.ndarray) and frame["x"].tolist() == [[1, 2], [3, 4]] and frame["s"] == "y"


def test_parse_workers_run_below_the_servers_cpu_priority():
    """A big body is parsed with the CPU inference leaves over: the worker runs WORKER_NICENESS lower."""
    import os

    from w2vla_server.transports.offload import WORKER_NICENESS, ParseWorkers

    workers = ParseWorkers(1, "json:loads")
    try:
        assert workers.call('{"a": [1, 2]}') == {"a": [1, 2]}
        (child,) = workers._children
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, child.pid) == min(19, mine + WORKER_NICENESS)
    finally:
        workers.close()
