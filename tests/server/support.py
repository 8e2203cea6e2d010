"""What the server tests share (fixtures that use these are in conftest.py):

- `FakeEngine`: a small, deterministic FAKE engine implementing `w2vla_server.engine.api.EngineAPI`, used by the
  transport tests (HTTP, Zenoh, openpi and StarVLA websockets); test_fake_engine.py pins its own behaviour;
- `make_obs`: an observation for it; `StarVLAStyleClient`: what the official W2-VLA client does on the wire;
- `REAL_TOKEN`, `ATOL`, `assert_matches_reference`: for the tests against the real tiny engine (conftest's `real`).

The fake
 raises the contract errors the real engine raises (missing/unknown view, wrong dtype/shape, NaN state, unknown
session, out-of-order step, too many sessions, not ready), keeps a per-session wrist history, and returns chunks
whose columns are functions of the observation and of that session's own history, so a transport test can check
that its bytes reached the engine intact and that sessions never mix:

    col 0: mean of the main view / 255        col 4: state[0] (0 without state)
    col 1: mean of the current wrist frame/255 col 5: len(instruction)
    (means over every 8th pixel row and column, so the fake costs ~0 compute at 224x224)
    col 2: mean of the session's wrist history (last `history_len` current-wrist means, padded at the start)
    col 3: the observation's step             col 6: row index h
"""

from __future__ import annotations

import asyncio
import re
import threading
import time
import uuid
from collections import deque
from concurrent.futures import CancelledError, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from w2vla_client import errors
from w2vla_client.types import ActionChunk, Metadata, Observation, Session, StageTimings

_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _mean(im: np.ndarray) -> float:
    """Mean / 255 over a strided subsample: ~0 compute even at 224x224 (tests send uniform frames)."""
    return float(im[::8, ::8].mean()) / 255.0


class FakeEngine:
    def __init__(
        self,
        *,
        ready: bool = True,
        image_size: int = 32,
        state_dim: int = 8,
        action_dim: int = 7,
        horizon: int = 8,
        history_len: int = 4,
        max_sessions: int = 64,
        delay_s: float = 0.0,
        main_views=("main",),
        wrist_views=("wrist",),
    ) -> None:
        assert action_dim >= 7
        self._md = Metadata(
            model_id="fake-engine",
            action_dim=action_dim,
            action_horizon=horizon,
            control_hz=10.0,
            image_size=image_size,
            wrist_image_size=image_size,
            main_views=tuple(main_views),
            wrist_views=tuple(wrist_views),
            required_views=tuple(main_views) + tuple(wrist_views),
            history_len=history_len,
            history_stride=1,
            state_dim=state_dim,
            server_version="fake",
            session_ttl_s=60.0,
            max_sessions=max_sessions,
        )
        self._ready = ready
        self.delay_s = delay_s
        self.fail_with: BaseException | None = None  # raised by act (simulates an engine bug)
        self._sessions: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(16, thread_name_prefix="fake-engine")
        self.requests = 0
        self.last_obs: Observation | None = None
        self.acts_started = 0
        self._listeners: list = []
        self.edge_errors: dict[str, int] = {}

    # ------------------------------------------------------------------ EngineAPI
    @property
    def metadata(self) -> Metadata:
        return self._md

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def state(self) -> str:
        return "ready" if self._ready else "warming"

    @property
    def checkpoint_extra(self) -> dict:
        return {}

    @property
    def live_sessions(self) -> int:
        return self.n_sessions

    def set_ready(self, ready: bool) -> None:
        self._ready = ready
        for fn in self._listeners:
            fn(ready)

    def add_state_listener(self, fn) -> None:
        self._listeners.append(fn)
        fn(self._ready)

    def count_error(self, code: str) -> None:
        self.edge_errors[code] = self.edge_errors.get(code, 0) + 1

    def check_ready(self) -> None:
        if not self._ready:
            raise errors.ServerUnavailableError(
                "server is warming up", field="server", expected="ready", got="warming up"
            )

    def create_session(self, session_id: str = "", *, owner: str = "") -> Session:
        sid = session_id or uuid.uuid4().hex[:12]
        if not _ID.match(sid):
            raise errors.InvalidObservationError(
                f"session_id: expected letters, digits, '-', '_' (1-64), got {sid!r}",
                field="session_id",
                expected="[A-Za-z0-9_-]{1,64}",
                got=repr(sid),
            )
        with self._lock:
            if sid not in self._sessions and len(self._sessions) >= self._md.max_sessions:
                raise errors.ResourceExhaustedError(
                    f"too many sessions ({self._md.max_sessions})",
                    field="sessions",
                    expected=f"<= {self._md.max_sessions}",
                    got=str(len(self._sessions) + 1),
                )
            self._sessions[sid] = {"next": 0, "hist": deque(maxlen=self._md.history_len), "first": None}
        return Session(session_id=sid, next_step=0, ttl_s=self._md.session_ttl_s)

    def reset_session(self, session_id: str) -> Session:
        with self._lock:
            self._get(session_id)
            self._sessions[session_id] = {"next": 0, "hist": deque(maxlen=self._md.history_len), "first": None}
        return Session(session_id=session_id, next_step=0, ttl_s=self._md.session_ttl_s)

    def close_session(self, session_id: str) -> None:
        with self._lock:
            self._get(session_id)
            del self._sessions[session_id]

    def act(self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False) -> ActionChunk:
        t0 = time.perf_counter()
        self.acts_started += 1
        self.check_ready()
        if self.fail_with is not None:
            raise self.fail_with
        self._validate(obs)
        if self.delay_s:
            time.sleep(self.delay_s)
        md = self._md
        wrist = md.wrist_views[0]
        cur_wrist = _mean(obs.images[wrist])
        with self._lock:
            if obs.stateless:
                h = obs.wrist_history.get(wrist)
                hist = [_mean(f) for f in h] if h is not None and len(h) else [cur_wrist]
            else:
                s = self._get(obs.session_id)
                if obs.step != s["next"]:
                    raise errors.StepOrderError(
                        f"step: expected {s['next']}, got {obs.step}",
                        field="step",
                        expected=str(s["next"]),
                        got=str(obs.step),
                        session_id=obs.session_id,
                    )
                s["next"] += 1
                if s["first"] is None:
                    s["first"] = cur_wrist
                s["hist"].append(cur_wrist)
                hist = list(s["hist"])
            hist = [hist[0]] * (md.history_len - len(hist)) + hist
            self.requests += 1
            self.last_obs = obs
        a = np.zeros((md.action_horizon, md.action_dim), np.float32)
        a[:, 0] = _mean(obs.images[md.main_views[0]]) if md.main_views else 0.0
        a[:, 1] = cur_wrist
        a[:, 2] = float(np.mean(hist))
        a[:, 3] = obs.step
        a[:, 4] = float(obs.state[0]) if obs.state is not None and len(obs.state) else 0.0
        a[:, 5] = len(obs.instruction)
        a[:, 6] = np.arange(md.action_horizon)
        ms = (time.perf_counter() - t0) * 1e3
        return ActionChunk(
            actions=a,
            start_step=obs.step,
            timings=StageTimings(total_ms=ms, batch_size=1),
            server_time=time.time(),
            session_id=obs.session_id,
            request_id=uuid.uuid4().hex[:12],
        )

    async def act_async(
        self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False
    ) -> ActionChunk:
        if self.delay_s:
            return await asyncio.get_running_loop().run_in_executor(self._pool, self.act, obs, timeout_s)
        return self.act(obs, timeout_s)  # ~0 compute: no thread hop, so benchmarks see the transport alone

    def submit(self, obs: Observation, request_id: str | None = None, *, normalized: bool = False):
        return self._pool.submit(self.act, obs)

    def result(self, fut, timeout_s: float | None = None) -> ActionChunk:
        try:
            return fut.result(timeout_s)
        except FutureTimeout:
            fut.cancel()
            raise errors.DeadlineExceededError(f"no chunk within {timeout_s} s") from None
        except CancelledError:
            raise errors.ServerUnavailableError("the request was cancelled") from None

    def cancel(self, fut) -> bool:
        return fut.cancel()

    def unnormalize_actions(self, normalized: np.ndarray) -> np.ndarray:
        return np.array(normalized, dtype=np.float32)  # the fake has no action statistics: both spaces agree

    def metrics_text(self) -> str:
        return (
            "# HELP w2vla_fake_requests_total Chunks computed.\n# TYPE w2vla_fake_requests_total counter\n"
            f"w2vla_fake_requests_total {self.requests}\n"
        )

    # ------------------------------------------------------------------ helpers
    def reset_all(self) -> None:
        """Back to a fresh, ready engine (tests share one server per module)."""
        with self._lock:
            self._sessions.clear()
        self._ready, self.fail_with, self.delay_s, self.last_obs = True, None, 0.0, None

    def session_next_step(self, session_id: str) -> int:
        with self._lock:
            return self._get(session_id)["next"]

    def has_session(self, session_id: str) -> bool:
        with self._lock:
            return session_id in self._sessions

    @property
    def n_sessions(self) -> int:
        with self._lock:
            return len(self._sessions)

    def _get(self, sid: str) -> dict:
        s = self._sessions.get(sid)
        if s is None:
            raise errors.SessionError(
                f"session {sid!r} not found (unknown, expired or closed)",
                field="session_id",
                expected="an open session",
                got=repr(sid),
                session_id=sid,
            )
        return s

    def _validate(self, obs: Observation) -> None:
        md = self._md
        size = md.image_size
        for v in md.required_views:
            if v not in obs.images:
                raise errors.InvalidObservationError(
                    f"images[{v!r}]: expected a ({size}, {size}, 3) uint8 frame, got nothing",
                    field=f"images[{v!r}]",
                    expected=f"({size}, {size}, 3) uint8",
                    got="missing",
                )
        for k, im in obs.images.items():
            f = f"images[{k!r}]"
            if k not in md.required_views:
                raise errors.InvalidObservationError(
                    f"{f}: unknown view; expected one of {list(md.required_views)}",
                    field=f,
                    expected=str(list(md.required_views)),
                    got=repr(k),
                )
            if im.dtype != np.uint8:
                raise errors.InvalidObservationError(
                    f"{f}: expected dtype uint8, got {im.dtype}", field=f, expected="uint8", got=str(im.dtype)
                )
            if im.shape != (size, size, 3):
                raise errors.InvalidObservationError(
                    f"{f}: expected shape ({size}, {size}, 3), got {im.shape}",
                    field=f,
                    expected=str((size, size, 3)),
                    got=str(im.shape),
                )
        if md.state_dim:
            if obs.state is None:
                raise errors.InvalidObservationError(
                    f"state: expected ({md.state_dim},) float32, got nothing",
                    field="state",
                    expected=f"({md.state_dim},) float32",
                    got="missing",
                )
            st = np.asarray(obs.state)
            if st.shape != (md.state_dim,) or st.dtype.kind != "f":
                raise errors.InvalidObservationError(
                    f"state: expected ({md.state_dim},) float, got {st.shape} {st.dtype}",
                    field="state",
                    expected=f"({md.state_dim},) float",
                    got=f"{st.shape} {st.dtype}",
                )
            if not np.isfinite(st).all():
                i = int(np.flatnonzero(~np.isfinite(st))[0])
                raise errors.InvalidObservationError(
                    f"state: expected finite values, got {st[i]} at index {i}",
                    field="state",
                    expected="finite values",
                    got=f"{st[i]} at [{i}]",
                )
        if not isinstance(obs.instruction, str):
            raise errors.InvalidObservationError(
                "instruction: expected text", field="instruction", expected="str", got=type(obs.instruction).__name__
            )
        if not obs.stateless and not obs.session_id:
            raise errors.InvalidObservationError(
                "session_id: expected a session id (or stateless=true)",
                field="session_id",
                expected="a session id",
                got="''",
            )


def make_obs(
    engine: FakeEngine,
    session_id: str = "",
    step: int = 0,
    main: int = 10,
    wrist: int = 20,
    state0: float = 0.5,
    instruction: str = "pick",
    **kw,
) -> Observation:
    md = engine.metadata
    s = md.image_size
    images = {v: np.full((s, s, 3), main, np.uint8) for v in md.main_views}
    images.update({v: np.full((s, s, 3), wrist, np.uint8) for v in md.wrist_views})
    state = np.zeros(md.state_dim, np.float32)
    if md.state_dim:
        state[0] = state0
    return Observation(
        images=images,
        instruction=instruction,
        state=state if md.state_dim else None,
        session_id=session_id,
        step=step,
        **kw,
    )


# ----------------------------------------------------------------------------------------------- real engine
REAL_TOKEN = "real-token"
REAL_TRANSPORTS = ("http", "zenoh", "openpi", "starvla")
ATOL = 1e-4


def run_robots(robot, n: int = 8, timeout_s: float = 60.0) -> None:
    """Run ``robot(k)`` for k in 0..n-1 on n threads and fail naming every robot that raised or did not finish: an
    exception in a plain ``threading.Thread`` only warns, so a test that joins its threads would pass without it."""
    errors: dict[int, str] = {}
    done: set[int] = set()

    def body(k: int) -> None:
        try:
            robot(k)
        except BaseException as e:  # noqa: BLE001 - reported below, with the robot's number
            errors[k] = repr(e)
        else:
            done.add(k)

    threads = [threading.Thread(target=body, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
    assert not errors, f"robots raised: {errors}"
    assert done == set(range(n)), f"robots that did not finish within {timeout_s:g} s: {sorted(set(range(n)) - done)}"


def assert_matches_reference(testing, engine, observations, actions) -> None:
    """`actions` equal in-process inference on `observations` (the session's own frames, seeded noise)."""
    ref = testing.reference_chunk(engine, observations)
    np.testing.assert_allclose(actions, ref, atol=ATOL, rtol=0)


# ----------------------------------------------------------------------------------------------- StarVLA wire
STARVLA_TOKEN = "sv-token"


class StarVLAStyleClient:
    """What the official `WebsocketClientPolicy` does on the wire: compression off, no size cap, `Api-Key` header,
    metadata on connect, `predict_action(dict) -> dict` with msgpack-numpy both ways."""

    def __init__(self, port: int, api_key: str | None = STARVLA_TOKEN) -> None:
        from websockets.sync.client import connect

        from w2vla_server.transports.openpi_ws import packer, unpackb

        self._unpackb = unpackb
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            compression=None,
            max_size=None,
            proxy=None,
            additional_headers=headers,
            open_timeout=5,
        )
        self.metadata = self._unpackb(self.ws.recv())
        self.pk = packer()

    def predict_action(self, query: dict) -> dict:
        self.ws.send(self.pk.pack(query))
        r = self.ws.recv()
        if isinstance(r, str):
            raise RuntimeError(f"Error in inference server:\n{r}")  # noqa: TRY004 - as the official client
        return self._unpackb(r)

    def close(self) -> None:
        self.ws.close()
