"""Scale-out on Ray Serve: N replicas of the engine (one model each), sessions sticky to the replica holding them.

    pip install "ray[serve]==2.61.0"
    serve run w2vla_server.scale.ray_serve:app_builder ckpt=/tmp/w2vla-tiny replicas=2          # HTTP on 127.0.0.1:8000
    python -m w2vla_server.scale.ray_serve --ckpt /tmp/w2vla-tiny --replicas 2 --http-port 8000 --grpc-port 50051
    python -m w2vla_server.scale.ray_serve --preset tiny --min-replicas 1 --max-replicas 4 --num-gpus-per-replica 1
    curl -s localhost:8000/v1/metadata                                                        # same routes as http_app

    from w2vla_server.scale.ray_serve import build_app                                              # in Python
    serve.run(build_app("/tmp/w2vla-tiny", replicas=2), name="w2vla", route_prefix="/")

The application (`build_app`) has two deployments:

* `PolicyReplica` (N replicas; `num_gpus` / `num_cpus` per replica; fixed `replicas` or autoscaling between
  `min_replicas` and `max_replicas`): each replica loads the checkpoint and owns one `Engine` (its worker thread
  batches the requests of the sessions it holds, exactly as `w2vla-serve` does on one box).
* `W2VLAIngress` (`ingress_replicas`, no GPU): the contract at the edge. HTTP through Ray Serve's own HTTP proxy,
  with `w2vla_server.transports.http_app.build_app` itself mounted as the deployment's ASGI app (same `/v1/...` routes,
  protobuf or JSON, same typed errors), and optionally gRPC (`grpc_port`): the production
  `w2vla_server.transports.grpc_service` started inside the ingress replica (unary, bidi stream, health; one ingress
  replica per node then, since they would share the port). Both call a `ClusterEngine`, an `EngineAPI` whose
  methods are calls on the `PolicyReplica` deployment handle.

Session affinity (Ray Serve's request-router API, not a balancer of ours): every call for a session carries
`handle.options(session_id=sid, multiplexed_model_id=sid)`, and the `PolicyReplica` deployment is configured with
`SessionAffinityRouter`, a `RequestRouter` subclass of Ray's experimental `ConsistentHashRouter` (the router Ray
ships to honour session stickiness) plus Ray's `MultiplexMixin`. Per request it picks exactly one replica:

1. the replica this router already sent the session to, while that replica is alive (so adding replicas never
   moves a live session, which a bare hash ring would do: the session's history would restart);
2. else the replica that reports holding the session: each replica registers the sessions it serves as
   multiplexed "models" (`@serve.multiplexed`), which Ray publishes to every router through the controller, so
   several ingress replicas or a restarted ingress agree;
3. else the consistent-hash ring (Ray's, deterministic across routers): a new session, or one whose replica died.

Never a fallback to a neighbour under backpressure (the request waits for its replica). A replica that is lost
(killed, crashed, its node gone, scaled down) is dropped from the routing set by Ray (`on_replica_actor_died` or
the controller's broadcast); a request in flight on it fails with Ray's actor error and the ingress retries it
(`failover_retries`), so it lands on a live replica, which does not know the session and, with
`recreate_sessions=True` (the default here), creates it afresh from this frame: the reply carries
`session_recreated=True` and the history restarts. It never silently continues another replica's state. With
`recreate_sessions=False` the client gets `SessionError` (NOT_FOUND) instead and the SDK re-creates the session.

Which replica answered is in every reply's request id: `<replica tag>.<request id>` (`replica_tag(request_id)`),
and the ingress's `/metrics` counts replies per replica, failovers and re-created sessions.

Not here: Zenoh and the websocket transports (use `w2vla_server.scale.zenoh_fanout` for a Zenoh router network);
Ray Serve's own gRPC proxy (`serve.start(grpc_options=...)`, not tried: the production gRPC service with its
health service and typed error trailers runs in the ingress replica instead, on its own port); moving a
session's history between replicas (a lost session restarts, flagged).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import logging
import os
import socket
import sys
import threading
import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from w2vla_client import errors
from w2vla_client.types import ActionChunk, Metadata, Observation, Session
from w2vla_server.config import ServerConfig
from w2vla_server.launch import checkpoint_choice, random_weights_refusal

try:
    import ray
    from ray import serve
    from ray.serve.config import RequestRouterConfig
    from ray.serve.experimental.consistent_hash_router import ConsistentHashRouter
    from ray.serve.request_router import MultiplexMixin
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the Ray Serve deployment needs ray[serve]: pip install 'w2vla[ray]'") from _e

log = logging.getLogger("w2vla_server.ray")

APP_NAME = "w2vla"
POLICY = "PolicyReplica"
INGRESS = "W2VLAIngress"
# Sessions each replica advertises to the routers (LRU, most recently used first). Ray's multiplexer touches a
# gauge per advertised id every 0.1 s, so this stays small; a replica holding more still serves them all (the
# routers' own sticky tables cover them), only the cross-router hint is lost for the least recently used ones.
ADVERTISED_SESSIONS_PER_REPLICA = 256
# Sessions one router remembers (LRU); entries also go when the session is closed or its replica dies.
STICKY_SESSIONS_PER_ROUTER = 100_000


# ----------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class RayServeConfig:
    """How the engine is spread over a Ray cluster (the model's own settings stay in `ServerConfig`)."""

    # Fixed number of PolicyReplica replicas (ignored when max_replicas > min_replicas: autoscaling).
    replicas: int = 1
    # Autoscaling bounds; None = `replicas` (no autoscaling). Scaling down drops the sessions of the removed
    # replica (their next reply says session_recreated).
    min_replicas: int | None = None
    max_replicas: int | None = None
    # Autoscaling target: requests in flight per replica (~ robots per replica at their control rate).
    target_ongoing_requests: float = 8.0
    # Resources of one PolicyReplica (a GPU replica: num_gpus=1; CPU here: num_gpus=0).
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    # torch intra-op threads per replica; 0 = max(1, int(num_cpus)).
    torch_threads: int = 0
    # Requests one replica takes at once (they queue and batch in its engine); None = ServerConfig.max_queue.
    max_ongoing_requests: int | None = None
    # Ingress replicas (HTTP through Ray's proxy); gRPC in the ingress needs exactly one per node.
    ingress_replicas: int = 1
    ingress_num_cpus: float = 0.0
    # gRPC served by the ingress replica on ServerConfig.host (None = off; 0 = a free port, see `/v1/cluster`).
    grpc_port: int | None = None
    # A create/act/reset whose replica was lost is retried this often on a live replica.
    failover_retries: int = 3
    # A live replica that does not hold a session re-creates it (reply flags session_recreated); False: NOT_FOUND.
    recreate_sessions: bool = True
    # Seconds a replica may take to load the model and warm up.
    warmup_timeout_s: float = 600.0
    # Which weights of `ckpt` every replica loads (`launch.CHECKPOINT_CHOICE`), as w2vla-serve's --step, --unnorm-key
    # and --base-vlm (an official W2-VLA run directory: the step, the dataset_statistics.json entry, the Qwen3-VL folder).
    step: int | None = None
    unnorm_key: str | None = None
    base_vlm: str | None = None
    # w2vla-serve's --vjepa and --trust-pickle (a step file without V-JEPA weights; pickled objects allowed).
    vjepa: str | None = None
    trust_pickle: bool = False
    # Ray Serve's per-request access log lines (one INFO line per call and hop; off: they cost time per request).
    access_log: bool = False

    def __post_init__(self) -> None:
        def check(cond: bool, name: str, expected: str) -> None:
            if not cond:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)!r}")

        check(isinstance(self.replicas, int) and self.replicas >= 1, "replicas", "an int >= 1")
        check(
            self.min_replicas is None or (isinstance(self.min_replicas, int) and self.min_replicas >= 0),
            "min_replicas",
            "None or an int >= 0",
        )
        check(
            self.max_replicas is None or (isinstance(self.max_replicas, int) and self.max_replicas >= 1),
            "max_replicas",
            "None or an int >= 1",
        )
        lo, hi = self.bounds()
        if lo > hi:
            raise ValueError(f"min_replicas: expected <= max_replicas ({hi}), got {lo}")
        check(self.target_ongoing_requests > 0, "target_ongoing_requests", "> 0")
        check(self.num_cpus >= 0, "num_cpus", ">= 0")
        check(self.num_gpus >= 0, "num_gpus", ">= 0")
        check(self.torch_threads >= 0, "torch_threads", ">= 0")
        check(
            self.max_ongoing_requests is None or self.max_ongoing_requests >= 1, "max_ongoing_requests", "None or >= 1"
        )
        check(self.ingress_replicas >= 1, "ingress_replicas", ">= 1")
        check(self.ingress_num_cpus >= 0, "ingress_num_cpus", ">= 0")
        check(self.grpc_port is None or 0 <= self.grpc_port <= 65535, "grpc_port", "None or a port in [0, 65535]")
        check(
            self.grpc_port is None or self.ingress_replicas == 1,
            "ingress_replicas",
            "1 when grpc_port is set (the ingress replica binds it)",
        )
        check(self.failover_retries >= 0, "failover_retries", ">= 0")
        check(self.warmup_timeout_s > 0, "warmup_timeout_s", "> 0")
        # `serve run ... key=value` parses values: `trust_pickle=no` must not turn into a truthy string
        check(
            self.step is None or (isinstance(self.step, int) and not isinstance(self.step, bool)),
            "step",
            "None or an int",
        )
        for name in ("unnorm_key", "base_vlm", "vjepa"):
            check(getattr(self, name) is None or isinstance(getattr(self, name), str), name, "None or a string")
        check(isinstance(self.trust_pickle, bool), "trust_pickle", "true or false")

    def bounds(self) -> tuple[int, int]:
        """(min, max) replicas; equal when not autoscaling."""
        lo = self.replicas if self.min_replicas is None else self.min_replicas
        hi = max(self.replicas, lo) if self.max_replicas is None else self.max_replicas
        if self.min_replicas is None and self.max_replicas is not None:
            lo = min(self.replicas, hi)
        return lo, hi

    @property
    def autoscaling(self) -> bool:
        lo, hi = self.bounds()
        return hi > lo


def replica_tag(request_id: str) -> str:
    """The replica that answered, from a reply's (or error's) request id `<replica tag>.<request id>`."""
    tag, sep, _ = (request_id or "").partition(".")
    return tag if sep else ""


def _lost_replica_errors() -> tuple[type[BaseException], ...]:
    """Ray's exceptions for a replica that died or cannot be reached (the request may be retried elsewhere)."""
    from ray import exceptions as rex

    return tuple(
        c
        for c in (
            getattr(rex, "ActorDiedError", None),
            getattr(rex, "ActorUnavailableError", None),
            getattr(rex, "RayActorError", None),
        )
        if c is not None
    )


# ----------------------------------------------------------------------------------------------- routing
class SessionAffinityRouter(MultiplexMixin, ConsistentHashRouter):
    """Ray Serve request router: one replica per session, for the session's whole life (see the module docstring).

    Configured on the PolicyReplica deployment through `RequestRouterConfig(request_router_class=...)`; Ray runs
    one instance inside every DeploymentHandle (each ingress replica, each proxy). `request_router_kwargs`:
    `num_virtual_nodes` (ring, default 100), `max_sticky_sessions` (LRU size of the sticky table).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._sticky: OrderedDict[str, Any] = OrderedDict()  # session id -> ReplicaID
        self._max_sticky = STICKY_SESSIONS_PER_ROUTER
        self.placements: Counter = Counter()  # how each session's replica was found ("sticky"/"holder"/"ring")

    def initialize_state(self, **kwargs: Any) -> None:
        self._max_sticky = int(kwargs.pop("max_sticky_sessions", STICKY_SESSIONS_PER_ROUTER))
        kwargs["num_fallback_replicas"] = 0  # strict affinity: a busy replica's sessions wait, never spill over
        super().initialize_state(**kwargs)

    @staticmethod
    def _session(pending_request: Any) -> str:
        if pending_request is None:
            return ""
        md = pending_request.metadata
        return md.session_id or md.multiplexed_model_id or ""

    def _place(self, sid: str) -> Any:
        """The replica for `sid`: sticky entry (alive) > a replica that reports holding it > the ring."""
        replicas = self._replicas
        rid = self._sticky.get(sid)
        if rid is not None and rid in replicas:
            self._sticky.move_to_end(sid)
            self.placements["sticky"] += 1
            return rid
        holders = sorted(
            (r for r in self._multiplexed_model_id_to_replica_ids.get(sid, ()) if r in replicas),
            key=lambda r: r.unique_id,
        )
        if holders:
            rid, how = holders[0], "holder"
        else:
            ranked = [r for r in self._lookup_ranked_replicas(sid) if r in replicas]
            rid, how = (ranked[0] if ranked else None), "ring"
            if rid is None and replicas:  # the ring lags the replica set for a moment: any live one, stably
                rid = min(replicas, key=lambda r: r.unique_id)
        if rid is None:
            return None
        if sid in self._sticky:
            self.placements["moved"] += 1
            log.info(
                "session %s: replica %s is gone, now on %s (%s)", sid, self._sticky[sid].unique_id, rid.unique_id, how
            )
        self.placements[how] += 1
        self._sticky[sid] = rid
        self._sticky.move_to_end(sid)
        while len(self._sticky) > self._max_sticky:
            self._sticky.popitem(last=False)
        return rid

    async def choose_replicas(self, candidate_replicas: list, pending_request: Any = None) -> list:
        if not candidate_replicas:
            return []
        if pending_request is not None:
            pending_request.routing_context.should_backoff = True
        sid = self._session(pending_request)
        if not sid:  # stateless request: any replica, the least loaded one wins
            return [candidate_replicas]
        # No await between the lookup and the table update: concurrent requests of one session agree.
        rid = self._place(sid)
        replica = self._replicas.get(rid) if rid is not None else None
        return [[replica]] if replica is not None else []

    def on_request_routed(self, pending_request: Any, replica_id: Any, result: Any) -> None:
        if pending_request is not None and pending_request.metadata.call_method == "close_session":
            self._sticky.pop(self._session(pending_request), None)

    def on_replica_actor_died(self, replica_id: Any) -> None:
        super().on_replica_actor_died(replica_id)
        # Ray drops the replica from the routing set; the hash ring must not place sessions on it either until
        # the controller's next broadcast rebuilds it.
        self._rebuild_ring(frozenset(self._replica_id_set))
        log.warning(
            "replica %s died; its sessions move to live replicas (re-created, flagged)",
            getattr(replica_id, "unique_id", replica_id),
        )


# ----------------------------------------------------------------------------------------------- replicas
def _load_engine(
    ckpt: str | None, preset: str, cfg: ServerConfig, timeout_s: float, choice: Mapping[str, Any] | None = None
) -> Any:
    """Load the model (`choice`: `launch.checkpoint_choice` of the `RayServeConfig`) and start a ready engine."""
    from w2vla_server.engine import Engine, describe
    from w2vla_server.launch import load_model

    model, source = load_model(
        ckpt, preset, seed=0 if cfg.seed is None else cfg.seed, device=cfg.device, dtype=cfg.dtype, **(choice or {})
    )
    engine = Engine(model, cfg)
    engine.start(wait=True, timeout=timeout_s)
    if not engine.ready:
        state = engine.state
        engine.close(timeout=0)
        raise RuntimeError(f"the engine did not become ready within {timeout_s:g} s (state {state!r})")
    log.info("replica serving %s from %s on %s", describe(engine), source, cfg.device)
    return engine


class _SessionSlot:
    """What a replica's multiplexer caches per session: nothing but the id (the engine owns the state)."""

    __slots__ = ("session_id",)

    def __init__(self, session_id: str) -> None:
        self.session_id = session_id


class PolicyReplica:
    """One replica: one model, one Engine. Methods return results or a `W2VLAError` as a value (never raise one
    across Ray), with the replica's tag prefixed to every request id."""

    def __init__(
        self,
        ckpt: str | None,
        preset: str,
        cfg: ServerConfig,
        torch_threads: int = 1,
        recreate_sessions: bool = True,
        warmup_timeout_s: float = 600.0,
        choice: Mapping[str, Any] | None = None,
    ) -> None:
        import torch

        torch.set_num_threads(max(1, int(torch_threads)))
        ctx = serve.get_replica_context()
        self.tag = ctx.replica_id.unique_id
        self.actor_name = ray.get_runtime_context().get_actor_name() or ""
        if cfg.device == "auto":
            cfg = replace(cfg, device="cuda" if torch.cuda.is_available() else "cpu")
        self.recreate = bool(recreate_sessions)
        self.engine = _load_engine(
            ckpt, preset, replace(cfg, recreate_sessions=self.recreate), warmup_timeout_s, choice
        )

    @serve.multiplexed(max_num_models_per_replica=ADVERTISED_SESSIONS_PER_REPLICA)
    async def _advertise(self, session_id: str) -> _SessionSlot:
        """Registers `session_id` as held here; Ray publishes the ids to every router (routing hints)."""
        return _SessionSlot(session_id)

    def _tagged(self, e: errors.W2VLAError) -> errors.W2VLAError:
        if not replica_tag(e.request_id):
            e.request_id = f"{self.tag}.{e.request_id or uuid.uuid4().hex[:16]}"
        return e

    async def metadata(self) -> Metadata:
        return self.engine.metadata

    async def replica_info(self) -> dict:
        """Who this replica is and what it holds (tests, `/v1/cluster`)."""
        return {
            "tag": self.tag,
            "actor_name": self.actor_name,
            "pid": os.getpid(),
            "ready": self.engine.ready,
            "sessions": sorted(self.engine.sessions.ids()),
            "device": str(self.engine.device),
        }

    async def metrics_text(self) -> str:
        return self.engine.metrics_text()

    async def create_session(self, session_id: str, owner: str = "") -> Session | errors.W2VLAError:
        try:
            s = self.engine.create_session(session_id, owner=owner)  # the quota is per replica
            await self._advertise(s.session_id)
            return s
        except errors.W2VLAError as e:
            return self._tagged(e)

    async def reset_session(self, session_id: str) -> Session | errors.W2VLAError:
        try:
            try:
                s = self.engine.reset_session(session_id)
            except errors.SessionError:
                if not self.recreate:
                    raise
                s = self.engine.create_session(session_id)  # its replica was lost: a reset starts fresh anyway
            await self._advertise(s.session_id)
            return s
        except errors.W2VLAError as e:
            return self._tagged(e)

    async def close_session(self, session_id: str) -> None | errors.W2VLAError:
        try:
            self.engine.close_session(session_id)
            return None
        except errors.W2VLAError as e:
            return self._tagged(e)

    async def act(self, obs: Observation, timeout_s: float | None = None) -> ActionChunk | errors.W2VLAError:
        try:
            chunk = await self.engine.act_async(obs, timeout_s=timeout_s)
            if chunk.session_id:
                await self._advertise(chunk.session_id)  # only sessions the engine accepted become routing hints
            return replace(chunk, request_id=f"{self.tag}.{chunk.request_id}")
        except errors.W2VLAError as e:
            return self._tagged(e)

    def check_health(self) -> None:
        """Ray Serve's health check: a replica whose engine stopped is restarted by the controller."""
        if self.engine.state in ("failed", "closed"):
            raise RuntimeError(f"engine {self.engine.state}")

    def __del__(self) -> None:
        eng = getattr(self, "engine", None)
        if eng is not None:
            eng.close(timeout=eng.cfg.drain_timeout_s)


# ----------------------------------------------------------------------------------------------- the ingress side
class _Stats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.replies: Counter = Counter()  # replica tag -> act replies
        self.failovers = 0
        self.recreated = 0
        self.lost: Counter = Counter()  # exception class name -> count
        self.edge_errors: Counter = Counter()  # error code -> count, raised by the ingress's transports


@dataclass
class _Ticket:
    obs: Observation
    cancelled: bool = False


class ClusterEngine:
    """`EngineAPI` over the PolicyReplica deployment: what the HTTP app and the gRPC service of the ingress call.

    Every session call carries the session id for the `SessionAffinityRouter`; a call whose replica is lost is
    retried (`retries`) and then lands on a live replica (see the module docstring). Sync methods (the gRPC
    service's threads, session calls of the HTTP app) block on the handle from a worker thread, never on the
    router's loop.
    """

    def __init__(self, handle: Any, metadata: Metadata, cfg: ServerConfig, retries: int = 3) -> None:
        self._handle = handle
        self._metadata = metadata
        self.cfg = cfg
        self.retries = int(retries)
        self.stats = _Stats()
        self._lost = _lost_replica_errors()
        self._ready = True
        self._listeners: list[Callable[[bool], None]] = []
        self._pool = concurrent.futures.ThreadPoolExecutor(4, thread_name_prefix="w2vla-ray-session")

    # ---------------------------------------------------------------------------------- EngineAPI
    @property
    def metadata(self) -> Metadata:
        return self._metadata

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def state(self) -> str:
        return "ready" if self._ready else "closed"

    @property
    def checkpoint_extra(self) -> dict[str, Any]:
        return {}  # the replicas hold the checkpoint; the ingress only routes

    @property
    def live_sessions(self) -> int:
        return -1  # spread over the replicas (each one's /cluster entry lists its own)

    def check_ready(self) -> None:
        if not self._ready:
            raise errors.ServerUnavailableError(
                "the ingress is shutting down; retry later", field="server", expected="ready", got="draining"
            )

    def add_state_listener(self, fn: Callable[[bool], None]) -> None:
        self._listeners.append(fn)
        fn(self._ready)

    def count_error(self, code: str) -> None:
        with self.stats.lock:
            self.stats.edge_errors[code] += 1

    def close(self) -> None:
        self._ready = False
        self._pool.shutdown(wait=False, cancel_futures=True)
        for fn in self._listeners:
            fn(False)

    def _options(self, method: str, sid: str) -> Any:
        if sid:
            return self._handle.options(method_name=method, session_id=sid, multiplexed_model_id=sid)
        return self._handle.options(method_name=method)

    def _note_lost(self, method: str, sid: str, e: BaseException, attempt: int) -> None:
        with self.stats.lock:
            self.stats.failovers += 1
            self.stats.lost[type(e).__name__] += 1
        log.warning(
            "%s for session %s: replica lost (%s: %s); retry %d/%d on a live replica",
            method,
            sid or "-",
            type(e).__name__,
            str(e).splitlines()[0][:200] if str(e) else "",
            attempt + 1,
            self.retries,
        )

    def _unavailable(self, method: str, sid: str, e: BaseException) -> errors.ServerUnavailableError:
        return errors.ServerUnavailableError(
            f"{method}: no live replica answered after {self.retries + 1} tries ({type(e).__name__}); retry later",
            field="replica",
            expected="a live PolicyReplica",
            got=type(e).__name__,
            session_id=sid,
        )

    def _result(self, out: Any) -> Any:
        if isinstance(out, errors.W2VLAError):
            raise out
        if isinstance(out, ActionChunk):
            with self.stats.lock:
                self.stats.replies[replica_tag(out.request_id)] += 1
                self.stats.recreated += int(out.session_recreated)
        return out

    async def _call(self, method: str, sid: str, *args: Any, timeout_s: float | None = None) -> Any:
        self.check_ready()
        h = self._options(method, sid)
        # The replica's engine enforces the deadline itself (a DeadlineExceededError comes back as a value); this
        # bound only catches a replica that stopped answering without dying.
        t = (timeout_s if timeout_s is not None else self.cfg.request_timeout_s) + 5.0

        async def once() -> Any:
            return await h.remote(*args)

        for attempt in range(self.retries + 1):
            try:
                return self._result(await asyncio.wait_for(once(), t))
            except asyncio.TimeoutError:
                raise errors.DeadlineExceededError(
                    f"{method}: no reply from the replica within {t:g} s",
                    field="timeout",
                    expected=f"<= {t:g} s",
                    got="no reply",
                    session_id=sid,
                ) from None
            except self._lost as e:
                if attempt == self.retries:
                    raise self._unavailable(method, sid, e) from None
                self._note_lost(method, sid, e, attempt)
                await asyncio.sleep(min(0.05 * 2**attempt, 0.5))
        raise AssertionError("unreachable")

    def _call_sync(self, method: str, sid: str, *args: Any, timeout_s: float | None = None) -> Any:
        self.check_ready()
        h = self._options(method, sid)
        t = timeout_s if timeout_s is not None else self.cfg.request_timeout_s
        for attempt in range(self.retries + 1):
            try:
                return self._result(h.remote(*args).result(timeout_s=t + 5.0))
            except self._lost as e:
                if attempt == self.retries:
                    raise self._unavailable(method, sid, e) from None
                self._note_lost(method, sid, e, attempt)
                time.sleep(min(0.05 * 2**attempt, 0.5))
            except TimeoutError:
                raise errors.DeadlineExceededError(
                    f"{method}: no reply within {t:g} s",
                    field="timeout",
                    expected=f"<= {t:g} s",
                    got="still running",
                    session_id=sid,
                ) from None
        raise AssertionError("unreachable")

    def _blocking(self, method: str, sid: str, *args: Any) -> Any:
        """A sync call, from any thread: on an event loop thread it runs on a worker thread (Ray forbids blocking
        on a handle from a running loop)."""
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return self._call_sync(method, sid, *args)
        return self._pool.submit(self._call_sync, method, sid, *args).result()

    def create_session(self, session_id: str = "", *, owner: str = "") -> Session:
        from w2vla_server.engine.sessions import SessionStore

        sid = session_id or uuid.uuid4().hex  # named here, so the router can place the session before it exists
        SessionStore.check_id(sid)
        return self._blocking("create_session", sid, sid, owner)

    def reset_session(self, session_id: str) -> Session:
        from w2vla_server.engine.sessions import SessionStore

        SessionStore.check_id(session_id)
        return self._blocking("reset_session", session_id, session_id)

    def close_session(self, session_id: str) -> None:
        from w2vla_server.engine.sessions import SessionStore

        SessionStore.check_id(session_id)
        self._blocking("close_session", session_id, session_id)

    def _sid(self, obs: Observation) -> str:
        return "" if obs.stateless else (obs.session_id or "")

    @staticmethod
    def _plain(normalized: bool) -> None:
        if normalized:
            raise errors.InvalidObservationError(
                "normalized actions are not served through the Ray ingress (the StarVLA dialect runs on a plain "
                "w2vla-serve)",
                field="normalized",
                expected="robot-unit actions",
                got="normalized=True",
            )

    def act(self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False) -> ActionChunk:
        self._plain(normalized)
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return self._call_sync("act", self._sid(obs), obs, timeout_s, timeout_s=timeout_s)
        return self._pool.submit(self._call_sync, "act", self._sid(obs), obs, timeout_s, timeout_s=timeout_s).result()

    async def act_async(
        self, obs: Observation, timeout_s: float | None = None, *, normalized: bool = False
    ) -> ActionChunk:
        self._plain(normalized)
        return await self._call("act", self._sid(obs), obs, timeout_s, timeout_s=timeout_s)

    def submit(self, obs: Observation, request_id: str | None = None, *, normalized: bool = False) -> _Ticket:
        """A ticket that `result` runs: a call routed to a replica cannot be withdrawn once sent, so until then
        `cancel` is the only way to drop it."""
        self._plain(normalized)
        return _Ticket(obs)

    def result(self, fut: _Ticket, timeout_s: float | None = None) -> ActionChunk:
        if fut.cancelled:
            raise errors.ServerUnavailableError("the request was cancelled", session_id=fut.obs.session_id)
        return self.act(fut.obs, timeout_s)

    def cancel(self, fut: _Ticket) -> bool:
        fut.cancelled = True
        return True

    def unnormalize_actions(self, normalized: np.ndarray) -> np.ndarray:
        self._plain(True)
        raise AssertionError("unreachable")

    def metrics_text(self) -> str:
        s = self.stats
        with s.lock:
            lines = [
                "# HELP w2vla_ray_replies_total Act replies through this ingress, by the replica that answered.",
                "# TYPE w2vla_ray_replies_total counter",
            ]
            lines += [f'w2vla_ray_replies_total{{replica="{t}"}} {n}' for t, n in sorted(s.replies.items())]
            lines += [
                "# HELP w2vla_ray_failovers_total Calls retried because their replica was lost.",
                "# TYPE w2vla_ray_failovers_total counter",
                f"w2vla_ray_failovers_total {s.failovers}",
                "# HELP w2vla_ray_sessions_recreated_total Replies flagged session_recreated.",
                "# TYPE w2vla_ray_sessions_recreated_total counter",
                f"w2vla_ray_sessions_recreated_total {s.recreated}",
                "# HELP w2vla_ready 1 when the ingress accepts requests.",
                "# TYPE w2vla_ready gauge",
                f"w2vla_ready {int(self._ready)}",
            ]
        return "\n".join(lines) + "\n"


@serve.ingress()
class W2VLAIngress:
    """The edge: `http_app`'s FastAPI app (through Ray's HTTP proxy) and, optionally, `grpc_service` on a port."""

    async def __init__(self, policy: Any, cfg: ServerConfig, retries: int = 3, grpc_port: int | None = None) -> None:
        self.cfg = cfg
        md = None
        for _ in range(600):  # replicas may still be loading the model
            try:
                md = await policy.options(method_name="metadata").remote()
                break
            except _lost_replica_errors():
                await asyncio.sleep(0.5)
        if md is None:
            raise RuntimeError("no PolicyReplica answered GetMetadata")
        self.engine = ClusterEngine(policy, md, cfg, retries)
        self.grpc = None
        if grpc_port is not None:
            from w2vla_server.launch import transport_kwargs
            from w2vla_server.transports.grpc_service import serve_grpc

            # the same limits, deadlines and TLS as a single server's gRPC port
            self.grpc = serve_grpc(self.engine, **{**transport_kwargs("grpc", cfg), "port": grpc_port})
            log.info("ingress gRPC listening on %s", self.grpc.address)

    def __serve_build_asgi_app__(self) -> Any:
        from w2vla_server.transports.http_app import build_app as build_http_app

        app = build_http_app(self.engine, token=self.cfg.token, max_message_bytes=self.cfg.max_message_bytes)
        engine, grpc_handle = self.engine, self.grpc

        @app.get("/v1/cluster", summary="Ray deployment: replies per replica, failovers, the ingress's gRPC address")
        async def cluster() -> dict:
            s = engine.stats
            with s.lock:
                return {
                    "replies_by_replica": dict(s.replies),
                    "failovers": s.failovers,
                    "sessions_recreated": s.recreated,
                    "lost_errors": dict(s.lost),
                    "grpc_address": grpc_handle.address if grpc_handle is not None else None,
                    "model_id": engine.metadata.model_id,
                }

        return app

    def grpc_address(self) -> str | None:
        return None if self.grpc is None else self.grpc.address

    def __del__(self) -> None:
        if getattr(self, "grpc", None) is not None:
            self.grpc.stop(2.0)
        if getattr(self, "engine", None) is not None:
            self.engine.close()


# ----------------------------------------------------------------------------------------------- the application
def build_app(
    ckpt: str | None = None,
    replicas: int = 1,
    *,
    preset: str = "tiny",
    server_config: ServerConfig | None = None,
    ray_config: RayServeConfig | None = None,
    **ray_options: Any,
) -> Any:
    """The Ray Serve application (`serve.run(build_app(...), name="w2vla", route_prefix="/")`).

    Args:
        ckpt: checkpoint directory, readable at the same path on every node (else the preset's bundled or random
            weights, as `w2vla-serve`).
        replicas: PolicyReplica replicas (one model each).
        server_config: the engine's settings (batching, sessions, seed, token, device; `host` is where the
            ingress's gRPC binds). Default `ServerConfig()`.
        ray_config / **ray_options: a `RayServeConfig`, or its fields as keywords (`min_replicas=`,
            `max_replicas=`, `num_gpus=`, `num_cpus=`, `grpc_port=`, ...).
    """
    cfg = server_config or ServerConfig(device="auto")
    rc = ray_config or RayServeConfig(replicas=replicas, **ray_options)
    if ray_config is not None and ray_options:
        rc = replace(rc, **ray_options)
    lo, hi = rc.bounds()
    threads = rc.torch_threads or max(1, int(rc.num_cpus))
    if rc.num_gpus == 0 and cfg.device.startswith("cuda"):
        raise ValueError(
            f"device: expected 'cpu' or 'auto' with num_gpus=0 (Ray gives such a replica no GPU), got {cfg.device!r}"
        )
    # "auto": cpu for CPU replicas; for GPU replicas it is resolved in each replica (Ray sets its
    # CUDA_VISIBLE_DEVICES), so the driver needs no GPU.
    pcfg = replace(cfg, device="cpu") if cfg.device == "auto" and rc.num_gpus == 0 else cfg
    scaling: dict[str, Any]
    if rc.autoscaling:
        scaling = {
            "autoscaling_config": {
                "min_replicas": lo,
                "max_replicas": hi,
                "initial_replicas": min(max(rc.replicas, lo, 1), hi),
                "target_ongoing_requests": rc.target_ongoing_requests,
            }
        }
    else:
        scaling = {"num_replicas": hi}
    policy = serve.deployment(
        PolicyReplica,
        name=POLICY,
        ray_actor_options={"num_cpus": rc.num_cpus, "num_gpus": rc.num_gpus},
        max_ongoing_requests=rc.max_ongoing_requests or cfg.max_queue,
        health_check_period_s=5.0,
        health_check_timeout_s=30.0,
        graceful_shutdown_timeout_s=cfg.drain_timeout_s,
        logging_config={"enable_access_log": rc.access_log},
        request_router_config=RequestRouterConfig(
            request_router_class=SessionAffinityRouter, request_router_kwargs={"num_virtual_nodes": 100}
        ),
        **scaling,
    ).bind(ckpt, preset, pcfg, threads, rc.recreate_sessions, rc.warmup_timeout_s, checkpoint_choice(rc))
    ingress = serve.deployment(
        W2VLAIngress,
        name=INGRESS,
        num_replicas=rc.ingress_replicas,
        ray_actor_options={"num_cpus": rc.ingress_num_cpus},
        max_ongoing_requests=4 * cfg.max_queue,
        logging_config={"enable_access_log": rc.access_log},
    ).bind(policy, cfg, rc.failover_retries, rc.grpc_port)
    return ingress


def _parse_value(v: str) -> Any:
    low = v.strip().lower()
    if low in ("none", "null", ""):
        return None
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def app_builder(args: Mapping[str, str]) -> Any:
    """`serve run w2vla_server.scale.ray_serve:app_builder ckpt=DIR replicas=2 max_batch=8 num_gpus=1 ...`: keys of
    `RayServeConfig` and `ServerConfig` (plus `ckpt`, `preset`, `allow_random_init`) as `key=value`. A paper-size
    preset without `ckpt` is refused, as by w2vla-serve."""
    vals = {k: _parse_value(v) if isinstance(v, str) else v for k, v in dict(args).items()}
    ckpt = vals.pop("ckpt", None)
    preset = vals.pop("preset", "tiny") or "tiny"
    allow_random_init = vals.pop("allow_random_init", False)
    if not isinstance(allow_random_init, bool):
        raise ValueError(f"allow_random_init: expected true or false, got {allow_random_init!r}")
    refusal = random_weights_refusal(None if ckpt is None else str(ckpt), str(preset), allow_random_init)
    if refusal:  # w2vla-serve's rule; here the flags are keys: ckpt=DIR or allow_random_init=true
        raise ValueError(
            refusal.replace("--ckpt DIR", "ckpt=DIR").replace("--allow-random-init", "allow_random_init=true")
        )
    rfields = {f.name for f in dataclasses.fields(RayServeConfig)}
    sfields = {f.name for f in dataclasses.fields(ServerConfig)}
    unknown = sorted(set(vals) - rfields - sfields)
    if unknown:
        raise ValueError(
            f"app_builder: unknown keys {unknown}; expected ckpt, preset or fields of RayServeConfig "
            f"{sorted(rfields)} / ServerConfig {sorted(sfields)}"
        )
    rc = RayServeConfig(**{k: v for k, v in vals.items() if k in rfields})
    skw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vals.items() if k in sfields and k not in rfields}
    skw.setdefault("device", "auto")
    cfg = ServerConfig(**skw)
    return build_app(
        None if ckpt is None else str(ckpt), rc.replicas, preset=str(preset), server_config=cfg, ray_config=rc
    )


# ----------------------------------------------------------------------------------------------- running it
def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class RayDeployment:
    """A running deployment: `.http_url`, `.grpc_address`, `.handle` (the ingress), `.shutdown()`."""

    http_url: str
    grpc_address: str | None
    handle: Any
    app_name: str
    started_ray: bool = False
    _closed: bool = field(default=False, repr=False)

    def policy_handle(self) -> Any:
        return serve.get_deployment_handle(POLICY, app_name=self.app_name)

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            serve.delete(self.app_name)
        except Exception:
            log.debug("serve.delete failed", exc_info=True)
        if self.started_ray:
            try:
                serve.shutdown()
            finally:
                ray.shutdown()

    def __enter__(self):  # -> RayDeployment
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def deploy(
    ckpt: str | None = None,
    replicas: int = 1,
    *,
    preset: str = "tiny",
    server_config: ServerConfig | None = None,
    ray_config: RayServeConfig | None = None,
    http_host: str = "127.0.0.1",
    http_port: int = 8000,
    address: str | None = None,
    num_cpus: int | None = None,
    app_name: str = APP_NAME,
    **ray_options: Any,
) -> RayDeployment:
    """Start (or join, `address=`) Ray, start Serve's HTTP proxy on `http_host:http_port`, deploy, wait ready."""
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address:
            kw["address"] = address
        elif num_cpus is not None:
            kw["num_cpus"] = num_cpus
        ray.init(**kw)
        started = True
    serve.start(
        http_options={"host": http_host, "port": http_port},
        logging_config={
            "enable_access_log": (ray_config.access_log if ray_config else bool(ray_options.get("access_log", False)))
        },
    )
    app = build_app(ckpt, replicas, preset=preset, server_config=server_config, ray_config=ray_config, **ray_options)
    handle = serve.run(app, name=app_name, route_prefix="/", blocking=False)
    grpc_addr = handle.grpc_address.remote().result(timeout_s=600)
    h = f"[{http_host}]" if ":" in http_host else http_host
    return RayDeployment(
        http_url=f"http://{h}:{http_port}",
        grpc_address=grpc_addr,
        handle=handle,
        app_name=app_name,
        started_ray=started,
    )


def replica_actor(tag: str, app_name: str = APP_NAME) -> Any:
    """The Ray actor of the PolicyReplica whose tag is `tag` (e.g. `replica_tag(chunk.request_id)`), for
    `ray.kill` in failure drills."""
    from ray.serve._private.common import DeploymentID, ReplicaID

    name = ReplicaID(unique_id=tag, deployment_id=DeploymentID(name=POLICY, app_name=app_name)).to_full_id_str()
    return ray.get_actor(name, namespace="serve")


def serve_from_cli(args: argparse.Namespace, cfg: ServerConfig) -> int:
    """`w2vla-serve --ray ...`: deploy on Ray (local, or `--ray-address`) and block until SIGTERM/SIGINT."""
    import signal

    rc = RayServeConfig(
        replicas=getattr(args, "replicas", 1) or 1,
        min_replicas=getattr(args, "min_replicas", None),
        max_replicas=getattr(args, "max_replicas", None),
        num_gpus=getattr(args, "num_gpus_per_replica", 0.0) or 0.0,
        num_cpus=getattr(args, "num_cpus_per_replica", 1.0),
        grpc_port=cfg.grpc_port,
        recreate_sessions=not getattr(args, "no_recreate_on_failover", False),
        **checkpoint_choice(args),
    )
    if cfg.zenoh or cfg.openpi_port is not None or cfg.starvla_port is not None:
        log.warning("--ray serves HTTP and gRPC only; Zenoh/openpi/StarVLA are off (see docs/deployment.md)")
    if cfg.http_port is None:
        print("w2vla-serve --ray: the Ray ingress needs HTTP (Ray's proxy); drop --no-http", file=sys.stderr)
        return 2
    if cfg.tls_cert is not None:  # HTTP goes through Ray's proxy, which would serve it (and the token) in clear
        print(
            "w2vla-serve --ray: --tls-cert/--tls-key are not supported with --ray (Ray's HTTP proxy serves plain "
            "HTTP); terminate TLS in front of the deployment (docs/deployment.md)",
            file=sys.stderr,
        )
        return 2
    if getattr(args, "device", "auto") == "auto":  # resolved per replica, not on this (driver) machine
        cfg = replace(cfg, device="auto")
    dep = deploy(
        getattr(args, "ckpt", None),
        rc.replicas,
        preset=getattr(args, "preset", "tiny"),
        server_config=cfg,
        ray_config=rc,
        http_host=cfg.host,
        http_port=cfg.http_port or free_port(cfg.host),
        address=getattr(args, "ray_address", None),
    )
    stop = threading.Event()  # after ray.init, which installs its own SIGTERM handler
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    log.info(
        "Ray deployment ready: HTTP %s, gRPC %s, %s",
        dep.http_url,
        dep.grpc_address or "off",
        f"replicas {rc.bounds()[0]}..{rc.bounds()[1]}" if rc.autoscaling else f"{rc.replicas} replica(s)",
    )
    try:
        while not stop.wait(0.5):
            pass
    finally:
        dep.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m w2vla_server.scale.ray_serve`: `w2vla-serve`'s flags plus the Ray ones (what `--ray` adds there)."""
    from w2vla_server.args import build_parser, config_from_args

    ap = build_parser()
    ap.prog = "python -m w2vla_server.scale.ray_serve"
    add_ray_arguments(ap)
    a = ap.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(a)
    except ValueError as e:
        print(f"w2vla-serve --ray: {e}", file=sys.stderr)
        return 2
    return serve_from_cli(a, cfg)


def add_ray_arguments(ap: argparse.ArgumentParser) -> None:
    """The `--ray` flag group (cli.py adds it with one call)."""
    have = {s for act in ap._actions for s in act.option_strings}
    if "--replicas" in have:  # cli.py already defines the group
        return
    g = ap.add_argument_group("Ray Serve scale-out (--ray)")
    if "--ray" not in have:
        g.add_argument("--ray", action="store_true", help="serve through Ray Serve replicas (pip install ray[serve])")
    g.add_argument("--replicas", type=int, default=1, help="PolicyReplica replicas, one model each (default 1)")
    g.add_argument("--min-replicas", type=int, help="autoscaling lower bound (default: --replicas)")
    g.add_argument("--max-replicas", type=int, help="autoscaling upper bound (default: --replicas)")
    g.add_argument("--num-gpus-per-replica", type=float, default=0.0, help="GPUs per replica (default 0: CPU)")
    g.add_argument("--num-cpus-per-replica", type=float, default=1.0, help="CPUs per replica (default 1)")
    g.add_argument("--ray-address", help="join this Ray cluster (default: start a local one)")
    g.add_argument(
        "--no-recreate-on-failover",
        action="store_true",
        help="a lost session gives NOT_FOUND instead of a fresh session flagged session_recreated",
    )


__all__ = [
    "APP_NAME",
    "ClusterEngine",
    "PolicyReplica",
    "RayDeployment",
    "RayServeConfig",
    "SessionAffinityRouter",
    "W2VLAIngress",
    "add_ray_arguments",
    "app_builder",
    "build_app",
    "deploy",
    "free_port",
    "main",
    "replica_actor",
    "replica_tag",
    "serve_from_cli",
]

if __name__ == "__main__":
    sys.exit(main())
