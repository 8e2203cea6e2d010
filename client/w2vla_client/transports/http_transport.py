"""HTTP transport over the standard library: one keep-alive connection, protobuf bodies, typed error bodies.

    >>> from w2vla_client.transports.http_transport import HttpTransport   # doctest: +SKIP
    >>> t = HttpTransport("127.0.0.1", 8000)                               # doctest: +SKIP
    >>> t.get_metadata(5.0).action_dim                                     # doctest: +SKIP

Routes of the server's HTTP transport: `GET /v1/metadata`, `POST /v1/sessions`, `POST /v1/sessions/{id}/act`,
`POST /v1/sessions/{id}/reset`, `DELETE /v1/sessions/{id}`; bodies and replies are `application/x-protobuf`
(`Accept` asks for protobuf errors too; a JSON error body is understood as well). `http.client` rather than
requests/httpx: no dependency, no proxy or .netrc lookups, and ~0.45 ms less per step than httpx on loopback
(301 KB observations, measured on the project's 2-core CPU VM); TCP_NODELAY is set on the socket, which
`http.client` does not do itself. The
deadline is the socket timeout plus `X-W2VLA-Timeout-S`, so the server gives up at the same time.
"""

from __future__ import annotations

import http.client
import json
import socket
import ssl
import threading
from typing import Dict, Optional, Tuple, Type, Union, overload
from urllib.parse import quote

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.transports import M, Transport, error_from_payload

PROTO = "application/x-protobuf"
_STATUS_TO_CODE = {
    400: "INVALID_ARGUMENT",
    401: "UNAUTHENTICATED",
    403: "UNAUTHENTICATED",
    404: "NOT_FOUND",
    409: "FAILED_PRECONDITION",
    413: "INVALID_ARGUMENT",
    429: "RESOURCE_EXHAUSTED",
    502: "UNAVAILABLE",
    503: "UNAVAILABLE",
    504: "DEADLINE_EXCEEDED",
}


def error_from_response(status: int, ctype: str, body: bytes) -> errors.W2VLAError:
    fallback = _STATUS_TO_CODE.get(status, "INTERNAL" if status >= 500 else "INVALID_ARGUMENT")
    msg = f"HTTP {status}"
    if "json" in ctype:
        try:
            d = json.loads(body.decode("utf-8", "replace"))
            if isinstance(d, dict) and "code" in d:
                return errors.from_code(
                    str(d.get("code")),
                    str(d.get("message", msg)),
                    **{k: str(d.get(k) or "") for k in ("field", "expected", "got", "request_id", "session_id")},
                )
            msg = f"HTTP {status}: {str(d)[:200]}"
        except ValueError:
            msg = f"HTTP {status}: {body[:200]!r}"
        return errors.from_code(fallback, msg)
    if not body:
        return errors.from_code(fallback, msg)
    return error_from_payload(body, fallback, f"HTTP {status}: {body[:200]!r}")


class HttpTransport(Transport):
    name = "http"

    def __init__(self, host: str, port: int, token: Optional[str] = None, tls: Union[bool, str, None] = None) -> None:
        self.host, self.port = host, int(port)
        # TLS: the system's CA certificates (True) or those of a PEM file (a path), hostname checked
        self._ssl = ssl.create_default_context(cafile=tls if isinstance(tls, str) else None) if tls else None
        self._headers: Dict[str, str] = {"Accept": PROTO, "Content-Type": PROTO}
        if token:
            self._headers["Authorization"] = f"Bearer {token}"
        self._conn: Optional[http.client.HTTPConnection] = None
        self._lock = threading.Lock()  # one request at a time on the one connection
        self._closed = False

    def describe(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'https' if self._ssl else 'http'}://{h}:{self.port}"

    def _connect(self, timeout_s: float) -> http.client.HTTPConnection:
        conn: http.client.HTTPConnection
        if self._ssl is not None:
            conn = http.client.HTTPSConnection(self.host, self.port, timeout=timeout_s, context=self._ssl)
        else:
            conn = http.client.HTTPConnection(self.host, self.port, timeout=timeout_s)
        conn.connect()
        conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return conn

    def _drop(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None

    def _request(self, method: str, path: str, body: bytes, timeout_s: float) -> Tuple[int, str, bytes]:
        """(status, content-type, body). A reused keep-alive connection the server closed is redialled once."""
        if self._closed:
            raise errors.ServerUnavailableError("the client is closed")
        headers = dict(self._headers)
        headers["X-W2VLA-Timeout-S"] = f"{max(timeout_s, 1e-3):.3f}"
        with self._lock:
            for attempt in (0, 1):
                reused = self._conn is not None
                try:
                    if self._conn is None:
                        self._conn = self._connect(timeout_s)
                    else:
                        self._conn.sock.settimeout(timeout_s)
                    self._conn.request(method, path, body=body, headers=headers)
                    resp = self._conn.getresponse()
                    data = resp.read()
                    if resp.getheader("connection", "").lower() == "close":
                        self._drop()
                    return resp.status, resp.getheader("content-type", ""), data
                except socket.timeout:  # noqa: UP041 - not yet TimeoutError's alias on Python 3.9
                    self._drop()
                    raise errors.DeadlineExceededError(
                        f"HTTP {method} {path}: no reply within {timeout_s:.3f} s"
                    ) from None
                except (
                    http.client.RemoteDisconnected,
                    BrokenPipeError,
                    ConnectionResetError,
                    ConnectionAbortedError,
                ) as e:
                    self._drop()
                    if reused and attempt == 0:
                        continue  # the server closed the idle keep-alive connection: dial again once
                    raise errors.ServerUnavailableError(
                        f"HTTP server at {self.describe()} went away ({type(e).__name__})"
                    ) from None
                except (OSError, http.client.HTTPException) as e:
                    self._drop()
                    raise errors.ServerUnavailableError(
                        f"HTTP server at {self.describe()} unreachable ({type(e).__name__}: {e})"
                    ) from None
        raise AssertionError("unreachable")  # pragma: no cover

    @overload
    def _call(self, method: str, path: str, body: bytes, timeout_s: float, reply_cls: None = None) -> None: ...

    @overload
    def _call(self, method: str, path: str, body: bytes, timeout_s: float, reply_cls: Type[M]) -> M: ...

    def _call(
        self, method: str, path: str, body: bytes, timeout_s: float, reply_cls: Optional[Type[M]] = None
    ) -> Optional[M]:
        status, ctype, data = self._request(method, path, body, timeout_s)
        if status >= 300:
            raise error_from_response(status, ctype, data)
        if reply_cls is None:
            return None
        if "json" in ctype:
            raise errors.InferenceError(f"HTTP {method} {path}: expected a protobuf reply, got {ctype}")
        try:
            return reply_cls.FromString(data)
        except Exception as e:  # noqa: BLE001 - a reply that does not parse
            raise errors.InferenceError(
                f"HTTP {method} {path}: the reply does not parse as {reply_cls.DESCRIPTOR.full_name} ({e})"
            ) from None

    @staticmethod
    def _sid(session_id: str) -> str:
        return quote(session_id, safe="")

    def get_metadata(self, timeout_s: float) -> pb.Metadata:
        return self._call("GET", "/v1/metadata", b"", timeout_s, pb.Metadata)

    def create_session(self, session_id: str, timeout_s: float) -> pb.Session:
        body = pb.CreateSessionRequest(session_id=session_id).SerializeToString()
        return self._call("POST", "/v1/sessions", body, timeout_s, pb.Session)

    def reset_session(self, session_id: str, timeout_s: float) -> pb.Session:
        return self._call("POST", f"/v1/sessions/{self._sid(session_id)}/reset", b"", timeout_s, pb.Session)

    def close_session(self, session_id: str, timeout_s: float) -> None:
        self._call("DELETE", f"/v1/sessions/{self._sid(session_id)}", b"", timeout_s)

    def act(self, obs: codec.EncodedObservation, timeout_s: float) -> pb.ActionChunk:
        h = obs.header
        path = f"/v1/sessions/{self._sid(h.session_id)}/act" if h.session_id and not h.stateless else "/v1/act"
        return self._call("POST", path, obs.SerializeToString(), timeout_s, pb.ActionChunk)

    def close(self) -> None:
        self._closed = True
        with self._lock:
            self._drop()
