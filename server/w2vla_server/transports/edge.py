"""The edge every transport shares: the message-size limit, request ids, the bearer token, protobuf parsing that
names the bad field (observations decoded by the protobuf library, `decode_observation`), and turning any exception
into one typed error (tracebacks go to the server log only).

    >>> from w2vla_server.transports.edge import check_token
    >>> check_token("s3cret", "Bearer s3cret")          # passes; a wrong or missing token raises AuthError

Dependency-free (numpy and protobuf through `w2vla_client` only), so every transport module can import it.

Tokens are accepted as `Authorization: Bearer <token>` (HTTP, Zenoh attachment, websockets) and as
`Authorization: Api-Key <token>`, which is what the unmodified `openpi-client` and StarVLA clients send
when given `api_key=`. Comparison is constant-time.
"""

from __future__ import annotations

import functools
import hmac
import ipaddress
import logging
import math
import ssl
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

from google.protobuf import descriptor, descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.types import Observation
from w2vla_server.config import DEFAULT_MAX_MESSAGE_BYTES
from w2vla_server.engine.api import new_request_id

if TYPE_CHECKING:  # what `Message.DESCRIPTOR` is with protobuf's upb backend
    from google._upb._message import Descriptor as UpbDescriptor

M = TypeVar("M", bound=Message)

_SCHEMES = ("bearer", "api-key", "apikey", "token")


def presented_token(header: str | None) -> str | None:
    """`Bearer x` / `Api-Key x` / a bare token -> `x`; None or blank -> None."""
    if header is None:
        return None
    value = header.strip()
    if not value:
        return None
    scheme, _, rest = value.partition(" ")
    if rest and scheme.lower() in _SCHEMES:
        return rest.strip()
    return value


def check_token(expected: str | None, header: str | None) -> None:
    """Raise AuthError unless `expected` is unset or `header` carries it."""
    if not expected:
        return
    got = presented_token(header)
    if got is None:
        raise errors.AuthError(
            "missing bearer token: send 'Authorization: Bearer <token>'",
            field="authorization",
            expected="Bearer <token>",
            got="nothing",
        )
    if not hmac.compare_digest(got.encode("utf-8", "surrogateescape"), expected.encode("utf-8")):
        raise errors.AuthError(
            "wrong bearer token", field="authorization", expected="the server's token", got="a different token"
        )


def as_typed_error(
    exc: BaseException, log: logging.Logger, request_id: str = "", context: str = "request"
) -> errors.W2VLAError:
    """Any exception -> a W2VLAError with a request id. Unexpected ones are logged with their traceback here,
    and the client sees only the request id to look it up with."""
    if isinstance(exc, errors.W2VLAError):
        if not exc.request_id:
            exc.request_id = request_id or new_request_id()
        return exc
    rid = request_id or new_request_id()
    log.error("%s %s failed", context, rid, exc_info=exc)
    return errors.InferenceError(
        f"internal server error (request {rid}); the traceback is in the server log", request_id=rid
    )


class ClientErrorLog:
    """One log line per client error, rate-limited: at most `burst` lines per `window_s` seconds per transport
    (a token bucket); the lines it drops are counted and the next line it writes says how many. Client errors
    are the sender's business (INFO, no traceback); our own faults are logged by `as_typed_error`, never
    dropped. A flood of bad requests thus costs the log a few lines a second, not megabytes.

        >>> errlog = ClientErrorLog(logging.getLogger("w2vla_server.grpc"), "gRPC")
        >>> errlog.client_error("Act from %s -> %s: %s", "ipv4:10.0.0.5:4242", "INVALID_ARGUMENT", "state: ...")
    """

    def __init__(
        self,
        log: logging.Logger,
        transport: str,
        what: str = "client errors",
        burst: int = 20,
        window_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.log, self.transport, self.what = log, transport, what
        self.burst, self.rate = float(burst), float(burst) / float(window_s)
        self._clock = clock
        self._tokens, self._last = float(burst), clock()
        self._lock = threading.Lock()
        self.dropped = 0  # since the last line written
        self.total_dropped = 0

    def reset(self) -> None:
        """A full budget again (tests start from one)."""
        with self._lock:
            self._tokens, self._last, self.dropped = self.burst, self._clock(), 0

    def __call__(self, msg: str, *args: object, level: int = logging.INFO) -> bool:
        return self.client_error(msg, *args, level=level)

    def client_error(self, msg: str, *args: object, level: int = logging.INFO) -> bool:
        """Log `msg % args` unless this transport's budget is spent; True if a line was written."""
        with self._lock:
            now = self._clock()
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
            self._last = now
            if self._tokens < 1.0:
                self.dropped += 1
                self.total_dropped += 1
                return False
            self._tokens -= 1.0
            dropped, self.dropped = self.dropped, 0
        if not self.log.isEnabledFor(level):
            return True
        if dropped:
            msg = f"{msg} (and %d more {self.transport} {self.what}, not logged)"
            args = (*args, dropped)
        self.log.log(level, msg, *args)
        return True


class ClientErrorBudget:
    """Refused requests per client host, a token bucket each: a client may have `burst` requests refused for its
    own mistakes (bad input: 400 / 413), then `per_s` a second. While its bucket is empty, its next requests are
    refused at once with RESOURCE_EXHAUSTED (`field: client_errors`, HTTP 429 with Retry-After), before their
    bodies are read or parsed. A flood of malformed requests thus costs the server a dictionary lookup each,
    not a parse; a well-behaved robot never spends any of its budget. `per_s=0` turns it off.

        >>> budget = ClientErrorBudget(per_s=10)           # a burst of 40, then 10 a second
        >>> budget.retry_after_s("10.0.0.5")              # 0.0: not blocked
        0.0
        >>> budget.charge("10.0.0.5")                     # after each 400 / 413 sent to it
    """

    BURST_S = 4.0  # the default burst: this many seconds of refill (40 at 10/s)

    def __init__(
        self,
        per_s: float = 10.0,
        burst: int | None = None,
        max_clients: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if burst is None:
            burst = max(1, math.ceil(self.BURST_S * per_s))
        self.per_s, self.burst, self.max_clients = float(per_s), float(burst), int(max_clients)
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # host -> (tokens, when)
        self._lock = threading.Lock()
        self.refused = 0  # requests refused because their client's budget was spent

    @property
    def enabled(self) -> bool:
        return self.per_s > 0

    def _tokens(self, host: str, now: float) -> float:
        tokens, when = self._buckets.get(host, (self.burst, now))
        return min(self.burst, tokens + (now - when) * self.per_s)

    def retry_after_s(self, host: str) -> float:
        """0 if `host` may send a request now; else the seconds until its bucket holds one token again."""
        if not self.enabled:
            return 0.0
        with self._lock:
            if host not in self._buckets:
                return 0.0
            tokens = self._tokens(host, self._clock())
            if tokens >= 1.0:
                return 0.0
            self.refused += 1
            return (1.0 - tokens) / self.per_s

    def charge(self, host: str) -> None:
        """One refused request of `host` (a bad input it sent)."""
        if not self.enabled:
            return
        with self._lock:
            now = self._clock()
            self._buckets[host] = (max(0.0, self._tokens(host, now) - 1.0), now)
            if len(self._buckets) > self.max_clients:  # forget the clients whose buckets have refilled
                self._buckets = {h: b for h, b in self._buckets.items() if self._tokens(h, now) < self.burst}

    def refusal(self, retry_s: float) -> errors.ResourceExhaustedError:
        """The typed error for a client whose budget is spent."""
        return errors.ResourceExhaustedError(
            f"client_errors: expected at most {self.burst:g} refused requests at once, then {self.per_s:g} a "
            f"second; this client is over that budget, retry in {retry_s:.2g} s",
            field="client_errors",
            expected=f"<= {self.burst:g} refused requests at once, then {self.per_s:g}/s",
            got="more",
        )


@dataclass(frozen=True)
class TLSFiles:
    """A server certificate chain and its private key (PEM files) for the transports that serve TLS: gRPC, HTTP
    (HTTPS) and the websockets (wss). `w2vla-serve --tls-cert FILE --tls-key FILE`."""

    cert: str
    key: str

    def read(self) -> tuple[bytes, bytes]:
        """(certificate chain, key) bytes; OSError naming the file when one is unreadable."""
        out = []
        for what, path in (("--tls-cert", self.cert), ("--tls-key", self.key)):
            try:
                with open(path, "rb") as f:
                    out.append(f.read())
            except OSError as e:
                raise OSError(f"{what}: cannot read {path!r} ({e.strerror or e})") from None
        return out[0], out[1]

    def ssl_context(self) -> ssl.SSLContext:
        """A server-side context (TLS 1.2 or newer) with this certificate loaded."""
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        self.read()  # a clear error for an unreadable file first

        def no_passphrase() -> str:  # an encrypted key would otherwise prompt on the server's terminal
            raise OSError(f"--tls-key: {self.key!r} is encrypted; expected an unencrypted PEM key")

        try:
            ctx.load_cert_chain(self.cert, self.key, password=no_passphrase)
        except ssl.SSLError as e:
            raise OSError(
                f"--tls-cert/--tls-key: {self.cert!r} and {self.key!r} are not a PEM certificate and its key ({e})"
            ) from None
        return ctx


def error_dict(err: errors.W2VLAError) -> dict[str, str]:
    """The typed Error as the JSON object every JSON-speaking transport returns."""
    return {
        "code": err.code,
        "message": err.message,
        "field": err.field,
        "expected": err.expected,
        "got": err.got,
        "request_id": err.request_id,
        "session_id": err.session_id,
    }


def client_host(host: str) -> str:
    """A client's host as the per-client quotas key it, the same on every transport: an IP address in its
    canonical form (an IPv4-mapped IPv6 address as IPv4, no zone), anything else as given."""
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return host
    mapped = getattr(ip, "ipv4_mapped", None)
    return str(mapped or ip)


# ----------------------------------------------------------------------------------------------- protobuf
# What parsing untrusted bytes may raise besides DecodeError (protobuf's backends differ: a value out of range, an
# overflow, a warning turned into an error, nesting too deep). All are the sender's fault and get our own words.
_PARSE_ERRORS = (DecodeError, ValueError, OverflowError, RecursionError, RuntimeWarning)


def parse_proto(cls: type[M], data: bytes, what: str = "body") -> M:
    """Parse `data` as `cls`; a malformed message raises InvalidObservationError naming the field when it can
    (a string field with bad UTF-8, e.g. `instruction`), else `what`. The library's own message is not echoed."""
    try:
        return cls.FromString(data)
    except _PARSE_ERRORS as e:
        name = cls.DESCRIPTOR.full_name
        field = _bad_utf8_field(cls, data) if isinstance(e, DecodeError) and "UTF-8" in str(e) else None
        if field:
            raise errors.InvalidObservationError(
                f"{field}: expected UTF-8 text, got invalid UTF-8 bytes",
                field=field,
                expected="UTF-8 text",
                got="invalid UTF-8 bytes",
            ) from None
        raise errors.InvalidObservationError(
            f"{what}: expected a serialized {name}, got {len(data)} bytes that do not parse",
            field=what,
            expected=f"serialized {name}",
            got=f"{len(data)} unparseable bytes",
        ) from None


_LENIENT = "w2vla_lenient"


@functools.cache
def _lenient_class(cls: type[Message]) -> type[Message]:
    """`cls` rebuilt with every string field declared as bytes (and maps as their repeated entries). Both are the
    same on the wire (length-delimited), so the twin parses what protobuf refuses for invalid UTF-8 and shows
    where it was; only the error path builds it."""
    fd = descriptor_pb2.FileDescriptorProto()
    cls.DESCRIPTOR.file.CopyToProto(fd)
    old = "." + fd.package
    fd.name = f"{_LENIENT}/{fd.name}"
    fd.package = f"{_LENIENT}.{fd.package}"

    def fix(msgs: Iterable[descriptor_pb2.DescriptorProto]) -> None:
        for m in msgs:
            for f in m.field:
                if f.type == f.TYPE_STRING:
                    f.type = f.TYPE_BYTES
                if f.type_name.startswith(old + "."):
                    f.type_name = "." + fd.package + f.type_name[len(old) :]
            if m.options.map_entry:  # a map is repeated entries on the wire; as such its key may be bytes
                m.options.ClearField("map_entry")
            fix(m.nested_type)

    fix(fd.message_type)
    del fd.service[:]  # only the messages are needed
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_LENIENT}.{cls.DESCRIPTOR.full_name}"))


def _bad_utf8_field(cls: type[Message], data: bytes) -> str | None:
    """The dotted name of the first string field (or map key) of `data`, a serialized `cls`, that is not UTF-8."""
    try:
        msg = _lenient_class(cls).FromString(data)  # type: ignore[arg-type]  # a class is hashable: python/mypy#11470
    except _PARSE_ERRORS:  # malformed for another reason too: the caller names the whole body
        return None
    return _find(msg, cls.DESCRIPTOR, "")


def _utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _find(msg: Message, desc: descriptor.Descriptor | UpbDescriptor, prefix: str) -> str | None:
    for fd in desc.fields:
        name = prefix + fd.name
        value = getattr(msg, fd.name)
        if fd.message_type is not None and fd.message_type.GetOptions().map_entry:
            key_fd, val_fd = fd.message_type.fields_by_name["key"], fd.message_type.fields_by_name["value"]
            for entry in value:
                if key_fd.type == key_fd.TYPE_STRING and not _utf8(entry.key):
                    return f"{name} (map key)"
                if val_fd.message_type is not None and entry.HasField("value"):
                    shown = entry.key.decode("utf-8") if isinstance(entry.key, bytes) else entry.key
                    found = _find(entry.value, val_fd.message_type, f"{name}[{shown!r}].")
                    if found:
                        return found
        elif fd.type == fd.TYPE_STRING:
            items = value if fd.is_repeated else [value]
            if not all(_utf8(v) for v in items):
                return name
        elif fd.message_type is not None:
            items = value if fd.is_repeated else ([value] if msg.HasField(fd.name) else [])
            for v in items:
                found = _find(v, fd.message_type, name + ".")
                if found:
                    return found
    return None


def decode_observation(data: bytes, what: str = "message") -> Observation:
    """A serialized `w2vla.v1.Observation` -> `Observation`, every error typed and naming its field (the tensor
    checks, shapes included, are `w2vla_client.codec.tensor_from_wire`'s)."""
    return codec.decode_observation(parse_proto(pb.Observation, data, what))


__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "ClientErrorLog",
    "TLSFiles",
    "as_typed_error",
    "check_token",
    "client_host",
    "error_dict",
    "new_request_id",
    "parse_proto",
    "presented_token",
    "decode_observation",
]
