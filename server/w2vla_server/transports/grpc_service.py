"""gRPC transport: `w2vla.v1.PolicyService` (unary Act, bidirectional Stream, sessions, metadata) + grpc.health.v1.

    w2vla-serve --preset tiny --grpc-port 50051 --no-http          # the CLI calls serve_grpc(engine, ...)

    import grpc
    from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb, policy_pb2_grpc as rpc
    ch = grpc.insecure_channel("127.0.0.1:50051", options=[("grpc.enable_http_proxy", 0)])
    stub = rpc.PolicyServiceStub(ch)
    md = stub.GetMetadata(pb.Empty(), timeout=5)      # add metadata=[("authorization", "Bearer <token>")] with --token
    sid = stub.CreateSession(pb.CreateSessionRequest(), timeout=5).session_id

Design (timings: loopback, 301 KB observations, a trivial handler, measured on the project's 2-core CPU VM):

* A sync `grpc.server` with a thread pool, not grpc.aio: sync unary measured 0.86-1.14 ms against 1.07-1.28 ms
  for aio, bidi streaming the same (0.71-0.80 ms); inference runs on the engine's worker thread either way, so
  a handler thread only decodes, submits and waits on a Future. A sync bidi stream holds one pool thread for its
  life, and grpc's own unary handlers hold one from the headers until the message is in.
* Admission (`_Gate`, an interceptor, before any handler): every call is served through a request-streaming
  handler, so our code runs when the headers arrive, not after the message. A PolicyService call without the
  token is refused UNAUTHENTICATED right there and never holds a slot. Then a call takes a slot of its class or
  is refused RESOURCE_EXHAUSTED at once (the typed error names `calls` or `streams`): data calls (Act, Stream,
  sessions) at most `max_workers` (32), health / reflection / GetMetadata at most `max_control_calls` (16, half
  of them long-lived Watch or reflection streams), so data calls can never starve probes; per client address
  (`context.peer()` without the port) at most `max_calls_per_peer` (16) data calls, `max_streams_per_peer` (8)
  of them Streams, and half the control budget. The pool has a thread for every admitted call plus
  `SPARE_THREADS` for refusing; grpc's `maximum_concurrent_rpcs` (4 x the pool) is only a backstop.
  Before this, 32 header-only unauthenticated Act calls filled `maximum_concurrent_rpcs` and health Check and
  every authenticated call got RESOURCE_EXHAUSTED for as long as they stayed open.
* Timeouts: a unary call whose request message has not arrived `message_timeout_s` (10 s) after its headers, and
  a stream that sends nothing for `idle_timeout_s` (60 s), are cancelled by one watchdog thread (the client sees
  CANCELLED; `W2VLAClient` reopens a stream on its next act). grpc's connection options do not do this (measured
  with a header-only call): `grpc.max_connection_idle_ms` counts it as an open call and leaves it alone, and
  `grpc.max_connection_age_ms` does end it, but also every healthy robot's stream at that age.
* Message size: our limit is `max_message_bytes` (default 32 MiB: three 480p cameras are 2.8 MB, a stateless
  8-frame 384^2 wrist history 3.5 MB). Act/Stream take raw bytes, so a larger message gets INVALID_ARGUMENT naming
  field "message", expected and got; grpc core's own receive/send limit is set to twice that as a memory backstop
  (beyond it grpc answers RESOURCE_EXHAUSTED itself, without our typed error). grpc's default is 4 MiB.
* HTTP/2 read-ahead raised from 64 KiB to 4 MiB on both sides (`LOOKAHEAD_BYTES`), for image-sized messages.
* Keepalive as in gRPC's keepalive guide (grpc/grpc `doc/keepalive.md`): pings every 20 s (10 s timeout), allowed
  without calls, clients may ping every 10 s without data and are never struck off; `grpc.so_reuseport=0` (on by
  default, grpc/grpc#19773) so a stale server on the same port makes bind fail instead of silently sharing it.
* Auth: with a token, every PolicyService call needs `authorization: Bearer <token>` metadata (else
  UNAUTHENTICATED, from the gate). The health service stays open (probes carry no token) and reveals nothing but
  readiness.
* Errors: the typed `w2vla.v1.Error` goes into the trailing metadata key `w2vla-error-bin` (serialized proto) and
  the status code follows docs/serving.md#errors (INVALID_ARGUMENT, NOT_FOUND, FAILED_PRECONDITION for step order,
  RESOURCE_EXHAUSTED, UNAVAILABLE, UNAUTHENTICATED, DEADLINE_EXCEEDED, INTERNAL with the request id). On Stream a
  per-request error is a `StreamResponse.error` and the stream stays open; replies keep request order.
* Health (`grpc.health.v1`): "" and "w2vla.v1.PolicyService" are NOT_SERVING until the engine is warm, SERVING
  while ready, NOT_SERVING again once draining.
* Reflection (`grpc.reflection.v1alpha`, on unless `--no-grpc-reflection`): `grpcurl -plaintext 127.0.0.1:50051
  list` / `describe w2vla.v1.PolicyService` work without the .proto files; it reveals the schema only, no data.
* A client that goes away (cancel, deadline) cancels its queued request (`context.add_callback`); a request that
  is already running finishes and its frame stays in the session history, which remains consistent.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from typing import Any, NoReturn

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.edge import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ClientErrorLog,
    TLSFiles,
    as_typed_error,
    check_token,
    client_host,
    decode_observation,
    new_request_id,
    parse_proto,
)

log = logging.getLogger("w2vla_server.grpc")
errlog = ClientErrorLog(log, "gRPC")  # client errors: one line each, rate-limited
streamlog = ClientErrorLog(log, "gRPC", "stream openings and endings")  # so a stream flood is a few lines too

SERVICE = "w2vla.v1.PolicyService"
ERROR_KEY = "w2vla-error-bin"
STATUS = {
    "INVALID_ARGUMENT": grpc.StatusCode.INVALID_ARGUMENT,
    "NOT_FOUND": grpc.StatusCode.NOT_FOUND,
    "FAILED_PRECONDITION": grpc.StatusCode.FAILED_PRECONDITION,
    "RESOURCE_EXHAUSTED": grpc.StatusCode.RESOURCE_EXHAUSTED,
    "UNAVAILABLE": grpc.StatusCode.UNAVAILABLE,
    "UNAUTHENTICATED": grpc.StatusCode.UNAUTHENTICATED,
    "DEADLINE_EXCEEDED": grpc.StatusCode.DEADLINE_EXCEEDED,
    "INTERNAL": grpc.StatusCode.INTERNAL,
}
KEEPALIVE_OPTIONS = [
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.keepalive_permit_without_calls", 1),
]
# Per-stream HTTP/2 read-ahead (grpc's default is 64 KiB): a 300 KB observation then arrives without waiting for
# WINDOW_UPDATE round trips. Measured here with a zero-time model, 2 x 224x224 + state over the Stream call:
# overhead p50 1.72 -> 1.56 ms (unary 1.99 -> 1.80 ms).
LOOKAHEAD_BYTES = 4 * 1024 * 1024
# grpc's own concurrent-call cap, as a multiple of the pool's threads (see serve_grpc).
BACKSTOP_FACTOR = 4


def server_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, Any]]:
    """The channel arguments of our server (see the module docstring for why each)."""
    hard = 2 * int(max_message_bytes)
    return [
        ("grpc.max_receive_message_length", hard),
        ("grpc.max_send_message_length", hard),
        *KEEPALIVE_OPTIONS,
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
        ("grpc.http2.max_ping_strikes", 0),
        ("grpc.so_reuseport", 0),
        ("grpc.http2.lookahead_bytes", LOOKAHEAD_BYTES),
    ]


def client_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, Any]]:
    """Channel arguments a client should use with this server (keepalive compatible, no proxy, sizes raised)."""
    hard = 2 * int(max_message_bytes)
    return [
        ("grpc.max_receive_message_length", hard),
        ("grpc.max_send_message_length", hard),
        *KEEPALIVE_OPTIONS,
        ("grpc.enable_http_proxy", 0),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.http2.lookahead_bytes", LOOKAHEAD_BYTES),
    ]


class PolicyServicer:
    """The handlers; raw bytes in and out (so sizes and bad UTF-8 get typed errors instead of grpc's INTERNAL).

    The token, the call budgets and the message timeouts are `_Gate`'s, which runs before any of these."""

    def __init__(self, engine: EngineAPI, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
        self.engine = engine
        self.max_message_bytes = int(max_message_bytes)

    # ------------------------------------------------------------------------------------------- helpers
    def _count(self, err: errors.W2VLAError) -> None:
        self.engine.count_error(err.code)

    def abort(self, context: grpc.ServicerContext, exc: BaseException, rid: str, what: str, edge: bool) -> NoReturn:
        """End the call with `exc` as a typed error (status code and the `w2vla-error-bin` trailer)."""
        err = as_typed_error(exc, log, rid, context=f"gRPC {what}")
        if edge or not isinstance(exc, errors.W2VLAError):
            self._count(err)
        errlog.client_error("gRPC %s from %s -> %s: %s", what, context.peer(), err.code, err)
        context.set_trailing_metadata(((ERROR_KEY, codec.encode_error(err).SerializeToString()),))
        context.abort(STATUS.get(err.code, grpc.StatusCode.INTERNAL), str(err))

    def _size(self, data: bytes) -> None:
        if len(data) > self.max_message_bytes:
            raise errors.InvalidObservationError(
                f"message: expected at most {self.max_message_bytes} bytes, got {len(data)}",
                field="message",
                expected=f"<= {self.max_message_bytes} bytes",
                got=f"{len(data)} bytes",
            )

    def _observation(self, data: bytes):
        self._size(data)
        return decode_observation(data, "message")

    def _act(self, obs, rid: str, context: grpc.ServicerContext, slot: list | None = None):
        """Run one observation; a caller that goes away cancels it while it is still queued.

        Unary calls register one termination callback; a stream registers one for its whole life and passes
        `slot`, the one-element list holding its current request (so a long stream holds no per-request state).
        """
        timeout = _deadline_s(context)
        eng = self.engine
        fut = eng.submit(obs, request_id=rid)
        if slot is not None:
            slot[0] = fut
            if not context.is_active():
                eng.cancel(fut)
        elif not context.add_callback(lambda: eng.cancel(fut)):
            eng.cancel(fut)  # the RPC already ended
        try:
            return eng.result(fut, timeout)
        finally:
            if slot is not None:
                slot[0] = None

    # ------------------------------------------------------------------------------------------- RPCs
    def GetMetadata(self, data: bytes, context: grpc.ServicerContext) -> bytes:
        rid = new_request_id()
        try:
            return codec.encode_metadata(self.engine.metadata).SerializeToString()
        except Exception as e:  # noqa: BLE001 - every failure becomes one typed error
            self.abort(context, e, rid, "GetMetadata", edge=True)

    def CreateSession(self, data: bytes, context: grpc.ServicerContext) -> bytes:
        rid, edge = new_request_id(), True
        try:
            req = parse_proto(pb.CreateSessionRequest, data, "message")
            edge = False
            s = self.engine.create_session(req.session_id, owner=session_owner(context.peer()))
            log.debug("gRPC CreateSession %s", s.session_id)
            return codec.encode_session(s).SerializeToString()
        except Exception as e:  # noqa: BLE001
            self.abort(context, e, rid, "CreateSession", edge)

    def ResetSession(self, data: bytes, context: grpc.ServicerContext) -> bytes:
        rid, edge = new_request_id(), True
        try:
            req = parse_proto(pb.SessionRequest, data, "message")
            edge = False
            return codec.encode_session(self.engine.reset_session(req.session_id)).SerializeToString()
        except Exception as e:  # noqa: BLE001
            self.abort(context, e, rid, "ResetSession", edge)

    def CloseSession(self, data: bytes, context: grpc.ServicerContext) -> bytes:
        rid, edge = new_request_id(), True
        try:
            req = parse_proto(pb.SessionRequest, data, "message")
            edge = False
            self.engine.close_session(req.session_id)
            return pb.Empty().SerializeToString()
        except Exception as e:  # noqa: BLE001
            self.abort(context, e, rid, "CloseSession", edge)

    def Act(self, data: bytes, context: grpc.ServicerContext) -> bytes:
        rid, edge = new_request_id(), True
        try:
            obs = self._observation(data)
            edge = False
            return codec.encode_chunk(self._act(obs, rid, context)).SerializeToString()
        except Exception as e:  # noqa: BLE001
            self.abort(context, e, rid, "Act", edge)

    def Stream(self, request_iterator: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[bytes]:
        peer = context.peer()
        streamlog("gRPC stream opened by %s", peer)
        slot: list = [None]  # the request in flight, cancelled if the client goes away

        def on_end() -> None:
            fut = slot[0]
            if fut is not None:
                self.engine.cancel(fut)

        context.add_callback(on_end)
        try:
            yield from self._stream_replies(request_iterator, context, slot)
        finally:
            streamlog("gRPC stream from %s ended", peer)

    def _stream_replies(
        self, request_iterator: Iterator[bytes], context: grpc.ServicerContext, slot: list
    ) -> Iterator[bytes]:
        for data in request_iterator:
            rid, edge = new_request_id(), True
            try:
                obs = self._observation(data)
                edge = False
                chunk = self._act(obs, rid, context, slot)
                resp = pb.StreamResponse()
                codec.encode_chunk(chunk, resp.chunk)  # filled in place, not copied in
            except Exception as e:  # noqa: BLE001 - a per-request error, the stream stays open
                err = as_typed_error(e, log, rid, context="gRPC Stream")
                if edge or not isinstance(e, errors.W2VLAError):
                    self._count(err)
                errlog.client_error("gRPC Stream from %s -> %s: %s", context.peer(), err.code, err)
                resp = pb.StreamResponse(error=codec.encode_error(err))
            yield resp.SerializeToString()


def _handlers(servicer: PolicyServicer) -> grpc.GenericRpcHandler:
    u = grpc.unary_unary_rpc_method_handler  # no (de)serializers: bytes in, bytes out
    return grpc.method_handlers_generic_handler(
        SERVICE,
        {
            "GetMetadata": u(servicer.GetMetadata),
            "CreateSession": u(servicer.CreateSession),
            "ResetSession": u(servicer.ResetSession),
            "CloseSession": u(servicer.CloseSession),
            "Act": u(servicer.Act),
            "Stream": grpc.stream_stream_rpc_method_handler(servicer.Stream),
        },
    )


# ----------------------------------------------------------------------------------------------- admission
DATA, CONTROL = "data", "control"
# PolicyService methods that read no session and run no model: budgeted with health and reflection, so that data
# calls can never starve them.
CONTROL_METHODS = frozenset({f"/{SERVICE}/GetMetadata"})
# Pool threads beyond the two budgets, for the calls being refused: a refusal takes one for well under 1 ms, and
# an admitted call can always find one.
SPARE_THREADS = 8
_OURS = f"/{SERVICE}/"
_NEVER = float("inf")


def session_owner(peer: str) -> str:
    """The client's key for the per-client session quota: its host, as the websocket transports key it
    ("ipv4:10.0.0.5:41234" -> "10.0.0.5", "ipv6:[::1]:41234" -> "::1")."""
    addr = peer_address(peer)
    kind, sep, host = addr.partition(":")
    return client_host(host.strip("[]")) if sep and kind in ("ipv4", "ipv6") else addr


def peer_address(peer: str) -> str:
    """`context.peer()` without the port, the key of the per-client limits: "ipv4:10.0.0.5:41234" ->
    "ipv4:10.0.0.5", "ipv6:[::1]:41234" -> "ipv6:[::1]"; anything else (a unix socket) is kept whole."""
    kind, sep, rest = peer.partition(":")
    if sep and kind in ("ipv4", "ipv6"):
        host, colon, port = rest.rpartition(":")
        if colon and port.isdigit():
            return f"{kind}:{host}"
    return peer


@dataclass(frozen=True)
class CallLimits:
    """The gate's limits (serve_grpc's keyword arguments of the same names; docs/security.md)."""

    max_calls: int = 32  # data calls at once (Act, Stream, the session calls); an open Stream holds one
    max_control_calls: int = 16  # health, reflection and GetMetadata calls at once
    max_calls_per_peer: int = 16  # data calls at once from one client address
    max_streams_per_peer: int = 8  # open Stream calls of one client address (each also counts as a data call)
    message_timeout_s: float = 10.0  # a unary call's request message must have arrived within this; 0 = never
    idle_timeout_s: float = 60.0  # a stream that sends no message for this long is cancelled; 0 = never

    def __post_init__(self) -> None:
        for name in ("max_calls", "max_control_calls", "max_calls_per_peer", "max_streams_per_peer"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        for name in ("message_timeout_s", "idle_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name}: expected seconds >= 0 (0 = never), got {v!r}")

    @property
    def control_calls_per_peer(self) -> int:
        """Health, reflection and GetMetadata calls at once from one client address: half the control budget, so
        that one address cannot hold all of it (a probe from elsewhere still gets through)."""
        return max(1, self.max_control_calls // 2)

    @property
    def control_streams(self) -> int:
        """Open health Watch and reflection streams at once: half the control budget, so that long-lived streams
        leave the other half to Check and GetMetadata."""
        return max(1, self.max_control_calls // 2)

    @property
    def pool_threads(self) -> int:
        return self.max_calls + self.max_control_calls + SPARE_THREADS


class _Admission:
    """Counts of admitted calls, by class and by client address; `admit` answers at once (never waits)."""

    def __init__(self, limits: CallLimits) -> None:
        self.limits = limits
        self._lock = threading.Lock()
        self._calls = {DATA: 0, CONTROL: 0}
        self._peer_calls: dict[tuple[str, str], int] = {}
        self._peer_streams: dict[str, int] = {}
        self._control_streams = 0

    def admit(self, cls: str, peer: str, stream: bool) -> errors.ResourceExhaustedError | None:
        """Take a slot, or return the typed error that refuses the call (its caller aborts with it)."""
        lim = self.limits
        data = cls == DATA
        cap, per_peer = (
            (lim.max_calls, lim.max_calls_per_peer) if data else (lim.max_control_calls, lim.control_calls_per_peer)
        )
        what = "data calls (Act, Stream, sessions)" if data else "health, reflection and GetMetadata calls"
        with self._lock:
            if data and stream:
                n = self._peer_streams.get(peer, 0)
                if n >= lim.max_streams_per_peer:
                    return _exhausted("streams", f"<= {lim.max_streams_per_peer} open Stream calls per client", n, peer)
            elif stream and self._control_streams >= lim.control_streams:
                expected = f"<= {lim.control_streams} open health Watch and reflection streams on this server"
                return _exhausted("streams", expected, self._control_streams, "")
            key = (cls, peer)
            n = self._peer_calls.get(key, 0)
            if n >= per_peer:
                return _exhausted("calls", f"<= {per_peer} concurrent {what} per client", n, peer)
            if self._calls[cls] >= cap:
                return _exhausted("calls", f"<= {cap} concurrent {what} on this server", self._calls[cls], "")
            self._calls[cls] += 1
            self._peer_calls[key] = n + 1
            if data and stream:
                self._peer_streams[peer] = self._peer_streams.get(peer, 0) + 1
            elif stream:
                self._control_streams += 1
        return None

    def release(self, cls: str, peer: str, stream: bool) -> None:
        with self._lock:
            self._calls[cls] -= 1
            _decrement(self._peer_calls, (cls, peer))
            if cls == DATA and stream:
                _decrement(self._peer_streams, peer)
            elif stream:
                self._control_streams -= 1

    def counts(self) -> dict[str, int]:
        """Admitted calls now, by class (for tests and debugging)."""
        with self._lock:
            return dict(self._calls)


def _decrement(d: dict[Any, int], key: Any) -> None:
    n = d.get(key, 0) - 1
    if n > 0:
        d[key] = n
    else:
        d.pop(key, None)


def _exhausted(field: str, expected: str, n: int, peer: str) -> errors.ResourceExhaustedError:
    got = f"{n + 1}" + (f" from {peer}" if peer else "")
    return errors.ResourceExhaustedError(
        f"{field}: expected {expected}, got {got}", field=field, expected=expected, got=got
    )


class _Call:
    """One admitted call: its slot (released once, when the call ends or its handler returns, whichever is first)
    and the deadline by which the request message it is waiting for must arrive (never while it is not waiting)."""

    __slots__ = ("_gate", "cls", "closed", "context", "deadline", "method", "peer", "stream")

    def __init__(
        self, gate: _Gate, context: grpc.ServicerContext, cls: str, peer: str, stream: bool, method: str
    ) -> None:
        self._gate = gate
        self.context = context
        self.cls = cls
        self.peer = peer
        self.stream = stream
        self.method = method
        self.deadline = _NEVER
        self.closed = False

    def close(self) -> None:
        gate = self._gate
        with gate.lock:
            if self.closed:
                return
            self.closed = True
            gate.waiting.discard(self)
        gate.admission.release(self.cls, self.peer, self.stream)


def _deadline_s(context: grpc.ServicerContext) -> float | None:
    """Seconds left before the caller's deadline, or None for a call without one.

    gRPC reports "no deadline" as a remaining time of about 2^63 ns or more, which a lock's wait cannot take
    (OverflowError: timestamp out of range for platform time_t); the engine applies its own request timeout."""
    left = context.time_remaining()
    if left is None or left > _NO_DEADLINE_S:
        return None
    return max(0.0, float(left))


_NO_DEADLINE_S = 1e6  # a remaining time beyond this (11 days) means the caller set no deadline


class _Gate(grpc.ServerInterceptor):
    """Runs before every call's handler (in grpc's polling thread, so it must not block):

    * PolicyService calls without the token are refused UNAUTHENTICATED by a handler that reads no request
      message, so they end at once and hold no slot (grpc's own unary handlers wait for the message first);
    * every other call is served through a request-streaming handler, so our code runs as soon as the headers are
      in: it takes a slot of its class (data or control) and of its client address or is refused
      RESOURCE_EXHAUSTED, then reads its request message(s) under the message / idle timeouts;
    * one watchdog thread cancels calls whose message is late (the client sees CANCELLED; `W2VLAClient` reopens
      a cancelled stream on its next act).
    """

    def __init__(self, servicer: PolicyServicer, token: str | None, limits: CallLimits) -> None:
        self.servicer = servicer
        self.token = token
        self.limits = limits
        self.admission = _Admission(limits)
        self.lock = threading.Lock()
        self.waiting: set[_Call] = set()  # admitted calls, each with its deadline (_NEVER while not waiting)
        self._wrapped: dict[str, tuple[grpc.RpcMethodHandler, grpc.RpcMethodHandler]] = {}
        self._stop = threading.Event()
        timeouts = [t for t in (limits.message_timeout_s, limits.idle_timeout_s) if t > 0]
        # A late call is cancelled at most one tick after its deadline.
        self._tick_s = min(1.0, max(0.01, min(timeouts) / 10)) if timeouts else 0.0
        self._watchdog: threading.Thread | None = None

    # ------------------------------------------------------------------------------------------- the interceptor
    def intercept_service(
        self, continuation: Callable[[Any], grpc.RpcMethodHandler | None], handler_call_details: Any
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if handler is None:
            return None  # UNIMPLEMENTED
        method: str = handler_call_details.method
        ours = method.startswith(_OURS)
        if ours and self.token:
            try:
                check_token(self.token, _authorization(handler_call_details.invocation_metadata))
            except errors.AuthError as e:
                return grpc.stream_unary_rpc_method_handler(functools.partial(self._refuse, e, method))
        cached = self._wrapped.get(method)
        if cached is not None and cached[0] is handler:
            return cached[1]
        wrapped = self._wrap(handler, CONTROL if not ours or method in CONTROL_METHODS else DATA, method)
        self._wrapped[method] = (handler, wrapped)
        return wrapped

    def _refuse(
        self, err: errors.W2VLAError, method: str, requests: Iterator[Any], context: grpc.ServicerContext
    ) -> Any:
        self.servicer.abort(context, err, new_request_id(), method, edge=True)

    def _wrap(self, h: grpc.RpcMethodHandler, cls: str, method: str) -> grpc.RpcMethodHandler:
        """`h` as a request-streaming handler that admits the call first."""
        des, ser = h.request_deserializer, h.response_serializer  # requests reach us as bytes (`_decode`)
        if h.request_streaming and h.response_streaming:
            fn_ss = h.stream_stream

            def bidi(requests: Iterator[Any], context: grpc.ServicerContext) -> Iterator[Any]:
                call = self._enter(context, cls, True, method)
                try:
                    yield from fn_ss(self._timed(requests, call, des), context)
                finally:
                    call.close()

            return grpc.stream_stream_rpc_method_handler(bidi, None, ser)
        if h.request_streaming:
            fn_su = h.stream_unary

            def client_stream(requests: Iterator[Any], context: grpc.ServicerContext) -> Any:
                call = self._enter(context, cls, True, method)
                try:
                    return fn_su(self._timed(requests, call, des), context)
                finally:
                    call.close()

            return grpc.stream_unary_rpc_method_handler(client_stream, None, ser)
        if h.response_streaming:
            fn_us = h.unary_stream

            def server_stream(requests: Iterator[Any], context: grpc.ServicerContext) -> Iterator[Any]:
                call = self._enter(context, cls, True, method)
                try:
                    request = self._one(requests, call, des)
                    yield from fn_us(request, context)
                finally:
                    call.close()

            return grpc.stream_stream_rpc_method_handler(server_stream, None, ser)
        fn_uu = h.unary_unary

        def unary(requests: Iterator[Any], context: grpc.ServicerContext) -> Any:
            call = self._enter(context, cls, False, method)
            try:
                return fn_uu(self._one(requests, call, des), context)
            finally:
                call.close()

        return grpc.stream_unary_rpc_method_handler(unary, None, ser)

    # ------------------------------------------------------------------------------------------- per call
    def _enter(self, context: grpc.ServicerContext, cls: str, stream: bool, method: str) -> _Call:
        peer = peer_address(context.peer())
        err = self.admission.admit(cls, peer, stream)
        if err is not None:
            self.servicer.abort(context, err, new_request_id(), method, edge=True)
        call = _Call(self, context, cls, peer, stream, method)
        with self.lock:
            self.waiting.add(call)
        if not context.add_callback(call.close):  # also released if grpc never resumes the handler
            call.close()
        return call

    def _one(self, requests: Iterator[bytes], call: _Call, des: Callable[[bytes], Any] | None) -> Any:
        """The one request message of a unary call, within the message timeout."""
        t = self.limits.message_timeout_s
        if t:
            call.deadline = time.monotonic() + t
        try:
            raw = next(requests)
        except StopIteration:
            err = errors.invalid("message", "one request message", "none (the client closed the call without one)")
            self.servicer.abort(call.context, err, new_request_id(), call.method, edge=True)
        finally:
            call.deadline = _NEVER
        return raw if des is None else self._decode(des, raw, call)

    def _timed(self, requests: Iterator[bytes], call: _Call, des: Callable[[bytes], Any] | None) -> Iterator[Any]:
        """A stream's request messages, each within the idle timeout of the previous reply."""
        t = self.limits.idle_timeout_s
        if not t and des is None:
            yield from requests
            return
        while True:
            if t:
                call.deadline = time.monotonic() + t
            try:
                raw = next(requests)
            except StopIteration:
                return
            finally:
                call.deadline = _NEVER
            yield raw if des is None else self._decode(des, raw, call)

    def _decode(self, des: Callable[[bytes], Any], raw: bytes, call: _Call) -> Any:
        """A health or reflection request parsed here rather than by grpc, which logs a traceback for bad bytes."""
        try:
            return des(raw)
        except Exception:  # noqa: BLE001 - whatever the parser raises, the bytes were the client's
            err = errors.invalid("message", "a serialized request of the method", f"{len(raw)} bytes that do not parse")
            self.servicer.abort(call.context, err, new_request_id(), call.method, edge=True)

    # ------------------------------------------------------------------------------------------- watchdog
    def start(self) -> None:
        if self._tick_s and self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, name="w2vla-grpc-watchdog", daemon=True)
            self._watchdog.start()

    def stop(self) -> None:
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(5.0)

    def _watch(self) -> None:
        while not self._stop.wait(self._tick_s):
            now = time.monotonic()
            with self.lock:
                late = [c for c in self.waiting if c.deadline < now]
            for c in late:
                self._expire(c)

    def _expire(self, call: _Call) -> None:
        """Cancel a late call; its handler then ends (grpc raises in its read) and releases the slot."""
        call.deadline = _NEVER
        t = self.limits.idle_timeout_s if call.stream else self.limits.message_timeout_s
        what = "next request message" if call.stream else "request message"
        errlog.client_error("gRPC %s from %s: no %s within %.3g s; cancelled", call.method, call.peer, what, t)
        call.context.cancel()


def _authorization(metadata: Any) -> str | None:
    for key, value in metadata or ():
        if key == "authorization":
            return value if isinstance(value, str) else bytes(value).decode("utf-8", "surrogateescape")
    return None


class GrpcHandle:
    """A running gRPC server: `.port`, `.address` ("host:port"), `.url`, `.health`, `.stop(timeout_s)`."""

    def __init__(
        self,
        server: grpc.Server,
        port: int,
        host: str,
        health_servicer: health.HealthServicer,
        engine: EngineAPI,
        gate: _Gate | None = None,
    ) -> None:
        self.server = server
        self.port = port
        self.host = host
        self.health = health_servicer
        self._engine = engine
        self._gate = gate
        self._stopped = threading.Event()
        self.tls = False  # serving TLS (`serve_grpc(tls=...)`)

    @property
    def limits(self) -> CallLimits | None:
        """The admission limits in force (None for a server built without the gate)."""
        return None if self._gate is None else self._gate.limits

    def admitted(self) -> dict[str, int]:
        """Calls holding a slot now, by class ("data", "control")."""
        return {} if self._gate is None else self._gate.admission.counts()

    @property
    def address(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"{h}:{self.port}"

    @property
    def url(self) -> str:
        return f"grpc://{self.address}"

    def set_serving(self, ready: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if ready else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE):
            self.health.set(name, status)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Health NOT_SERVING, stop accepting RPCs, give in-flight ones `timeout_s`, then cancel the rest."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.health.enter_graceful_shutdown()
        self.server.stop(grace=timeout_s).wait(timeout_s + 5.0)
        if self._gate is not None:
            self._gate.stop()
        log.debug("gRPC server on %s stopped", self.address)

    def __enter__(self):  # -> GrpcHandle
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_grpc(
    engine: EngineAPI,
    host: str = "127.0.0.1",
    port: int = 50051,
    token: str | None = None,
    *,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    max_workers: int = 32,
    reflection: bool = True,
    max_control_calls: int = 16,
    max_calls_per_peer: int = 16,
    max_streams_per_peer: int = 8,
    message_timeout_s: float = 10.0,
    idle_timeout_s: float = 60.0,
    tls: TLSFiles | None = None,
) -> GrpcHandle:
    """Start the gRPC server on host:port (0 = a free port) and return once it listens. `reflection`: serve
    `grpc.reflection.v1alpha` for the policy and health services (`grpcurl 127.0.0.1:50051 list`).

    Admission (see `_Gate`; refused calls get RESOURCE_EXHAUSTED with the typed error at once):

    * `max_workers`: data calls at once (Act, Stream, CreateSession, ResetSession, CloseSession; an open Stream
      holds one); `max_control_calls`: health, reflection and GetMetadata calls at once (half of them may be
      long-lived health Watch / reflection streams), a budget data calls cannot take;
    * `max_calls_per_peer`: data calls at once from one client address (`context.peer()` without the port),
      `max_streams_per_peer`: its open Stream calls; one address gets at most half the control budget;
    * `message_timeout_s`: a unary call whose request message has not fully arrived this long after its headers
      is cancelled; `idle_timeout_s`: so is a stream that sends no message for this long (0 = never, either).

    `tls`: serve TLS with this certificate and key (clients: `W2VLAClient(host, tls="ca.pem")`, or
    `grpc.secure_channel`); default plaintext.

    grpc's thread pool has a thread for every call the budgets admit plus `SPARE_THREADS` for refusing the
    rest, so an admitted call never queues for a thread."""
    limits = CallLimits(
        max_calls=max_workers,
        max_control_calls=max_control_calls,
        max_calls_per_peer=max_calls_per_peer,
        max_streams_per_peer=max_streams_per_peer,
        message_timeout_s=message_timeout_s,
        idle_timeout_s=idle_timeout_s,
    )
    servicer = PolicyServicer(engine, max_message_bytes=max_message_bytes)
    gate = _Gate(servicer, token, limits)
    threads = limits.pool_threads
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="w2vla-grpc"),
        options=server_options(max_message_bytes),
        interceptors=(gate,),
        # A backstop only (it refuses every call, health included): reached when refusals queue for the spare
        # threads faster than they are answered.
        maximum_concurrent_rpcs=BACKSTOP_FACTOR * threads,
    )
    server.add_generic_rpc_handlers((_handlers(servicer),))
    hs = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    if reflection:
        from grpc_reflection.v1alpha import reflection as grpc_reflection

        names = (SERVICE, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, grpc_reflection.SERVICE_NAME)
        grpc_reflection.enable_server_reflection(names, server)
    bind = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        if tls is None:
            bound = server.add_insecure_port(bind)
        else:
            cert, key = tls.read()
            bound = server.add_secure_port(bind, grpc.ssl_server_credentials([(key, cert)]))
    except RuntimeError as e:
        raise OSError(f"gRPC: cannot listen on {bind} ({e}); is another server using the port?") from None
    if not bound:
        raise OSError(f"gRPC: cannot listen on {bind}; is another server using the port?")
    handle = GrpcHandle(server, bound, host, hs, engine, gate)
    handle.tls = tls is not None
    handle.set_serving(False)
    gate.start()
    server.start()
    engine.add_state_listener(lambda ready: None if handle._stopped.is_set() else handle.set_serving(ready))
    log.debug("gRPC listening on %s", handle.address)
    return handle


__all__ = [
    "ERROR_KEY",
    "SERVICE",
    "CallLimits",
    "GrpcHandle",
    "PolicyServicer",
    "client_options",
    "peer_address",
    "serve_grpc",
    "server_options",
]
