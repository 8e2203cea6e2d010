"""gRPC transport: unary calls on one reused channel, a deadline on every call, the typed error from the trailer.

    >>> from w2vla_client.transports.grpc_transport import GrpcTransport   # doctest: +SKIP
    >>> t = GrpcTransport("127.0.0.1", 50051, token=None)                  # doctest: +SKIP
    >>> t.get_metadata(5.0).action_dim                                     # doctest: +SKIP

Channel options: message limits raised from grpc's 4 MiB, keepalive pings every 20 s that the server permits (it
allows one every 10 s; grpc/grpc `doc/keepalive.md`), `grpc.enable_http_proxy=0` so `$http_proxy` is never used
for a robot's LAN or loopback, and a short reconnect backoff (0.1 s up to 1 s instead of grpc's 1 s up to 120 s,
grpc/grpc `doc/connection-backoff.md`) so a restarted server is found again within a second, and a 4 MiB HTTP/2
read-ahead. A call on a broken
connection fails fast with UNAVAILABLE; `W2VLAClient` owns the retry policy.

`act` goes over the bidirectional `Stream` RPC by default (`stream=True`): one long-lived call per client, each
observation one message, each reply a `StreamResponse` (chunk or typed error) in order. On the project's 2-core
CPU VM (loopback, 301 KB observations, a trivial handler) it measured 0.71-0.80 ms back to back against
0.86-1.14 ms for unary calls (no per-call HTTP/2 stream set-up, metadata and trailers). A stream has no
per-message deadline, so a watchdog thread cancels the call when the step's deadline passes
(`DeadlineExceededError`); a broken or cancelled stream is reopened on the next act. The server side is the same
engine either way. `stream=False` sends each act as a unary `Act` call with its own deadline.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Type, Union

import grpc
from google.protobuf.message import Message

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.transports import M, Transport, error_from_payload

ERROR_KEY = "w2vla-error-bin"
SERVICE = "/w2vla.v1.PolicyService/"
# method -> (request type, reply type). The callables are made on the channel directly rather than through the
# generated policy_pb2_grpc stub, whose import refuses any grpcio older than the grpcio-tools that generated it.
_METHODS: Dict[str, Tuple[Type[Message], Type[Message]]] = {
    "GetMetadata": (pb.Empty, pb.Metadata),
    "CreateSession": (pb.CreateSessionRequest, pb.Session),
    "ResetSession": (pb.SessionRequest, pb.Session),
    "CloseSession": (pb.SessionRequest, pb.Empty),
    "Act": (pb.Observation, pb.ActionChunk),
}
# grpc's untyped call objects: a unary-unary callable, a stream's metadata.
_Unary = Callable[..., Any]
_Metadata = Optional[Tuple[Tuple[str, str], ...]]
# gRPC status -> our error code when the server sent no typed Error (connection trouble, grpc's own limits).
_STATUS_TO_CODE = {
    "INVALID_ARGUMENT": "INVALID_ARGUMENT",
    "OUT_OF_RANGE": "INVALID_ARGUMENT",
    "NOT_FOUND": "NOT_FOUND",
    "FAILED_PRECONDITION": "FAILED_PRECONDITION",
    "RESOURCE_EXHAUSTED": "RESOURCE_EXHAUSTED",
    "UNAVAILABLE": "UNAVAILABLE",
    "CANCELLED": "UNAVAILABLE",
    "ABORTED": "UNAVAILABLE",
    "UNAUTHENTICATED": "UNAUTHENTICATED",
    "PERMISSION_DENIED": "UNAUTHENTICATED",
    "DEADLINE_EXCEEDED": "DEADLINE_EXCEEDED",
}


def channel_options(max_message_bytes: int = 64 << 20) -> List[Tuple[str, Any]]:
    return [
        ("grpc.max_receive_message_length", int(max_message_bytes)),
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.keepalive_time_ms", 20_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.enable_http_proxy", 0),
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
        # HTTP/2 per-stream read-ahead (default 64 KiB): replies and, on the server side, 300 KB observations
        # need no WINDOW_UPDATE round trips (w2vla_server.transports.grpc_service.LOOKAHEAD_BYTES).
        ("grpc.http2.lookahead_bytes", 4 * 1024 * 1024),
    ]


def error_from_rpc(e: grpc.RpcError) -> errors.W2VLAError:
    """The exact typed error from the `w2vla-error-bin` trailer, else one mapped from the status code."""
    code = e.code() if hasattr(e, "code") else None
    name = code.name if code is not None else "UNAVAILABLE"
    details = (e.details() if hasattr(e, "details") else "") or name
    try:
        trailers = e.trailing_metadata() if hasattr(e, "trailing_metadata") else None
    except Exception:  # noqa: BLE001 - a call that never started has no trailers
        trailers = None
    for key, value in trailers or ():
        if key == ERROR_KEY and isinstance(value, bytes):
            return error_from_payload(value, _STATUS_TO_CODE.get(name, "INTERNAL"), details)
    mapped = _STATUS_TO_CODE.get(name, "INTERNAL")
    if mapped == "UNAVAILABLE":
        return errors.ServerUnavailableError(f"gRPC server unavailable ({name}: {details})")
    if mapped == "DEADLINE_EXCEEDED":
        return errors.DeadlineExceededError(f"gRPC call exceeded its deadline ({details})")
    return errors.from_code(mapped, f"gRPC {name}: {details}")


def _serialize(m: Any) -> bytes:  # bytes, a protobuf message or a codec.EncodedObservation
    return m if isinstance(m, bytes) else m.SerializeToString()


class GrpcTransport(Transport):
    name = "grpc"

    def __init__(
        self,
        host: str,
        port: int,
        token: Optional[str] = None,
        max_message_bytes: int = 64 << 20,
        options: Optional[Sequence[Tuple[str, Any]]] = None,
        stream: bool = True,
        tls: Union[bool, str, None] = None,
    ) -> None:
        self.address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        opts = dict(channel_options(max_message_bytes))
        opts.update(dict(options or ()))
        if tls:
            roots = None
            if isinstance(tls, str):
                with open(tls, "rb") as f:  # the CA certificate(s) to check the server against
                    roots = f.read()
            creds = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(self.address, creds, options=list(opts.items()))
        else:
            self._channel = grpc.insecure_channel(self.address, options=list(opts.items()))
        self.tls = bool(tls)
        self._rpc: Dict[str, _Unary] = {
            name: self._channel.unary_unary(
                SERVICE + name, request_serializer=_serialize, response_deserializer=rep.FromString
            )
            for name, (req, rep) in _METHODS.items()
        }
        self._md: _Metadata = (("authorization", f"Bearer {token}"),) if token else None
        self._closed = False
        self._stream: Optional[_ActStream] = None
        self._use_stream = bool(stream)
        self._stream_lock = threading.Lock()

    def describe(self) -> str:
        return f"grpc://{self.address}"

    def _call(
        self, method: _Unary, request: Union[Message, codec.EncodedObservation], reply_cls: Type[M], timeout_s: float
    ) -> M:
        """Call `method`, whose reply is a `reply_cls` (its response deserializer, `_METHODS`)."""
        if self._closed:
            raise errors.ServerUnavailableError("the client is closed")
        try:
            reply: M = method(request, timeout=timeout_s, metadata=self._md)
        except grpc.RpcError as e:
            raise error_from_rpc(e) from None
        return reply

    def get_metadata(self, timeout_s: float) -> pb.Metadata:
        return self._call(self._rpc["GetMetadata"], pb.Empty(), pb.Metadata, timeout_s)

    def create_session(self, session_id: str, timeout_s: float) -> pb.Session:
        request = pb.CreateSessionRequest(session_id=session_id)
        return self._call(self._rpc["CreateSession"], request, pb.Session, timeout_s)

    def reset_session(self, session_id: str, timeout_s: float) -> pb.Session:
        return self._call(self._rpc["ResetSession"], pb.SessionRequest(session_id=session_id), pb.Session, timeout_s)

    def close_session(self, session_id: str, timeout_s: float) -> None:
        self._call(self._rpc["CloseSession"], pb.SessionRequest(session_id=session_id), pb.Empty, timeout_s)

    def act(self, obs: codec.EncodedObservation, timeout_s: float) -> pb.ActionChunk:
        if not self._use_stream:
            return self._call(self._rpc["Act"], obs, pb.ActionChunk, timeout_s)
        with self._stream_lock:  # one message in flight per stream: replies then match requests
            if self._closed:
                raise errors.ServerUnavailableError("the client is closed")
            if self._stream is None or self._stream.broken:
                if self._stream is not None:
                    self._stream.close()  # ends its request iterator and watchdog threads
                self._stream = _ActStream(self._channel, self._md)
            return self._stream.act(obs, timeout_s)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with self._stream_lock:
                if self._stream is not None:
                    self._stream.close()
                    self._stream = None
            self._channel.close()


_END = object()  # ends a stream's request iterator


class _ActStream:
    """One bidirectional `Stream` call: `act` writes one observation and reads its reply.

    grpc's sync client consumes the request iterator on its own thread, so requests go through a queue; the reply
    is read on the caller's thread. A watchdog thread (one per stream) cancels the call when a step outlives its
    deadline; the stream is then `broken`, and the transport closes it (ending both threads) and opens a new one
    on the next act. The watchdog sleeps until the earliest deadline it may have to enforce (a step's, or
    `IDLE_WAKE_S` when none is in flight) and is woken early only when a step's deadline comes before that: with
    the same timeout every step, about once per timeout. (It used to poll every 20 ms: 50 wake-ups a second in the
    robot's process, and a hung step was cancelled up to 20 ms late.)
    """

    IDLE_WAKE_S = 10.0

    def __init__(self, channel: grpc.Channel, md: _Metadata) -> None:
        self._requests: queue.SimpleQueue[Any] = queue.SimpleQueue()
        rpc = channel.stream_stream(
            SERVICE + "Stream", request_serializer=_serialize, response_deserializer=pb.StreamResponse.FromString
        )
        self._call = rpc(iter(self._requests.get, _END), metadata=md)
        self.broken = False
        # (step number, monotonic time it must finish by) of the step in flight; a fresh tuple per step, so the
        # watchdog never cancels a later step for an earlier one's deadline.
        self._deadline: Optional[Tuple[int, float]] = None
        self._steps = 0
        self._expired = False
        self._closed = False
        self._cv = threading.Condition(threading.Lock())
        self._wake_at = float("inf")  # when the watchdog will look next (under _cv)
        self._watchdog = threading.Thread(target=self._watch, name="w2vla-grpc-stream-watchdog", daemon=True)
        self._watchdog.start()

    def _watch(self) -> None:
        with self._cv:
            while not self._closed:
                now = time.monotonic()
                d = self._deadline
                if d is not None and now > d[1] and self._deadline is d:
                    self._expired = True
                    self._call.cancel()
                    return
                self._wake_at = d[1] if d is not None else now + self.IDLE_WAKE_S
                self._cv.wait(max(0.0, self._wake_at - now) + 0.001)

    def _set_deadline(self, d: Optional[Tuple[int, float]]) -> None:
        with self._cv:
            self._deadline = d
            if d is not None and d[1] < self._wake_at:
                self._cv.notify()

    def act(self, obs: codec.EncodedObservation, timeout_s: float) -> pb.ActionChunk:
        self._steps += 1
        self._set_deadline((self._steps, time.monotonic() + float(timeout_s)))
        try:
            # Serialized here, not on grpc's request thread: an EncodedObservation holds views of the caller's
            # arrays, which must not be read after this call returns (a step that outlives its deadline).
            self._requests.put(obs.SerializeToString())
            reply: pb.StreamResponse = next(self._call)
        except StopIteration:
            self.broken = True
            raise errors.ServerUnavailableError("gRPC stream closed by the server") from None
        except grpc.RpcError as e:
            self.broken = True
            if self._expired:
                raise errors.DeadlineExceededError(
                    f"gRPC stream step exceeded its deadline of {timeout_s:.3f} s"
                ) from None
            raise error_from_rpc(e) from None
        finally:
            self._deadline = None  # no wake-up needed: the watchdog finds no step in flight when it looks
        if reply.HasField("error"):
            from w2vla_client import codec

            raise codec.decode_error(reply.error)
        return reply.chunk

    def close(self) -> None:
        self.broken = True
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._requests.put(_END)
        self._call.cancel()
