"""The engine: the one owner of the model; a worker thread batches requests across sessions and runs inference.

    python -c "
    import numpy as np
    from w2vla_core.model import W2VLA
    from w2vla_client.types import Observation
    from w2vla_server.config import ServerConfig
    from w2vla_server.engine import Engine
    with Engine(W2VLA.from_preset('tiny'), ServerConfig(seed=0)).start() as eng:
        sid = eng.create_session().session_id
        obs = Observation(images={v: np.zeros((64, 64, 3), np.uint8) for v in eng.metadata.required_views},
                          state=np.zeros(eng.metadata.state_dim, np.float32), session_id=sid, step=0)
        c = eng.act(obs)
        print(c.actions.shape, c.timings)
    "

Implements `w2vla_server.engine.api.EngineAPI` (transports are typed against that protocol). One request:

    act(obs) -> Preprocessor.prepare (caller's thread: validate, resize, normalize the state)
             -> admission (bounded queue: RESOURCE_EXHAUSTED when full)
             -> SessionStore.advance (step order, push the wrist frames, the padded clips; RTC reference)
             -> queue -> worker thread: collate a batch (<= max_batch, waits <= max_wait_ms for batch-mates)
             -> `W2VLA.predict_chunk` (the model's one inference path): VLM -> wrist encoder -> predictor + adapter
                -> action head (RTC-guided or plain), each stage timed through its `mark` hook, with
                torch.cuda.synchronize on CUDA; under torch.autocast when `ServerConfig.dtype` is not float32
             -> unnormalize with the checkpoint's action Normalizer -> ActionChunk (float32, future resolved)

`infer_staged` is `predict_chunk` with the timing hook, the serving dtype and the RTC guides (equal results for the
same noise: tests/server/test_engine.py). Dtype and compiling (`ServerConfig.dtype`, `.compile`): the engine casts
every weight to the serving dtype and, with `compile`, has the action head compile its Euler loop
(`FlowMatchingActionHead.compile_sampler`, CUDA graphs on CUDA), which the warm-up then compiles.

Inference never runs on the caller's thread or an event loop: `act` blocks on a `concurrent.futures.Future`,
`act_async` awaits it (the worker's completion crosses threads with one `loop.call_soon_threadsafe`). `close()`
drains: new requests get UNAVAILABLE, queued and running ones finish (up to `drain_timeout_s`), then the worker stops. Unexpected
exceptions are logged with their traceback under the request id; callers only ever see the typed
`w2vla_client.errors` classes.

Noise: with `ServerConfig.seed` set, a request's initial noise is `request_noise(request_seed(seed, session_id,
step), H, A)`, independent of which batch it lands in, so a test can recompute any reply in process. Either way it
is scaled by `noise_scale` (`ServerConfig.noise_scale`, else the checkpoint's `action_head.inference_noise_scale`):
at 0 every request starts from the zero chunk, so the same observation and history give the same chunk.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hashlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from w2vla_client.errors import (
    DeadlineExceededError,
    InferenceError,
    InvalidObservationError,
    ResourceExhaustedError,
    ServerUnavailableError,
    W2VLAError,
)
from w2vla_client.types import ActionChunk, Metadata, Observation, RTCRequest, Session, StageTimings
from w2vla_core.action_head import rtc as rtc_lib
from w2vla_core.action_head.rtc import Guide
from w2vla_core.batch import Batch
from w2vla_core.checkpoint import LoadedCheckpoint
from w2vla_core.data.normalization import Normalizer
from w2vla_server.config import ServerConfig
from w2vla_server.engine.api import new_request_id
from w2vla_server.engine.preprocess import Prepared, Preprocessor
from w2vla_server.engine.sessions import SessionStore

logger = logging.getLogger(__name__)

STAGES = ("queue", "preprocess", "vlm", "wrist_encoder", "predictor_adapter", "action_head", "postprocess", "total")
# A session counts as "active" for the batching wait if it sent a request this recently (seconds).
_ACTIVE_WINDOW_S = 2.0
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)

NEW, WARMING, READY, DRAINING, CLOSED, FAILED = "new", "warming", "ready", "draining", "closed", "failed"


def server_version() -> str:
    try:
        from importlib.metadata import version

        return version("w2vla")
    except Exception:  # noqa: BLE001 - not installed as a distribution (source tree)
        return "0.1.0"


def request_seed(base_seed: int, session_id: str, step: int) -> int:
    """The per-request noise seed derived from the server seed, the session id and the step (63-bit)."""
    digest = hashlib.blake2b(f"{base_seed}|{session_id}|{step}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def request_noise(seed: int, horizon: int, action_dim: int) -> torch.Tensor:
    """Initial flow noise (H, A) float32 for one request (CPU generator, so identical on every device)."""
    return torch.randn((horizon, action_dim), generator=torch.Generator().manual_seed(seed), dtype=torch.float32)


def _release(waiter: asyncio.Future) -> None:
    """Wake `act_async`'s waiter (on its loop), once."""
    if not waiter.done():
        waiter.set_result(None)


def _unlock(fut: _ChunkFuture) -> None:
    fut._done_lock.release()


class _ChunkFuture(concurrent.futures.Future):
    """A Future that knows its request id (for logs and typed errors).

    `wait_done` blocks on a plain lock that the future's first done-callback releases: the worker's completion then
    wakes the waiting thread once. `Future.result(timeout)` waits on the future's Condition instead, and the woken
    thread then has to take the Condition's lock, which the worker still holds while it notifies (a second
    wake-up, on the critical path of every reply)."""

    def __init__(self, request_id: str, session_id: str) -> None:
        super().__init__()
        self.request_id = request_id
        self.session_id = session_id
        self._done_lock = threading.Lock()
        self._done_lock.acquire()
        self.add_done_callback(_unlock)

    def wait_done(self, timeout: float | None) -> bool:
        """True once the future is done (result, exception or cancelled); False after `timeout` seconds."""
        if self._done_lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
            self._done_lock.release()
            return True
        return False


@dataclass
class _Request:
    request_id: str
    session_id: str
    step: int
    prepared: Prepared
    clips: Mapping[str, np.ndarray]
    generation: int | None  # None: stateless (nothing is stored back)
    guide: Guide | None
    noise: torch.Tensor | None  # (H, A) seeded N(0, I) or None (drawn by the worker, which scales both by noise_scale)
    future: _ChunkFuture
    t_receipt: float
    t_enqueue: float
    preprocess_ms: float
    recreated: bool
    normalized: bool = False  # reply in the model's normalized action space (before the action Normalizer)


@dataclass
class StageTimes:
    """Per-batch stage times in ms (the request-level ones are added by the worker)."""

    preprocess_ms: float = 0.0
    vlm_ms: float = 0.0
    wrist_encoder_ms: float = 0.0
    predictor_adapter_ms: float = 0.0
    action_head_ms: float = 0.0
    postprocess_ms: float = 0.0
    batch_size: int = 0


class _Metrics:
    """Counters and histograms for the Prometheus text exposition (no dependency)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.requests = 0
        self.ok = 0
        self.cancelled = 0
        self.errors: dict[str, int] = {}
        self.batches = 0
        self.lat_buckets = [0] * (len(_LATENCY_BUCKETS) + 1)
        self.lat_sum = 0.0
        self.batch_buckets = [0] * (len(_BATCH_BUCKETS) + 1)
        self.batch_sum = 0
        self.stage_sum = {s: 0.0 for s in STAGES}

    def error(self, code: str) -> None:
        with self.lock:
            self.errors[code] = self.errors.get(code, 0) + 1

    def observe(self, total_s: float, t: StageTimings) -> None:
        with self.lock:
            self.ok += 1
            self.lat_sum += total_s
            self.lat_buckets[
                next((i for i, b in enumerate(_LATENCY_BUCKETS) if total_s <= b), len(_LATENCY_BUCKETS))
            ] += 1
            for s in STAGES:
                self.stage_sum[s] += getattr(t, f"{s}_ms") / 1000.0

    def batch(self, n: int) -> None:
        with self.lock:
            self.batches += 1
            self.batch_sum += n
            self.batch_buckets[next((i for i, b in enumerate(_BATCH_BUCKETS) if n <= b), len(_BATCH_BUCKETS))] += 1


def _hist(
    lines: list[str],
    name: str,
    help_: str,
    bounds: Sequence[float],
    counts: Sequence[int],
    total: float,
    fmt: Callable[[float], str],
) -> None:
    lines += [f"# HELP {name} {help_}", f"# TYPE {name} histogram"]
    cum = 0
    for b, c in zip(bounds, counts, strict=False):
        cum += c
        lines.append(f'{name}_bucket{{le="{fmt(b)}"}} {cum}')
    cum += counts[-1]
    lines += [f'{name}_bucket{{le="+Inf"}} {cum}', f"{name}_sum {total:.6g}", f"{name}_count {cum}"]


class Engine:
    """Owns one W2VLA model and serves `EngineAPI` (see the module docstring).

    Args:
        model: a `W2VLA`, or the `LoadedCheckpoint` of `w2vla_core.checkpoint.load_checkpoint` (its normalizers
            are used).
        cfg: server config (device, batching, queue, sessions, RTC defaults, seed).
        normalizers: {"action": Normalizer, "state": Normalizer}; overrides the checkpoint's. Missing = identity.
        model_id: id reported in Metadata (default: cfg.model_id, else the checkpoint dir name, else the preset).

    Call `start()` (warm-up, then ready) and `close()` (drain), or use it as a context manager after `start()`.
    """

    def __init__(
        self,
        model: Any,
        cfg: ServerConfig | None = None,
        *,
        normalizers: Mapping[str, Normalizer] | None = None,
        model_id: str | None = None,
    ) -> None:
        self.cfg = cfg = cfg or ServerConfig()
        ckpt_path: Path | None = None
        norms: dict[str, Normalizer] = {}
        # What the trainer recorded in the checkpoint (`config.json` "extra": dataset, step, ...); {} otherwise.
        self._checkpoint_extra: dict[str, Any] = {}
        if isinstance(model, LoadedCheckpoint):
            norms = dict(model.normalizers)
            ckpt_path = model.path
            self._checkpoint_extra = dict(model.extra or {})
            model = model.model
        if normalizers is not None:
            norms = dict(normalizers)
        self.device = self._device(cfg.device)
        self.dtype: torch.dtype = getattr(torch, cfg.dtype)
        # The engine owns the model: eval mode, no parameter grads (RTC's VJP differentiates w.r.t. actions only),
        # every weight in the serving dtype (a no-op for a model loaded in it).
        self.model = model.to(device=self.device, dtype=self.dtype).eval().requires_grad_(False)
        mc = self.model.cfg
        self.compile_mode: str | None = None
        if cfg.compile:
            self.compile_mode = cfg.compile_mode_in_force
            self.model.action_head.compile_sampler(self.compile_mode, backend=cfg.compile_backend)
        ah = mc.action_head
        self.horizon, self.action_dim = ah.action_horizon, ah.action_dim
        self.action_norm = norms.get("action")
        if self.action_norm is not None and self.action_norm.dim != ah.action_dim:
            raise ValueError(
                f"normalizers['action']: expected dim {ah.action_dim} (model action_dim), got {self.action_norm.dim}"
            )
        self.num_steps = cfg.num_steps or ah.num_inference_steps
        self.noise_scale = float(ah.inference_noise_scale if cfg.noise_scale is None else cfg.noise_scale)
        self.preprocessor = Preprocessor(
            mc, norms, max_instruction_bytes=cfg.max_instruction_bytes, max_image_side=cfg.max_image_side
        )
        self.sessions = SessionStore(
            mc.wrist_views,
            mc.history_len,
            mc.history_stride,
            cfg.session_ttl_s,
            cfg.max_sessions,
            max_sessions_per_owner=cfg.sessions_per_client,
        )
        mid = model_id or cfg.model_id or (ckpt_path.name if ckpt_path is not None else f"{mc.name}-random")
        self._metadata = Metadata(
            model_id=mid,
            action_dim=ah.action_dim,
            action_horizon=ah.action_horizon,
            control_hz=mc.control_hz,
            image_size=mc.vlm.image_size,
            wrist_image_size=mc.wrist_encoder.img_size,
            main_views=tuple(mc.main_views),
            wrist_views=tuple(mc.wrist_views),
            required_views=self.preprocessor.required_views,
            history_len=mc.history_len,
            history_stride=mc.history_stride,
            state_dim=ah.state_dim,
            server_version=server_version(),
            session_ttl_s=cfg.session_ttl_s,
            max_sessions=cfg.max_sessions,
            vlm_views=tuple(mc.vlm_views),
        )
        self.metrics = _Metrics()
        self._cv = threading.Condition()
        self._queue: deque[_Request] = deque()
        self._reserved = 0  # admitted, not yet queued
        self._busy = False  # the worker is running a batch
        self._state = NEW
        self._recent: dict[str, float] = {}  # session id ("" = stateless) -> last request time
        self._listeners: list[Callable[[bool], None]] = []
        self._worker: threading.Thread | None = None
        self._ready_event = threading.Event()
        self._gen = torch.Generator().manual_seed(int.from_bytes(os.urandom(8), "little") & ((1 << 63) - 1))
        self.warmup_s: float | None = None
        self._sync = (lambda: torch.cuda.synchronize(self.device)) if self.device.type == "cuda" else (lambda: None)

    @staticmethod
    def _device(name: str) -> torch.device:
        dev = torch.device(name)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(
                f"device: expected an available CUDA device, got {name!r} "
                "(torch.cuda.is_available() is False; pass --device cpu)"
            )
        return dev

    # ------------------------------------------------------------------------------------------- lifecycle
    def start(self, wait: bool = True, timeout: float | None = None) -> Engine:
        """Start the worker thread (it warms up, then reports ready). `wait=True` blocks until ready."""
        with self._cv:
            if self._state != NEW:
                raise RuntimeError(f"engine: start() expected a new engine, got state {self._state!r}")
            self._state = WARMING
            self._worker = threading.Thread(target=self._run, name="w2vla-engine", daemon=True)
            self._worker.start()
        if wait:
            self.wait_ready(timeout)
        return self

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Block until ready (True) or failed/closed/timed out (False)."""
        self._ready_event.wait(timeout)
        return self.ready

    def add_state_listener(self, fn: Callable[[bool], None]) -> None:
        """Call `fn(ready)` now and on every readiness change (from the worker or the closing thread)."""
        with self._cv:
            self._listeners.append(fn)
            ready = self._state == READY
        fn(ready)

    def _set_state(self, state: str) -> None:
        with self._cv:
            old, self._state = self._state, state
            listeners = list(self._listeners)
            self._cv.notify_all()
        if (old == READY) != (state == READY):
            for fn in listeners:
                try:
                    fn(state == READY)
                except Exception:
                    logger.exception("engine state listener failed")

    def close(self, timeout: float | None = None) -> None:
        """Drain: refuse new requests (UNAVAILABLE), let queued and running ones finish, stop the worker."""
        timeout = self.cfg.drain_timeout_s if timeout is None else timeout
        with self._cv:
            if self._state in (CLOSED,):
                return
            started = self._worker is not None
        self._set_state(DRAINING)
        self._ready_event.set()
        deadline = time.monotonic() + timeout
        with self._cv:
            if self._queue or self._reserved:
                logger.info("draining %d queued request(s)", len(self._queue) + self._reserved)
            while started and (self._queue or self._reserved or self._busy):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            dropped = list(self._queue)
            self._queue.clear()
            self._state = CLOSED
            self._cv.notify_all()
        for r in dropped:
            if r.future.set_running_or_notify_cancel():
                r.future.set_exception(
                    ServerUnavailableError(
                        f"the server shut down before request {r.request_id} ran",
                        request_id=r.request_id,
                        session_id=r.session_id,
                    )
                )
        if dropped:
            logger.warning("drain timed out after %.1f s: %d queued request(s) refused", timeout, len(dropped))
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(max(0.0, deadline - time.monotonic()) + 5.0)
        self._set_state(CLOSED)
        logger.info("engine closed")

    def __enter__(self):  # -> Engine
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- EngineAPI
    @property
    def metadata(self) -> Metadata:
        return self._metadata

    @property
    def ready(self) -> bool:
        return self._state == READY

    @property
    def state(self) -> str:
        """ "new", "warming", "ready", "draining", "closed" or "failed"."""
        return self._state

    @property
    def compiled(self) -> bool:
        """True when the action head runs its compiled Euler loop (`ServerConfig.compile`)."""
        return bool(self.model.action_head.compiled)

    @property
    def precision(self) -> str:
        """ "<dtype>, eager" or "<dtype>, compiled (<mode>, <backend>)": what the startup log and /metrics say."""
        name = str(self.dtype).replace("torch.", "")
        if not self.compiled:
            return f"{name}, eager"
        return f"{name}, compiled ({self.compile_mode}, {self.cfg.compile_backend})"

    @property
    def live_sessions(self) -> int:
        return len(self.sessions)

    @property
    def checkpoint_extra(self) -> dict[str, Any]:
        """The served checkpoint's provenance (`LoadedCheckpoint.extra`; {} for a bare model)."""
        return self._checkpoint_extra

    def check_ready(self) -> None:
        st = self._state
        if st == READY:
            return
        why = {
            NEW: "is not started",
            WARMING: "is warming up",
            DRAINING: "is shutting down",
            CLOSED: "is shut down",
            FAILED: "failed to warm up (see the server log)",
        }[st]
        raise ServerUnavailableError(f"the server {why}; retry later", field="server", expected="ready", got=st)

    def _count(self, e: W2VLAError) -> None:
        self.metrics.error(e.code)

    def count_error(self, code: str) -> None:
        """Count an error a transport raised at its edge (decode, auth, size) in `metrics_text`."""
        self.metrics.error(code)

    def create_session(self, session_id: str = "", *, owner: str = "") -> Session:
        try:
            self.check_ready()
            return self.sessions.create(session_id, owner=owner)
        except W2VLAError as e:
            self._count(e)
            raise

    def reset_session(self, session_id: str) -> Session:
        try:
            self.check_ready()
            return self.sessions.reset(session_id)
        except W2VLAError as e:
            self._count(e)
            raise

    def close_session(self, session_id: str) -> None:
        try:
            self.check_ready()
            self.sessions.close(session_id)
        except W2VLAError as e:
            self._count(e)
            raise

    def act(self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False) -> ActionChunk:
        """Blocks the calling thread until the chunk is ready (never runs inference on it). `normalized`: see
        `submit`."""
        return self.result(self.submit(obs, normalized=normalized), timeout_s)

    async def act_async(
        self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False
    ) -> ActionChunk:
        """Awaits the chunk; validation runs inline (cheap), inference on the worker thread. `normalized`: see
        `submit`.

        The worker's completion wakes this coroutine with one `call_soon_threadsafe` and the deadline is a
        `call_later` on the same waiter (`asyncio.wrap_future` + `wait_for` chained two more futures through the
        loop: chunk ready -> coroutine running measured 0.13 -> 0.11 ms p50 on the openpi transport, 2-core VM).
        """
        fut = self.submit(obs, normalized=normalized)
        timeout = self._timeout(timeout_s)
        loop = asyncio.get_running_loop()
        waiter = loop.create_future()

        def wake(_: concurrent.futures.Future) -> None:  # on the worker thread (here, if already done)
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is waiting any more
                loop.call_soon_threadsafe(_release, waiter)

        fut.add_done_callback(wake)
        deadline = loop.call_later(timeout, _release, waiter)
        try:
            await waiter
        except asyncio.CancelledError:  # the caller went away (e.g. its connection closed)
            if fut.cancel():
                self._note_cancel(fut)
            raise
        finally:
            deadline.cancel()
        if not fut.done():  # woken by the deadline
            if fut.cancel():
                self._note_cancel(fut)
            raise self._deadline(fut, timeout)
        try:
            return fut.result()  # a chunk, or the typed inference error
        except concurrent.futures.CancelledError:
            raise self._cancelled(fut) from None

    def metrics_text(self) -> str:
        m = self.metrics
        with m.lock:
            lines = [
                "# HELP w2vla_requests_total Act requests received.",
                "# TYPE w2vla_requests_total counter",
                f"w2vla_requests_total {m.requests}",
                "# HELP w2vla_requests_ok_total Act requests answered with a chunk.",
                "# TYPE w2vla_requests_ok_total counter",
                f"w2vla_requests_ok_total {m.ok}",
                "# HELP w2vla_requests_cancelled_total Requests whose caller went away before they ran.",
                "# TYPE w2vla_requests_cancelled_total counter",
                f"w2vla_requests_cancelled_total {m.cancelled}",
                "# HELP w2vla_model_info The served model's dtype and whether its action head is compiled.",
                "# TYPE w2vla_model_info gauge",
                f'w2vla_model_info{{dtype="{str(self.dtype).replace("torch.", "")}",compiled="{str(self.compiled).lower()}"'
                f',compile_mode="{self.compile_mode or ""}"}} 1',
                "# HELP w2vla_errors_total Errors by code.",
                "# TYPE w2vla_errors_total counter",
            ]
            lines += [f'w2vla_errors_total{{code="{c}"}} {n}' for c, n in sorted(m.errors.items())]
            _hist(
                lines,
                "w2vla_request_latency_seconds",
                "Receipt to chunk ready, seconds.",
                _LATENCY_BUCKETS,
                m.lat_buckets,
                m.lat_sum,
                lambda b: f"{b:g}",
            )
            _hist(
                lines,
                "w2vla_batch_size",
                "Requests per forward pass.",
                _BATCH_BUCKETS,
                m.batch_buckets,
                float(m.batch_sum),
                lambda b: str(int(b)),
            )
            lines += [
                "# HELP w2vla_stage_seconds_total Time spent per stage over answered requests, seconds.",
                "# TYPE w2vla_stage_seconds_total counter",
            ]
            lines += [f'w2vla_stage_seconds_total{{stage="{s}"}} {v:.6g}' for s, v in m.stage_sum.items()]
        with self._cv:
            depth = len(self._queue)
        lines += [
            "# HELP w2vla_sessions Live sessions.",
            "# TYPE w2vla_sessions gauge",
            f"w2vla_sessions {len(self.sessions)}",
            "# HELP w2vla_sessions_evicted_total Sessions evicted after their TTL.",
            "# TYPE w2vla_sessions_evicted_total counter",
            f"w2vla_sessions_evicted_total {self.sessions.evicted_total}",
            "# HELP w2vla_queue_depth Requests waiting for the worker.",
            "# TYPE w2vla_queue_depth gauge",
            f"w2vla_queue_depth {depth}",
            "# HELP w2vla_ready 1 when the engine accepts requests.",
            "# TYPE w2vla_ready gauge",
            f"w2vla_ready {int(self.ready)}",
        ]
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------------------------------- requests
    def _timeout(self, timeout_s: float | None) -> float:
        t = self.cfg.request_timeout_s
        return t if timeout_s is None else max(0.0, min(float(timeout_s), t))

    def _deadline(self, fut: _ChunkFuture, timeout: float) -> DeadlineExceededError:
        e = DeadlineExceededError(
            f"no chunk within {timeout:.3g} s",
            field="timeout",
            expected=f"<= {timeout:.3g} s",
            got="still running",
            request_id=fut.request_id,
            session_id=fut.session_id,
        )
        self._count(e)
        return e

    def _note_cancel(self, fut: _ChunkFuture) -> None:
        with self.metrics.lock:
            self.metrics.cancelled += 1
        logger.debug("request %s cancelled by its caller", fut.request_id)

    def _cancelled(self, fut: _ChunkFuture) -> ServerUnavailableError:
        e = ServerUnavailableError("the request was cancelled", request_id=fut.request_id, session_id=fut.session_id)
        self._count(e)
        return e

    def result(self, fut: concurrent.futures.Future, timeout_s: float | None = None) -> ActionChunk:
        """Wait for a future from `submit`; DeadlineExceededError after the timeout (the request is cancelled)."""
        timeout = self._timeout(timeout_s)
        try:
            if isinstance(fut, _ChunkFuture):
                fut.wait_done(timeout)
                return fut.result(0)  # TimeoutError when still not done
            return fut.result(timeout)
        except concurrent.futures.TimeoutError:
            if fut.cancel():
                self._note_cancel(fut)
            raise self._deadline(fut, timeout) from None
        except concurrent.futures.CancelledError:
            raise self._cancelled(fut) from None

    def cancel(self, fut: concurrent.futures.Future) -> bool:
        """Cancel a request whose caller went away (True if it had not started; a running one just finishes)."""
        done = fut.cancel()
        if done and isinstance(fut, _ChunkFuture):
            self._note_cancel(fut)
        return done

    def unnormalize_actions(self, normalized: np.ndarray) -> np.ndarray:
        """Normalized actions (..., A) -> robot units float32, exactly as the engine does for its replies (the
        checkpoint's action Normalizer; a copy when the checkpoint has no action statistics)."""
        a = torch.from_numpy(np.array(normalized, dtype=np.float32))  # a copy: the input may be read-only
        if self.action_norm is None:
            return a.numpy()
        return self.action_norm.unnormalize_torch(a).numpy()

    def submit(self, obs: Observation, request_id: str | None = None, *, normalized: bool = False) -> _ChunkFuture:
        """Validate, commit to the session and queue one observation; returns the future of its chunk.

        `normalized=True`: the chunk's `actions` are the action head's output in the model's normalized action
        space, before the checkpoint's action Normalizer (`unnormalize_actions` turns them into robot units);
        with no action statistics both spaces are the same.

        Raises the typed errors of validation, admission and session ordering right away (nothing is queued and the
        session is untouched); inference errors arrive through the future.
        """
        t_receipt = time.perf_counter()
        rid = request_id or new_request_id()
        sid = getattr(obs, "session_id", "") or ""
        with self.metrics.lock:
            self.metrics.requests += 1
        try:
            self.check_ready()
            prepared = self.preprocessor.prepare(obs)
            stateless = prepared.wrist_history is not None
            if not stateless and not sid:
                raise InvalidObservationError(
                    "session_id: expected a session id (or stateless=True with wrist_history), got ''",
                    field="session_id",
                    expected="a session id, or stateless mode",
                    got="''",
                )
            if not isinstance(obs.step, int) or isinstance(obs.step, bool) or obs.step < 0:
                raise InvalidObservationError(
                    f"step: expected an int >= 0, got {obs.step!r}",
                    field="step",
                    expected="int >= 0",
                    got=repr(obs.step),
                )
            prep_ms = (time.perf_counter() - t_receipt) * 1000.0
            if getattr(obs, "observe_only", False):
                return self._observe_only(obs, prepared, rid, sid, stateless, t_receipt, prep_ms)
            with self._cv:
                self.check_ready()
                if len(self._queue) + self._reserved >= self.cfg.max_queue:
                    raise ResourceExhaustedError(
                        f"queue: at most {self.cfg.max_queue} requests may wait, the queue is full; retry later",
                        field="queue",
                        expected=f"<= {self.cfg.max_queue} queued",
                        got=f"{self.cfg.max_queue + 1}",
                    )
                self._reserved += 1
            try:
                req = self._commit(obs, prepared, rid, sid, stateless, t_receipt, prep_ms)
                req.normalized = bool(normalized)
                with self._cv:
                    self._queue.append(req)
                    now = time.monotonic()
                    self._recent[req.session_id] = now
                    if len(self._recent) > 4 * self.cfg.max_sessions:
                        self._recent = {k: t for k, t in self._recent.items() if now - t < _ACTIVE_WINDOW_S}
                    self._cv.notify_all()
            finally:
                with self._cv:
                    self._reserved -= 1
                    self._cv.notify_all()
        except W2VLAError as e:
            e.request_id = e.request_id or rid
            e.session_id = e.session_id or sid
            self._count(e)
            logger.debug("request %s (session %s): %s %s", rid, sid, e.code, e)
            raise
        except Exception:
            logger.exception("request %s (session %s): unexpected error before inference", rid, sid)
            err = InferenceError(
                f"internal error (request {rid}; the server log has the details)", request_id=rid, session_id=sid
            )
            self._count(err)
            raise err from None
        return req.future

    def _observe_only(
        self, obs: Observation, p: Prepared, rid: str, sid: str, stateless: bool, t_receipt: float, prep_ms: float
    ) -> _ChunkFuture:
        """Append the wrist frame(s) to the session history without inference; the future is already done."""
        if stateless:
            raise InvalidObservationError(
                "observe_only: expected a session (it appends to the session's history), got a stateless observation",
                field="observe_only",
                expected="observe_only with a session_id",
                got="stateless=True",
            )
        adv = self.sessions.advance(
            sid, obs.step, p.wrist_frames, rtc_prev_start=None, recreate=self.cfg.recreate_sessions
        )
        total_ms = (time.perf_counter() - t_receipt) * 1000.0
        fut = _ChunkFuture(rid, sid)
        fut.set_result(
            ActionChunk(
                actions=np.zeros((0, self.action_dim), np.float32),
                start_step=int(obs.step),
                timings=StageTimings(preprocess_ms=prep_ms, total_ms=total_ms, batch_size=0),
                server_time=time.time(),
                session_id=sid,
                request_id=rid,
                session_recreated=adv.recreated,
            )
        )
        return fut

    def _commit(
        self, obs: Observation, p: Prepared, rid: str, sid: str, stateless: bool, t_receipt: float, prep_ms: float
    ) -> _Request:
        guide = None
        if stateless:
            clips, generation, recreated = p.wrist_history, None, False
            sid = ""
        else:
            r = p.rtc
            adv = self.sessions.advance(
                sid,
                obs.step,
                p.wrist_frames,
                rtc_prev_start=None if r is None else r.prev_chunk_start_step,
                recreate=self.cfg.recreate_sessions,
            )
            clips, generation, recreated = adv.clips, adv.generation, adv.recreated
            if r is not None and adv.prev_chunk is not None:
                guide = self._guide(r, adv.prev_chunk)
        noise = None
        if self.cfg.seed is not None:
            noise = request_noise(request_seed(self.cfg.seed, sid, obs.step), self.horizon, self.action_dim)
        return _Request(
            request_id=rid,
            session_id=sid,
            step=int(obs.step),
            prepared=p,
            clips=clips,
            generation=generation,
            guide=guide,
            noise=noise,
            future=_ChunkFuture(rid, sid),
            t_receipt=t_receipt,
            t_enqueue=time.perf_counter(),
            preprocess_ms=prep_ms,
            recreated=recreated,
        )

    def _guide(self, r: RTCRequest, prev: np.ndarray) -> Guide:
        schedule = "zeros" if r.mode == "prefix" else self.cfg.rtc_schedule  # prefix: the hard mask, i < d
        w = rtc_lib.prefix_weights(self.horizon, r.delay_steps, r.executed_steps, schedule)
        y = rtc_lib.shift_chunk(prev, r.executed_steps)
        beta = r.max_guidance if r.max_guidance > 0 else self.cfg.rtc_max_guidance
        return Guide(mode=r.mode, weights=w, target=y, beta=float(beta))

    # ------------------------------------------------------------------------------------------- worker
    def _run(self) -> None:
        try:
            if self.cfg.warmup:
                self._warmup()
        except Exception:
            logger.exception("warm-up failed; the engine will refuse requests")
            self._set_state(FAILED)
            self._ready_event.set()
            return
        with self._cv:
            if self._state != WARMING:  # closed during warm-up
                self._ready_event.set()
                return
        self._set_state(READY)
        self._ready_event.set()
        logger.info(
            "engine ready on %s (model %s, %s, %d Euler steps, noise scale %g, max batch %d, max wait %.1f ms%s)",
            self.device,
            self._metadata.model_id,
            self.precision,
            self.num_steps,
            self.noise_scale,
            self.cfg.max_batch,
            self.cfg.max_wait_ms,
            "" if self.warmup_s is None else f", warm-up {self.warmup_s:.2f} s",
        )
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            try:
                self._process(batch)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _warmup(self) -> None:
        t0 = time.perf_counter()
        mc = self.model.cfg
        s, ws = mc.vlm.image_size, mc.wrist_encoder.img_size
        p = Prepared(
            vlm_images={v: np.zeros((s, s, 3), np.uint8) for v in mc.vlm_views},
            wrist_frames={v: np.zeros((ws, ws, 3), np.uint8) for v in mc.wrist_views},
            state=np.zeros(mc.action_head.state_dim, np.float32) if mc.action_head.state_dim else None,
            instruction="warm up",
            wrist_history=None,
            rtc=None,
        )
        clips = {v: np.zeros((mc.history_len, ws, ws, 3), np.uint8) for v in mc.wrist_views}
        guide = Guide(
            "vjp",
            rtc_lib.prefix_weights(self.horizon, 1, 1, self.cfg.rtc_schedule),
            torch.zeros(self.horizon, self.action_dim),
            1.0,
        )
        for n, g in ((1, None), (self.cfg.max_batch, None), (1, guide)):
            batch = self.preprocessor.collate([(p, clips)] * n, self.device)
            self.infer_staged(batch, guides=[g] * n)
        self.warmup_s = time.perf_counter() - t0

    def _expected_batch(self, now: float) -> int:
        return sum(1 for t in self._recent.values() if now - t < _ACTIVE_WINDOW_S)

    def _next_batch(self) -> list[_Request] | None:
        """Up to max_batch requests; waits at most max_wait_ms after the oldest arrived for the active sessions."""
        cfg = self.cfg
        with self._cv:
            while True:
                while not self._queue:
                    if self._state in (CLOSED, FAILED):
                        return None
                    self._cv.wait()
                deadline = self._queue[0].t_enqueue + cfg.max_wait_ms / 1000.0
                while len(self._queue) < cfg.max_batch and self._state == READY:
                    now = time.perf_counter()
                    if len({r.session_id for r in self._queue}) >= self._expected_batch(time.monotonic()):
                        break
                    if now >= deadline:
                        break
                    self._cv.wait(deadline - now)
                batch = []
                while self._queue and len(batch) < cfg.max_batch:
                    r = self._queue.popleft()
                    if r.future.set_running_or_notify_cancel():
                        batch.append(r)
                if batch:
                    self._busy = True
                    self._cv.notify_all()
                    return batch
                self._cv.notify_all()

    def _process(self, reqs: list[_Request]) -> None:
        t_start = time.perf_counter()
        n = len(reqs)
        try:
            t0 = time.perf_counter()
            batch = self.preprocessor.collate([(r.prepared, r.clips) for r in reqs], self.device)
            noise = torch.stack(
                [
                    r.noise
                    if r.noise is not None
                    else torch.randn((self.horizon, self.action_dim), generator=self._gen)
                    for r in reqs
                ]
            )
            if self.noise_scale != 1.0:  # one place for seeded and drawn noise alike
                noise = noise * self.noise_scale
            self._sync()
            collate_ms = (time.perf_counter() - t0) * 1000.0
            norm, times = self.infer_staged(batch, noise=noise, guides=[r.guide for r in reqs])
            t1 = time.perf_counter()
            norm_cpu = norm.detach().float().cpu()  # (B, H, A) normalized
            if self.action_norm is not None:
                actions = self.action_norm.unnormalize_torch(norm_cpu).numpy()
            else:
                actions = norm_cpu.numpy().copy()
            norm_np = norm_cpu.numpy()
            post_ms = (time.perf_counter() - t1) * 1000.0
        except Exception:
            ids = ", ".join(r.request_id for r in reqs)
            logger.exception("inference failed for request(s) %s", ids)
            for r in reqs:
                e = InferenceError(
                    f"inference failed (request {r.request_id}; the server log has the traceback)",
                    request_id=r.request_id,
                    session_id=r.session_id,
                )
                self._count(e)
                r.future.set_exception(e)
            return
        self.metrics.batch(n)
        for i, r in enumerate(reqs):
            if r.generation is not None:
                self.sessions.set_prev_chunk(r.session_id, r.generation, r.step, norm_np[i])
            now = time.perf_counter()
            t = StageTimings(
                queue_ms=(t_start - r.t_enqueue) * 1000.0,
                preprocess_ms=r.preprocess_ms + collate_ms,
                vlm_ms=times.vlm_ms,
                wrist_encoder_ms=times.wrist_encoder_ms,
                predictor_adapter_ms=times.predictor_adapter_ms,
                action_head_ms=times.action_head_ms,
                postprocess_ms=post_ms,
                total_ms=(now - r.t_receipt) * 1000.0,
                batch_size=n,
            )
            chunk = ActionChunk(
                actions=norm_np[i].copy() if r.normalized else actions[i],
                start_step=r.step,
                timings=t,
                server_time=time.time(),
                session_id=r.session_id,
                request_id=r.request_id,
                session_recreated=r.recreated,
            )
            self.metrics.observe(t.total_ms / 1000.0, t)
            logger.debug(
                "request %s (session %s, step %d): %.1f ms, batch %d", r.request_id, r.session_id, r.step, t.total_ms, n
            )
            r.future.set_result(chunk)

    # ------------------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def infer_staged(
        self,
        batch: Batch,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        guides: Sequence[Guide | None] | None = None,
        num_steps: int | None = None,
    ) -> tuple[torch.Tensor, StageTimes]:
        """Normalized chunks (B, H, A) float32 from `W2VLA.predict_chunk`, with the time of each stage.

        `predict_chunk(batch, num_steps=, noise=, generator=, guides=)` under the serving dtype's autocast, timed
        through its `mark` hook (device-synchronized); `guides[i]` (RTC) switches sample i to guided sampling over
        the same encoded context.
        """
        times = StageTimes(batch_size=batch.size)
        sync = self._sync
        marks = [time.perf_counter()]

        def mark(_stage: str) -> None:
            sync()
            marks.append(time.perf_counter())

        out = self.model.predict_chunk(
            batch,
            num_steps=num_steps or self.num_steps,
            noise=noise,
            generator=generator,
            guides=guides,
            autocast=self.dtype,
            mark=mark,
        )
        t0, t1, t2, t3, t4 = marks
        times.vlm_ms = (t1 - t0) * 1000.0
        times.wrist_encoder_ms = (t2 - t1) * 1000.0
        times.predictor_adapter_ms = (t3 - t2) * 1000.0
        times.action_head_ms = (t4 - t3) * 1000.0
        return out, times


def describe(engine: Engine) -> str:
    """One line about the served model (for logs)."""
    md = engine.metadata
    return (
        f"model {md.model_id}: views {list(md.main_views)} + wrist {list(md.wrist_views)}, action "
        f"({md.action_horizon}, {md.action_dim}), history {md.history_len}x{md.history_stride}, "
        f"{md.control_hz:g} Hz, state {md.state_dim}, {engine.precision}"
    )


__all__ = ["Engine", "StageTimes", "describe", "new_request_id", "request_noise", "request_seed", "server_version"]
