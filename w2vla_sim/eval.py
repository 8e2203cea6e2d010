"""``w2vla-eval``: closed-loop evaluation of a served policy on FRESH simulator layouts, through the real client.

    w2vla-serve --grpc-port 50051 --no-http &                     # the bundled tiny checkpoint
    MUJOCO_GL=egl w2vla-eval --server 127.0.0.1:50051 --env metaworld/pick-place-v3 --episodes 100 \\
        --exclude-layouts data/mw50 --video /tmp/rollouts.mp4

Every episode runs on an *evaluation* layout seed (``0 .. 999``, :mod:`w2vla_sim.layouts`; demonstrations are
recorded on seeds ``>= 1000`` only), starting at ``--seed-offset``; ``--exclude-layouts DATASET`` also skips every
seed listed in ``DATASET/meta/w2vla_layouts.json`` and fails if an episode would still land on one. Actions come
from :class:`~w2vla_client.W2VLAClient` driven by the :class:`~w2vla_client.controller.RealtimeController` at the
environment's control rate (Meta-World: 80 Hz). Each episode prints one line (success, steps, chunks, starved
ticks), and the last stdout line is one JSON object::

    {"success_rate": 0.9, "episodes": 10, "successes": 9, "mean_steps": 71.3, "actions_per_s": 310.2,
     "starvation": 0, "starved_ticks": 0, "chunk_latency_ms": {"p50": ..., "p90": ..., "max": ...}, ...}

**Time: how wall-clock latency maps onto simulated time.** On this CPU one simulated step (physics + two renders)
costs more wall time than its 12.5 ms of control period, and the simulator shares the cores with the server, so
neither the wall clock nor "the world waits for the policy" is an honest clock. The controller runs on a
:class:`~w2vla_client.controller.SimClock` that advances exactly ``1 / control_hz`` per env step (lockstep: the
simulation waits, in wall time, for the controller's request thread to finish reacting to each tick), and:

* a chunk request takes the observation of the current tick; its **measured wall-clock round trip** ``L``
  (client resize + encode + transport + server queue + inference + decode) is charged **1:1 in simulated time**:
  the chunk becomes usable at the first tick at or after ``t_obs + L``. Meanwhile the simulation keeps stepping
  on the previous chunk, exactly as a real robot would have for ``L`` seconds (the world does not pause for the
  policy, the simulator's own slowness is not charged to the policy);
* if the previous chunk runs out before then, the controller holds its last action, and those ticks are
  counted as **starvation** (``starvation`` = events, ``starved_ticks`` = ticks), never hidden;
* the controller measures and compensates the delay in simulated time (its estimate, RTC's ``d``, the choice
  of when to request and which action of a late chunk is current are all on the simulated clock);
* the first chunk of an episode is waited for at rest (as ``RealtimeController.start(wait=True)`` does on a
  robot): no latency is charged for it;
* ``--latency-ms X`` charges a fixed ``X`` instead of the measured ``L`` (deterministic experiments, tests; the
  controller's first delay estimate is then ``X`` too, not the warm-up round trip); ``--latency-ms 0`` is the
  idealized zero-latency (lockstep) policy.

**Slowing down.** An 8-action chunk at 80 Hz covers 100 ms: with a round trip near that, a new chunk would arrive
with almost all its actions past. ``--min-speed S`` (default 0.25) lets the controller play chunks more slowly, at
the fastest speed one request in flight sustains at the measured delay (and down to ``S`` while a reply is
overdue); Meta-World's delta actions (``dx, dy, dz``) are scaled by the speed, so the hand follows the same path,
only later, and are held at 0 when the controller is starved. Slowed ticks are counted (``slowed_ticks``).
``--min-speed 1`` plays at full speed and holds when starved.

**Wrist history.** Every env step's frame reaches the server, in order: the tick's frame goes with the chunk
request when the controller takes one there, otherwise as an ``observe_only`` observation (appended to the
session's wrist history, no inference), so the server's history has the training frame spacing (the dataset's
fps and ``history_stride``) although chunks are requested only every few steps. ``--history-pace playback``
sends one frame per policy step of *playback* instead (while slowed to half speed, every other env step's frame is
left out, counted in ``frames_skipped``), so the motion between history frames is that of the training data.

**Rates.** ``actions_per_s`` is the action *generation* rate seen through the client: ``action_horizon / median
chunk round trip`` (wall clock). ``control_hz`` is the rate actions are applied at; ``sim_speed`` is simulated
seconds per wall second of the whole loop (rendering and ``observe_only`` calls included).

``--video PATH`` saves the first ``--video-episodes`` episodes, main and wrist views side by side (upscaled), as
mp4 (PyAV) or, for a ``.gif`` path, as a GIF (Pillow); each episode ends on a green (success) or red frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from w2vla_client.types import RTC_MODES as WIRE_RTC_MODES
from w2vla_sim.base import rate_dims

log = logging.getLogger("w2vla_sim.eval")

DEFAULT_ENV = "metaworld/pick-place-v3"
DEFAULT_MAX_STEPS = 500
BLENDS = ("crossfade", "rtc", "none")
RTC_MODES = tuple(m for m in WIRE_RTC_MODES if m != "off")  # "off" is --blend crossfade / none
HISTORY_PACES = ("playback", "ticks")
# A session id is 1-64 of [A-Za-z0-9_-] (the server's rule); a prefix of 59 leaves room for "-<layout>" (< 1000).
SESSION_PREFIX_MAX = 59
_SESSION_PREFIX = re.compile(rf"[A-Za-z0-9_-]{{1,{SESSION_PREFIX_MAX}}}")


# ----------------------------------------------------------------------------------------------- layouts
def fresh_layouts(n: int, seed_offset: int = 0, exclude: Iterable[int] = ()) -> list[int]:
    """``n`` evaluation layout seeds from ``seed_offset`` on, never one in ``exclude``; all in the eval split."""
    from w2vla_sim.layouts import eval_seeds, split_of_seed

    if n < 1:
        raise ValueError(f"episodes: expected >= 1, got {n}")
    if seed_offset < 0:
        raise ValueError(f"seed_offset: expected >= 0, got {seed_offset}")
    bad = {int(s) for s in exclude}
    seeds = eval_seeds(n, start=seed_offset, exclude=bad)
    wrong = [s for s in seeds if split_of_seed(s) != "eval" or s in bad]
    if wrong:  # eval_seeds guarantees this; checked again because the whole figure rests on it
        raise AssertionError(f"layouts {wrong} are not fresh evaluation layouts")
    return seeds


def excluded_layouts(datasets: Sequence[str | os.PathLike[str]]) -> set[int]:
    """Every layout seed the recorded datasets used (``DIR/meta/w2vla_layouts.json``); a dataset without it fails."""
    from w2vla_sim.layouts import LAYOUTS_FILE, load_used_seeds

    out: set[int] = set()
    for d in datasets:
        if not (Path(d) / LAYOUTS_FILE).is_file():
            raise FileNotFoundError(
                f"--exclude-layouts {d}: expected {Path(d) / LAYOUTS_FILE} (written by w2vla-sim record)"
            )
        out |= load_used_seeds(d)
    return out


# ----------------------------------------------------------------------------------------------- sim-time policy
class SimLatencyPolicy:
    """The controller's policy in simulation: calls the client, then charges the round trip in simulated time.

    ``act`` runs on the controller's request thread. It measures the wall-clock round trip ``L`` of
    ``client.act`` and then sleeps on the :class:`SimClock` until ``t_obs + L`` (or ``t_obs + latency_s`` when
    fixed), so the chunk reaches the controller that much simulated time after its observation. The first
    request of an episode is not charged (the robot waits for it at rest).
    """

    def __init__(self, client: Any, clock: Any, latency_s: float | None = None, session_id: str | None = None) -> None:
        self.client = client
        self.clock = clock
        self.latency_s = latency_s
        self.session_id = session_id  # reset() moves the client to this session (None: resets the current one)
        self.metadata = client.metadata
        self.first = True
        self.wall_latencies: list[float] = []  # every chunk request of this episode, seconds
        self.server_ms: list[float] = []  # the server's own time per request (receipt to chunk ready)
        self.sim_latencies: list[float] = []  # what was charged in simulated time (first request excluded)

    def act(self, obs: Any) -> Any:
        t_obs = self.clock.now()
        w0 = time.perf_counter()
        chunk = self.client.act(obs)
        wall = time.perf_counter() - w0
        self.wall_latencies.append(wall)
        self.server_ms.append(float(getattr(chunk.timings, "total_ms", float("nan"))))
        if self.first:
            self.first = False
            return chunk
        lat = wall if self.latency_s is None else self.latency_s
        self.sim_latencies.append(lat)
        self.clock.sleep_until(t_obs + lat)
        return chunk

    def reset(self) -> None:
        if self.session_id is None:
            self.client.reset()
        else:
            self.client.reset(session_id=self.session_id)


class FrameFeeder:
    """The current tick's observation, for the controller's ``get_observation``; remembers which ticks it gave out."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.tick = -1
        self.obs: Any = None
        self.claimed: set[int] = set()
        self.duplicates = 0

    def publish(self, tick: int, obs: Any) -> None:
        with self._lock:
            self.tick, self.obs = tick, obs

    def take(self) -> Any:
        with self._lock:
            if self.tick in self.claimed:  # two requests on one tick would send its frame twice (never expected)
                self.duplicates += 1
                log.error("tick %d: a second chunk request on the same frame", self.tick)
            self.claimed.add(self.tick)
            return self.obs


# ----------------------------------------------------------------------------------------------- config, results
@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run (the fields of ``w2vla-eval``)."""

    env: str = DEFAULT_ENV
    episodes: int = 10
    seed_offset: int = 0
    exclude_layouts: tuple[str, ...] = ()
    max_steps: int = DEFAULT_MAX_STEPS
    blend: str = "crossfade"
    # With blend "rtc": how the server makes the new chunk continue the old one (`RTCRequest.mode`).
    rtc_mode: str = "vjp"
    crossfade_steps: float | None = None
    # Fixed simulated latency per chunk request in seconds; None = the measured wall round trip.
    latency_s: float | None = None
    # Slack, in control ticks, the controller adds to its delay estimate when it chooses the request step.
    request_margin_ticks: float = 1.0
    # At most this many of a chunk's actions run before the next request (never later than the latency allows);
    # None: as late as the latency allows. 4 (50 ms at 80 Hz) re-plans often enough for the bundled checkpoint's
    # 16-action chunks: 94 / 100 against 78 / 100 as late as safe at 20 ms (docs/demo.md).
    execution_steps: int | None = 4
    # Lowest playback speed when the delay is longer than a chunk covers at full speed (1.0: never slow down).
    min_speed: float = 0.25
    # Wrist history frames: "ticks" sends every env step's frame; "playback" one per policy step of playback (every
    # tick at full speed, every other one at half speed: the motion between frames is the training data's).
    history_pace: str = "ticks"
    # Square render size; None = the served model's larger input size.
    size: int | None = None
    video: str | None = None
    video_episodes: int = 3
    video_scale: int = 4
    # Wall seconds the loop waits for the first chunk of an episode.
    first_chunk_timeout_s: float = 60.0
    # JSON lines file: one line naming the run, then one per finished episode (written as each one ends).
    results: str | None = None
    # Continue the run in `results`: episodes already there are not run again (the run must be the same one).
    resume: bool = False
    # Each episode runs in its own session "<prefix>-<layout>" (client-chosen id); "" = one server-assigned session
    # reset per episode. With a server started with --seed (noise from seed, session id and step) an episode's
    # replies are then the same in every run: with a fixed latency the whole evaluation repeats exactly.
    session_prefix: str = ""
    # The seed of the server the run talks to, where the caller knows it (w2vla-demo --seed): recorded in the run line
    # of `results`, so --resume refuses to continue a run made against another seed.
    server_seed: int | None = None
    # The scale of the server's starting flow noise, where the caller knows it (w2vla-demo: its in-process server's
    # `noise_scale`): recorded in the run line too, so --resume refuses to mix runs sampled differently.
    server_noise_scale: float | None = None
    # Its Euler step count, where the caller knows it (w2vla-demo: `engine.num_steps`): recorded in the run line too.
    server_num_steps: int | None = None

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes: expected >= 1, got {self.episodes}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1, got {self.max_steps}")
        if self.blend not in BLENDS:
            raise ValueError(f"blend: expected one of {BLENDS}, got {self.blend!r}")
        if self.rtc_mode not in RTC_MODES:
            raise ValueError(f"rtc_mode: expected one of {RTC_MODES}, got {self.rtc_mode!r}")
        if self.latency_s is not None and self.latency_s < 0:
            raise ValueError(f"latency: expected >= 0 s, got {self.latency_s}")
        if self.resume and not self.results:
            raise ValueError("resume: needs results (--results PATH), the file the run continues")
        if self.video_scale < 1:
            raise ValueError(f"video_scale: expected >= 1, got {self.video_scale}")
        if not 0.0 < self.min_speed <= 1.0:
            raise ValueError(f"min_speed: expected in (0, 1], got {self.min_speed}")
        if self.execution_steps is not None and self.execution_steps < 1:
            raise ValueError(f"execution_steps: expected >= 1 (or None: as late as safe), got {self.execution_steps}")
        if self.history_pace not in HISTORY_PACES:
            raise ValueError(f"history_pace: expected one of {HISTORY_PACES}, got {self.history_pace!r}")
        if self.session_prefix and not _SESSION_PREFIX.fullmatch(self.session_prefix):
            raise ValueError(f"session_prefix: expected 1-59 letters, digits, '-' or '_', got {self.session_prefix!r}")

    def session_for(self, seed: int) -> str | None:
        """The session id an episode on layout ``seed`` runs in (None: the client's session, reset)."""
        return f"{self.session_prefix}-{seed}" if self.session_prefix else None


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool
    steps: int  # env steps taken (the success step when it succeeded)
    chunks: int
    starvation_events: int
    starved_ticks: int
    wall_s: float
    latency_ms_p50: float  # wall round trip of this episode's chunk requests
    stale_chunks: int = 0
    slowed_ticks: int = 0
    min_speed_played: float = 1.0
    request_errors: int = 0
    duplicates: int = 0
    observe_only: int = 0
    # env steps whose frame was not sent (history_pace "playback" while slowed down)
    frames_skipped: int = 0
    frames_sent: int = -1  # observations the session accepted (the client's step counter at the end)
    # Times the server expected another step than the client sent and the client resynchronized (after a lost reply,
    # or because another client sends to the same session id: two runs with one --session-prefix on one server), and
    # times the session was gone and the client re-created it (a server restart, TTL, or another client closed it).
    step_resyncs: int = 0
    sessions_recreated: int = 0

    def line(self, n: int, successes: int) -> str:
        tag = "success" if self.success else "FAIL   "
        return (
            f"episode {self.index + 1:>3}/{n} layout {self.seed:>3}: {tag} steps {self.steps:>3}  chunks "
            f"{self.chunks:>3}  starved {self.starved_ticks} ticks  slowed {self.slowed_ticks}  "
            f"latency p50 {self.latency_ms_p50:5.1f} ms  "
            f"wall {self.wall_s:5.1f} s   [{successes}/{self.index + 1} = {successes / (self.index + 1):.0%}]"
        )


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def _r(x: float, nd: int = 2) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


# ----------------------------------------------------------------------------------------------- video
class VideoWriter:
    """Main | wrist frames side by side, nearest-upscaled; mp4 through PyAV, GIF through Pillow."""

    def __init__(self, path: str | os.PathLike[str], fps: float, scale: int = 4) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self.scale = int(scale)
        self.frames = 0
        self._gif: list[Any] = []
        self._container = None
        self._stream = None
        self.path.parent.mkdir(parents=True, exist_ok=True)

    @property
    def is_gif(self) -> bool:
        return self.path.suffix.lower() == ".gif"

    def compose(self, images: dict[str, np.ndarray], border: tuple[int, int, int] | None = None) -> np.ndarray:
        views = [np.asarray(images[k]) for k in ("main", "wrist") if k in images] or list(images.values())
        h = max(v.shape[0] for v in views)
        views = [
            v if v.shape[0] == h else np.repeat(np.repeat(v, h // v.shape[0], 0), h // v.shape[1], 1) for v in views
        ]
        gap = np.full((h, 2, 3), 255, np.uint8)
        row = np.concatenate([x for v in views for x in (v, gap)][:-1], axis=1)
        row = np.repeat(np.repeat(row, self.scale, 0), self.scale, 1)
        if border is not None:
            b = max(2, self.scale * 2)
            row = row.copy()
            row[:b], row[-b:], row[:, :b], row[:, -b:] = border, border, border, border
        if row.shape[0] % 2 or row.shape[1] % 2:  # yuv420p wants even sides
            row = row[: row.shape[0] // 2 * 2, : row.shape[1] // 2 * 2]
        return np.ascontiguousarray(row)

    def add(self, images: dict[str, np.ndarray], border: tuple[int, int, int] | None = None, repeat: int = 1) -> None:
        frame = self.compose(images, border)
        for _ in range(repeat):
            self._write(frame)

    def _write(self, frame: np.ndarray) -> None:
        self.frames += 1
        if self.is_gif:
            from PIL import Image

            if self.frames % 2 == 0:  # GIF delays are in 10 ms units: keep every other frame of 80 Hz
                return
            self._gif.append(Image.fromarray(frame))
            return
        import av

        if self._container is None:
            from fractions import Fraction

            self._container = av.open(str(self.path), mode="w")
            rate = Fraction(self.fps).limit_denominator(1000)
            for codec in ("libx264", "h264", "mpeg4"):
                if codec in av.codecs_available:
                    break
            self._stream = self._container.add_stream(codec, rate=rate)
            self._stream.width, self._stream.height = frame.shape[1], frame.shape[0]
            self._stream.pix_fmt = "yuv420p"
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)

    def close(self) -> None:
        if self.is_gif:
            if self._gif:
                ms = int(round(2000.0 / self.fps))
                self._gif[0].save(self.path, save_all=True, append_images=self._gif[1:], duration=max(ms, 20), loop=0)
            self._gif = []
            return
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None


# ----------------------------------------------------------------------------------------------- the loop
def _observation(obs: dict[str, Any], prompt: str, observe_only: bool = False) -> Any:
    from w2vla_client.types import Observation

    state = obs.get("state")
    return Observation(
        images=dict(obs["images"]),
        instruction=prompt,
        state=None if state is None else np.asarray(state, np.float32),
        observe_only=observe_only,
    )


def _for_model(obs: dict[str, Any], state_dim: int) -> dict[str, Any]:
    """The env's observation as the served model takes it: without the state when the model has none
    (``Metadata.state_dim == 0``, trained with ``--state-dim 0``), which the server would refuse by name."""
    if state_dim == 0 and "state" in obs:
        return {k: v for k, v in obs.items() if k != "state"}
    return obs


def _step_dims(action_names: Sequence[str]) -> list[int]:
    """Gripper dims are held as steps by the controller (never ramped)."""
    return [i for i, n in enumerate(action_names) if "grip" in n.lower()]


def _rate_dims(action_names: Sequence[str]) -> list[int]:
    """Delta dims (``dx``, ``dy``, ``dz``, ...: a displacement per step) are rates for the controller: scaled by the
    playback speed when it slows down, and held at 0 (not repeated) while it is starved."""
    return rate_dims(action_names)


def run_episode(
    env: Any,
    client: Any,
    seed: int,
    cfg: EvalConfig,
    index: int = 0,
    *,
    initial_delay_s: float = 0.02,
    video: VideoWriter | None = None,
) -> tuple[EpisodeResult, list[float], list[float]]:
    """One closed-loop episode on layout ``seed`` (see the module docstring for the clock).

    Returns the result, the wall round trips (s) of the episode's chunk requests and the server's own time (ms)
    of each (the first request included in both).
    """
    from w2vla_client.controller import RealtimeController, SimClock

    spec = env.spec
    hz = float(spec.fps)
    md = client.metadata
    if abs(float(md.control_hz) - hz) > 1e-6:
        log.warning(
            "the model's control rate is %.3g Hz, the env's %.3g Hz: chunks are resampled by the controller",
            md.control_hz,
            hz,
        )
    t0 = time.perf_counter()
    clock = SimClock(hz)
    policy = SimLatencyPolicy(client, clock, cfg.latency_s, cfg.session_for(seed))
    feeder = FrameFeeder()
    ctrl = RealtimeController(
        policy,
        control_hz=hz,
        get_observation=feeder.take,
        blend=cfg.blend,
        rtc_mode=cfg.rtc_mode,
        crossfade_steps=cfg.crossfade_steps,
        step_dims=_step_dims(spec.action_names),
        execution_steps=cfg.execution_steps,
        request_margin_s=cfg.request_margin_ticks / hz,
        # a fixed latency is known: the first estimate is not the machine's warm-up round trip
        initial_delay_s=initial_delay_s if cfg.latency_s is None else cfg.latency_s,
        min_speed=cfg.min_speed,
        rate_dims=_rate_dims(spec.action_names),
        clock=clock,
    )
    ctrl.reset()  # the client's session starts over: step 0, empty wrist history
    resyncs0, recreated0 = int(getattr(client, "step_resyncs", 0)), int(getattr(client, "sessions_recreated", 0))
    sd = int(md.state_dim)
    obs = _for_model(env.reset(seed), sd)
    feeder.publish(0, obs)
    success, steps, observe_only, skipped = False, 0, 0, 0
    last_p = -math.inf  # playback position of the last frame sent
    try:
        ctrl.start(wait=False)
        if not ctrl.wait_for_first_chunk(cfg.first_chunk_timeout_s):
            raise RuntimeError(
                f"layout {seed}: no first chunk within {cfg.first_chunk_timeout_s} s "
                f"({ctrl.stats().last_error or 'no reply'})"
            )
        clock.wait_idle()
        limit = min(cfg.max_steps, spec.max_episode_steps)
        for i in range(limit):
            if i > 0:
                feeder.publish(i, obs)
                clock.advance(1)  # tick i: the request thread takes this frame if a request is due now
            p = ctrl.progress(clock.now())
            if i in feeder.claimed:
                last_p = p
            elif cfg.history_pace == "ticks" or p - last_p >= 1.0 - 1e-6:
                client.act(_observation(obs, spec.prompt, observe_only=True))
                observe_only += 1
                last_p = p
            else:
                skipped += 1
            action = ctrl.action_at(clock.now())
            if video is not None:
                video.add(obs["images"])
            obs, _, _, truncated, info = env.step(np.asarray(action, np.float32))
            obs = _for_model(obs, sd)
            steps = i + 1
            if info["success"]:
                success = True
                break
            if truncated:
                break
    finally:
        clock.close()
        ctrl.stop()
    if video is not None:
        video.add(obs["images"], border=(40, 200, 60) if success else (220, 40, 40), repeat=int(hz // 2))
    st = ctrl.stats()
    return (
        EpisodeResult(
            index=index,
            seed=seed,
            success=success,
            steps=steps,
            chunks=st.chunks_received,
            starvation_events=st.starvation_events,
            starved_ticks=st.starved_ticks,
            wall_s=time.perf_counter() - t0,
            latency_ms_p50=_pct(policy.wall_latencies, 50) * 1e3,
            stale_chunks=st.stale_chunks,
            slowed_ticks=st.slowed_ticks,
            min_speed_played=st.min_speed_played,
            request_errors=st.request_errors,
            duplicates=feeder.duplicates,
            observe_only=observe_only,
            frames_skipped=skipped,
            frames_sent=int(getattr(client, "step", -1)),
            step_resyncs=int(getattr(client, "step_resyncs", 0)) - resyncs0,
            sessions_recreated=int(getattr(client, "sessions_recreated", 0)) - recreated0,
        ),
        policy.wall_latencies,
        policy.server_ms,
    )


def warm_up(client: Any, env: Any, n: int = 3) -> float:
    """A few chunk requests in a throw-away session: the median round trip (s), the controller's first estimate."""
    obs = _for_model(env.reset(999), int(client.metadata.state_dim))  # an eval layout; nothing is scored
    lat = []
    for _ in range(n):
        t = time.perf_counter()
        client.act(_observation(obs, env.spec.prompt))
        lat.append(time.perf_counter() - t)
    client.reset()
    return float(np.median(lat[1:] if len(lat) > 1 else lat))


def evaluate(
    client: Any, cfg: EvalConfig, *, print_fn: Callable[[str], Any] | None = print, env: Any = None
) -> dict[str, Any]:
    """Run ``cfg.episodes`` episodes through ``client`` (a connected ``W2VLAClient``); returns the summary dict."""
    from w2vla_sim.envs import make_env

    t_start = time.perf_counter()
    exclude = excluded_layouts(cfg.exclude_layouts) if cfg.exclude_layouts else set()
    seeds = fresh_layouts(cfg.episodes, cfg.seed_offset, exclude)
    md = client.metadata
    size = cfg.size or max(int(md.image_size), int(md.wrist_image_size))
    own_env = env is None
    if own_env:
        env = make_env(cfg.env, size=size, max_episode_steps=max(cfg.max_steps, 1))
    spec = env.spec
    missing = [v for v in md.required_views if v not in spec.views]
    if missing:
        raise ValueError(
            f"the served model needs views {list(md.required_views)}; {cfg.env} renders "
            f"{list(spec.views)} (missing {missing})"
        )
    if md.action_dim != spec.action_dim:
        raise ValueError(f"the served model's action_dim is {md.action_dim}, {cfg.env} takes {spec.action_dim}")
    run_id = {
        "env": cfg.env,
        "model_id": md.model_id,
        "action_horizon": int(md.action_horizon),
        "blend": cfg.blend,
        "latency_s": cfg.latency_s,
        "max_steps": cfg.max_steps,
        "min_speed": cfg.min_speed,
        "history_pace": cfg.history_pace,
        "execution_steps": cfg.execution_steps,
        "image_size": size,
    }
    if cfg.blend == "rtc":
        run_id["rtc_mode"] = cfg.rtc_mode
    if cfg.session_prefix:
        run_id["session_prefix"] = cfg.session_prefix
    if cfg.server_seed is not None:
        run_id["server_seed"] = cfg.server_seed
    if cfg.server_noise_scale is not None:
        run_id["noise_scale"] = cfg.server_noise_scale
    if cfg.server_num_steps is not None:
        run_id["num_steps"] = cfg.server_num_steps
    done, out = _open_results(cfg, run_id)
    video = VideoWriter(cfg.video, spec.fps, cfg.video_scale) if cfg.video else None
    results: list[EpisodeResult] = []
    wall_lat: list[float] = []
    server_ms: list[float] = []
    try:
        est = warm_up(client, env)
        if print_fn:
            print_fn(
                f"w2vla-eval: {cfg.env} at {spec.fps:g} Hz, {cfg.episodes} fresh layouts "
                f"{seeds[0]}..{seeds[-1]} ({len(exclude)} recorded layouts excluded), model "
                f"{md.model_id or '?'} (horizon {md.action_horizon}), blend {cfg.blend}, latency "
                f"{'measured' if cfg.latency_s is None else f'{cfg.latency_s * 1e3:g} ms fixed'}; "
                f"warm round trip {est * 1e3:.1f} ms" + (f"; {len(done)} episodes from {cfg.results}" if done else "")
            )
        successes, warned_resync = 0, False
        for i, seed in enumerate(seeds):
            if seed in done:
                res, lats, srv = done[seed]
                res = dataclasses.replace(res, index=i)
            else:
                vid = video if (video is not None and i < cfg.video_episodes) else None
                res, lats, srv = run_episode(env, client, seed, cfg, i, initial_delay_s=est, video=vid)
                if out is not None:
                    rec = {"seed": seed, "result": dataclasses.asdict(res), "latencies_s": lats, "server_ms": srv}
                    out.write(json.dumps(rec) + "\n")
                    out.flush()
            results.append(res)
            # logged (stderr, --quiet too): the run's figures may come from mixed wrist histories
            if (res.step_resyncs or res.sessions_recreated) and not warned_resync:
                warned_resync = True
                log.warning(
                    "%s%s", shared_session_warning(cfg, res), " (an episode from --results)" if seed in done else ""
                )
            wall_lat += lats[1:]  # the first request of each episode is waited for at rest; kept out of the rate
            server_ms += srv[1:]
            successes += res.success
            if print_fn:
                print_fn(res.line(cfg.episodes, successes))
    finally:
        if out is not None:
            out.close()
        if video is not None:
            video.close()
        if own_env:
            env.close()
    wall = time.perf_counter() - t_start
    n = len(results)
    succ = [r for r in results if r.success]
    steps_total = sum(r.steps for r in results)
    p50 = _pct(wall_lat, 50)
    lo, hi = wilson(len(succ), n)
    summary = {
        "success_rate": round(len(succ) / n, 4),
        "episodes": n,
        "successes": len(succ),
        "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_steps": round(steps_total / n, 2),
        "mean_steps_success": round(float(np.mean([r.steps for r in succ])), 2) if succ else None,
        "actions_per_s": _r(md.action_horizon / p50 if p50 > 0 else float("nan"), 1),
        "chunk_latency_ms": {
            "p50": _r(p50 * 1e3),
            "p90": _r(_pct(wall_lat, 90) * 1e3),
            "p99": _r(_pct(wall_lat, 99) * 1e3),
            "max": _r(max(wall_lat) * 1e3 if wall_lat else float("nan")),
            "server_p50": _r(_pct(server_ms, 50)),
        },
        "starvation": sum(r.starvation_events for r in results),
        "starved_ticks": sum(r.starved_ticks for r in results),
        "chunks": sum(r.chunks for r in results),
        "actions_per_chunk_executed": _r(steps_total / max(1, sum(r.chunks for r in results)), 2),
        "observe_only": sum(r.observe_only for r in results),
        "frames_skipped": sum(r.frames_skipped for r in results),
        "history_pace": cfg.history_pace,
        "stale_chunks": sum(r.stale_chunks for r in results),
        "slowed_ticks": sum(r.slowed_ticks for r in results),
        "min_speed_played": _r(min((r.min_speed_played for r in results), default=1.0), 3),
        "min_speed": cfg.min_speed,
        "request_errors": sum(r.request_errors for r in results),
        "step_resyncs": sum(r.step_resyncs for r in results),
        "sessions_recreated": sum(r.sessions_recreated for r in results),
        "control_hz": spec.fps,
        "action_horizon": md.action_horizon,
        "blend": cfg.blend if cfg.blend != "rtc" else f"rtc ({cfg.rtc_mode})",
        "latency": "measured" if cfg.latency_s is None else f"fixed {cfg.latency_s * 1e3:g} ms",
        "sim_speed": _r(steps_total / spec.fps / wall, 3),
        "wall_s": round(wall, 1),
        "env": cfg.env,
        "model_id": md.model_id,
        "image_size": size,
        "max_steps": cfg.max_steps,
        "seeds": [seeds[0], seeds[-1]],
        "seed_offset": cfg.seed_offset,
        "excluded_layouts": len(exclude),
        "failed_seeds": [r.seed for r in results if not r.success],
        "video": cfg.video,
        "results": cfg.results,
        "episodes_resumed": sum(1 for sd in seeds if sd in done),
    }
    return summary


def shared_session_warning(cfg: EvalConfig, res: EpisodeResult) -> str:
    """The line logged the first time an episode's session changed under the run."""
    where = f"session {cfg.session_for(res.seed)!r}" if cfg.session_prefix else "its session"
    cause = "a reply lost to a deadline, the session's TTL, or a server restart"
    if cfg.session_prefix:
        cause = (
            "another client uses the same id (two runs with one --session-prefix on one server share every layout's "
            f"session and mix their wrist histories: give each run its own prefix), or {cause}"
        )
    return (
        f"layout {res.seed}: {where} changed under this run: the client resynchronized its step "
        f"{res.step_resyncs} time(s) and re-created the session {res.sessions_recreated} time(s); likely cause: "
        f"{cause} (step_resyncs and sessions_recreated in the summary and --results)"
    )


def _open_results(
    cfg: EvalConfig, run_id: dict[str, Any]
) -> tuple[dict[int, tuple[EpisodeResult, list[float], list[float]]], Any]:
    """The episodes already in ``cfg.results`` (with ``resume``) by layout seed, and the file to append to."""
    if not cfg.results:
        return {}, None
    path = Path(cfg.results)
    done: dict[int, tuple[EpisodeResult, list[float], list[float]]] = {}
    if path.exists() and path.stat().st_size:
        if not cfg.resume:
            raise ValueError(f"results: {path} already holds a run; pass --resume to continue it, or another path")
        lines = path.read_text().splitlines()
        try:
            head = json.loads(lines[0])["run"]
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"results: {path} is not a w2vla-eval results file (no run line)") from None
        if head != run_id:
            diff = sorted(k for k in set(head) | set(run_id) if head.get(k) != run_id.get(k))
            raise ValueError(f"--resume {path}: that run differs from this one in {diff}; use another --results path")
        for line in lines[1:]:
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # the line an interrupted run was writing
            done[int(rec["seed"])] = (EpisodeResult(**rec["result"]), rec["latencies_s"], rec["server_ms"])
        out = path.open("a")
        if lines[-1] and not path.read_text().endswith("\n"):
            out.write("\n")
        return done, out
    path.parent.mkdir(parents=True, exist_ok=True)
    out = path.open("w")
    out.write(json.dumps({"run": run_id}) + "\n")
    out.flush()
    return done, out


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def save_success_chart(
    labels: Sequence[str],
    rates: Sequence[float],
    ci95: Sequence[Sequence[float]],
    title: str,
    path: str | os.PathLike[str],
    xlabel: str = "task",
) -> str:
    """Success per task with its 95 % interval as a bar chart (PNG); matplotlib when installed, else Pillow.
    Returns which drew it."""
    tasks = list(labels)
    rates = [float(r) for r in rates]
    los = [float(c[0]) for c in ci95]
    his = [float(c[1]) for c in ci95]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None
    if plt is not None:
        wide = max((len(str(s)) for s in tasks), default=1) > 3
        fig, ax = plt.subplots(figsize=(1.0 + (0.9 if wide else 0.6) * len(tasks), 3.6 if wide else 3.2))
        x = np.arange(len(tasks))
        err = np.array(
            [[r - lo for r, lo in zip(rates, los, strict=True)], [hi - r for r, hi in zip(rates, his, strict=True)]]
        )
        ax.bar(x, rates, color="#4c72b0", yerr=np.clip(err, 0, None), capsize=3)
        ax.set_xticks(x, labels, rotation=30 if wide else 0, ha="right" if wide else "center", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success (95% Wilson)")
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return "matplotlib"
    from PIL import Image, ImageDraw

    step = 8 * min(16, max((len(str(s)) for s in tasks), default=1)) + 12 if tasks else 40
    step = max(40, step)
    w, h, pad, bw = 60 + step * len(tasks), 240, 30, 24
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    d.text((5, 5), title, fill="black")
    base = h - pad
    scale = h - 2 * pad - 10
    for i, (r, lo, hi) in enumerate(zip(rates, los, his, strict=True)):
        x0 = pad + step * i
        d.rectangle([x0, base - r * scale, x0 + bw, base], fill=(76, 114, 176))
        cx = x0 + bw // 2
        d.line([cx, base - hi * scale, cx, base - lo * scale], fill="black")
        d.text((x0 + 2, base + 4), str(tasks[i])[:16], fill="black")
    d.line([pad - 4, base, w - 5, base], fill="black")
    img.save(path)
    return "pillow"


# ----------------------------------------------------------------------------------------------- CLI
def build_parser(prog: str = "w2vla-eval") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        allow_abbrev=False,  # `--seed N` must not silently mean --seed-offset N (w2vla-demo's --seed seeds the server)
        description="Closed-loop evaluation of a W2-VLA server on fresh "
        "simulator layouts (see the module docstring for how latency maps onto sim time).",
        epilog="LIBERO's official protocol: w2vla-eval --suite SUITE --out DIR [--tasks ...] [--trials N] [--resume] "
        "(w2vla-eval --suite libero_spatial --help; the [libero] extra).",
    )
    add_client_arguments(p)
    add_eval_arguments(p)
    p.add_argument("--log-level", default="WARNING")
    return p


def add_client_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that reach a running server: --server, --transport, --token, --timeout-s (every suite's CLI)."""
    p.add_argument("--server", default="127.0.0.1:50051", help="HOST:PORT (or a grpc:// / http:// URL)")
    p.add_argument("--transport", choices=("grpc", "http", "zenoh"), default=None, help="default: from --server")
    p.add_argument("--token", default=os.environ.get("W2VLA_TOKEN"), help="bearer token (default $W2VLA_TOKEN)")
    p.add_argument("--timeout-s", type=float, default=30.0, help="deadline of each client call (default 30)")


def add_eval_arguments(p: argparse.ArgumentParser, episodes: int = 10) -> None:
    p.add_argument("--env", default=DEFAULT_ENV, help=f"simulator env (default {DEFAULT_ENV})")
    p.add_argument("--episodes", type=int, default=episodes, help=f"episodes (default {episodes})")
    p.add_argument("--seed-offset", type=int, default=0, help="first evaluation layout index (default 0)")
    p.add_argument(
        "--exclude-layouts",
        action="append",
        default=[],
        metavar="DATASET",
        help="a recorded dataset whose layouts (meta/w2vla_layouts.json) must not be evaluated on; repeatable",
    )
    p.add_argument("--max-steps", type=int, default=DEFAULT_MAX_STEPS, help="step limit per episode (default 500)")
    p.add_argument("--blend", choices=BLENDS, default="crossfade", help="chunk switching (default crossfade)")
    p.add_argument(
        "--rtc-mode",
        choices=RTC_MODES,
        default="vjp",
        help='with --blend rtc: "vjp" / "jacobian_free" guidance, or "prefix" (a head trained with '
        "action_head.prefix_max_delay continues the committed actions; default vjp)",
    )
    p.add_argument("--crossfade-steps", type=float, default=None, help="crossfade length in policy steps")
    p.add_argument(
        "--latency-ms",
        type=float,
        default=None,
        help="charge this fixed latency per chunk in simulated time (default: the measured round trip)",
    )
    p.add_argument(
        "--request-margin-ticks",
        type=float,
        default=1.0,
        help="slack (control ticks) on the delay estimate when choosing the request step (default 1)",
    )
    p.add_argument(
        "--execution-steps",
        type=int,
        default=EvalConfig.execution_steps,
        help="request after at most this many actions of a chunk, or earlier when the latency needs it (default 4; "
        "0 = as late as the latency allows)",
    )
    p.add_argument(
        "--min-speed",
        type=float,
        default=0.25,
        help="lowest playback speed when the delay is longer than a chunk covers at full speed: the remaining "
        "actions are time-stretched (delta actions scaled) so a chunk lasts until the next is due (default 0.25; "
        "1 = never slow down, hold when starved)",
    )
    p.add_argument(
        "--history-pace",
        choices=HISTORY_PACES,
        default="ticks",
        help="wrist history frames: one per env step (ticks, default) or one per policy step of playback "
        "(playback: while slowed down some env steps' frames are not sent)",
    )
    p.add_argument("--size", type=int, default=None, help="render size (default: the model's input size)")
    p.add_argument("--video", default=None, metavar="PATH", help="save rollouts (main | wrist): .mp4 or .gif")
    p.add_argument("--video-episodes", type=int, default=3, help="episodes in the video (default 3)")
    p.add_argument(
        "--results",
        default=None,
        metavar="PATH",
        help="JSON lines: the run, then one line per episode as it ends (an interrupted run can be resumed)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --results (finished episodes are kept)")
    p.add_argument(
        "--session-prefix",
        default="",
        metavar="PREFIX",
        help="run each episode in its own session PREFIX-<layout>: against a server started with --seed, every "
        "episode's replies repeat from run to run. Two runs at once on one server need different prefixes (the same "
        "id is one session: they would share its history; a run whose session changes under it warns and counts it, "
        "step_resyncs and sessions_recreated). Default: one server-assigned session, reset per episode",
    )
    p.add_argument("--quiet", action="store_true", help="only the final JSON line")


def config_from_args(a: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        env=a.env,
        episodes=a.episodes,
        seed_offset=a.seed_offset,
        exclude_layouts=tuple(a.exclude_layouts),
        max_steps=a.max_steps,
        blend=a.blend,
        rtc_mode=a.rtc_mode,
        crossfade_steps=a.crossfade_steps,
        latency_s=None if a.latency_ms is None else a.latency_ms / 1e3,
        request_margin_ticks=a.request_margin_ticks,
        execution_steps=a.execution_steps or None,
        min_speed=a.min_speed,
        history_pace=a.history_pace,
        size=a.size,
        video=a.video,
        video_episodes=a.video_episodes,
        results=a.results,
        resume=a.resume,
        session_prefix=a.session_prefix,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=str(args.log_level).upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        print(f"w2vla-eval: {e}", file=sys.stderr)
        return 2
    from w2vla_client import W2VLAClient, errors

    pr = None if args.quiet else (lambda s: print(s, flush=True))
    try:
        with W2VLAClient(args.server, args.transport, token=args.token, timeout_s=args.timeout_s) as client:
            client.connect()
            summary = evaluate(client, cfg, print_fn=pr)
    except (ValueError, FileNotFoundError) as e:
        print(f"w2vla-eval: {e}", file=sys.stderr)
        return 2
    except errors.W2VLAError as e:
        print(f"w2vla-eval: server error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary), flush=True)
    return 0


__all__ = [
    "EvalConfig",
    "EpisodeResult",
    "FrameFeeder",
    "SimLatencyPolicy",
    "VideoWriter",
    "evaluate",
    "excluded_layouts",
    "fresh_layouts",
    "main",
    "run_episode",
    "save_success_chart",
    "wilson",
]

if __name__ == "__main__":
    sys.exit(main())
