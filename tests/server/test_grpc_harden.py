"""gRPC hardening (harden): calls without the token are refused before they hold anything, health and metadata keep
a budget of their own, per-client limits on calls and streams, half-sent calls and idle streams time out, and
absurd tensor shapes (a 2^64 dimension, (0, 2^62, 2^62), 70 dimensions) are INVALID_ARGUMENT in our words with no
traceback in the log. Each test failed on the code before the fix (see the harden commit for the numbers)."""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from w2vla_client import W2VLAClient, codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.proto.w2vla.v1 import policy_pb2_grpc as rpc
from w2vla_server.testing import auth_metadata, grpc_error, make_observation, start_server
from w2vla_server.transports import grpc_service
from w2vla_server.transports.edge import decode_observation, parse_proto
from w2vla_server.transports.grpc_service import serve_grpc

TOKEN = "s3cret"
GOOD = auth_metadata(TOKEN)
T = 10  # per-call deadline, seconds
ACT = "/w2vla.v1.PolicyService/Act"
STREAM = "/w2vla.v1.PolicyService/Stream"
SERVING = health_pb2.HealthCheckResponse.SERVING


@pytest.fixture(scope="module")
def srv():
    with start_server(transports=("grpc",), token=TOKEN, seed=0, max_wait_ms=0) as s:
        yield s


@contextlib.contextmanager
def second_server(srv, **limits):
    """Another gRPC server on the same engine, with the gate's limits given here (small ones, short timeouts)."""
    h = serve_grpc(srv.engine, "127.0.0.1", 0, TOKEN, max_message_bytes=srv.config.max_message_bytes, **limits)
    try:
        yield h
    finally:
        h.stop(1.0)


def channel(address: str) -> grpc.Channel:
    return grpc.insecure_channel(address, options=grpc_service.client_options())


class HeaderOnly:
    """`n` calls that send their headers and then never a message: each request iterator blocks until `close`."""

    def __init__(self, address: str, method: str, n: int, metadata=None, streaming_replies: bool = False) -> None:
        self._release = threading.Event()
        self._channel = channel(address)
        kind = self._channel.stream_stream if streaming_replies else self._channel.stream_unary
        call = kind(method)
        self.calls = [
            call(self._never(), timeout=60, metadata=metadata)
            if streaming_replies
            else call.future(self._never(), timeout=60, metadata=metadata)
            for _ in range(n)
        ]

    def _never(self):
        self._release.wait()
        return
        yield b""

    def finished(self, within_s: float) -> list:
        """The calls that have ended by `within_s` from now (all of them as soon as they have)."""
        end = time.monotonic() + within_s
        while time.monotonic() < end and not all(c.done() for c in self.calls):
            time.sleep(0.01)
        return [c for c in self.calls if c.done()]

    def close(self) -> None:
        self._release.set()
        for c in self.calls:
            c.cancel()
        self._channel.close()


@contextlib.contextmanager
def header_only(*args, **kw):
    h = HeaderOnly(*args, **kw)
    try:
        yield h
    finally:
        h.close()


def health_check(address: str) -> tuple[int, float]:
    with channel(address) as ch:
        grpc.channel_ready_future(ch).result(timeout=T)
        t0 = time.monotonic()
        status = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=T).status
        return status, time.monotonic() - t0


def authenticated_act(srv, address: str) -> float:
    """CreateSession + Act with the token; the seconds the Act took."""
    with channel(address) as ch:
        st = rpc.PolicyServiceStub(ch)
        sid = st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=GOOD).session_id
        obs = codec.encode_observation(make_observation(srv.metadata, sid, 0))
        t0 = time.monotonic()
        assert st.Act(obs, timeout=T, metadata=GOOD).start_step == 0
        return time.monotonic() - t0


def rejected(fn, code: grpc.StatusCode):
    with pytest.raises(grpc.RpcError) as ei:
        fn()
    assert ei.value.code() == code, (ei.value.code(), ei.value.details())
    return grpc_error(ei.value)


def wait_for(cond, within_s: float = 5.0) -> None:
    end = time.monotonic() + within_s
    while not cond():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.01)


# ----------------------------------------------------------------------------------------------- lockout
def test_unauthenticated_header_only_calls_do_not_lock_anyone_out(srv):
    """Before: 32 such Act calls filled maximum_concurrent_rpcs (32) and held it; health Check and an authenticated
    Act then got RESOURCE_EXHAUSTED within 0.01 s for as long as the 32 stayed open."""
    with (
        header_only(srv.grpc_address, ACT, 48) as acts,
        header_only(srv.grpc_address, STREAM, 8, streaming_replies=True) as streams,
    ):
        # Refused at once, without waiting for the message their clients never send.
        for calls in (acts, streams):
            done = calls.finished(5.0)
            assert len(done) == len(calls.calls)
            assert {c.code() for c in done} == {grpc.StatusCode.UNAUTHENTICATED}
        assert grpc_error(acts.calls[0]).field == "authorization"
        assert srv.handles["grpc"].admitted() == {"data": 0, "control": 0}
        # answered (not RESOURCE_EXHAUSTED, which raises): no wall-clock bound, the status is the property
        status, _ = health_check(srv.grpc_address)
        assert status == SERVING
        authenticated_act(srv, srv.grpc_address)  # asserts its chunk


def test_health_and_metadata_have_a_budget_data_calls_cannot_take(srv):
    with (
        second_server(srv, max_workers=4, message_timeout_s=30) as h,
        header_only(h.address, ACT, 4, metadata=GOOD) as held,  # authenticated, never sending their message
    ):
        wait_for(lambda: h.admitted()["data"] == 4)
        assert not held.finished(0.2)
        with channel(h.address) as ch:
            st = rpc.PolicyServiceStub(ch)
            e = rejected(lambda: st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=GOOD), _EXHAUSTED)
            assert e.field == "calls" and e.expected.startswith("<= 4 concurrent data calls") and e.got == "5"
            assert st.GetMetadata(pb.Empty(), timeout=T, metadata=GOOD).model_id == srv.metadata.model_id
        status, _ = health_check(h.address)
        assert status == SERVING


_EXHAUSTED = grpc.StatusCode.RESOURCE_EXHAUSTED


# ----------------------------------------------------------------------------------------------- per client
def test_per_client_limits_on_calls_and_streams(srv):
    with second_server(srv, max_calls_per_peer=3, max_streams_per_peer=2) as h, channel(h.address) as ch:
        st = rpc.PolicyServiceStub(ch)
        md = srv.metadata
        sids = [st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=GOOD).session_id for _ in range(3)]
        feeds = [queue.SimpleQueue() for _ in range(3)]
        streams = [st.Stream(iter(q.get, None), timeout=30, metadata=GOOD) for q in feeds]
        try:
            for q, sid in zip(feeds[:2], sids[:2], strict=True):
                q.put(codec.encode_observation(make_observation(md, sid, 0)))
            for s in streams[:2]:
                assert next(s).HasField("chunk")
            third = rejected(lambda: next(streams[2]), _EXHAUSTED)
            assert third.field == "streams" and third.expected == "<= 2 open Stream calls per client"
            assert third.got == "3 from ipv4:127.0.0.1"
            assert h.admitted()["data"] == 2
            with header_only(h.address, ACT, 1, metadata=GOOD):  # the third data call of this client
                wait_for(lambda: h.admitted()["data"] == 3)
                e = rejected(
                    lambda: st.CloseSession(pb.SessionRequest(session_id=sids[2]), timeout=T, metadata=GOOD), _EXHAUSTED
                )
                assert e.field == "calls" and "per client" in e.expected and e.got == "4 from ipv4:127.0.0.1"
                assert health_check(h.address)[0] == SERVING  # health counts apart
        finally:
            for q in feeds:
                q.put(None)
        wait_for(lambda: h.admitted()["data"] == 0)
        st.CloseSession(pb.SessionRequest(session_id=sids[2]), timeout=T, metadata=GOOD)  # room again


def test_admission_counts_each_client_address_apart():
    adm = grpc_service._Admission(grpc_service.CallLimits(max_calls=4, max_calls_per_peer=2, max_streams_per_peer=1))
    a, b = "ipv4:10.0.0.5", "ipv4:10.0.0.6"
    assert adm.admit("data", a, True) is None
    assert adm.admit("data", a, True).field == "streams"
    assert adm.admit("data", a, False) is None
    assert adm.admit("data", a, False).got == "3 from ipv4:10.0.0.5"
    assert adm.admit("data", b, True) is None and adm.admit("data", b, False) is None  # b is not held back by a
    e = adm.admit("data", "ipv4:10.0.0.7", False)
    assert e.expected.startswith("<= 4 concurrent data calls") and e.got == "5"
    adm.release("data", a, True)
    assert adm.admit("data", a, True) is None
    for peer, port in (("ipv4:10.0.0.5", "41234"), ("ipv6:[::1]", "5"), ("ipv6:%5B::1%5D", "60000")):
        assert grpc_service.peer_address(f"{peer}:{port}") == peer
    assert grpc_service.peer_address("unix:/tmp/w2vla.sock") == "unix:/tmp/w2vla.sock"


# ----------------------------------------------------------------------------------------------- timeouts
def test_idle_streams_and_half_sent_calls_time_out(srv):
    md = srv.metadata
    with second_server(srv, idle_timeout_s=0.8, message_timeout_s=0.5) as h, channel(h.address) as ch:
        st = rpc.PolicyServiceStub(ch)
        # A stream that acts once and then goes quiet is cancelled about 0.8 s later, and its slot is freed.
        sid = st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=GOOD).session_id
        feed: queue.SimpleQueue = queue.SimpleQueue()
        s = st.Stream(iter(feed.get, None), timeout=30, metadata=GOOD)
        feed.put(codec.encode_observation(make_observation(md, sid, 0)))
        assert next(s).HasField("chunk")
        t0 = time.monotonic()
        e = rejected(lambda: next(s), grpc.StatusCode.CANCELLED)
        assert e.code == "UNAVAILABLE"  # what W2VLAClient makes of it: it opens a new stream on the next act
        assert 0.7 < time.monotonic() - t0 < 4.0
        feed.put(None)
        wait_for(lambda: h.admitted()["data"] == 0)
        # One that keeps sending (every 0.2 s, for 1.2 s) stays open.
        feed = queue.SimpleQueue()
        s = st.Stream(iter(feed.get, None), timeout=30, metadata=GOOD)
        for step in range(1, 7):
            feed.put(codec.encode_observation(make_observation(md, sid, step)))
            assert next(s).chunk.start_step == step
            time.sleep(0.2)
        feed.put(None)
        assert list(s) == []
        # A unary call whose message never comes is cancelled after the message timeout.
        with header_only(h.address, ACT, 3, metadata=GOOD) as held:
            t0 = time.monotonic()
            done = held.finished(3.0)
            assert len(done) == 3 and {c.code() for c in done} == {grpc.StatusCode.CANCELLED}
            assert 0.4 < time.monotonic() - t0 < 3.0
        wait_for(lambda: h.admitted()["data"] == 0)
        # The client library rides over an idle-closed stream: its next act reopens it.
        with W2VLAClient(h.address, token=TOKEN, timeout_s=T, resize_images=False) as c:
            first = make_observation(md)
            assert c.act(first).start_step == 0
            time.sleep(1.5)
            assert c.act(first).start_step == 1


# ----------------------------------------------------------------------------------------------- shapes
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _tensor(dtype: str, dims: list[int], data: bytes = b"") -> bytes:
    """A serialized Tensor with any dims: varints of up to 10 bytes, as a hand-made client may send them."""
    return _field(1, dtype.encode()) + _field(2, b"".join(_varint(d) for d in dims)) + _field(3, data)


def _observation_with(srv, sid: str, *, wrist: bytes | None = None, state: bytes | None = None) -> bytes:
    """A valid step-0 observation of `sid` whose wrist image or state is the given serialized Tensor."""
    m = codec.encode_observation(make_observation(srv.metadata, sid, 0))
    extra = b""
    if wrist is not None:
        del m.images["wrist"]
        extra += _field(4, _field(1, b"wrist") + _field(2, wrist))
    if state is not None:
        m.ClearField("state")  # (a second state field would be merged into the first, not replace it)
        extra += _field(5, state)
    return m.SerializeToString() + extra


SHAPES = {
    "2^64": [2**64],  # protobuf keeps the low 64 bits of an int64 varint: 0
    "int64 max": [0, 2**63 - 1],
    "2^31": [2**31, 0],
    "(0, 2^62, 2^62)": [0, 2**62, 2**62],
    "(0, 2^31 - 1, 2^31 - 1)": [0, 2**31 - 1, 2**31 - 1],
    "70 dims": [1] * 70,
}


@pytest.mark.parametrize("where", ["wrist", "state"])
@pytest.mark.parametrize("case", sorted(SHAPES))
def test_absurd_shapes_are_invalid_argument_in_our_words(srv, caplog, case, where):
    dims = SHAPES[case]
    dtype = "|u1" if where == "wrist" else "<f4"
    data = b"\0" * (4 if where == "state" else 1) if dims == [1] * 70 else b""
    with channel(srv.grpc_address) as ch, caplog.at_level(logging.DEBUG):
        sid = rpc.PolicyServiceStub(ch).CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=GOOD).session_id
        body = _observation_with(srv, sid, **{where: _tensor(dtype, dims, data)})
        act = ch.unary_unary(ACT)
        e = rejected(lambda: act(body, timeout=T, metadata=GOOD), grpc.StatusCode.INVALID_ARGUMENT)
    assert e.field == ("images['wrist']" if where == "wrist" else "state"), e.__dict__
    assert e.expected and e.got and e.request_id
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records if r.exc_info]


@pytest.mark.parametrize(
    "shape", [(2**64,), (2**64, 0), (0, 2**64), (0, 2**62, 2**62), (0, 2**31 - 1, 2**31 - 1), (0,) * 70, (2.0,)]
)
def test_the_codec_checks_shapes_before_numpy_sees_them(shape):
    """The shared tensor decoding (every transport's): dims of Python ints, as JSON transports pass them."""
    with pytest.raises(errors.InvalidObservationError) as ei:
        codec.tensor_from_wire("<f4", shape, b"", "state")
    e = ei.value
    assert e.field == "state" and e.expected and e.got
    assert str(e).startswith(f"state: expected {e.expected}, got ")
    ok = codec.tensor_from_wire("<f4", (0, 3), b"", "state")
    assert ok.shape == (0, 3)


class _Raising:
    """A message class whose parser raises `exc`, like protobuf's backends do besides DecodeError."""

    DESCRIPTOR = pb.Observation.DESCRIPTOR
    exc: BaseException = ValueError()

    @classmethod
    def FromString(cls, data: bytes):  # noqa: N802 - protobuf's name
        raise cls.exc


@pytest.mark.parametrize(
    "exc",
    [ValueError("Value out of range: 18446744073709551616"), OverflowError("int too big"), RuntimeWarning("odd")],
)
def test_every_protobuf_parse_error_is_ours(exc):
    _Raising.exc = exc
    with pytest.raises(errors.InvalidObservationError) as ei:
        parse_proto(_Raising, b"\x08\x01", "message")
    e = ei.value
    assert e.field == "message" and e.expected == "serialized w2vla.v1.Observation"
    assert str(exc) not in str(e)
    with pytest.raises(errors.InvalidObservationError) as ei:
        decode_observation(b"\x0a\xff\xff\xff", "message")  # a DecodeError: its text is not echoed either
    assert "Wire format" not in str(ei.value) and "corrupt" not in str(ei.value)


def test_the_wire_helpers_encode_like_protobuf():
    assert pb.Tensor.FromString(_tensor("<f4", [2, 3], b"\0" * 24)) == pb.Tensor(
        dtype="<f4", shape=[2, 3], data=b"\0" * 24
    )
    assert np.array_equal(codec.decode_tensor(pb.Tensor.FromString(_tensor("|u1", [2**64])), "x"), np.zeros(0))
