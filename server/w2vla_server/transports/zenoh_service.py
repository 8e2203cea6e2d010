"""Zenoh transport: queryables under a key prefix, serialized `w2vla.v1` protobuf payloads both ways.

    w2vla-serve --ckpt DIR --zenoh --zenoh-listen tcp/127.0.0.1:7447   # CLI: serve_zenoh(engine, listen, prefix, token)

    # robot side (mode "client", no listener, no scouting):
    import json, zenoh
    c = zenoh.Config(); c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps(["tcp/127.0.0.1:7447"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(c)
    act = s.declare_querier("w2vla/act", timeout=10, consolidation=zenoh.ConsolidationMode.NONE)
    reply = act.get(payload=obs_msg.SerializeToString(), attachment=b"Bearer <token>").recv()
    chunk = ActionChunk.FromString(reply.ok.payload.to_bytes())   # reply.err: a serialized w2vla.v1.Error

| key | query payload | reply payload |
|---|---|---|
| `<prefix>/act` | Observation | ActionChunk |
| `<prefix>/metadata` | - | Metadata |
| `<prefix>/sessions/create` | CreateSessionRequest (or nothing) | Session |
| `<prefix>/sessions/reset` | SessionRequest | Session |
| `<prefix>/sessions/close` | SessionRequest | Empty |
| `<prefix>/health` | - | the bytes `SERVING` once warm; else `reply_err` UNAVAILABLE |
| `<prefix>/metrics` | - | Prometheus text (UTF-8) |

Every failure is a `reply_err` whose payload is a serialized `w2vla.v1.Error` (code, field, expected, got, request
id), encoding `application/protobuf;w2vla.v1.Error`. With a token, each query must carry the attachment
`Bearer <token>` (or the bare token). An optional selector parameter bounds one act call:
`w2vla/act?timeout_s=0.5`.

Threads: one queryable on `<prefix>/**` with zenoh's FIFO channel (zenoh's own threads only enqueue), served by a
pool of our own worker threads (`workers`, default 16) that all take from it. A worker answers its query itself,
blocking on `engine.act` for `act` (inference runs on the engine's worker; concurrent robots are batched there),
so zenoh's threads never wait for inference. A service never stopped stops itself from an atexit hook. No asyncio
loop here: each extra thread hop measured ~0.1 ms on this machine (callback 0.20-0.26 ms, FIFO + own thread
0.31-0.33 ms, + an asyncio loop hop 0.40-0.43 ms, 301 KB raw queries). Every query is dropped (`with query:`) as
soon as it is answered, which is what finalizes the reply for the querier (zenoh-python's `Query.drop` docstring:
finalization waits for the drop, and Python finalizers are not reliable; without it `get` waits for its timeout).

Network: peer mode, listening only on the `listen` endpoints (`tcp/127.0.0.1:0` picks a free port, reported by
`handle.port`), multicast and gossip scouting off unless asked: robots connect to an explicit endpoint.
Shared memory: zenoh 1.10.2 enables its SHM transport by default (payloads above 3 KB between SHM-capable
sessions on one host travel through /dev/shm, checked with `payload.as_shm()`; `handle.stats["shm_payloads"]`
counts the observations that arrived that way). Replies (a chunk is < 1 KB) stay under the SHM threshold, so no
explicit ShmProvider is used server-side. Pass `shm=False` to turn it off (e.g. a container with a tiny /dev/shm).
"""

from __future__ import annotations

import atexit
import json
import logging
import re
import socket
import threading
import time
from collections.abc import Iterable

from w2vla_client import codec, errors
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.edge import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ClientErrorLog,
    as_typed_error,
    check_token,
    decode_observation,
    parse_proto,
)

try:
    import zenoh
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the Zenoh transport needs eclipse-zenoh: pip install 'w2vla[zenoh]'") from _e

log = logging.getLogger("w2vla_server.zenoh")
errlog = ClientErrorLog(log, "Zenoh")  # client errors: one line each, rate-limited

KEYS = ("act", "metadata", "sessions/create", "sessions/reset", "sessions/close", "health", "metrics")
_PORT0 = re.compile(r"^(tcp|udp|tls|quic)/(.+):0$")
_ERR_ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("w2vla.v1.Error")
_ENC = {
    name: zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(f"w2vla.v1.{name}")
    for name in ("ActionChunk", "Metadata", "Session", "Empty")
}


def _free_port(host: str) -> int:
    host = host.strip("[]")
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def resolve_endpoints(listen: Iterable[str]) -> list[str]:
    """`tcp/127.0.0.1:0` -> `tcp/127.0.0.1:<a free port>` (zenoh does not report the port it bound)."""
    out = []
    for ep in listen:
        m = _PORT0.match(ep)
        out.append(f"{m.group(1)}/{m.group(2)}:{_free_port(m.group(2))}" if m else ep)
    return out


def zenoh_config(
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast_scouting: bool = False,
    shm: bool = True,
) -> zenoh.Config:
    """A zenoh Config with explicit endpoints and, by default, no multicast/gossip scouting."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(multicast_scouting)))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shm)))
    return c


class ZenohHandle:
    """A running Zenoh service: `.port` (of the first listen endpoint), `.endpoints`, `.prefix`, `.stats`,
    `.stop(timeout_s)` (finishes in-flight act queries first, then undeclares and closes the session)."""

    def __init__(
        self,
        engine: EngineAPI,
        session,
        endpoints: list[str],
        prefix: str,
        token: str | None,
        max_message_bytes: int,
        workers: int = 16,
    ) -> None:
        self._engine, self._session, self._token = engine, session, token
        self.endpoints, self.prefix = endpoints, prefix
        self.max_message_bytes = max_message_bytes
        self.port = 0
        for ep in endpoints:
            tail = ep.rsplit(":", 1)
            if len(tail) == 2 and tail[1].isdigit():
                self.port = int(tail[1])
                break
        self.stats = {"queries": 0, "errors": 0, "shm_payloads": 0}
        self._inflight = 0
        self._draining = False
        self._lock = threading.Lock()
        self._stopped = False
        self._queryable = session.declare_queryable(f"{prefix}/**", zenoh.handlers.FifoChannel(1024))
        self._rx = self._queryable.handler
        self._workers = [
            threading.Thread(target=self._serve, name=f"w2vla-zenoh-{self.port}-{i}", daemon=True)
            for i in range(workers)
        ]
        for t in self._workers:
            t.start()
        # A service never stopped is stopped at exit: atexit runs before the interpreter finalizes, and a worker
        # still blocked in zenoh's native recv() when finalization tears the session down aborts the process
        # ("FATAL: exception not rethrown") as the thread is killed inside zenoh's Rust frames.
        atexit.register(self._stop_at_exit)

    @property
    def url(self) -> str:
        return f"zenoh:{','.join(self.endpoints)} prefix {self.prefix}"

    # ------------------------------------------------------------------ threads
    def _serve(self) -> None:
        """One of the worker threads that all take queries from the one FIFO channel (zenoh's own threads only
        enqueue); each answers its query, blocking on `engine.act` for act (concurrent ones batch)."""
        n = len(self.prefix) + 1
        while True:
            try:
                query = self._rx.recv()
            except zenoh.ZError:  # undeclared / session closed
                return
            except Exception:  # pragma: no cover - never seen; keep serving
                log.exception("zenoh receive failed")
                continue
            key = str(query.key_expr)
            name = key[n:] if key.startswith(self.prefix + "/") else ""
            try:
                self._dispatch(query, key, name)
            except Exception as e:  # noqa: BLE001 - every failure becomes one typed reply_err
                self._reply_err(query, as_typed_error(e, log, context=f"zenoh {name}"))

    def _dispatch(self, query, key: str, name: str) -> None:
        self._count("queries")
        if "*" in key or "$" in key or name not in KEYS:
            raise errors.InvalidObservationError(
                f"key {key!r}: expected one of {[f'{self.prefix}/{k}' for k in KEYS]} (a concrete key)",
                field="key_expr",
                expected=f"{self.prefix}/{{{','.join(KEYS)}}}",
                got=key,
            )
        att = query.attachment
        check_token(self._token, att.to_bytes().decode("utf-8", "surrogateescape") if att is not None else None)
        payload = query.payload
        data = b""
        if payload is not None:
            if payload.as_shm() is not None:
                self._count("shm_payloads")
            data = payload.to_bytes()
            if len(data) > self.max_message_bytes:
                raise errors.InvalidObservationError(
                    f"payload: expected at most {self.max_message_bytes} bytes, got {len(data)}",
                    field="payload",
                    expected=f"<= {self.max_message_bytes} bytes",
                    got=f"{len(data)} bytes",
                )
        if name == "act":
            if self._draining:
                raise errors.ServerUnavailableError(
                    "server is shutting down", field="server", expected="serving", got="draining"
                )
            timeout = self._timeout(query)
            with self._lock:
                self._inflight += 1
            try:
                obs = decode_observation(data, "payload")
                chunk = self._engine.act(obs, timeout_s=timeout)
            finally:
                with self._lock:
                    self._inflight -= 1
            self._reply(query, codec.encode_chunk(chunk).SerializeToString(), _ENC["ActionChunk"])
            return
        e = self._engine
        if name == "metadata":
            self._reply(query, codec.encode_metadata(e.metadata).SerializeToString(), _ENC["Metadata"])
        elif name == "sessions/create":
            s = e.create_session(parse_proto(pb.CreateSessionRequest, data, "payload").session_id)
            self._reply(query, codec.encode_session(s).SerializeToString(), _ENC["Session"])
        elif name == "sessions/reset":
            s = e.reset_session(self._session_id(data))
            self._reply(query, codec.encode_session(s).SerializeToString(), _ENC["Session"])
        elif name == "sessions/close":
            e.close_session(self._session_id(data))
            self._reply(query, b"", _ENC["Empty"])
        elif name == "health":
            e.check_ready()
            self._reply(query, b"SERVING", zenoh.Encoding.TEXT_PLAIN)
        elif name == "metrics":
            text = e.metrics_text().rstrip("\n") + (
                "\n# HELP w2vla_zenoh_queries_total Zenoh queries received.\n# TYPE w2vla_zenoh_queries_total counter\n"
                f"w2vla_zenoh_queries_total {self.stats['queries']}\n"
                "# HELP w2vla_zenoh_errors_total Zenoh queries answered with reply_err.\n"
                f"# TYPE w2vla_zenoh_errors_total counter\nw2vla_zenoh_errors_total {self.stats['errors']}\n"
                "# HELP w2vla_zenoh_shm_payloads_total Observations received through shared memory.\n"
                "# TYPE w2vla_zenoh_shm_payloads_total counter\n"
                f"w2vla_zenoh_shm_payloads_total {self.stats['shm_payloads']}\n"
            )
            self._reply(query, text.encode(), zenoh.Encoding.TEXT_PLAIN)

    @staticmethod
    def _session_id(data: bytes) -> str:
        sid = parse_proto(pb.SessionRequest, data, "payload").session_id
        if not sid:
            raise errors.InvalidObservationError(
                "session_id: expected a session id, got ''", field="session_id", expected="a session id", got="''"
            )
        return sid

    @staticmethod
    def _timeout(query) -> float | None:
        v = query.parameters.get("timeout_s")
        if v is None:
            return None
        try:
            t = float(v)
            if t > 0:
                return t
        except ValueError:
            pass
        raise errors.InvalidObservationError(
            f"timeout_s: expected a positive number of seconds, got {v!r}",
            field="timeout_s",
            expected="a positive number",
            got=repr(v),
        )

    def _count(self, name: str) -> None:
        with self._lock:
            self.stats[name] += 1

    def _reply(self, query, payload: bytes, encoding) -> None:
        try:
            with query:
                query.reply(query.key_expr, payload, encoding=encoding)
        except Exception:  # the querier went away (timeout, closed session): nothing to answer
            errlog.client_error("zenoh reply on %s not delivered (querier gone)", self.prefix)

    def _reply_err(self, query, err: errors.W2VLAError) -> None:
        self._count("errors")
        errlog.client_error("zenoh %s -> %s: %s", query.key_expr, err.code, err)
        try:
            with query:
                query.reply_err(codec.encode_error(err).SerializeToString(), encoding=_ERR_ENCODING)
        except Exception:
            errlog.client_error("zenoh error reply on %s not delivered (querier gone)", self.prefix)

    # ------------------------------------------------------------------ lifecycle
    def _stop_at_exit(self) -> None:
        self.stop(1.0)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._stopped:
            return
        self._stopped = True
        atexit.unregister(self._stop_at_exit)
        self._draining = True
        deadline = time.monotonic() + timeout_s
        while self._inflight and time.monotonic() < deadline:
            time.sleep(0.005)
        try:
            self._queryable.undeclare()
        except Exception:  # pragma: no cover
            log.debug("undeclare failed", exc_info=True)
        for t in self._workers:
            t.join(max(0.1, deadline - time.monotonic()))
        try:
            self._session.close()
        except Exception:  # pragma: no cover
            log.debug("zenoh session close failed", exc_info=True)
        log.debug("zenoh service %s stopped", self.prefix)

    def __enter__(self):  # -> ZenohHandle
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_zenoh(
    engine: EngineAPI,
    listen: list[str],
    prefix: str = "w2vla",
    token: str | None = None,
    *,
    connect: Iterable[str] = (),
    mode: str = "peer",
    multicast_scouting: bool = False,
    shm: bool = True,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    workers: int = 16,
    session_config: zenoh.Config | None = None,
) -> ZenohHandle:
    """Open a zenoh session listening on `listen` and serve `engine` under `prefix`; returns once declared.

    `workers`: threads serving the query channel, i.e. the most act queries in flight at once (more wait in the
    FIFO). `session_config` (a `zenoh.Config`) replaces the generated one entirely (then `listen` only gives
    `.port`)."""
    prefix = prefix.strip("/")
    if not prefix or any(c in prefix for c in "*$?#"):
        raise ValueError(f"prefix: expected a concrete key expression such as 'w2vla' or 'robots/arm1', got {prefix!r}")
    endpoints = resolve_endpoints(listen)
    cfg = (
        session_config
        if session_config is not None
        else zenoh_config(mode, endpoints, connect, multicast_scouting, shm)
    )
    session = zenoh.open(cfg)
    handle = ZenohHandle(engine, session, endpoints, prefix, token, max_message_bytes, workers)
    log.debug("zenoh serving %s/{%s} on %s", prefix, ",".join(KEYS), endpoints)
    return handle


__all__ = ["KEYS", "ZenohHandle", "resolve_endpoints", "serve_zenoh", "zenoh_config"]
