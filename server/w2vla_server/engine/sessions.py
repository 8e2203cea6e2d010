"""Per-robot session state: wrist history rings, step ordering, the previous chunk for RTC, TTL and a cap.

    >>> import numpy as np
    >>> from w2vla_server.engine.sessions import SessionStore
    >>> store = SessionStore(wrist_views=("wrist",), history_len=4, history_stride=1, ttl_s=60, max_sessions=2)
    >>> s = store.create()
    >>> adv = store.advance(s.session_id, 0, {"wrist": np.zeros((32, 32, 3), np.uint8)})
    >>> adv.clips["wrist"].shape           # the first frame repeated, exactly as training pads an episode start
    (4, 32, 32, 3)

One `HistoryRing` (w2vla_core/data/history.py, the padding function shared with training) per wrist view per
session. `advance` is the only way frames get in: under the session's lock it checks the step (the next one, by
exactly one; a late, duplicate or gapped step raises `StepOrderError` and leaves the history untouched), checks the
RTC reference (if asked), then pushes every view and returns copies of the clips. No state is shared between
sessions; the store's own lock only guards the id -> session map.

Expiry is lazy: every store call first evicts sessions idle longer than `ttl_s` (the store is small, at most
`max_sessions`), and remembers recently evicted ids so their error says "expired" rather than "unknown".

Owners. `create(owner=...)` records who asked (the transport's key for the client: the websocket transports pass
the peer's address). With `max_sessions_per_owner` set, an owner already holding that many live sessions gets
ResourceExhaustedError (field "sessions_per_client") while everyone else can still create theirs; the empty owner
is the shared pool, bounded by `max_sessions` alone. A session closed or evicted frees its owner's slot; a
recreated (evicted) id comes back as its former owner's, under the same quota.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from w2vla_client.errors import InvalidObservationError, ResourceExhaustedError, SessionError, StepOrderError
from w2vla_client.types import SESSION_ID_RE, Session
from w2vla_core.data.history import HistoryRing

logger = logging.getLogger(__name__)

# How many evicted/closed ids are remembered for better error messages.
_TOMBSTONES = 1024


@dataclass
class _State:
    session_id: str
    rings: dict[str, HistoryRing]
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    # Step the next observation must carry.
    next_step: int = 0
    # Bumped by reset/close: a result computed for an older generation never lands in the new one.
    generation: int = 0
    # Previous chunk in normalized action space (H, A) float32, and the step it started at.
    prev_chunk: np.ndarray | None = None
    prev_start: int | None = None
    # The first observation after a recreation may carry any step.
    any_first_step: bool = False
    closed: bool = False
    # Who created it ("" = the shared pool): the key of the per-owner quota.
    owner: str = ""


@dataclass(frozen=True)
class Advance:
    """What one accepted observation gives the engine."""

    # History clip per wrist view (length, H, W, 3), oldest first; a copy (safe to use without the lock).
    clips: dict[str, np.ndarray]
    # Session generation the clip belongs to (pass it back to `set_prev_chunk`).
    generation: int
    # The previous normalized chunk (H, A) when an RTC reference was requested, else None.
    prev_chunk: np.ndarray | None
    # The session was created by this call (recreate mode).
    recreated: bool = False


class SessionStore:
    """Thread-safe map of session id -> state.

    Args:
        wrist_views: wrist view names (one ring each).
        history_len, history_stride: clip length and stride (from the model config).
        ttl_s: idle time after which a session is evicted.
        max_sessions: cap on live sessions (create beyond it raises ResourceExhaustedError).
        max_sessions_per_owner: cap on the live sessions of one non-empty owner (None: no per-owner cap).
        clock: monotonic clock in seconds (tests pass a fake one).
    """

    def __init__(
        self,
        wrist_views: tuple[str, ...],
        history_len: int,
        history_stride: int,
        ttl_s: float,
        max_sessions: int,
        clock: Callable[[], float] = time.monotonic,
        max_sessions_per_owner: int | None = None,
    ) -> None:
        if not wrist_views:
            raise ValueError("wrist_views: expected at least one wrist view, got ()")
        if max_sessions_per_owner is not None and not max_sessions_per_owner >= 1:
            raise ValueError(f"max_sessions_per_owner: expected None or >= 1, got {max_sessions_per_owner!r}")
        self.wrist_views = tuple(wrist_views)
        self.history_len = int(history_len)
        self.history_stride = int(history_stride)
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self.max_sessions_per_owner = None if max_sessions_per_owner is None else int(max_sessions_per_owner)
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[str, _State] = {}
        self._owned: Counter[str] = Counter()  # non-empty owner -> its live sessions
        self._gone: OrderedDict[str, tuple[str, str]] = OrderedDict()  # id -> ("expired" | "closed", owner)
        self.evicted_total = 0

    # ------------------------------------------------------------------------------------------- bookkeeping
    def __len__(self) -> int:
        with self._lock:
            self._evict_locked(self._clock())
            return len(self._sessions)

    def _evict_locked(self, now: float) -> None:
        dead = [sid for sid, s in self._sessions.items() if now - s.last_used > self.ttl_s]
        for sid in dead:
            st = self._sessions.pop(sid)
            st.closed = True
            self._disown(st)
            self._remember(sid, "expired", st.owner)
            self.evicted_total += 1
            logger.info("session %s expired after %.0f s idle", sid, now - st.last_used)

    def _remember(self, sid: str, why: str, owner: str) -> None:
        self._gone[sid] = (why, owner)
        self._gone.move_to_end(sid)
        while len(self._gone) > _TOMBSTONES:
            self._gone.popitem(last=False)

    def _disown(self, st: _State) -> None:
        if st.owner:
            self._owned[st.owner] -= 1
            if self._owned[st.owner] <= 0:
                del self._owned[st.owner]

    def _check_room_locked(self, owner: str, session_id: str, what: str) -> None:
        """Raise ResourceExhaustedError when `owner` holds its quota or every session is taken."""
        q = self.max_sessions_per_owner
        if owner and q is not None and self._owned[owner] >= q:
            raise ResourceExhaustedError(
                f"sessions_per_client: {what}, this client already holds {self._owned[owner]} live sessions, "
                f"at most {q} per client; close one or wait {self.ttl_s:g} s for idle ones to expire",
                field="sessions_per_client",
                expected=f"<= {q} live sessions per client",
                got=f"{self._owned[owner] + 1}",
                session_id=session_id,
            )
        if len(self._sessions) >= self.max_sessions:
            raise ResourceExhaustedError(
                f"sessions: {what}, at most {self.max_sessions} live sessions, all taken; close one or wait "
                f"{self.ttl_s:g} s for idle ones to expire",
                field="sessions",
                expected=f"<= {self.max_sessions} live sessions",
                got=f"{len(self._sessions) + 1}",
                session_id=session_id,
            )

    def _add_locked(self, sid: str, now: float, owner: str) -> _State:
        rings = {v: HistoryRing(self.history_len, self.history_stride) for v in self.wrist_views}
        st = _State(session_id=sid, rings=rings, last_used=now, owner=owner)
        self._sessions[sid] = st
        if owner:
            self._owned[owner] += 1
        self._gone.pop(sid, None)
        return st

    def _info(self, st: _State) -> Session:
        return Session(session_id=st.session_id, next_step=st.next_step, ttl_s=self.ttl_s)

    @staticmethod
    def check_id(session_id: str) -> None:
        if not isinstance(session_id, str) or not SESSION_ID_RE.match(session_id):
            shown = (
                session_id if isinstance(session_id, str) and len(session_id) <= 80 else (repr(session_id)[:80] + "...")
            )
            raise InvalidObservationError(
                f"session_id: expected 1-64 letters, digits, '-' or '_', got {shown!r}",
                field="session_id",
                expected="1-64 of [A-Za-z0-9_-]",
                got=repr(shown),
                session_id="",
            )

    def _get_locked(self, session_id: str) -> _State:
        st = self._sessions.get(session_id)
        if st is None:
            self.check_id(session_id)
            why = self._gone.get(session_id, ("", ""))[0]
            if why == "expired":
                msg = f"session {session_id!r} expired (idle longer than {self.ttl_s:g} s); create a new one"
            elif why == "closed":
                msg = f"session {session_id!r} was closed; create a new one"
            else:
                msg = f"session {session_id!r} is unknown; create it first"
            raise SessionError(
                msg, field="session_id", expected="a live session id", got=repr(session_id), session_id=session_id
            )
        return st

    # ------------------------------------------------------------------------------------------- API
    def create(self, session_id: str = "", *, owner: str = "") -> Session:
        """A new session (server-generated id when empty) of `owner` ("" = the shared pool). An existing id is
        reset (create is idempotent; it keeps its owner)."""
        if session_id:
            self.check_id(session_id)
        now = self._clock()
        with self._lock:
            self._evict_locked(now)
            if session_id and session_id in self._sessions:
                st = self._sessions[session_id]
            else:
                self._check_room_locked(owner, session_id, "cannot create a session")
                st = self._add_locked(session_id or uuid.uuid4().hex, now, owner)
                logger.info("session %s created (%d live)", st.session_id, len(self._sessions))
                return self._info(st)
        self._reset_state(st, now)
        logger.info("session %s re-created (reset)", st.session_id)
        return self._info(st)

    def reset(self, session_id: str) -> Session:
        """Forget the history and previous chunk; the next observation must carry step 0."""
        now = self._clock()
        with self._lock:
            self._evict_locked(now)
            st = self._get_locked(session_id)
        self._reset_state(st, now)
        logger.info("session %s reset", session_id)
        return self._info(st)

    @staticmethod
    def _reset_state(st: _State, now: float) -> None:
        with st.lock:
            for ring in st.rings.values():
                ring.reset()
            st.next_step = 0
            st.generation += 1
            st.prev_chunk = None
            st.prev_start = None
            st.any_first_step = False
            st.last_used = now

    def close(self, session_id: str) -> None:
        with self._lock:
            self._evict_locked(self._clock())
            st = self._get_locked(session_id)
            del self._sessions[session_id]
            self._disown(st)
            self._remember(session_id, "closed", st.owner)
        with st.lock:
            st.closed = True
            st.generation += 1
        logger.info("session %s closed", session_id)

    def get(self, session_id: str) -> Session:
        with self._lock:
            self._evict_locked(self._clock())
            return self._info(self._get_locked(session_id))

    def ids(self) -> list[str]:
        with self._lock:
            self._evict_locked(self._clock())
            return list(self._sessions)

    def owned(self, owner: str) -> int:
        """Live sessions of `owner` (of the shared pool for "")."""
        with self._lock:
            self._evict_locked(self._clock())
            if owner:
                return self._owned[owner]
            return sum(1 for s in self._sessions.values() if not s.owner)

    def advance(
        self,
        session_id: str,
        step: int,
        frames: Mapping[str, np.ndarray],
        *,
        rtc_prev_start: int | None = None,
        recreate: bool = False,
    ) -> Advance:
        """Accept the observation at `step`: push one frame per wrist view, return the clips.

        `frames` holds every wrist view at the model's wrist size (H, W, 3) uint8. With `rtc_prev_start` set, the
        session must hold a previous chunk that started at that step (else StepOrderError, nothing pushed).
        `recreate=True` creates an unknown (evicted) id afresh; its first step may be any step.
        """
        missing = [v for v in self.wrist_views if v not in frames]
        if missing:
            raise InvalidObservationError(
                f"images: expected wrist views {list(self.wrist_views)}, missing {missing}",
                field="images",
                expected=str(list(self.wrist_views)),
                got=f"missing {missing}",
                session_id=session_id,
            )
        now = self._clock()
        recreated = False
        with self._lock:
            self._evict_locked(now)
            st = self._sessions.get(session_id)
            if st is None and recreate:
                self.check_id(session_id)
                owner = self._gone.get(session_id, ("", ""))[1]  # an evicted id comes back as its owner's
                self._check_room_locked(owner, session_id, f"cannot recreate {session_id!r}")
                st = self._add_locked(session_id, now, owner)
                st.any_first_step = True
                recreated = True
                logger.info("session %s recreated for step %d (%d live)", session_id, step, len(self._sessions))
            elif st is None:
                self._get_locked(session_id)  # raises the right SessionError
            st.last_used = now  # claimed under the store lock, so eviction cannot race with this call
        with st.lock:
            if st.closed:
                raise SessionError(
                    f"session {session_id!r} was closed while this request arrived",
                    field="session_id",
                    expected="a live session id",
                    got=repr(session_id),
                    session_id=session_id,
                )
            if st.any_first_step and st.rings[self.wrist_views[0]].last_step is None:
                st.next_step = int(step)
            if step != st.next_step:
                if step < st.next_step:
                    why = "duplicate" if step == st.next_step - 1 else "late"
                    detail = (
                        f"a {why} step (the session is at step {st.next_step - 1})"
                        if st.next_step
                        else "a step before the session's first one"
                    )
                else:
                    detail = f"{step - st.next_step} missed step(s)"
                raise StepOrderError(
                    f"step: expected {st.next_step}, got {step} ({detail}); the history is unchanged",
                    field="step",
                    expected=str(st.next_step),
                    got=str(step),
                    session_id=session_id,
                )
            prev = None
            if rtc_prev_start is not None:
                if st.prev_chunk is None or st.prev_start != rtc_prev_start:
                    held = "no previous chunk" if st.prev_chunk is None else f"the chunk of step {st.prev_start}"
                    raise StepOrderError(
                        f"rtc.prev_chunk_start_step: expected {st.prev_start}, got {rtc_prev_start} (the session "
                        f"holds {held}); the history is unchanged",
                        field="rtc.prev_chunk_start_step",
                        expected="none held" if st.prev_start is None else str(st.prev_start),
                        got=str(rtc_prev_start),
                        session_id=session_id,
                    )
                prev = st.prev_chunk
            for v in self.wrist_views:
                st.rings[v].push(frames[v], step)
            clips = {v: st.rings[v].clip() for v in self.wrist_views}  # np.stack: a copy
            st.next_step = int(step) + 1
            st.any_first_step = False
            st.last_used = now
            return Advance(clips=clips, generation=st.generation, prev_chunk=prev, recreated=recreated)

    def set_prev_chunk(self, session_id: str, generation: int, start_step: int, chunk: np.ndarray) -> bool:
        """Remember the normalized chunk (H, A) that started at `start_step`; ignored after a reset/close."""
        with self._lock:
            st = self._sessions.get(session_id)
        if st is None:
            return False
        with st.lock:
            if st.generation != generation or st.closed:
                return False
            if st.prev_start is not None and start_step < st.prev_start:
                return False
            st.prev_chunk = np.array(chunk, dtype=np.float32, copy=True)
            st.prev_start = int(start_step)
            return True
