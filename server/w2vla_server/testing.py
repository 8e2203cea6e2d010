"""Run a real w2vla server in-process on 127.0.0.1 with port 0 (tests, benchmarks, transport and client work).

    from w2vla_server.testing import make_observation, start_server

    with start_server(transports=("grpc", "http"), seed=0, max_batch=4) as srv:
        srv.grpc_address          # "127.0.0.1:PORT"       (None when gRPC is off)
        srv.http_url              # "http://127.0.0.1:PORT"
        srv.engine                # the in-process Engine (act() it directly to compare)
        sid = srv.engine.create_session().session_id
        obs = make_observation(srv.metadata, session_id=sid, step=0)
        chunk = srv.engine.act(obs)

Everything here is the production code path (`launch.start_transports` builds the same transports `w2vla-serve`
does); nothing is monkeypatched. The model is the `tiny` preset with seeded random weights unless `ckpt=` or
`model=` is given; `tiny_checkpoint(dir)` writes one to disk with non-trivial normalization statistics.

API:

* `start_server(ckpt=None, preset="tiny", transports=("grpc",), *, model=None, ready=True, **config)` ->
  context manager yielding a `RunningServer`. `transports` from "grpc", "http", "zenoh", "openpi", "starvla"
  (each on port 0; Zenoh on tcp/127.0.0.1:<free>); `**config` goes to `ServerConfig` (e.g. `token="s3cret"`,
  `seed=0`, `max_batch=4`, `session_ttl_s=1`). `ready=False` starts the transports but not the engine, so the
  server answers exactly as it does while warming up (UNAVAILABLE, health NOT_SERVING) until you call
  `srv.engine.start()`. On exit the engine drains and the transports stop.
* `RunningServer`: `.engine`, `.config`, `.metadata`, `.handles` (name -> handle), `.grpc_address`, `.grpc_port`,
  `.http_url`, `.openpi_url`, `.starvla_url`, `.zenoh_endpoint`, `.zenoh_prefix`, `.grpc_channel(timeout_s=10)`
  (a ready channel with the client options of grpc_service.client_options).
* `tiny_model(seed=0)`, `tiny_normalizers(cfg)`, `tiny_checkpoint(path, seed=0) -> Path`.
* `tiny_libero_run(path, seed=0) -> (ckpt, pt)`: a tiny checkpoint shaped like LIBERO (7-D actions, 8-D state,
  20 Hz) and, beside it, the official run-directory files its clients read (`RUN/checkpoints/<x>.pt`).
* `make_observation(metadata, session_id="", step=0, *, seed=None, size=None, instruction=..., rtc=None,
  stateless=False)` -> a valid random Observation (frames at the model's sizes unless `size=` is given).
* `reference_chunk(engine, observations)` -> the chunk the server must return for the last observation of a
  session, recomputed in process from that session's own frames (needs `seed=`).
* `auth_metadata(token)` -> gRPC metadata; `grpc_error(rpc_error)` -> the typed W2VLAError from the
  `w2vla-error-bin` trailer.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from w2vla_client.types import Metadata, Observation, RTCRequest
from w2vla_server.config import ServerConfig

log = logging.getLogger(__name__)

ALL_TRANSPORTS = ("grpc", "http", "zenoh", "openpi", "starvla")


def tiny_model(seed: int = 0, preset: str = "tiny") -> Any:
    """A W2VLA of the preset with weights from `seed` (the global torch RNG is left untouched)."""
    import torch

    from w2vla_core.model import W2VLA

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return W2VLA.from_preset(preset).eval()


def tiny_normalizers(cfg: Any) -> dict[str, Any]:
    """Action and state Normalizers with non-trivial statistics for a model config (min_max, like training)."""
    from w2vla_core.data.normalization import FeatureStats, Normalizer

    def stats(dim: int, lo: float, span: float) -> FeatureStats:
        mn = lo + 0.1 * np.arange(dim)
        mx = mn + span + 0.5 * np.arange(dim)
        return FeatureStats(mean=(mn + mx) / 2, std=(mx - mn) / 4, min=mn, max=mx, q01=mn, q99=mx, count=100)

    ah = cfg.action_head
    out = {"action": Normalizer(stats(ah.action_dim, -2.0, 3.0), cfg.action_norm)}
    if ah.state_dim:
        out["state"] = Normalizer(stats(ah.state_dim, -1.0, 2.0), cfg.state_norm)
    return out


def tiny_checkpoint(path: str | Path, seed: int = 0, preset: str = "tiny") -> Path:
    """Write a checkpoint directory (weights, tokenizer, config, normalization.json) of the preset; returns it."""
    from w2vla_core.checkpoint import save_checkpoint

    model = tiny_model(seed, preset)
    return save_checkpoint(
        model,
        Path(path),
        normalizers=tiny_normalizers(model.cfg),
        extra={"source": "w2vla_server.testing.tiny_checkpoint", "seed": seed},
    )


def make_observation(
    md: Metadata,
    session_id: str = "",
    step: int = 0,
    *,
    seed: int | None = None,
    size: int | None = None,
    instruction: str = "pick up the red cube",
    rtc: RTCRequest | None = None,
    stateless: bool = False,
) -> Observation:
    """A valid random observation for `md` (from `engine.metadata` or GetMetadata).

    Frames are uint8 at the model's sizes (VLM views at `image_size`, wrist views at `wrist_image_size`) unless
    `size` is given; `stateless=True` adds a random wrist history of `history_len` frames.
    """
    rng = np.random.default_rng(seed if seed is not None else step)
    images = {}
    for v in md.required_views:
        s = size or (md.wrist_image_size if v in md.wrist_views and v not in md.main_views else md.image_size)
        images[v] = rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    state = rng.uniform(-1, 1, md.state_dim).astype(np.float32) if md.state_dim else None
    hist = {}
    if stateless:
        s = size or md.wrist_image_size
        hist = {v: rng.integers(0, 256, (md.history_len, s, s, 3), dtype=np.uint8) for v in md.wrist_views}
    return Observation(
        images=images,
        instruction=instruction,
        state=state,
        session_id=session_id,
        step=step,
        wrist_history=hist,
        stateless=stateless,
        rtc=rtc,
    )


def reference_chunk(engine: Any, observations: list[Observation]) -> np.ndarray:
    """The chunk `engine` must answer for the last of one session's observations (steps 0..t, in order), computed
    in process with `W2VLA.predict_chunk` from those frames alone: the history clip is rebuilt with
    `clip_indices` (the training padding), frames are resized like the server does, the state and actions go
    through the engine's normalizers, and the noise is the one `ServerConfig.seed` derives for (session, step).
    Compare with a tolerance (~1e-4): batching with other sessions changes float rounding, not the result.
    """
    import torch

    from w2vla_core.batch import Batch
    from w2vla_core.data.history import clip_indices
    from w2vla_server.engine import request_noise, request_seed
    from w2vla_server.engine.preprocess import resize_uint8

    if engine.cfg.seed is None:
        raise ValueError("reference_chunk: the engine needs ServerConfig.seed to derive the request noise")
    cfg = engine.model.cfg
    last = observations[-1]
    t = int(last.step)
    if [o.step for o in observations] != list(range(t + 1)):
        raise ValueError("reference_chunk: expected the session's observations of steps 0..t in order")

    def f(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).float().div(255.0)

    idx = clip_indices(t, cfg.history_len, cfg.history_stride, 0, t, "past")
    ws, vs = cfg.wrist_encoder.img_size, cfg.vlm.image_size
    wrist = {
        v: f(np.stack([resize_uint8(observations[i].images[v], ws) for i in idx])).permute(3, 0, 1, 2)[None]
        for v in cfg.wrist_views
    }  # (1, 3, h, S, S)
    images = {v: f(resize_uint8(last.images[v], vs)).permute(2, 0, 1)[None] for v in cfg.vlm_views}
    state = None
    if last.state is not None:
        s = np.asarray(last.state, np.float32)
        norm = engine.preprocessor.state_norm
        state = torch.from_numpy(norm.normalize(s) if norm is not None else s)[None]
    batch = Batch(images=images, wrist_history=wrist, instructions=[last.instruction], state=state)
    ah = cfg.action_head
    noise = request_noise(request_seed(engine.cfg.seed, last.session_id, t), ah.action_horizon, ah.action_dim)
    noise = noise * engine.noise_scale  # as the engine's worker scales it
    out = engine.model.predict_chunk(batch, num_steps=engine.num_steps, noise=noise[None].to(engine.device))
    out = out[0].float().cpu().numpy()
    return engine.action_norm.unnormalize(out) if engine.action_norm is not None else out


def auth_metadata(token: str | None) -> list[tuple[str, str]]:
    """gRPC call metadata carrying the bearer token (empty without one)."""
    return [("authorization", f"Bearer {token}")] if token else []


def grpc_error(exc: Any) -> Any:
    """The typed W2VLAError a failed gRPC call carries (from its `w2vla-error-bin` trailer)."""
    from w2vla_client.transports.grpc_transport import error_from_rpc

    return error_from_rpc(exc)


@dataclass
class RunningServer:
    engine: Any
    config: ServerConfig
    handles: dict[str, Any] = field(default_factory=dict)
    _channels: list[Any] = field(default_factory=list)

    @property
    def metadata(self) -> Metadata:
        return self.engine.metadata

    def _port(self, name: str) -> int | None:
        h = self.handles.get(name)
        return None if h is None else int(h.port)

    @property
    def grpc_port(self) -> int | None:
        return self._port("grpc")

    @property
    def grpc_address(self) -> str | None:
        p = self.grpc_port
        return None if p is None else f"127.0.0.1:{p}"

    @property
    def http_url(self) -> str | None:
        p = self._port("http")
        return None if p is None else f"http://127.0.0.1:{p}"

    @property
    def openpi_url(self) -> str | None:
        p = self._port("openpi")
        return None if p is None else f"ws://127.0.0.1:{p}"

    @property
    def starvla_url(self) -> str | None:
        p = self._port("starvla")
        return None if p is None else f"ws://127.0.0.1:{p}"

    @property
    def zenoh_endpoint(self) -> str | None:
        h = self.handles.get("zenoh")
        return None if h is None else next(iter(h.endpoints))

    @property
    def zenoh_prefix(self) -> str:
        return self.config.zenoh_prefix

    def grpc_channel(self, timeout_s: float = 10.0) -> Any:
        """A channel to this server with our client options, ready; closed when the server stops."""
        import grpc

        from w2vla_server.transports.grpc_service import client_options

        if self.grpc_address is None:
            raise RuntimeError("grpc_channel: this server was started without the 'grpc' transport")
        ch = grpc.insecure_channel(self.grpc_address, options=client_options(self.config.max_message_bytes))
        grpc.channel_ready_future(ch).result(timeout=timeout_s)
        self._channels.append(ch)
        return ch


@contextlib.contextmanager
def start_server(
    ckpt: str | Path | None = None,
    preset: str = "tiny",
    transports: tuple[str, ...] = ("grpc",),
    *,
    model: Any = None,
    ready: bool = True,
    **config: Any,
) -> Iterator[RunningServer]:
    """Start an engine and the given transports on 127.0.0.1, port 0 each; see the module docstring."""
    from w2vla_server.engine import Engine
    from w2vla_server.launch import start_transports, stop_transports

    unknown = [t for t in transports if t not in ALL_TRANSPORTS]
    if unknown:
        raise ValueError(f"transports: expected a subset of {ALL_TRANSPORTS}, got unknown {unknown}")
    ports = {f"{t}_port": (0 if t in transports else None) for t in ("grpc", "http", "openpi", "starvla")}
    cfg = ServerConfig(host="127.0.0.1", zenoh="zenoh" in transports, zenoh_listen=("tcp/127.0.0.1:0",), **ports)
    cfg = replace(cfg, **config)
    if model is None:
        if ckpt is not None:
            from w2vla_core.checkpoint import load_checkpoint

            model = load_checkpoint(ckpt)
        else:
            model = tiny_model(0, preset)
    engine = Engine(model, cfg)
    handles: dict[str, Any] = {}
    srv = RunningServer(engine=engine, config=cfg)
    try:
        if ready:
            engine.start(wait=True, timeout=120)
            if not engine.ready:
                raise RuntimeError(f"start_server: the engine did not become ready (state {engine.state!r})")
        handles = start_transports(engine, cfg)
        srv.handles = handles
        yield srv
    finally:
        for ch in srv._channels:
            ch.close()
        engine.close(timeout=cfg.drain_timeout_s)
        stop_transports(handles, 2.0)


__all__ = [
    "ALL_TRANSPORTS",
    "RunningServer",
    "auth_metadata",
    "grpc_error",
    "make_observation",
    "reference_chunk",
    "start_server",
    "tiny_checkpoint",
    "tiny_model",
    "tiny_normalizers",
]


def tiny_libero_run(path: str | Path, seed: int = 0) -> tuple[Path, Path]:
    """A tiny checkpoint shaped like LIBERO (7-D actions, 8-D state, 20 Hz, random weights from `seed`) in
    `path/ckpt`, and the official run-directory files the official clients read (config.yaml,
    dataset_statistics.json under `path/run`); returns (checkpoint dir, the run's checkpoints/<x>.pt path)."""
    import dataclasses

    import torch

    from w2vla_core.checkpoint import save_checkpoint
    from w2vla_core.config import get_config
    from w2vla_core.model import W2VLA
    from w2vla_core.official.convert import write_client_files

    root = Path(path)
    ah = dataclasses.replace(get_config("tiny").action_head, action_dim=7, state_dim=8)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = W2VLA.from_preset("tiny", action_head=ah, control_hz=20.0).eval()
    ckpt = save_checkpoint(
        model,
        root / "ckpt",
        normalizers=tiny_normalizers(model.cfg),
        extra={"dataset": "/data/libero_spatial_no_noops/", "source": "w2vla_server.testing.tiny_libero_run"},
    )
    return ckpt, write_client_files(ckpt, root / "run")
