"""`W2VLAClient`: the robot's handle on a W2-VLA policy server, over gRPC (default), HTTP or Zenoh.

    >>> from w2vla_client import W2VLAClient
    >>> with W2VLAClient("127.0.0.1:50051") as client:                    # doctest: +SKIP
    ...     print(client.metadata.action_dim, client.metadata.required_views)
    ...     chunk = client.act({"images": {"main": rgb, "wrist": wrist_rgb},
    ...                         "state": joints, "prompt": "pick up the red cube"})
    ...     chunk.actions            # (H, A) float32, chunk.actions[0] is for this step
    ...     client.reset()           # new episode: the server forgets the wrist history

What it does for you:

* **Sessions and steps.** The session is opened on the first `act` (or `connect()`), and the client numbers the
  steps (0, 1, 2, ... within a session); `reset()` starts a new episode at step 0, `close()` (or the `with`
  block) ends the session and the connection.
* **Images** are resized here with the server's own filter (`w2vla_client.images`), so full camera frames never
  cross the network: main views to `metadata.image_size`, wrist views to `wrist_image_size` (the wrist
  encoder's), or to `max(image_size, wrist_image_size)` when the model's VLM sees the wrist view too
  (`metadata.vlm_views` names it, or is empty because the server does not say). Frames already at the size, or
  smaller, are sent as they are. `resize_images=False` turns this off.
* **Deadlines.** Every call has one (`timeout_s`, or `act(obs, timeout_s=...)`), passed to the server too.
* **Reconnect.** While the server is unreachable (restart, network), calls are retried with exponential backoff
  (`backoff_s`) for up to `reconnect_timeout_s`. A server that restarted has lost the session: the client creates
  it again (same id), restarts the step count, logs a warning, and flags the chunk `session_recreated=True` (the
  count is `client.sessions_recreated`; `on_session_recreated(chunk)` is called if given). The same flag comes when
  the server itself re-created an evicted session.
* **Step order.** After a lost reply (e.g. a deadline) the server may be one step ahead or behind; its typed
  `StepOrderError` says which step it expects, and the client resynchronizes once and resends.
* **Errors**: one family (`w2vla_client.errors`), the same classes from every transport: `InvalidObservationError`
  (names the field, expected and got), `SessionError` / `StepOrderError`, `AuthError`,
  `ResourceExhaustedError`, `ServerUnavailableError` / `DeadlineExceededError`, `InferenceError`.

Thread-safe (one call at a time per client); use one client per robot.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from typing import Any, Callable, Mapping, Optional, Sequence, Tuple, TypeVar, Union

import numpy as np

from w2vla_client import codec, errors
from w2vla_client.images import needs_resize, resize_uint8
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.transports import TLS_SCHEMES, Transport, make_transport, parse_address
from w2vla_client.types import SESSION_ID_RE, ActionChunk, Metadata, Observation, Session

log = logging.getLogger("w2vla_client")

T = TypeVar("T")
ObservationLike = Union[Observation, Mapping[str, Any]]


class W2VLAClient:
    """A policy server connection with sessions, steps, reconnect and typed errors.

    Args:
        host: "host:port", "host" (with `port=` or the transport's default port 50051 / 8000 / 7447), or a URL
            ("grpc://h:p", "http://h:p", Zenoh's "tcp/h:p") whose scheme picks the transport.
        transport: "grpc" (default), "http" or "zenoh" (needs the `zenoh` extra).
        token: the server's bearer token, if it has one.
        timeout_s: deadline of each call.
        resize_images: resize frames to the server's sizes before sending (see the module docstring).
        zenoh_prefix / zenoh_connect: the server's key prefix; explicit Zenoh endpoints (default "tcp/host:port").
        session_id: a client-chosen session id (letters, digits, '-', '_'; at most 64); default: the server picks.
        instruction: default task instruction for observations that carry none.
        reconnect: retry unreachable-server failures with backoff; `reconnect_timeout_s` bounds the retrying of
            one call (default `timeout_s`), `backoff_s` = (first wait, longest wait).
        grpc_stream: gRPC only: send acts over one long-lived bidirectional `Stream` call (default, the faster
            path) or, with False, as unary `Act` calls (see `w2vla_client.transports.grpc_transport`).
        on_session_recreated: called with the chunk whenever the session had to be re-created.
        tls: gRPC and HTTP: None (default: TLS only for a `grpcs://` or `https://` URL, checked against the
            system's CA certificates), False, True, or the path of a PEM file of the CA certificate(s) to check the
            server's certificate against (for a self-signed certificate: the certificate itself).
    """

    # Only on a client made by `w2vla_client.discovery.connect()`: the `ServerEntry` it picked. Typed Any because
    # this module may not import discovery, which imports it (no import cycles: tests/server/test_architecture.py).
    fleet_entry: Any

    def __init__(
        self,
        host: str = "127.0.0.1",
        transport: Optional[str] = None,
        *,
        port: Optional[int] = None,
        token: Optional[str] = None,
        timeout_s: float = 10.0,
        resize_images: bool = True,
        zenoh_prefix: str = "w2vla",
        zenoh_connect: Optional[Sequence[str]] = None,
        session_id: str = "",
        instruction: str = "",
        reconnect: bool = True,
        reconnect_timeout_s: Optional[float] = None,
        backoff_s: Tuple[float, float] = (0.05, 0.25),
        max_message_bytes: int = 64 << 20,
        grpc_options: Optional[Sequence[Tuple[str, Any]]] = None,
        grpc_stream: bool = True,
        on_session_recreated: Optional[Callable[[ActionChunk], Any]] = None,
        tls: Union[bool, str, None] = None,
        _transport: Optional[Transport] = None,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: expected > 0, got {timeout_s}")
        self.transport_name, self.host, self.port = parse_address(host, port, transport)
        if tls is None:
            tls = host.strip().split("://", 1)[0].lower() in TLS_SCHEMES if "://" in host else False
        self.timeout_s = float(timeout_s)
        self.resize_images = bool(resize_images)
        self.instruction = instruction
        self.reconnect = bool(reconnect)
        self.reconnect_timeout_s = float(timeout_s if reconnect_timeout_s is None else reconnect_timeout_s)
        self.backoff_s = (float(backoff_s[0]), float(backoff_s[1]))
        self.on_session_recreated = on_session_recreated
        if session_id and not SESSION_ID_RE.match(session_id):
            raise ValueError(f"session_id: expected 1-64 letters, digits, '-' or '_', got {session_id!r}")
        self._requested_sid = session_id
        self._transport = (
            _transport
            if _transport is not None
            else make_transport(
                self.transport_name,
                self.host,
                self.port,
                token=token,
                zenoh_prefix=zenoh_prefix,
                zenoh_connect=zenoh_connect,
                max_message_bytes=max_message_bytes,
                grpc_options=grpc_options,
                grpc_stream=grpc_stream,
                tls=tls,
            )
        )
        self._lock = threading.RLock()
        self._metadata: Optional[Metadata] = None
        self._session: Optional[Session] = None
        self._sid = ""  # kept across a lost session, so it is re-created under the same id
        self._step = 0
        self._closed = False
        self._down_since: Optional[float] = None
        # Counters a robot may log.
        self.sessions_recreated = 0
        self.reconnects = 0
        self.step_resyncs = 0

    def __repr__(self) -> str:
        return (
            f"W2VLAClient({self._transport.describe()}, session={self._sid or None}, step={self._step}, "
            f"timeout_s={self.timeout_s})"
        )

    # ------------------------------------------------------------------------------------------- properties
    @property
    def metadata(self) -> Metadata:
        """The served model's metadata (fetched once, with retries)."""
        md = self._metadata
        if md is None:
            with self._lock:
                if self._metadata is None:
                    m = self._retry(lambda t: self._transport.get_metadata(t), "metadata", self.timeout_s)
                    self._metadata = codec.decode_metadata(m)
                md = self._metadata
        return md

    @property
    def session_id(self) -> str:
        """The current session id ("" before the first act)."""
        return self._session.session_id if self._session is not None else ""

    @property
    def step(self) -> int:
        """The step the next observation will carry."""
        return self._step

    @property
    def transport(self) -> Transport:
        return self._transport

    # ------------------------------------------------------------------------------------------- lifecycle
    def connect(self) -> W2VLAClient:
        """Fetch the metadata and open the session now instead of on the first act (fail early at start-up)."""
        with self._lock:
            _ = self.metadata
            if self._session is None:
                self._open_session(self.timeout_s)
        return self

    def reset(self, session_id: Optional[str] = None) -> None:
        """Start a new episode: the server forgets this session's wrist history; the next step is 0.

        With `session_id` (letters, digits, '-', '_'; at most 64), the episode runs in that session instead: the
        current one is closed (best effort) and the next act opens `session_id` (or resets it, if the server
        already has it). A server started with `--seed` derives a request's noise from (seed, session id, step),
        so one id per episode (say, per evaluation layout) makes every episode's replies reproducible.
        """
        with self._lock:
            self._check_open()
            if session_id is not None and not SESSION_ID_RE.match(session_id):
                raise ValueError(
                    "session_id: expected 1-64 letters, digits, '-' or '_' (or None: keep the current session), "
                    f"got {session_id!r}"
                )
            if session_id is not None and session_id != self._sid:
                if self._session is not None:
                    try:
                        self._transport.close_session(self._sid, min(self.timeout_s, 2.0))
                    except errors.W2VLAError as e:
                        log.debug("reset: closing session %s failed: %s", self._sid, e)
                self._requested_sid, self._sid, self._session, self._step = session_id, "", None, 0
                return
            if self._session is None:
                self._step = 0
                return
            try:
                s = self._retry(lambda t: self._transport.reset_session(self._sid, t), "reset", self.timeout_s)
                self._session = codec.decode_session(s)
                self._step = self._session.next_step
            except errors.SessionError:
                log.warning("reset: the server no longer knows session %s; a new one opens on the next act", self._sid)
                self._session = None
                self._step = 0

    def close(self) -> None:
        """Close the session on the server (best effort, short deadline) and the connection. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._session is not None:
                    self._transport.close_session(self._sid, min(self.timeout_s, 2.0))
            except errors.W2VLAError as e:
                log.debug("close: the session could not be closed on the server (%s)", e)
            finally:
                self._session = None
                self._transport.close()

    def __enter__(self) -> W2VLAClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise errors.ServerUnavailableError("the client is closed")

    # ------------------------------------------------------------------------------------------- act
    def act(
        self,
        obs: ObservationLike,
        *,
        timeout_s: Optional[float] = None,
        reconnect_timeout_s: Optional[float] = None,
    ) -> ActionChunk:
        """One observation in, one action chunk out (`chunk.actions[i]` is for step `chunk.start_step + i`).

        `obs` is an `Observation` or a dict `{"images": {view: (H, W, 3) uint8}, "state": (S,), "prompt": str}`
        (also "instruction", and for stateless mode "wrist_history"). The session id and step are the client's.
        `reconnect_timeout_s` bounds the retrying of this call (default: the client's): a control loop that would
        rather send a fresh observation than wait with an old one passes a short one (`RealtimeController` does).
        """
        t = self.timeout_s if timeout_s is None else float(timeout_s)
        budget = self.reconnect_timeout_s if reconnect_timeout_s is None else float(reconnect_timeout_s)
        with self._lock:
            self._check_open()
            o = self._prepare(obs)
            enc = codec.encode_observation_parts(o)  # tensors encoded once, the images never copied before sending
            msg = enc.header  # session, step and RTC are set on the header per attempt
            if not o.instruction and self.instruction:
                msg.instruction = self.instruction
            if not o.timestamp:
                msg.timestamp = time.time()
            tr = self._transport

            def call(tt: float) -> pb.ActionChunk:
                return tr.act(enc, tt)

            if o.stateless:  # nothing kept on the server: no session, the observation's own step
                return self._finish(self._retry(call, "act", t, budget), False)
            recreated = resynced = False
            for _ in range(4):
                if self._session is None:
                    self._open_session(t, budget)
                msg.session_id = self._sid
                msg.step = self._step
                try:
                    m = self._retry(call, "act", t, budget)
                except errors.StepOrderError as e:
                    if e.field == "step" and e.expected.lstrip("-").isdigit() and not resynced:
                        log.warning(
                            "step out of order (sent %d, the server expects %s): resynchronizing",
                            self._step,
                            e.expected,
                        )
                        self._step = int(e.expected)
                        self.step_resyncs += 1
                        resynced = True
                        continue
                    if e.field.startswith("rtc") and msg.HasField("rtc"):
                        log.info("the server holds no chunk for this RTC request (%s); sending it unguided", e)
                        msg.ClearField("rtc")
                        continue
                    raise
                except errors.SessionError as e:  # unknown / expired / closed: the server lost it (restart)
                    if recreated:
                        raise
                    log.warning(
                        "session %s is gone on the server (%s); re-creating it, steps restart at 0",
                        self._sid,
                        e.message,
                    )
                    self._session = None
                    recreated = True
                    msg.ClearField("rtc")  # the new session holds no previous chunk to guide toward
                    continue
                self._step = int(msg.step) + 1
                return self._finish(m, recreated)
            raise errors.SessionError(
                f"act: could not get a step accepted in session {self._sid!r}", session_id=self._sid
            )

    def _finish(self, m: pb.ActionChunk, recreated: bool) -> ActionChunk:
        chunk = codec.decode_chunk(m, writable=True)  # the actions a copy, writable, owned by the caller
        if recreated or chunk.session_recreated:
            self.sessions_recreated += 1
            if not recreated:
                log.warning(
                    "the server re-created session %s (restart or eviction): its history started over", chunk.session_id
                )
            chunk = replace(chunk, session_recreated=True)
            cb = self.on_session_recreated
            if cb is not None:
                cb(chunk)
        return chunk

    def _open_session(self, timeout_s: float, reconnect_timeout_s: Optional[float] = None) -> None:
        sid = self._sid or self._requested_sid
        s = codec.decode_session(
            self._retry(
                lambda t: self._transport.create_session(sid, t), "create session", timeout_s, reconnect_timeout_s
            )
        )
        self._session = s
        self._sid = s.session_id
        self._step = s.next_step
        log.debug("session %s opened at step %d", s.session_id, s.next_step)

    def _prepare(self, obs: ObservationLike) -> Observation:
        o = obs if isinstance(obs, Observation) else codec.observation_from_dict(obs)
        if self.resize_images:
            o = self._resize(o)
        return o

    def _resize(self, o: Observation) -> Observation:
        md = self.metadata
        main, wrist = set(md.main_views), set(md.wrist_views)

        def target(view: str) -> int:
            # A wrist view feeds the wrist encoder at wrist_image_size, and the VLM too at image_size when the
            # model's VLM sees the wrist (Metadata does not say): send it at the larger of the two, never smaller
            # than a size the server uses it at.
            if view in wrist and view not in main:
                if md.vlm_views and view not in md.vlm_views:
                    return int(md.wrist_image_size)
                return max(int(md.wrist_image_size), int(md.image_size))
            if view in main and view not in wrist:
                return int(md.image_size)
            return 0  # unknown (the server names it in its error): left alone

        images, changed = dict(o.images), False
        for v, img in o.images.items():
            a = np.asarray(img)
            size = target(v)
            if a.ndim == 3 and a.dtype == np.uint8 and needs_resize(a, size):
                images[v] = resize_uint8(a, size)
                changed = True
        hist = dict(o.wrist_history)
        for v, clip in o.wrist_history.items():
            a = np.asarray(clip)
            size = target(v)
            if a.ndim == 4 and a.dtype == np.uint8 and len(a) and needs_resize(a[0], size):
                hist[v] = np.stack([resize_uint8(f, size) for f in a])
                changed = True
        return replace(o, images=images, wrist_history=hist) if changed else o

    # ------------------------------------------------------------------------------------------- retries
    def _retry(
        self, call: Callable[[float], T], what: str, timeout_s: float, reconnect_timeout_s: Optional[float] = None
    ) -> T:
        """`call(deadline)`, retried with backoff while the server is unreachable, for up to reconnect_timeout_s
        (default: the client's).

        A deadline that passes is not retried (the server may have done the work; the caller decides)."""
        budget = self.reconnect_timeout_s if reconnect_timeout_s is None else reconnect_timeout_s
        budget_end = time.monotonic() + budget
        backoff = self.backoff_s[0]
        while True:
            try:
                out = call(timeout_s)
            except errors.DeadlineExceededError:
                raise
            except errors.ServerUnavailableError as e:
                now = time.monotonic()
                if self._down_since is None:
                    self._down_since = now
                    log.warning(
                        "%s: server %s unavailable (%s)%s",
                        what,
                        self._transport.describe(),
                        e.message,
                        "; retrying with backoff" if self.reconnect else "",
                    )
                if not self.reconnect or self._closed or now + backoff > budget_end:
                    raise
                time.sleep(backoff)
                backoff = min(backoff * 2.0, self.backoff_s[1])
                continue
            except errors.W2VLAError:
                self._reachable(what)  # it answered, if only with an error
                raise
            self._reachable(what)
            return out

    def _reachable(self, what: str) -> None:
        if self._down_since is not None:
            log.warning(
                "%s: server %s reachable again after %.2f s",
                what,
                self._transport.describe(),
                time.monotonic() - self._down_since,
            )
            self._down_since = None
            self.reconnects += 1
