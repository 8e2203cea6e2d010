"""The real-time chunk controller: the robot's control loop never waits on the network.

    >>> from w2vla_client import RealtimeController, W2VLAClient       # doctest: +SKIP
    >>> client = W2VLAClient("127.0.0.1:50051")                        # doctest: +SKIP
    >>> ctrl = RealtimeController(client, control_hz=500, get_observation=robot.observe,
    ...                           send_action=robot.command, step_dims=[6])   # doctest: +SKIP
    >>> with ctrl:                                                     # doctest: +SKIP
    ...     time.sleep(10.0)                                           # the loop runs on its own thread
    >>> ctrl.stats()                                                   # doctest: +SKIP

Two threads meet at two pointer swaps under one short lock:

* The **request thread** owns all network I/O. Chunks live on one grid of policy steps (`policy_hz`, from the
  server's metadata): a chunk computed from the observation taken at grid step k has its action i at step k + i.
  After each chunk arrives it picks the step of the next observation as late as the measured delay allows (so the
  next chunk lands, and its crossfade ends, before the current chunk runs out), sleeps until that step's time,
  takes the observation, calls `policy.act` (blocking, on this thread only), and hands the chunk over.
* The **control side** (the push loop thread at `control_hz`, or the robot's own loop through `action_at(t)` /
  `step()`) only reads the current chunk, switches to a newer one when it is there, interpolates to the control
  rate and blends the switch. Nothing on this side can block on I/O.

Switching: `blend="crossfade"` fades from the old chunk to the new one over `crossfade_steps` policy steps;
`blend="rtc"` also sends `RTCRequest(d, s, prev_chunk_start_step)` so the server guides the new chunk's first d
actions onto the old plan (Real-Time Chunking: Black, Galliker, Levine 2025, arXiv 2506.07339); `blend="none"`
switches at once. The delay estimate that sets d and the request time is a decaying maximum over a sliding window
of recent delays: a spike is honoured at once and forgotten over a few requests (LeRobot's RTC tracker is a
running max that never forgets).

Slowing down (`min_speed` < 1; default 1, never): when the measured delay is too long for one request in flight to
keep up at full speed (an 8-action chunk at 80 Hz covers 100 ms; at an 80 ms round trip a new chunk arrives with
almost all its actions past), the chunks are played more slowly, on a progress clock counted in policy steps of
playback: at the fastest sustainable speed, `(H - 1) / (2 D - 1 + margin)` (D the delay estimate and the margin
`request_margin_s`, in policy steps), and slower still, down to `min_speed`, while a reply is overdue and the
actions left would run out before it. A chunk's action i plays at the progress its observation was taken at plus i,
so a new chunk goes on from the index the robot's playback covered during its delay (at full speed: the steps of
the delay). `rate_dims` are dims that command a rate (a displacement per step): they are scaled by the speed, so
a slowed chunk covers the same path. Stats: `slowed_ticks`, `min_speed_played`, `speed`.

Interpolation is linear per dimension, except `step_dims` (grippers): those hold each action for its whole step
and switch to the new chunk at once, never ramp. A switch that comes while an earlier one is still blending fades
from what was being sent (the blend), not from the older chunk alone.

The hold policy: when the current chunk has run out and no newer one has come (starvation: a slow reply, a
server restart, a network stall), every tick sends the last action sent, unchanged (or `safe_action`, if
given), and is counted (`starved_ticks`); `rate_dims` are held at 0 (standing still) rather than repeated. With
`min_speed` < 1 or `rate_dims`, a hold also pauses playback (speed 0), so the next chunk goes on from where the
robot stopped, not past actions it never executed. Control resumes with the first chunk that still has actions ahead: it
fades from the held action to the new chunk over `resume_steps` policy steps (in every blend mode; RTC cannot
guide a chunk onto a held pose), so the robot never jumps. A chunk that arrives with all its actions already past
is not played (counted in `stale_chunks`); the hold goes on until a fresh one comes.

Faults: requests that fail are retried with backoff (`retry_backoff_s`), each retry with a fresh observation.
A policy whose `act` takes `reconnect_timeout_s` (`W2VLAClient`) is asked to retry an unreachable server only as
long as its reply could still be played (`request_retry_s`; default one chunk's length less the delay estimate),
so a request does not carry an observation too old for its chunk to be of use. The first failure, a still-failing line every
`FAILURE_LOG_INTERVAL_S`, and the recovery are logged (warnings, on the request thread).

Time comes from an injected clock (`clock=`): an object with `now()` and `sleep_until(t, stop)`. The default,
`WallClock`, is `time.monotonic`. `SimClock` is a simulated clock for simulators slower (or faster) than real
time: its time moves only when the simulation loop calls `advance()`, and `advance()` returns only once the
controller's request thread has finished reacting to the new time (taken its observation, made its request) and
sleeps again, so every delay is measured and compensated in simulated time, whatever the wall time it cost.
(`w2vla_sim.eval` uses it and maps the server's wall-time latency onto simulated time; see that module.)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from typing import (
    Any,
    Callable,
    Deque,
    Dict,
    List,
    Mapping,
    Optional,
    Protocol,
    Sequence,
    Tuple,
    Union,
    cast,
    overload,
)

import numpy as np

from w2vla_client import errors
from w2vla_client.types import ActionChunk, Metadata, Observation, RTCRequest

log = logging.getLogger("w2vla_client.controller")

BLEND_MODES = ("crossfade", "rtc", "none")
INTERPOLATIONS = ("linear", "step")


class Policy(Protocol):
    """What the controller needs: `W2VLAClient` is one; a test's in-process fake is another."""

    @property
    def metadata(self) -> Metadata: ...

    def act(self, obs: Any) -> ActionChunk: ...


# ----------------------------------------------------------------------------------------------- delay estimate
class DelayEstimator:
    """A decaying maximum over the last `window` delays: `max_i delay_i * decay**age_i` (age 0 = newest).

    >>> est = DelayEstimator(window=8, decay=0.5, initial_s=0.1)
    >>> est.estimate()
    0.1
    >>> for d in (0.05, 0.4, 0.05, 0.05, 0.05, 0.05):
    ...     est.add(d)
    >>> round(est.estimate(), 4)   # the 0.4 spike, four samples old, weighs 0.4 * 0.5**4 = 0.025 < 0.05
    0.05
    """

    def __init__(self, window: int = 16, decay: float = 0.85, initial_s: float = 0.1) -> None:
        if window < 1:
            raise ValueError(f"window: expected >= 1, got {window}")
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"decay: expected in (0, 1], got {decay}")
        self.window = int(window)
        self.decay = float(decay)
        self.initial_s = float(initial_s)
        self._samples: Deque[float] = deque(maxlen=self.window)
        self._weights = decay ** np.arange(self.window)

    def add(self, delay_s: float) -> None:
        self._samples.appendleft(float(delay_s))

    def estimate(self) -> float:
        if not self._samples:
            return self.initial_s
        s = np.fromiter(self._samples, dtype=np.float64, count=len(self._samples))
        return float(np.max(s * self._weights[: len(s)]))

    def __len__(self) -> int:
        return len(self._samples)


# ----------------------------------------------------------------------------------------------- one chunk on the grid
class TimedChunk:
    """A chunk placed in time: action i at `t0 + i / hz`; `value(t)` interpolates it per dimension.

    Linear dims ramp between neighbouring actions; step dims (a boolean mask) hold action i over [i, i + 1).
    Before t0 it gives action 0, after the last action it holds the last one (`exhausted(t)` says so).
    """

    __slots__ = (
        "_dz",
        "actions",
        "horizon",
        "hz",
        "k0",
        "max_step_change",
        "p0",
        "request_id",
        "session_recreated",
        "start_step",
        "t0",
        "t_arrival",
    )

    def __init__(
        self,
        actions: np.ndarray,
        t0: float,
        hz: float,
        step_mask: np.ndarray,
        k0: int = 0,
        start_step: int = 0,
        t_arrival: float = 0.0,
        request_id: str = "",
        session_recreated: bool = False,
        p0: Optional[float] = None,
    ) -> None:
        a = np.array(actions, dtype=np.float64)  # a private copy: the wire array is read-only
        assert a.ndim == 2 and a.shape[0] >= 1, a.shape  # (H, A)
        self.actions = a
        dz = np.diff(a, axis=0)  # (H-1, A)
        dz[:, step_mask] = 0.0
        self._dz = dz
        self.t0 = float(t0)
        self.hz = float(hz)
        self.horizon = int(a.shape[0])
        self.k0 = int(k0)
        # Playback position of action 0 (the controller's progress clock, in policy steps; see `at`).
        self.p0 = float(k0) if p0 is None else float(p0)
        self.start_step = int(start_step)
        self.t_arrival = float(t_arrival)
        self.request_id = request_id
        self.session_recreated = session_recreated
        lin = ~step_mask
        self.max_step_change = float(np.max(np.abs(dz[:, lin]))) if dz.size and lin.any() else 0.0

    @property
    def t_end(self) -> float:
        """Time of the last action."""
        return self.t0 + (self.horizon - 1) / self.hz

    def exhausted(self, t: float) -> bool:
        return t > self.t_end + 1e-9

    def value(self, t: float) -> np.ndarray:
        """The action at time `t`, played at full speed from `t0`."""
        return self.at((t - self.t0) * self.hz)

    def at(self, x: float) -> np.ndarray:
        """The action at fractional index `x` (0 = action 0; the controller's progress clock less `p0`)."""
        # numpy types an array's row as Any: each result is annotated where it is made
        if x <= 0.0:
            first: np.ndarray = self.actions[0].copy()
            return first
        i = int(x + 1e-9)  # a time on the grid belongs to its step despite rounding
        if i >= self.horizon - 1:
            last: np.ndarray = self.actions[-1].copy()
            return last
        out: np.ndarray = self.actions[i] + (x - i) * self._dz[i]
        return out


def _blended(
    new: Callable[[float], np.ndarray],
    old: Callable[[float], np.ndarray],
    t0: float,
    cf_s: float,
    lin_f: np.ndarray,
) -> Callable[[float], np.ndarray]:
    """What `action_at` sends during a blend window: `new` faded in over `old` from t0 for cf_s (linear dims)."""

    def value(t: float) -> np.ndarray:
        out = new(t)
        if t < t0 + cf_s:
            w = (t - t0) / cf_s
            out = out + (1.0 - w) * (old(t) - out) * lin_f
        return out

    return value


def _takes(fn: Callable[..., Any], name: str) -> bool:
    """Whether `fn` has a parameter called `name`."""
    import inspect

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _step_mask(action_dim: int, interpolation: Union[str, Sequence[str]], step_dims: Sequence[int]) -> np.ndarray:
    if isinstance(interpolation, str):
        kinds = [interpolation] * action_dim
    else:
        kinds = list(interpolation)
        if len(kinds) != action_dim:
            raise ValueError(f"interpolation: expected {action_dim} entries (one per action dim), got {len(kinds)}")
    bad = [k for k in kinds if k not in INTERPOLATIONS]
    if bad:
        raise ValueError(f"interpolation: expected each of {INTERPOLATIONS}, got {bad[0]!r}")
    mask = np.array([k == "step" for k in kinds], dtype=bool)
    for d in step_dims:
        if not -action_dim <= int(d) < action_dim:
            raise ValueError(f"step_dims: dim {d} out of range for action_dim {action_dim}")
        mask[int(d)] = True
    return mask


# ----------------------------------------------------------------------------------------------- stats
def _pct(values: Union[Sequence[float], np.ndarray], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else float("nan")


@dataclass(frozen=True)
class ControllerStats:
    """A snapshot of the controller's counters (milliseconds where the name says so)."""

    ticks: int = 0
    # Ticks on which the current chunk had run out and no newer chunk had come (the last/safe action was held).
    starved_ticks: int = 0
    # Times the controller went from fed to starved.
    starvation_events: int = 0
    chunks_received: int = 0
    # Switches from one chunk to a newer one (the first chunk of a run is not one).
    chunk_switches: int = 0
    request_errors: int = 0
    last_error: str = ""
    # Chunks the server made for a re-created session (server restart or eviction).
    sessions_recreated: int = 0
    # Chunks that arrived with all their actions already past: not played (the hold goes on), counted.
    stale_chunks: int = 0
    # Ticks played below full speed (`min_speed` < 1: the delay exceeded what a chunk covers at full speed).
    slowed_ticks: int = 0
    # The lowest playback speed used so far (1.0: never slowed) and the speed of the latest tick.
    min_speed_played: float = 1.0
    speed: float = 1.0
    # Duration of policy.act, over the recent window (the first request, often a warm-up, is in first_latency_ms).
    latency_p50_ms: float = float("nan")
    latency_p90_ms: float = float("nan")
    latency_p99_ms: float = float("nan")
    latency_max_ms: float = float("nan")
    first_latency_ms: float = float("nan")
    # Current delay estimate (observation time -> chunk in hand) and the d it gives, in policy steps.
    delay_estimate_ms: float = float("nan")
    delay_steps: int = 0
    # Largest tick-to-tick change of the sent action (linear dims, max-abs) during a switch window.
    max_switch_jump: float = 0.0
    # Largest gap between the new and the old chunk at the moment of a switch (before blending).
    max_switch_gap: float = 0.0
    # Largest step-to-step change inside any chunk received (linear dims): the reference for smoothness.
    max_intra_chunk_step: float = 0.0
    # Recent per-switch values, oldest first.
    switch_jumps: Tuple[float, ...] = ()
    switch_gaps: Tuple[float, ...] = ()
    # Push loop only: how late each tick woke (p50/p99/max) and the longest tick body (interpolate + send).
    tick_jitter_p50_ms: float = float("nan")
    tick_jitter_p99_ms: float = float("nan")
    tick_jitter_max_ms: float = float("nan")
    max_tick_compute_ms: float = float("nan")
    # Push loop only: ticks dropped because the loop woke more than one period late.
    overruns: int = 0
    # How late the request thread woke for a planned observation (CPU starvation of that thread shows here).
    max_request_wake_late_ms: float = 0.0

    def as_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["switch_jumps"] = list(self.switch_jumps)
        d["switch_gaps"] = list(self.switch_gaps)
        return d


# ----------------------------------------------------------------------------------------------- clocks
class Clock(Protocol):
    """What the controller reads time from and sleeps on (seconds; monotonic)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float, stop: Optional[threading.Event] = None) -> bool:
        """Return once time `t` has come (at once if it has); True if `stop` was set instead (or meanwhile)."""
        ...


class WallClock:
    """Real time: `now()` is `time.monotonic()` (or the given function); `sleep_until` waits on `stop`."""

    def __init__(self, now: Callable[[], float] = time.monotonic, sleep: Callable[[float], Any] = time.sleep) -> None:
        self._now = now
        self.sleep = sleep

    def now(self) -> float:
        return self._now()

    def sleep_until(self, t: float, stop: Optional[threading.Event] = None) -> bool:
        rem = t - self._now()
        if rem > 0:
            if stop is not None:
                return stop.wait(rem)
            self.sleep(rem)
        return bool(stop is not None and stop.is_set())


class SimClock:
    """Simulated time for a lockstep simulation: `now() = tick / hz`, and time moves only in `advance()`.

        >>> clock = SimClock(hz=80.0)
        >>> clock.now(), clock.advance(4), clock.now()
        (0.0, None, 0.05)

    Threads that follow it (the controller attaches its request thread: `attach(thread)`) sleep in
    `sleep_until(t)` until the simulation has advanced to `t`. `advance()` (and `wait_idle()`) returns only once
    every attached, live thread is asleep again with a deadline still ahead, so the simulation's next step sees
    everything those threads did in reaction to the new time (an observation taken, a request sent and its reply
    handled), however long that took in wall time. Sleeping threads poll `stop` every `poll_s` wall seconds (an
    `Event` cannot notify this clock's condition); `close()` wakes every sleeper for good (`sleep_until` -> True).
    `wait_idle` raises `TimeoutError` after `idle_timeout_s` wall seconds (None: wait for ever).
    """

    def __init__(
        self, hz: float, start_tick: int = 0, *, idle_timeout_s: Optional[float] = 300.0, poll_s: float = 0.02
    ) -> None:
        if not hz > 0:
            raise ValueError(f"hz: expected > 0, got {hz}")
        self.hz = float(hz)
        self._tick = int(start_tick)
        self.idle_timeout_s = idle_timeout_s
        self.poll_s = float(poll_s)
        self._cv = threading.Condition()
        self._threads: List[threading.Thread] = []
        self._asleep: Dict[threading.Thread, float] = {}  # thread -> the time it sleeps until
        self._closed = False

    @property
    def tick(self) -> int:
        return self._tick

    @property
    def closed(self) -> bool:
        return self._closed

    def now(self) -> float:
        return self._tick / self.hz

    def attach(self, thread: threading.Thread) -> None:
        """Make `advance()` wait for `thread` (until it ends) each tick."""
        with self._cv:
            if thread not in self._threads:
                self._threads.append(thread)
            self._cv.notify_all()

    def sleep_until(self, t: float, stop: Optional[threading.Event] = None) -> bool:
        me = threading.current_thread()
        with self._cv:
            try:
                while True:
                    if self._closed or (stop is not None and stop.is_set()):
                        return True
                    if self._tick / self.hz >= t - 1e-9:
                        return False
                    if self._asleep.get(me) != t:
                        self._asleep[me] = t
                        self._cv.notify_all()
                    self._cv.wait(self.poll_s)
            finally:
                if self._asleep.pop(me, None) is not None:
                    self._cv.notify_all()

    def _busy(self) -> List[threading.Thread]:
        now = self._tick / self.hz
        self._threads = [th for th in self._threads if th.is_alive()]
        return [th for th in self._threads if not self._asleep.get(th, -math.inf) > now + 1e-9]

    def wait_idle(self, timeout_s: Optional[float] = None) -> None:
        """Block until every attached live thread sleeps with a deadline after now (or the clock is closed)."""
        limit = self.idle_timeout_s if timeout_s is None else timeout_s
        end = None if limit is None else time.monotonic() + limit
        with self._cv:
            while not self._closed:
                busy = self._busy()
                if not busy:
                    return
                if end is not None and time.monotonic() > end:
                    raise TimeoutError(
                        f"SimClock: thread(s) {[th.name for th in busy]} still busy at tick "
                        f"{self._tick} after {limit} s"
                    )
                self._cv.wait(self.poll_s)

    def advance(self, ticks: int = 1) -> None:
        """Move time `ticks` ticks on, wake the sleepers that are due, and wait until they sleep again."""
        if ticks < 0:
            raise ValueError(f"ticks: expected >= 0, got {ticks}")
        with self._cv:
            self._tick += int(ticks)
            self._cv.notify_all()
        self.wait_idle()

    def close(self) -> None:
        """Wake every sleeper for good (their `sleep_until` returns True) and stop waiting for anyone."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()


def _as_clock(clock: Union[Clock, Callable[[], float]], sleep: Callable[[float], Any]) -> Any:
    if hasattr(clock, "now") and hasattr(clock, "sleep_until"):
        return clock
    if callable(clock):
        return WallClock(clock, sleep)
    raise TypeError(f"clock: expected an object with now() and sleep_until(t, stop), or a function, got {clock!r}")


# ----------------------------------------------------------------------------------------------- the controller
class RealtimeController:
    """Plays a policy's chunks at the control rate without ever blocking the control loop on the network.

    See the module docstring for the hold policy and the fault behaviour.

    Args:
        policy: anything with `act(obs) -> ActionChunk` and `metadata` (`W2VLAClient`, or an in-process policy).
        control_hz: rate of the push loop (`send_action` calls per second). The pull API accepts any rate.
        get_observation: `() -> dict | Observation`, called on the request thread right at each request's step.
            Without it, feed observations with `set_observation(obs)` (the latest one is used).
        send_action: `(np.ndarray) -> None`; given, `start()` runs the push loop thread at `control_hz`.
            Without it, call `action_at(t)` / `step()` from your own loop.
        policy_hz: rate of the actions inside a chunk; default the server's `metadata.control_hz`.
        blend: "crossfade" (default), "rtc" (send d and s, the server guides the prefix) or "none".
        crossfade_steps: crossfade length in policy steps (float; default 2 for crossfade, 0 for rtc).
        interpolation: "linear" / "step", or one per action dim. `step_dims`: dims held as steps (grippers).
        safe_action: sent while starved instead of holding the last action: an array, or a callable
            `(last_action) -> action`.
        execution_steps: fixed s (actions of a chunk run before the next request) if you want requests more often
            than the delay requires; never later than the latency-safe step. Default: as late as safe.
        delay_window / delay_decay / initial_delay_s: the delay estimator (see DelayEstimator); RTC's d is the
            estimate in policy steps, rounded up.
        request_margin_s: slack added to the estimate when choosing when to request: the next chunk is planned
            to land, and its crossfade to end, this long before the current chunk's last action (it absorbs a
            late wake-up of the request thread and latency above the estimate).
        rtc_mode / rtc_max_guidance: passed through in `RTCRequest`.
        spin_s: the push loop busy-waits the last `spin_s` seconds before each tick (less jitter, more CPU).
        retry_backoff_s: (first, max) wait after a failed request before the next one.
        request_retry_s: how long one request may retry an unreachable server inside the policy (passed as
            `act(obs, reconnect_timeout_s=...)` to a policy whose `act` takes it, as `W2VLAClient.act` does);
            default: as long as the reply could still arrive with actions ahead, one chunk's length
            ((H - 1) / policy_hz) less the delay estimate. After that the controller retries with a new observation.
        resume_steps: after a hold, the fade from the held action to the new chunk, in policy steps (default 2;
            0: switch at once). The longer of this and `crossfade_steps` is used.
        min_speed: the lowest playback speed (in (0, 1]; default 1: never slow down) when the delay is longer than
            a chunk covers at full speed (see the module docstring).
        rate_dims: action dims that are rates (a displacement per step, e.g. delta xyz): scaled by the playback
            speed, held at 0 while starved.
        clock: where time comes from: a `Clock` (an object with `now()` and `sleep_until(t, stop)`: `WallClock`
            (default), `SimClock` for lockstep simulation) or, as before, a function returning monotonic seconds
            (then `sleep` is the push loop's sleep). `action_at(t)` takes times from this clock.
    """

    FAILURE_LOG_INTERVAL_S = 5.0  # while requests keep failing: one warning per interval

    def __init__(
        self,
        policy: Policy,
        control_hz: float = 500.0,
        get_observation: Optional[Callable[[], Union[Mapping[str, Any], Observation]]] = None,
        send_action: Optional[Callable[[np.ndarray], Any]] = None,
        *,
        policy_hz: Optional[float] = None,
        blend: str = "crossfade",
        crossfade_steps: Optional[float] = None,
        interpolation: Union[str, Sequence[str]] = "linear",
        step_dims: Sequence[int] = (),
        safe_action: Union[None, np.ndarray, Callable[[Optional[np.ndarray]], Any]] = None,
        execution_steps: Optional[int] = None,
        min_execution_steps: int = 1,
        delay_window: int = 16,
        delay_decay: float = 0.85,
        initial_delay_s: float = 0.1,
        request_margin_s: float = 0.05,
        rtc_mode: str = "vjp",
        rtc_max_guidance: float = 0.0,
        spin_s: float = 0.0,
        retry_backoff_s: Tuple[float, float] = (0.02, 0.25),
        request_retry_s: Optional[float] = None,
        resume_steps: float = 2.0,
        min_speed: float = 1.0,
        rate_dims: Sequence[int] = (),
        stats_window: int = 10000,
        clock: Union[Clock, Callable[[], float], None] = None,
        sleep: Callable[[float], Any] = time.sleep,
    ) -> None:
        if blend not in BLEND_MODES:
            raise ValueError(f"blend: expected one of {BLEND_MODES}, got {blend!r}")
        if control_hz <= 0:
            raise ValueError(f"control_hz: expected > 0, got {control_hz}")
        self.policy = policy
        md = policy.metadata
        self.metadata = md
        self.control_hz = float(control_hz)
        self.policy_hz = float(policy_hz if policy_hz is not None else md.control_hz)
        if not self.policy_hz > 0:
            raise ValueError(f"policy_hz: expected > 0 (or metadata.control_hz > 0), got {self.policy_hz}")
        self.get_observation = get_observation
        self.send_action = send_action
        self.blend = blend
        if crossfade_steps is None:
            crossfade_steps = 0.0 if blend in ("rtc", "none") else 2.0
        if crossfade_steps < 0:
            raise ValueError(f"crossfade_steps: expected >= 0, got {crossfade_steps}")
        self.crossfade_steps = 0.0 if blend == "none" else float(crossfade_steps)
        self.action_dim = int(md.action_dim)
        self._interp_spec = (interpolation, tuple(step_dims))
        self._step_mask: Optional[np.ndarray] = None
        self._lin_f = np.empty(0)
        self._lin_any = False
        if not 0.0 < min_speed <= 1.0:
            raise ValueError(f"min_speed: expected in (0, 1], got {min_speed}")
        self.min_speed = float(min_speed)
        self.rate_dims = tuple(int(d) for d in rate_dims)
        self._rate_mask = np.zeros(0, dtype=bool)
        self._rate_any = False
        if self.action_dim > 0:
            self._set_mask(_step_mask(self.action_dim, interpolation, step_dims))
        self.safe_action = safe_action
        self.execution_steps = execution_steps
        self.min_execution_steps = max(1, int(min_execution_steps))
        self.request_margin_s = float(request_margin_s)
        self.rtc_mode = rtc_mode
        self.rtc_max_guidance = float(rtc_max_guidance)
        self.spin_s = float(spin_s)
        self.retry_backoff_s = (float(retry_backoff_s[0]), float(retry_backoff_s[1]))
        if not resume_steps >= 0:
            raise ValueError(f"resume_steps: expected >= 0, got {resume_steps}")
        self.resume_steps = float(resume_steps)
        if request_retry_s is not None and not request_retry_s >= 0:
            raise ValueError(f"request_retry_s: expected >= 0, got {request_retry_s}")
        self.request_retry_s = None if request_retry_s is None else float(request_retry_s)
        self._pass_retry = _takes(policy.act, "reconnect_timeout_s")
        self._act_with_retry: Callable[..., ActionChunk] = policy.act  # called so only when _pass_retry
        self._clock = _as_clock(time.monotonic if clock is None else clock, sleep)
        self.clock: Callable[[], float] = self._clock.now
        self.sleep = getattr(self._clock, "sleep", None) or sleep
        self.delays = DelayEstimator(delay_window, delay_decay, initial_delay_s)

        self._lock = threading.Lock()
        self._stop = threading.Event()  # a new one per start(): a thread left over from a stopped run sees its own
        self._stop.set()
        self._first_chunk = threading.Event()
        self._request_thread: Optional[threading.Thread] = None
        self._control_thread: Optional[threading.Thread] = None
        self._obs: Union[None, Mapping[str, Any], Observation] = None
        self._obs_event = threading.Event()
        self.error: Optional[BaseException] = None  # what stopped the push loop, if anything did

        # The grid: policy step k is at t_origin + k / policy_hz.
        self._t_origin: Optional[float] = None
        # The progress clock, in policy steps: (t_anchor, progress at t_anchor, speed since then). A chunk's action i
        # plays at progress p0 + i, p0 being the progress when its observation was taken. At full speed progress is
        # (t - t_origin) * policy_hz; the control side moves the anchor only when it changes the speed.
        self._pc: Tuple[float, float, float] = (0.0, 0.0, 1.0)
        # The observation time of the request in flight (None: none), for the control side's speed choice.
        self._inflight_t_obs: Optional[float] = None
        # Request thread side.
        self._latest: Optional[TimedChunk] = None
        self._rtc_ok = False
        # Hand-over slot.
        self._pending: Optional[TimedChunk] = None
        # Control side.
        self._cur: Optional[TimedChunk] = None
        self._prev_value: Optional[Callable[[float], np.ndarray]] = None
        self._switch_t = -math.inf
        self._switch_cf_s = 0.0  # length of the open blend window
        self._last_out: Optional[np.ndarray] = None
        self._starved = False
        self._in_switch = False

        # Counters.
        self._n = dict(
            ticks=0,
            starved_ticks=0,
            starvation_events=0,
            chunks_received=0,
            chunk_switches=0,
            request_errors=0,
            sessions_recreated=0,
            stale_chunks=0,
            overruns=0,
            slowed_ticks=0,
        )
        self._min_speed_played = 1.0
        self._last_error = ""
        self._latencies: Deque[float] = deque(maxlen=1000)
        self._first_latency = float("nan")
        self._max_jump = 0.0
        self._max_gap = 0.0
        self._max_intra = 0.0
        self._cur_jump = 0.0
        self._jumps: Deque[float] = deque(maxlen=256)
        self._gaps: Deque[float] = deque(maxlen=256)
        self._logged_starvations = 0
        self._max_wake_late = 0.0
        self._stats_window = int(stats_window)
        self._jitter = np.full(self._stats_window, np.nan)
        self._compute = np.full(self._stats_window, np.nan)
        self._jit_i = 0
        self._max_compute = float("nan")

    def _set_mask(self, mask: np.ndarray) -> None:
        self._step_mask = mask
        self._lin_f = (~mask).astype(np.float64)  # (A,) 1 on linear dims, 0 on step dims
        self._lin_any = bool((~mask).any())
        a = int(mask.shape[0])
        rate = np.zeros(a, dtype=bool)
        for d in self.rate_dims:
            if not -a <= d < a:
                raise ValueError(f"rate_dims: dim {d} out of range for action_dim {a}")
            rate[d] = True
        self._rate_mask = rate
        self._rate_any = bool(rate.any())

    # ------------------------------------------------------------------------------------------- lifecycle
    def start(self, wait: bool = True, timeout_s: float = 30.0) -> RealtimeController:
        """Start the request thread (and the push loop if `send_action` was given).

        With `wait`, blocks until the first chunk is in (raises ServerUnavailableError after `timeout_s`); the push
        loop always starts ticking only once the first chunk is in, so its first tick has something to play.
        """
        if self.running:
            raise RuntimeError("controller already started")
        stop = threading.Event()
        self._stop = stop
        self.error = None
        self._request_thread = threading.Thread(
            target=self._request_loop, args=(stop,), name="w2vla-requests", daemon=True
        )
        self._request_thread.start()
        attach = getattr(self._clock, "attach", None)  # a SimClock waits for the request thread each tick
        if attach is not None:
            attach(self._request_thread)
        if self.send_action is not None:
            self._control_thread = threading.Thread(
                target=self._control_loop, args=(stop,), name="w2vla-control", daemon=True
            )
            self._control_thread.start()
            if attach is not None:
                attach(self._control_thread)
        if wait and not self.wait_for_first_chunk(timeout_s):
            err = self._last_error or "no reply yet"
            self.stop()
            raise errors.ServerUnavailableError(f"no first chunk within {timeout_s} s ({err})")
        return self

    def wait_for_first_chunk(self, timeout_s: Optional[float] = None) -> bool:
        return self._first_chunk.wait(timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop both threads. A request in flight is abandoned: its chunk is dropped when it comes."""
        self._stop.set()
        self._obs_event.set()
        for th in (self._control_thread, self._request_thread):
            if th is not None and th is not threading.current_thread():
                th.join(timeout_s)
        self._control_thread = None
        self._request_thread = None

    @property
    def running(self) -> bool:
        return not self._stop.is_set()

    def reset(self) -> None:
        """New episode: stop, forget every chunk and the grid, and reset the policy's session if it can.

        Counters are kept. Call `start()` again to go on."""
        self.stop()
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()
        with self._lock:
            self._t_origin = None
            self._pc = (0.0, 0.0, 1.0)
            self._inflight_t_obs = None
            self._latest = self._pending = self._cur = None
            self._prev_value = None
            self._switch_t = -math.inf
            self._last_out = None
            self._starved = self._in_switch = False
            self._rtc_ok = False
            self._obs = None
            self._first_chunk.clear()

    def __enter__(self) -> RealtimeController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def set_observation(self, obs: Union[Mapping[str, Any], Observation]) -> None:
        """Without `get_observation`: hand in the robot's latest observation (cheap, never blocks)."""
        self._obs = obs
        self._obs_event.set()

    # ------------------------------------------------------------------------------------------- the control side
    def step(self) -> np.ndarray:
        """The action for now (pull API, for a loop you run yourself)."""
        return self.action_at(self.clock())

    def action_at(self, t: Optional[float] = None) -> np.ndarray:
        """The action to apply at time `t` (the controller's clock, default now). Never blocks on I/O.

        Call it once per control tick with non-decreasing times: it switches chunks, blends and counts.
        """
        if t is None:
            t = self.clock()
        pend = self._pending
        if pend is not None and t >= pend.t_arrival:
            self._switch(pend, t)
        cur = self._cur
        n = self._n
        n["ticks"] += 1
        if cur is None:
            held = self._starved_action(None)
            if held is None:
                raise errors.ServerUnavailableError("no action chunk yet (start() waits for the first one)")
            return held
        paced = self.min_speed < 1.0 or self._rate_any
        if paced:
            self._set_speed(t, self._choose_speed(t, cur))
        if self._exhausted(cur, t):
            if paced:  # the hold pauses playback: the next chunk goes on from where the robot stopped
                self._set_speed(t, 0.0)
            if not self._starved:
                self._starved = True
                n["starvation_events"] += 1
            n["starved_ticks"] += 1
            out = self._starved_action(cur)
            self._last_out = out
            return out
        self._starved = False
        out = self._value(cur, t)
        if self._in_switch:
            cf_s = self._switch_cf_s
            if t < self._switch_t + cf_s and self._prev_value is not None:
                w = (t - self._switch_t) / cf_s
                old = self._prev_value(t)
                out += (1.0 - w) * (old - out) * self._lin_f  # step dims take the new chunk's value at once
            last = self._last_out
            if last is not None and self._lin_any:
                jump = float(np.max(np.abs((out - last) * self._lin_f)))
                if jump > self._cur_jump:
                    self._cur_jump = jump
            if t >= self._switch_t + cf_s:
                self._close_switch()
        speed = self._pc[2]
        if speed < 1.0:
            n["slowed_ticks"] += 1
            if speed < self._min_speed_played:
                self._min_speed_played = speed
            if self._rate_any:  # a rate (a delta per step) played slower covers the same path: scaled by the speed
                out = np.where(self._rate_mask, out * speed, out)
        self._last_out = out
        return out

    # ------------------------------------------------------------------------------------------- the progress clock
    def progress(self, t: Optional[float] = None) -> float:
        """Playback position at time `t` (default now), in policy steps since the first observation of the run:
        `(t - t0) * policy_hz` at full speed, less when slowed down or held."""
        return self._progress(self.clock() if t is None else t)

    def _progress(self, t: float) -> float:
        """Playback position at time `t`, in policy steps (extrapolated at the current speed)."""
        t_a, p_a, speed = self._pc
        return p_a + (t - t_a) * self.policy_hz * speed

    def _value(self, chunk: TimedChunk, t: float) -> np.ndarray:
        return chunk.at(self._progress(t) - chunk.p0)

    def _exhausted(self, chunk: TimedChunk, t: float) -> bool:
        """All of `chunk`'s actions are past at `t` (its last action, index H - 1, was due before)."""
        return self._progress(t) - chunk.p0 > chunk.horizon - 1 + 1e-6

    def _value_fn(self, chunk: TimedChunk) -> Callable[[float], np.ndarray]:
        return lambda t: self._value(chunk, t)

    def planned_speed(self, delay_s: float, horizon: int) -> float:
        """The fastest playback speed (at most 1, at least `min_speed`) at which chunks of `horizon` actions keep
        coming in time with one request in flight and a delay of `delay_s`: a chunk arrives with delay * speed of
        its steps consumed, and must last, from there, until the next one, requested at its arrival, arrives.
        (H - 1 >= 2 * D * speed - speed + margin * speed, D and the margin in policy steps; the last action covers
        one step.)"""
        if self.min_speed >= 1.0:
            return 1.0
        need = 2.0 * delay_s * self.policy_hz - 1.0 + self.request_margin_s * self.policy_hz
        if need <= 0.0:
            return 1.0
        return max(self.min_speed, min(1.0, (horizon - 1) / need))

    def _choose_speed(self, t: float, cur: TimedChunk) -> float:
        """Full speed while the delay allows; slower (time-stretched playback) when the delay is longer than what a
        chunk covers at full speed, and slower still while a reply is due and the actions left would run out
        before it (never below `min_speed`; when even that is not enough the hold policy takes over)."""
        est = self.delays.estimate()
        speed = self.planned_speed(est, cur.horizon)
        t_in = self._inflight_t_obs
        if t_in is not None and cur is self._latest:
            rem = cur.horizon - 1 - (self._progress(t) - cur.p0)  # steps left in the chunk
            due = (t_in + est - t) * self.policy_hz  # steps of time until the reply is due
            if rem > 0.0:
                speed = min(speed, rem / due) if due > 0.0 else self.min_speed
        return max(self.min_speed, min(1.0, speed))

    def _set_speed(self, t: float, speed: float) -> None:
        if speed != self._pc[2]:
            self._pc = (t, self._progress(t), speed)

    def _close_switch(self) -> None:
        self._in_switch = False
        self._jumps.append(self._cur_jump)
        if self._cur_jump > self._max_jump:
            self._max_jump = self._cur_jump

    @overload
    def _starved_action(self, cur: TimedChunk) -> np.ndarray: ...

    @overload
    def _starved_action(self, cur: None) -> Optional[np.ndarray]: ...

    def _starved_action(self, cur: Optional[TimedChunk]) -> Optional[np.ndarray]:
        """What is sent while starved: the safe action, else the last action sent, else the last action of `cur`
        (the current chunk); None only before the first chunk without a safe action."""
        # numpy types these copies as Any: each is annotated where it is made
        sa = self.safe_action
        if sa is not None:
            safe: np.ndarray = np.array(sa(self._last_out) if callable(sa) else sa, dtype=np.float64)
            return safe
        if self._last_out is not None:
            sent: np.ndarray = self._last_out.copy()
        elif cur is None:
            return None
        else:
            sent = cur.actions[-1].copy()
        if self._rate_any:  # a rate held unchanged would keep moving: it holds still instead
            sent[self._rate_mask] = 0.0
        return sent

    def _switch(self, new: TimedChunk, t: float) -> None:
        with self._lock:
            if self._pending is new:
                self._pending = None
        old = self._cur
        if self._in_switch:  # a switch inside a switch: close the open one's record first
            self._close_switch()
        self._cur = new
        if old is None:  # the first chunk of a run: nothing to switch from
            self._prev_value = None
            return
        self._n["chunk_switches"] += 1
        old_value: Callable[[float], np.ndarray]
        cf_s = self.crossfade_steps / self.policy_hz
        if self._starved or self._last_out is None:  # held: fade from what the robot was really sent
            held = self._starved_action(new)

            def hold(_t: float, _h: np.ndarray = held) -> np.ndarray:
                return _h

            old_value = hold
            cf_s = max(self.crossfade_steps, self.resume_steps) / self.policy_hz
        elif self._prev_value is not None and t < self._switch_t + self._switch_cf_s:
            # a switch inside an open blend: fade from the blend being sent, not from the older chunk alone
            old_value = _blended(self._value_fn(old), self._prev_value, self._switch_t, self._switch_cf_s, self._lin_f)
        else:
            old_value = self._value_fn(old)
        if self._lin_any:
            gap = float(np.max(np.abs((self._value(new, t) - old_value(t)) * self._lin_f)))
            self._gaps.append(gap)
            if gap > self._max_gap:
                self._max_gap = gap
        self._prev_value = old_value
        self._switch_t = t
        self._switch_cf_s = cf_s
        self._in_switch = True
        self._cur_jump = 0.0

    # ------------------------------------------------------------------------------------------- the push loop
    def _control_loop(self, stop: threading.Event) -> None:
        while not self._first_chunk.wait(0.05):
            if stop.is_set():
                return
        period = 1.0 / self.control_hz
        clock, sleep, spin, send = self.clock, self.sleep, self.spin_s, self.send_action
        wall = isinstance(self._clock, WallClock)
        assert send is not None
        t_next = clock()
        i = 0
        w = self._stats_window
        try:
            while not stop.is_set():
                t_next += period
                # a simulated clock: sleep on it (no spinning; time only moves when it is advanced)
                if not wall and self._clock.sleep_until(t_next, stop):
                    return
                while wall:
                    rem = t_next - clock()
                    if rem <= 0.0:
                        break
                    if rem > spin:
                        sleep(rem - spin)
                    # else: busy-wait the last `spin` seconds
                t_wake = clock()
                late = t_wake - t_next
                if late > period:  # woke more than a period late: drop the missed ticks, never burst
                    self._n["overruns"] += int(late / period)
                    t_next = t_wake
                send(self.action_at(t_wake))
                dt = clock() - t_wake
                j = i % w
                self._jitter[j] = late
                self._compute[j] = dt
                i += 1
                self._jit_i = i
                if not dt <= self._max_compute:  # also replaces the initial nan
                    self._max_compute = dt
        except BaseException as e:  # a robot-side error stops the controller; it is kept for the caller
            self.error = e
            log.exception("control loop stopped")
            stop.set()

    # ------------------------------------------------------------------------------------------- the request thread
    def _time_of(self, p: float) -> float:
        """When the progress clock reaches `p` at its current speed."""
        t_a, p_a, speed = self._pc
        if speed <= 0.0:  # paused (a hold): as soon as possible
            return -math.inf
        return t_a + (p - p_a) / (self.policy_hz * speed)

    def _plan(self, latest: TimedChunk) -> Tuple[float, int]:
        """(time of the next observation, d in policy steps) from the latest chunk and the delay estimate.

        Everything is counted in policy steps of playback (at full speed, steps of the grid): the delay
        consumes est * speed of them, and the next chunk must arrive, and its crossfade end, by the last action of
        this one."""
        est = self.delays.estimate()
        speed = self.planned_speed(est, latest.horizon)
        d = int(math.ceil(est * self.policy_hz * speed - 1e-9))
        d_f = (est + self.request_margin_s) * self.policy_hz * speed
        cf = self.crossfade_steps * speed
        s_safe = int(math.floor((latest.horizon - 1) - d_f - cf + 1e-9))  # float noise: not a step
        s = s_safe if self.execution_steps is None else min(int(self.execution_steps), s_safe)
        s = max(s, self.min_execution_steps)
        return max(self._time_of(latest.p0 + s), self.clock()), d  # never a time already past

    def _take_observation(self, stop: threading.Event) -> Union[None, Mapping[str, Any], Observation]:
        if self.get_observation is not None:
            return self.get_observation()
        while self._obs is None and not stop.is_set():
            self._obs_event.wait(0.05)
            self._obs_event.clear()
        return self._obs

    def _request_loop(self, stop: threading.Event) -> None:
        backoff = self.retry_backoff_s[0]
        failures = 0  # consecutive failed requests
        failing_since = 0.0
        next_failure_log = 0.0
        while not stop.is_set():
            prev = self._latest
            d = 0
            t_plan = 0.0
            if prev is None:
                self._t_origin = self.clock()  # the grid starts at the first observation
                self._pc = (self._t_origin, 0.0, 1.0)
            else:
                t_plan, d = self._plan(prev)
                if self._clock.sleep_until(t_plan, stop):
                    return
            try:
                # The chunk is placed where the observation was really taken (the thread may wake late): its action
                # 0 at the progress of that time; RTC's s is the previous chunk's actions played by then, rounded.
                t_obs = self.clock()
                p_obs = 0.0
                if prev is not None:
                    late = t_obs - t_plan
                    if late > self._max_wake_late:
                        self._max_wake_late = late
                    p_obs = self._progress(t_obs)
                obs = self._take_observation(stop)
                if stop.is_set():
                    return
                if self.blend == "rtc" and prev is not None and self._rtc_ok:
                    s = int(round(p_obs - prev.p0))
                    if 0 < s < prev.horizon:
                        obs = self._with_rtc(
                            # None only from a get_observation that returned nothing: the codec refuses it
                            # (InvalidObservationError), as W2VLAClient.act would; the stopped case returned above.
                            cast("Union[Mapping[str, Any], Observation]", obs),
                            RTCRequest(
                                delay_steps=max(0, min(d, prev.horizon - s)),
                                executed_steps=s,
                                prev_chunk_start_step=prev.start_step,
                                mode=self.rtc_mode,
                                max_guidance=self.rtc_max_guidance,
                            ),
                        )
                t_send = self.clock()
                budget = self._retry_budget() if self._pass_retry else None
                self._inflight_t_obs = t_obs
                try:
                    chunk = (
                        self.policy.act(obs)
                        if budget is None
                        else self._act_with_retry(obs, reconnect_timeout_s=budget)
                    )
                finally:
                    self._inflight_t_obs = None
                t_recv = self.clock()
                if stop.is_set():
                    return
                timed = self._accept(chunk, p_obs, t_obs, t_recv)
            except Exception as e:  # never kills the thread: the control side holds, this side retries
                if stop.is_set():
                    return
                self._n["request_errors"] += 1
                self._last_error = f"{type(e).__name__}: {e}"
                self._rtc_ok = False
                now = time.monotonic()
                if failures == 0:
                    failing_since, next_failure_log = now, now + self.FAILURE_LOG_INTERVAL_S
                    hold = "safe_action" if self.safe_action is not None else "the last action"
                    if isinstance(e, errors.W2VLAError):
                        log.warning(
                            "request failed (%s); holding %s while retrying with backoff (%.2f s up to %.2f s)",
                            self._last_error,
                            hold,
                            *self.retry_backoff_s,
                        )
                    else:
                        log.exception("request failed; holding %s while retrying with backoff", hold)
                elif now >= next_failure_log:
                    next_failure_log = now + self.FAILURE_LOG_INTERVAL_S
                    log.warning(
                        "still failing: %d requests in %.1f s (%d ticks held so far); last error: %s",
                        failures + 1,
                        now - failing_since,
                        self._n["starved_ticks"],
                        self._last_error,
                    )
                else:
                    log.debug("request failed again (%s)", self._last_error)
                failures += 1
                if self._clock.sleep_until(self.clock() + backoff, stop):
                    return
                backoff = min(backoff * 2.0, self.retry_backoff_s[1])
                continue
            backoff = self.retry_backoff_s[0]
            if failures:
                log.warning(
                    "requests succeed again after %d failure(s) in %.2f s; %s",
                    failures,
                    time.monotonic() - failing_since,
                    "the chunk is stale, holding until a fresh one" if self._exhausted(timed, t_recv) else "resuming",
                )
                failures = 0
            latency = t_recv - t_send
            if self._n["chunks_received"] == 0:
                self._first_latency = latency  # often a warm-up: kept out of the estimate and the percentiles
            else:
                self._latencies.append(latency)
                # A delay longer than a chunk (an outage the policy retried through) cannot be planned around: it
                # counts as one chunk's length (at the lowest speed), so it does not hold the estimate far above the
                # link for many requests.
                self.delays.add(min(t_recv - t_obs, (timed.horizon - 1) / (self.policy_hz * self.min_speed)))
            self._n["chunks_received"] += 1
            self._rtc_ok = True
            with self._lock:
                self._latest = timed
                if not self._exhausted(timed, t_recv) or self._cur is None:  # a stale chunk is not played: hold on
                    self._pending = timed
            self._first_chunk.set()
            self._log_starvation()

    def _retry_budget(self) -> Optional[float]:
        """How long the next request may retry an unreachable server: `request_retry_s`, else as long as its reply
        could still arrive with actions ahead (one chunk's length less the delay estimate); None: unknown."""
        if self.request_retry_s is not None:
            return self.request_retry_s
        latest = self._latest
        h = latest.horizon if latest is not None else int(self.metadata.action_horizon)
        if h <= 1:
            return None
        return max(0.0, (h - 1) / (self.policy_hz * max(self._pc[2], self.min_speed)) - self.delays.estimate())

    def _log_starvation(self) -> None:
        """Logging happens here, on the request thread: a log handler's I/O must never stall the control loop."""
        ev = self._n["starvation_events"]
        if ev > self._logged_starvations:
            log.warning(
                "starved %d time(s) so far (%d ticks held); delay estimate %.1f ms, last error: %s",
                ev,
                self._n["starved_ticks"],
                self.delays.estimate() * 1e3,
                self._last_error or "none",
            )
            self._logged_starvations = ev

    def _with_rtc(self, obs: Union[Mapping[str, Any], Observation], rtc: RTCRequest) -> Observation:
        if not isinstance(obs, Observation):
            from w2vla_client import codec  # the dict form has no rtc key: go through the dataclass

            obs = codec.observation_from_dict(obs)
        return replace(obs, rtc=rtc)

    def _accept(self, chunk: ActionChunk, p_obs: float, t_obs: float, t_recv: float) -> TimedChunk:
        a = np.asarray(chunk.actions)
        if a.ndim != 2 or a.shape[0] < 1:
            raise errors.InferenceError(f"actions: expected a (H, A) chunk, got shape {a.shape}")
        if self._step_mask is None:  # the metadata did not say the action dim: take it from the first chunk
            self.action_dim = int(a.shape[1])
            self._set_mask(_step_mask(self.action_dim, *self._interp_spec))
        assert self._step_mask is not None
        if a.shape[1] != self.action_dim:
            raise errors.InferenceError(f"actions: expected {self.action_dim} action dims, got {a.shape[1]}")
        if not np.all(np.isfinite(a)):
            raise errors.InferenceError("actions: the chunk has NaN or inf values; not played")
        timed = TimedChunk(
            a,
            t_obs,
            self.policy_hz,
            self._step_mask,
            k0=int(round(p_obs)),
            start_step=chunk.start_step,
            t_arrival=t_recv,
            request_id=chunk.request_id,
            session_recreated=chunk.session_recreated,
            p0=p_obs,
        )
        if chunk.session_recreated:
            self._n["sessions_recreated"] += 1
            log.warning(
                "chunk from a re-created session %s (server restart or eviction): its history started over at step %d",
                chunk.session_id or "?",
                chunk.start_step,
            )
        if self._exhausted(timed, t_recv):
            self._n["stale_chunks"] += 1
        if timed.max_step_change > self._max_intra:
            self._max_intra = timed.max_step_change
        return timed

    # ------------------------------------------------------------------------------------------- stats
    def stats(self) -> ControllerStats:
        lat = [x * 1e3 for x in list(self._latencies)]
        n = min(self._jit_i, self._stats_window)
        jit = self._jitter[:n] * 1e3 if n else np.empty(0)
        d_est = self.delays.estimate()
        return ControllerStats(
            **{k: int(v) for k, v in self._n.items()},
            last_error=self._last_error,
            latency_p50_ms=_pct(lat, 50),
            latency_p90_ms=_pct(lat, 90),
            latency_p99_ms=_pct(lat, 99),
            latency_max_ms=max(lat) if lat else float("nan"),
            first_latency_ms=self._first_latency * 1e3,
            delay_estimate_ms=d_est * 1e3,
            delay_steps=int(math.ceil(d_est * self.policy_hz - 1e-9)),
            max_request_wake_late_ms=self._max_wake_late * 1e3,
            max_switch_jump=self._max_jump,
            max_switch_gap=self._max_gap,
            max_intra_chunk_step=self._max_intra,
            switch_jumps=tuple(self._jumps),
            switch_gaps=tuple(self._gaps),
            tick_jitter_p50_ms=_pct(jit, 50),
            tick_jitter_p99_ms=_pct(jit, 99),
            tick_jitter_max_ms=float(np.max(jit)) if n else float("nan"),
            max_tick_compute_ms=self._max_compute * 1e3,
            min_speed_played=self._min_speed_played,
            speed=self._pc[2],
        )

    @property
    def current_chunk(self) -> Optional[TimedChunk]:
        return self._cur

    @property
    def starved(self) -> bool:
        """True while the current chunk has run out and no newer one has come: the hold policy's action is sent."""
        return self._starved
