"""The wire transports behind `W2VLAClient`: one small interface, three implementations, one error family.

    >>> from w2vla_client.transports import parse_address
    >>> parse_address("10.0.0.5:50051", None, "grpc")
    ('grpc', '10.0.0.5', 50051)
    >>> parse_address("http://robot-server:8000", None, None)
    ('http', 'robot-server', 8000)

Each transport speaks the `w2vla.v1` protobuf messages (proto/w2vla/v1/policy.proto) and raises only
`w2vla_client.errors.W2VLAError` subclasses: the server's typed `Error` rebuilt exactly (gRPC trailer
`w2vla-error-bin`, HTTP error body, Zenoh `reply_err` payload), and connection trouble as
`ServerUnavailableError` / `DeadlineExceededError`. A transport's third-party module is imported only when that
transport is made (grpc, zenoh); HTTP uses the standard library.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple, TypeVar, Union

from google.protobuf.message import Message

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb

TRANSPORTS = ("grpc", "http", "zenoh")
DEFAULT_PORTS = {"grpc": 50051, "http": 8000, "zenoh": 7447}
_SCHEMES = {"grpc": "grpc", "grpcs": "grpc", "http": "http", "https": "http", "tcp": "zenoh", "zenoh": "zenoh"}
TLS_SCHEMES = ("grpcs", "https")  # a URL with one of these turns TLS on (W2VLAClient's tls=True)
# A reply's message class (the transports parse each reply as the type its call returns).
M = TypeVar("M", bound=Message)


class Transport:
    """What `W2VLAClient` needs from a transport. Every method takes a deadline in seconds."""

    name = "?"

    def get_metadata(self, timeout_s: float) -> pb.Metadata:
        raise NotImplementedError

    def create_session(self, session_id: str, timeout_s: float) -> pb.Session:
        raise NotImplementedError

    def reset_session(self, session_id: str, timeout_s: float) -> pb.Session:
        raise NotImplementedError

    def close_session(self, session_id: str, timeout_s: float) -> None:
        raise NotImplementedError

    def act(self, obs: codec.EncodedObservation, timeout_s: float) -> pb.ActionChunk:
        """One observation (`SerializeToString()` gives the `pb.Observation`; its scalar fields are on `.header`)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the connection (idempotent)."""

    def describe(self) -> str:
        return self.name


def parse_address(host: str, port: Optional[int], transport: Optional[str]) -> Tuple[str, str, int]:
    """(transport, host, port) from `"host:port"`, `"host"` + port, or a URL (`http://h:p`, `grpc://h:p`,
    `tcp/h:p` for Zenoh). A scheme that disagrees with an explicit `transport` is a ValueError."""
    if not isinstance(host, str) or not host:
        raise ValueError(f"host: expected 'host:port' or a URL, got {host!r}")
    h = host.strip()
    scheme = None
    if "://" in h:
        scheme, h = h.split("://", 1)
    elif h.startswith("tcp/"):
        scheme, h = "tcp", h[4:]
    if scheme is not None:
        s = scheme.lower()
        if s not in _SCHEMES:
            raise ValueError(f"host: unknown scheme {scheme!r}; expected one of {sorted(_SCHEMES)}")
        implied = _SCHEMES[s]
        if transport is not None and transport != implied:
            raise ValueError(f"host {host!r} names transport {implied!r}, but transport={transport!r}")
        transport = implied
    transport = transport or "grpc"
    if transport not in TRANSPORTS:
        raise ValueError(f"transport: expected one of {TRANSPORTS}, got {transport!r}")
    h = h.rstrip("/")
    if "/" in h:
        raise ValueError(f"host: expected no path, got {host!r}")
    hp: Optional[int] = None
    if h.startswith("["):  # [ipv6]:port
        end = h.find("]")
        if end < 0:
            raise ValueError(f"host: unbalanced '[' in {host!r}")
        rest = h[end + 1 :]
        h = h[1:end]
        if rest.startswith(":"):
            hp = _port(rest[1:], host)
    elif h.count(":") == 1:
        h, p = h.split(":")
        hp = _port(p, host)
    if port is not None and hp is not None and int(port) != hp:
        raise ValueError(f"host {host!r} has port {hp}, but port={port}")
    final = hp if hp is not None else (int(port) if port is not None else DEFAULT_PORTS[transport])
    return transport, h or "127.0.0.1", final


def _port(p: str, host: str) -> int:
    if not p.isdigit() or not 0 < int(p) < 65536:
        raise ValueError(f"host: expected a port in 1..65535 in {host!r}, got {p!r}")
    return int(p)


def make_transport(
    transport: str,
    host: str,
    port: int,
    *,
    token: Optional[str] = None,
    zenoh_prefix: str = "w2vla",
    zenoh_connect: Optional[Sequence[str]] = None,
    max_message_bytes: int = 64 << 20,
    grpc_options: Optional[Sequence[Tuple[str, Any]]] = None,
    grpc_stream: bool = True,
    tls: Union[bool, str, None] = None,
) -> Transport:
    """Build a transport; its third-party module is imported here, and a missing one names the extra. `tls`: None
    or False = plaintext; True = TLS checked against the system's CA certificates; a path = TLS checked against the
    CA certificate(s) in that PEM file (a self-signed server certificate is its own CA). gRPC and HTTP only; Zenoh
    takes TLS from its endpoints and config (`zenoh_connect=["tls/host:7447"]`)."""
    if transport == "grpc":
        try:
            from w2vla_client.transports.grpc_transport import GrpcTransport
        except ImportError as e:  # pragma: no cover - grpcio is a hard dependency
            raise ImportError(f"the gRPC transport needs grpcio: pip install w2vla-client ({e})") from e
        return GrpcTransport(
            host,
            port,
            token=token,
            max_message_bytes=max_message_bytes,
            options=grpc_options,
            stream=grpc_stream,
            tls=tls,
        )
    if transport == "http":
        from w2vla_client.transports.http_transport import HttpTransport

        return HttpTransport(host, port, token=token, tls=tls)
    if transport == "zenoh":
        try:
            from w2vla_client.transports.zenoh_transport import ZenohTransport
        except ImportError as e:
            raise ImportError(
                f"the Zenoh transport needs eclipse-zenoh: pip install 'w2vla-client[zenoh]' ({e})"
            ) from e
        if tls:
            raise ValueError("tls: the Zenoh transport takes TLS from its endpoints (zenoh_connect=['tls/host:port'])")
        return ZenohTransport(host, port, token=token, prefix=zenoh_prefix, connect=zenoh_connect)
    raise ValueError(f"transport: expected one of {TRANSPORTS}, got {transport!r}")


def error_from_payload(data: bytes, fallback_code: str, fallback_message: str) -> errors.W2VLAError:
    """A serialized `w2vla.v1.Error` -> its exact class; unparseable bytes -> the fallback code's class."""
    if data:
        try:
            m = pb.Error.FromString(data)
            if m.code or m.message:
                from w2vla_client import codec

                return codec.decode_error(m)
        except Exception:  # noqa: BLE001 - not a protobuf Error: fall through to the fallback
            pass
    return errors.from_code(fallback_code, fallback_message)
