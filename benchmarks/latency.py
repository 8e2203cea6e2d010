"""W2-VLA latency benchmark: action generation rate in process, per stage, and through every transport.

    python benchmarks/latency.py                                   # bundled checkpoint, else the tiny preset
    python benchmarks/latency.py --preset tiny --transports grpc,http,zenoh,openpi --sessions 1,4,8
    python benchmarks/latency.py --device cuda --preset w2vla-4b --dtype bfloat16 --compile --transports none

What it measures (benchmarks/README.md explains every number):

1. **In process** (the baseline): one observation (the model's views as uint8 frames at the model's image size, the
   state, a wrist history clip) goes through the engine's own staged path, `Engine.infer_staged` (the code the
   server runs: `W2VLA.predict_chunk`, VLM -> wrist encoder -> predictor + adapter -> action head, each stage
   device-synchronized by its timing hook), plus the engine's preprocessing (validate, resize, collate) and
   postprocessing (copy to the host, unnormalize). The engine is the server's own, built with
   `ServerConfig(dtype=--dtype, compile=--compile, compile_mode=--compile-mode)`: the serving dtype's autocast
   and, compiled, the action head's whole Euler loop under torch.compile. A compiled run first times 3 chunks
   (the compile) and compares one chunk with the eager loop on the same noise (`head.eager_sampling()`).
   `--chunks` chunks after `--warmup` warm-up ones; p50/p90/p99 per stage and for the whole chunk.
   Action generation rate = chunk length / p50 chunk latency; the run passes when it is > 80 Hz (the W2-VLA paper's
   real-time claim: a 16-action chunk in 183 ms, 87.43 Hz, on its robot).
2. **Per transport** (gRPC, HTTP, Zenoh, openpi websocket), against a server this script starts in process on
   127.0.0.1 (port 0) with the production transports (`w2vla_server.launch.start_transports`): one session, requests
   back to back, the same observation through `engine.act` in process first (`--baseline separate`, the default;
   `interleaved` puts one in-process act before each request instead). Round trip p50/p90/p99, and the overhead =
   round trip minus the server's own receipt-to-chunk time for that request (the reply's `StageTimings.total_ms`),
   compared with the loopback floors in `FLOORS_MS` below and with 1 ms. The difference of the
   round-trip and in-process p50s is reported too.
3. **Sessions in parallel** (`--sessions 1,4,8`): that many robots, one thread and one session each, back to back
   against a server with the default batching (`ServerConfig.max_batch`, `max_wait_ms`): throughput in chunks/s and
   actions/s, latency, and the mean batch size the replies' timings report.

Prints a table (stdout), saves a PNG plot (`--plot`; matplotlib, else a PIL bar chart), and ends with one JSON line.
Exit status: 0 when the in-process rate is > `--target-hz` (80), 1 when it is not, 2 for a usage or environment
error (for example `--device cuda` without CUDA).

A transport whose module, dependency or client is missing, or that fails, is skipped with a note (in the table and
under "notes" in the JSON) instead of stopping the run.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import json
import logging
import math
import os
import platform
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
try:  # an editable install provides these; a bare copy of the repository (the GPU check) may not
    import w2vla_server  # noqa: F401
except ImportError:  # pragma: no cover - depends on the install
    for p in (REPO, REPO / "server", REPO / "client"):
        sys.path.insert(0, str(p))

import torch

from w2vla_server.config import COMPILE_MODES

log = logging.getLogger("w2vla.bench")

TRANSPORTS = ("grpc", "http", "zenoh", "openpi")
MODEL_STAGES = ("vlm", "wrist_encoder", "predictor_adapter", "action_head")
STAGES = ("preprocess", *MODEL_STAGES, "postprocess")
DEFAULT_TARGET_HZ = 80.0

# Loopback floors measured on this project's 2-core VM on 2026-12-13 with a standalone benchmark (not shipped): a
# trivial handler in its own process, back to back, p50 range over default and malloc-tuned runs; 2 x 224x224x3
# uint8 + state = 301 KB. The row matching each transport as we build it; the target is our overhead within ~1 ms
# of these (benchmarks/README.md, `floor p50`).
FLOORS_MS: dict[str, tuple[float, float, str]] = {
    "grpc": (0.68, 0.80, "gRPC bidi stream, sync server + sync client (iterator)"),  # W2VLAClient's act path
    "http": (0.65, 1.06, "uvicorn httptools+uvloop, raw bytes, stdlib http.client + NODELAY"),
    "zenoh": (0.45, 0.68, "Zenoh TCP querier (NONE consolidation), with/without SHM optimisation"),
    "openpi": (0.38, 0.73, "websockets asyncio server + sync client, msgpack (openpi)"),
}
FLOOR_PAYLOAD_BYTES = 2 * 224 * 224 * 3 + 4 * 8


class BenchError(Exception):
    """A usage or environment problem: printed as one line, exit status 2."""


# ----------------------------------------------------------------------------------------------- small helpers
def pct(xs: Sequence[float]) -> dict[str, float]:
    """p50/p90/p99 (linear interpolation) and the mean of a non-empty sample, in the sample's unit."""
    a = np.asarray(list(xs), dtype=np.float64)
    if a.size == 0:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "mean": float("nan"), "n": 0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "mean": float(a.mean()), "n": int(a.size)}


def rounded(x: Any, nd: int = 3) -> Any:
    """Round every float in a JSON-like structure (NaN/inf become None, so the JSON line stays valid)."""
    if isinstance(x, float):
        return None if not math.isfinite(x) else round(x, nd)
    if isinstance(x, dict):
        return {k: rounded(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v, nd) for v in x]
    return x


def load_avg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return None


def memory_mib(device: torch.device) -> dict[str, float | None]:
    """Memory so far, MiB: on CUDA torch's allocated now and peak allocated / reserved on `device` since the process
    started (weights, activations, compile and CUDA-graph pools); the process's peak resident set on the host."""
    out: dict[str, float | None] = {
        "device_allocated": None,
        "device_peak_allocated": None,
        "device_peak_reserved": None,
    }
    if device.type == "cuda":
        out["device_allocated"] = torch.cuda.memory_allocated(device) / 2**20
        out["device_peak_allocated"] = torch.cuda.max_memory_allocated(device) / 2**20
        out["device_peak_reserved"] = torch.cuda.max_memory_reserved(device) / 2**20
    try:
        import resource

        out["host_peak_rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    except (ImportError, OSError):  # pragma: no cover - not on Linux
        out["host_peak_rss"] = None
    return out


def parse_sessions(s: str) -> list[int]:
    s = s.strip()
    if s in ("", "0", "none", "off"):
        return []
    try:
        out = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated session counts such as 1,4,8, got {s!r}") from None
    if any(n < 1 for n in out):
        raise argparse.ArgumentTypeError(f"expected session counts >= 1, got {s!r}")
    return out


def parse_transports(s: str) -> list[str]:
    s = s.strip()
    if s in ("", "none", "off"):
        return []
    out = [t.strip() for t in s.split(",") if t.strip()]
    bad = [t for t in out if t not in TRANSPORTS]
    if bad:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated subset of {','.join(TRANSPORTS)} (or none), got unknown {bad}"
        )
    return list(dict.fromkeys(out))


def positive(kind: type, minimum: float = 1) -> Callable[[str], Any]:
    def conv(s: str) -> Any:
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected >= {minimum}, got {v}")
        return v

    return conv


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="benchmarks/latency.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--ckpt", help="checkpoint directory (w2vla-train output)")
    src.add_argument(
        "--preset",
        help="random-weight model of a preset (tiny, w2vla-4b). Default: the bundled "
        "checkpoint (w2vla_sim/assets/) when there is one, else tiny",
    )
    ap.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    ap.add_argument(
        "--dtype",
        default="auto",
        choices=("auto", "float32", "bfloat16", "float16"),
        help="serving dtype (ServerConfig.dtype, w2vla-serve --dtype): bfloat16 / float16 cast every weight and run "
        "W2VLA.predict_chunk under torch.autocast (auto: bfloat16 on CUDA, float32 on CPU)",
    )
    ap.add_argument(
        "--transports",
        type=parse_transports,
        default=list(TRANSPORTS),
        metavar="LIST",
        help=f"comma-separated subset of {','.join(TRANSPORTS)}, or none (default: all)",
    )
    ap.add_argument("--chunks", type=positive(int), default=200, help="timed chunks per measurement (default 200)")
    ap.add_argument("--warmup", type=positive(int, 0), default=20, help="untimed chunks first (default 20)")
    ap.add_argument(
        "--sessions",
        type=parse_sessions,
        default=[1, 4, 8],
        metavar="LIST",
        help="parallel session counts, e.g. 1,4,8; none to skip (default 1,4,8)",
    )
    ap.add_argument(
        "--parallel-transport",
        default="auto",
        help="transport of the parallel-sessions run: auto (grpc if listed, else the first client "
        "transport, else inproc), grpc, http, zenoh or inproc",
    )
    ap.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the action head's whole Euler loop (ServerConfig.compile, w2vla-serve --compile; CUDA: "
        "mode reduce-overhead = CUDA graphs of the loop; CPU: inductor default); falls back to eager with a note",
    )
    ap.add_argument(
        "--compile-mode",
        default=None,
        choices=COMPILE_MODES,
        help="torch.compile mode with --compile (ServerConfig.compile_mode; default: reduce-overhead on CUDA, "
        "default on CPU)",
    )
    ap.add_argument(
        "--compile-backend",
        default="inductor",
        help="torch.compile backend with --compile (ServerConfig.compile_backend; default inductor; aot_eager / "
        "eager trace without generating code)",
    )
    ap.add_argument(
        "--baseline",
        default="separate",
        choices=("separate", "interleaved"),
        help="the in-process acts per transport: a separate block, then the requests back to back "
        "(default), or one before each request",
    )
    ap.add_argument(
        "--no-bare",
        action="store_true",
        help="skip the bare-transport baselines (a minimal gRPC / websocket / Zenoh server that spends "
        "the same compute per request and replies 200 bytes: the transport's own overhead here; "
        "then the same with no compute, 'bare0')",
    )
    ap.add_argument(
        "--no-malloc-tuning",
        action="store_true",
        help="keep glibc's malloc thresholds (default: raise them as w2vla-serve does, w2vla_client.tuning)",
    )
    ap.add_argument("--threads", type=positive(int), default=2, help="torch.set_num_threads (default 2)")
    ap.add_argument(
        "--omp-wait-policy",
        default="env",
        choices=("env", "passive", "active"),
        help="OpenMP idle threads: env (leave OMP_WAIT_POLICY as it is), passive (sleep) or active "
        "(spin). libgomp reads it at start-up, so the script re-executes itself with it set",
    )
    ap.add_argument(
        "--payload-size",
        type=positive(int, 8),
        default=None,
        metavar="PX",
        help="side of the frames sent (default: the model's image size; 224 sends the 301 KB payload "
        "the FLOORS_MS floors were measured with)",
    )
    ap.add_argument("--max-batch", type=positive(int), default=None, help="server max_batch (default: ServerConfig)")
    ap.add_argument(
        "--max-wait-ms",
        type=positive(float, 0.0),
        default=None,
        help="server batching wait for the parallel run (default: ServerConfig)",
    )
    ap.add_argument(
        "--target-hz",
        type=positive(float, 0.0),
        default=DEFAULT_TARGET_HZ,
        help="pass when the in-process rate is above this (default 80)",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights and inputs (default 0)")
    ap.add_argument(
        "--plot",
        default=None,
        metavar="PATH",
        help="PNG path (default: <tmp>/w2vla-latency-<preset>-<device>.png); none to skip",
    )
    ap.add_argument("--json-only", action="store_true", help="print only the final JSON line on stdout")
    ap.add_argument("--log-level", default="WARNING", help="logging level of the server and this script")
    return ap


# ----------------------------------------------------------------------------------------------- model
@dataclasses.dataclass
class Setup:
    model: Any  # W2VLA or LoadedCheckpoint
    cfg: Any  # W2VLAConfig
    device: torch.device
    dtype: torch.dtype
    preset: str
    source: str
    checkpoint: str | None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise BenchError(f"--device: expected auto, cpu, cuda or cuda:N, got {name!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise BenchError(
                f"--device {name}: CUDA is not available on this machine "
                f"(torch {torch.__version__}, torch.cuda.is_available() is False); "
                "run with --device cpu (e.g. --preset tiny) or on a GPU host"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise BenchError(f"--device {name}: expected an index < {torch.cuda.device_count()} (visible GPUs)")
    elif dev.type != "cpu":
        raise BenchError(f"--device: expected cpu or cuda, got {name!r}")
    return dev


def bundled_checkpoint() -> Path | None:
    """The tiny checkpoint shipped under w2vla_sim/assets/ (what w2vla-serve serves without --ckpt), if any."""
    from w2vla_server.launch import bundled_checkpoint as find

    return find("tiny")


def build_setup(a: argparse.Namespace, device: torch.device, notes: list[str]) -> Setup:
    """The model to measure, loaded the way `w2vla-serve` loads it (`w2vla_server.launch.load_model`)."""
    from w2vla_server.launch import load_model, model_of

    dname = a.dtype if a.dtype != "auto" else ("bfloat16" if device.type == "cuda" else "float32")
    dtype = getattr(torch, dname)
    ckpt = a.ckpt
    if ckpt is None and a.preset is None:
        found = bundled_checkpoint()
        if found is not None:
            ckpt = str(found)
    if ckpt is not None and not (Path(ckpt) / "config.json").is_file():
        raise BenchError(f"--ckpt: expected a checkpoint directory with config.json, got {ckpt!r}")
    preset = a.preset or "tiny"
    t0 = time.perf_counter()
    try:
        with torch.random.fork_rng(devices=[]):
            loaded, source = load_model(ckpt, preset, seed=a.seed, device=str(device), dtype=dname, bundled=False)
    except ValueError as e:
        raise BenchError(f"--preset: {e}") from None
    model_of(loaded).eval()
    cfg = model_of(loaded).cfg
    if ckpt is not None:
        return Setup(loaded, cfg, device, dtype, cfg.name, source, ckpt)
    notes.append(f"built {preset} with random weights (seed {a.seed}) on {device} in {time.perf_counter() - t0:.1f} s")
    if a.preset is None:
        notes.append("no bundled checkpoint under w2vla_sim/assets/: using the tiny preset with random weights")
    return Setup(loaded, cfg, device, dtype, preset, source, None)


def param_count(model: Any) -> int:
    from w2vla_server.launch import parameter_count

    return parameter_count(model)


# ----------------------------------------------------------------------------------------------- compile
@dataclasses.dataclass
class CompileState:
    requested: bool = False
    active: bool = False
    mode: str | None = None
    backend: str | None = None
    compile_s: float | None = None
    note: str = "eager"
    max_abs_diff: float | None = None


def compile_check(engine: Any, obs: Any) -> tuple[float, float]:
    """(seconds of the first 3 chunks, max |compiled - eager|) on one chunk with the same noise.

    `engine` was built with `ServerConfig.compile`, so its action head holds the compiled Euler loop
    (`FlowMatchingActionHead.compile_sampler`); the first chunk compiles it (and, with CUDA graphs, the next ones
    record and replay), then the same chunk runs again inside `head.eager_sampling()`, the eager loop.
    """
    p = engine.preprocessor.prepare(obs)
    batch = engine.preprocessor.collate([(p, p.wrist_history)], engine.device)
    g = torch.Generator().manual_seed(1234)
    noise = torch.randn((1, engine.horizon, engine.action_dim), generator=g)
    t0 = time.perf_counter()
    for _ in range(3):  # compile, record (CUDA graphs), replay
        out_c, _ = engine.infer_staged(batch, noise=noise)
    out_c = out_c.detach().float().cpu()
    warm = time.perf_counter() - t0
    with engine.model.action_head.eager_sampling():
        out_e, _ = engine.infer_staged(batch, noise=noise)
    return warm, float((out_c - out_e.detach().float().cpu()).abs().max())


# ----------------------------------------------------------------------------------------------- inputs
def observation_parts(md: Any, size: int, seed: int) -> tuple[dict[str, np.ndarray], np.ndarray | None, dict]:
    """Frames for every required view at `size` (uint8), a state, and a wrist history clip per wrist view."""
    rng = np.random.default_rng(seed)
    images = {v: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for v in md.required_views}
    state = rng.uniform(-1, 1, md.state_dim).astype(np.float32) if md.state_dim else None
    ws = md.wrist_image_size
    hist = {v: rng.integers(0, 256, (md.history_len, ws, ws, 3), dtype=np.uint8) for v in md.wrist_views}
    return images, state, hist


def payload_bytes(images: dict[str, np.ndarray], state: np.ndarray | None) -> int:
    return int(sum(a.nbytes for a in images.values()) + (0 if state is None else state.nbytes))


# ----------------------------------------------------------------------------------------------- in process
def run_inprocess(
    engine: Any, obs_stateless: Any, chunks: int, warmup: int, progress: Callable[[str], None]
) -> dict[str, list[float]]:
    """The engine's staged path, one observation at a time; per-chunk stage times and totals in ms."""
    sync = engine._sync if hasattr(engine, "_sync") else (lambda: None)
    norm = getattr(engine, "action_norm", None)
    rec: dict[str, list[float]] = {s: [] for s in (*STAGES, "total", "stage_sum")}
    for i in range(warmup + chunks):
        t0 = time.perf_counter()
        p = engine.preprocessor.prepare(obs_stateless)
        batch = engine.preprocessor.collate([(p, p.wrist_history)], engine.device)
        sync()
        t1 = time.perf_counter()
        out, st = engine.infer_staged(batch)
        t2 = time.perf_counter()
        a = out.detach().float().cpu()
        actions = norm.unnormalize_torch(a).numpy() if norm is not None else a.numpy()
        t3 = time.perf_counter()
        assert actions.shape[-2:] == (engine.horizon, engine.action_dim)
        if i < warmup:
            if i == 0:
                progress(f"  first chunk {1000 * (t3 - t0):.1f} ms (includes one-time work)")
            continue
        stage = {
            "preprocess": 1000 * (t1 - t0),
            "vlm": st.vlm_ms,
            "wrist_encoder": st.wrist_encoder_ms,
            "predictor_adapter": st.predictor_adapter_ms,
            "action_head": st.action_head_ms,
            "postprocess": 1000 * (t3 - t2),
        }
        for k, v in stage.items():
            rec[k].append(float(v))
        rec["total"].append(1000 * (t3 - t0))
        rec["stage_sum"].append(float(sum(stage.values())))
    return rec


# ----------------------------------------------------------------------------------------------- servers
@contextlib.contextmanager
def running_transports(engine: Any, base_cfg: Any, names: Sequence[str], notes: list[str]) -> Iterator[dict]:
    """Start each transport on its own (port 0, 127.0.0.1) with the production `start_transports`, so one that
    cannot start is skipped with a note; yields name -> handle, or name -> "skipped: reason"."""
    from w2vla_server.launch import start_transports, stop_transports

    handles: dict[str, Any] = {}
    started: list[dict] = []
    try:
        for name in names:
            ports = {f"{t}_port": (0 if t == name else None) for t in ("grpc", "http", "openpi", "starvla")}
            cfg = dataclasses.replace(base_cfg, zenoh=(name == "zenoh"), **ports)
            try:
                h = start_transports(engine, cfg)
            except Exception as e:  # noqa: BLE001 - TransportError, OSError, a missing dependency: skip it
                msg = f"{name}: server transport did not start ({type(e).__name__}: {e})"
                notes.append(msg)
                handles[name] = f"skipped: {msg}"
                continue
            started.append(h)
            handles[name] = h[name]
        yield handles
    finally:
        for h in reversed(started):
            stop_transports(h, 2.0)


class OpenpiClient:
    """The unmodified PyPI openpi-client against our openpi websocket transport (one connection = one session)."""

    def __init__(self, port: int, views: Sequence[str]) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.policy = WebsocketClientPolicy("127.0.0.1", port)
        self.views = list(views)

    def act(
        self, images: dict[str, np.ndarray], state: np.ndarray | None, instruction: str
    ) -> tuple[np.ndarray, float | None, int | None]:
        obs: dict[str, Any] = {f"observation/{v}": images[v] for v in self.views}
        if state is not None:
            obs["observation/state"] = state
        obs["prompt"] = instruction
        out = self.policy.infer(obs)
        server_ms = (out.get("policy_timing") or {}).get("infer_ms")
        return np.asarray(out["actions"]), (None if server_ms is None else float(server_ms)), None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.policy._ws.close()


class SdkClient:
    """`W2VLAClient` over grpc / http / zenoh, frames sent as they are (no client-side resize)."""

    def __init__(self, name: str, handle: Any, prefix: str) -> None:
        from w2vla_client import W2VLAClient

        if name == "grpc":
            addr = f"127.0.0.1:{handle.port}"
            self.client = W2VLAClient(addr, transport="grpc", resize_images=False, timeout_s=60.0)
        elif name == "http":
            self.client = W2VLAClient(f"http://127.0.0.1:{handle.port}", resize_images=False, timeout_s=60.0)
        elif name == "zenoh":
            ep = next(iter(handle.endpoints))
            self.client = W2VLAClient(ep, transport="zenoh", zenoh_prefix=prefix, resize_images=False, timeout_s=60.0)
        else:
            raise ValueError(f"SdkClient: expected grpc, http or zenoh, got {name!r}")
        self.client.connect()

    def act(
        self, images: dict[str, np.ndarray], state: np.ndarray | None, instruction: str
    ) -> tuple[np.ndarray, float | None, int | None]:
        from w2vla_client.types import Observation

        c = self.client.act(Observation(images=images, state=state, instruction=instruction))
        return c.actions, float(c.timings.total_ms), int(c.timings.batch_size)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()


class InprocClient:
    """`engine.act` in this process (one session): the baseline the transports are compared with."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self.sid = engine.create_session().session_id
        self.step = 0

    def act(
        self, images: dict[str, np.ndarray], state: np.ndarray | None, instruction: str
    ) -> tuple[np.ndarray, float | None, int | None]:
        from w2vla_client.types import Observation

        c = self.engine.act(
            Observation(images=images, state=state, instruction=instruction, session_id=self.sid, step=self.step)
        )
        self.step += 1
        return c.actions, float(c.timings.total_ms), int(c.timings.batch_size)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.engine.close_session(self.sid)


def make_client(name: str, handle: Any, engine: Any, cfg: Any, md: Any) -> Any:
    if name == "inproc":
        return InprocClient(engine)
    if name == "openpi":
        return OpenpiClient(handle.port, md.required_views)
    return SdkClient(name, handle, cfg.zenoh_prefix)


# ----------------------------------------------------------------------------------------------- bare transports
BARE_TRANSPORTS = ("grpc", "openpi", "zenoh")
BARE_REPLY = b"\0" * 200  # about the size of a serialized 8 x 4 chunk with its timings


def _busy(seconds: float) -> None:
    """Keep the cores busy with torch work for `seconds`, as inference does between a request and its reply."""
    a = torch.ones(192, 192)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = torch.tanh(a @ a)


def thread_wake_us(n: int = 300) -> dict[str, float]:
    """The machine's cost of one hand-off between threads, in microseconds: a thread blocked on a lock until
    another releases it, release to running again (p10 / p50 / p90 over `n`). Every reply pays one such hand-off
    (the engine's worker thread -> the transport's thread), which no transport change removes."""
    import threading

    out: list[float] = []
    for _ in range(n):
        lock, t = threading.Lock(), [0.0]
        lock.acquire()

        def release(lock=lock, t=t) -> None:
            time.sleep(0.001)  # the main thread is asleep in acquire() by now
            t[0] = time.perf_counter()
            lock.release()

        th = threading.Thread(target=release)
        th.start()
        lock.acquire()
        out.append((time.perf_counter() - t[0]) * 1e6)
        th.join()
    p = pct(out)
    return {"p10": float(np.percentile(out, 10)), "p50": p["p50"], "p90": p["p90"], "n": n}


@contextlib.contextmanager
def bare_server(name: str, work_s: float) -> Iterator[Callable[[bytes], tuple[float, float]]]:
    """A minimal server for one transport that spends `work_s` of torch compute per request and replies 200 bytes,
    and a client `send(payload) -> (round trip ms, server handler ms)`: the transport alone, under the same
    payload and the same compute between request and reply as the real server (no decode, no engine)."""
    spent: list[float] = []

    def work() -> None:
        t0 = time.perf_counter()
        _busy(work_s)
        spent.append((time.perf_counter() - t0) * 1000.0)

    if name == "grpc":
        import queue as _queue
        from concurrent import futures as _futures

        import grpc

        from w2vla_server.transports.grpc_service import client_options, server_options

        def stream(it, _ctx):
            for _ in it:
                work()
                yield BARE_REPLY

        srv = grpc.server(_futures.ThreadPoolExecutor(4), options=server_options())
        srv.add_generic_rpc_handlers(
            (
                grpc.method_handlers_generic_handler(
                    "bare.Bare", {"Stream": grpc.stream_stream_rpc_method_handler(stream)}
                ),
            )
        )
        port = srv.add_insecure_port("127.0.0.1:0")
        srv.start()
        ch = grpc.insecure_channel(f"127.0.0.1:{port}", options=client_options())
        q: _queue.SimpleQueue = _queue.SimpleQueue()
        end = object()
        call = ch.stream_stream("/bare.Bare/Stream")(iter(q.get, end))

        def send(p: bytes) -> tuple[float, float]:
            t0 = time.perf_counter()
            q.put(p)
            next(call)
            return (time.perf_counter() - t0) * 1000.0, spent[-1]

        try:
            yield send
        finally:
            q.put(end)
            call.cancel()
            ch.close()
            srv.stop(0)
    elif name == "openpi":
        import asyncio

        from websockets.asyncio.server import serve
        from websockets.sync.client import connect

        started = threading.Event()
        box: dict[str, Any] = {}

        async def handler(conn) -> None:
            async for _ in conn:
                work()
                await conn.send(BARE_REPLY)

        async def main() -> None:
            async with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as s:
                box["port"] = s.sockets[0].getsockname()[1]
                box["stop"] = asyncio.get_running_loop().create_future()
                started.set()
                await box["stop"]

        loop = asyncio.new_event_loop()
        th = threading.Thread(target=loop.run_until_complete, args=(main(),), daemon=True)
        th.start()
        started.wait(10)
        try:
            with connect(f"ws://127.0.0.1:{box['port']}", compression=None, max_size=None) as ws:

                def send(p: bytes) -> tuple[float, float]:
                    t0 = time.perf_counter()
                    ws.send(p)
                    ws.recv()
                    return (time.perf_counter() - t0) * 1000.0, spent[-1]

                yield send
        finally:
            loop.call_soon_threadsafe(box["stop"].set_result, None)
            th.join(5)
    elif name == "zenoh":
        import zenoh

        from w2vla_client.transports.zenoh_transport import client_config
        from w2vla_server.transports.zenoh_service import resolve_endpoints, zenoh_config

        eps = resolve_endpoints(["tcp/127.0.0.1:0"])
        server = zenoh.open(zenoh_config("peer", eps))

        def on_query(query) -> None:
            with query:
                work()
                query.reply(query.key_expr, BARE_REPLY)

        qable = server.declare_queryable("bare/act", on_query)
        client = zenoh.open(client_config(eps))
        querier = client.declare_querier("bare/act", timeout=10.0, consolidation=zenoh.ConsolidationMode.NONE)

        def send(p: bytes) -> tuple[float, float]:
            t0 = time.perf_counter()
            for r in querier.get(payload=p):
                r.ok.payload.to_bytes()
            return (time.perf_counter() - t0) * 1000.0, spent[-1]

        try:
            yield send
        finally:
            querier.undeclare()
            qable.undeclare()
            client.close()
            server.close()
    else:
        raise ValueError(f"bare_server: expected one of {BARE_TRANSPORTS}, got {name!r}")


def run_bare(name: str, payload_bytes: int, work_s: float, chunks: int, warmup: int) -> dict[str, Any]:
    """The bare transport's overhead (round trip - handler time) per request, back to back, at our payload size."""
    payload = np.random.default_rng(0).integers(0, 256, payload_bytes, dtype=np.uint8).tobytes()
    over = []
    with bare_server(name, work_s) as send:
        for i in range(warmup + chunks):
            rt, srv = send(payload)
            if i >= warmup:
                over.append(rt - srv)
    return {
        "overhead_pct_ms": pct(over),
        "work_ms": 1000.0 * work_s,
        "payload_bytes": payload_bytes,
        "what": {
            "grpc": "grpc sync server, bidi stream, our channel options",
            "openpi": "websockets asyncio server + sync client, compression off",
            "zenoh": "zenoh peer queryable (callback) + client querier",
        }[name],
    }


def run_transport(
    name: str,
    handle: Any,
    engine: Any,
    cfg: Any,
    md: Any,
    images: dict,
    state: Any,
    instruction: str,
    chunks: int,
    warmup: int,
    baseline: str = "separate",
) -> dict[str, Any]:
    """One session: per request round trip and server total, and the in-process `engine.act` on the same input.

    `baseline="separate"`: the in-process acts run first as their own block, then the transport's requests back to
    back (each sent as soon as the previous reply is decoded, as the floors were measured). `"interleaved"`: each
    request follows an in-process act, so both see the same load, and every request starts with caches cold from
    35 ms of inference (closer to a paced robot than to back to back)."""
    if baseline not in ("separate", "interleaved"):
        raise ValueError(f"baseline: expected 'separate' or 'interleaved', got {baseline!r}")
    client = make_client(name, handle, engine, cfg, md)
    base = InprocClient(engine)
    rt, server, inproc = [], [], []

    def inproc_act(i: int) -> None:
        t0 = time.perf_counter()
        base.act(images, state, instruction)
        if i >= warmup:
            inproc.append(1000 * (time.perf_counter() - t0))

    try:
        if baseline == "separate":
            for i in range(warmup + chunks):
                inproc_act(i)
        for i in range(warmup + chunks):
            if baseline == "interleaved":
                inproc_act(i)
            t1 = time.perf_counter()
            actions, server_ms, _ = client.act(images, state, instruction)
            t2 = time.perf_counter()
            if actions.shape != (md.action_horizon, md.action_dim):
                raise RuntimeError(
                    f"{name}: expected a ({md.action_horizon}, {md.action_dim}) chunk, got {actions.shape}"
                )
            if i >= warmup:
                rt.append(1000 * (t2 - t1))
                server.append(float("nan") if server_ms is None else server_ms)
    finally:
        client.close()
        base.close()
    rt_a, srv_a = np.asarray(rt), np.asarray(server)
    over = rt_a - srv_a
    over = over[np.isfinite(over)]
    rtp, inp = pct(rt), pct(inproc)
    out = {
        "round_trip_ms": rtp,
        "server_total_ms": pct(srv_a[np.isfinite(srv_a)]),
        "inproc_act_ms": inp,
        "overhead_ms": pct(over)["p50"],
        "overhead_pct_ms": pct(over),
        "overhead_vs_inproc_ms": rtp["p50"] - inp["p50"],
    }
    lo, hi, row = FLOORS_MS[name]
    out["floor_ms"] = {"lo": lo, "hi": hi, "row": row}
    out["within_1ms_of_floor"] = bool(out["overhead_ms"] <= hi + 1.0) if math.isfinite(out["overhead_ms"]) else None
    out["overhead_le_1ms"] = bool(out["overhead_ms"] <= 1.0) if math.isfinite(out["overhead_ms"]) else None
    out["baseline"] = baseline
    return out


def run_parallel(
    name: str,
    handle: Any,
    engine: Any,
    cfg: Any,
    md: Any,
    images: dict,
    state: Any,
    instruction: str,
    n: int,
    chunks: int,
    warmup: int,
) -> dict[str, Any]:
    """`n` robots (a thread and a session each) back to back; throughput, latency, mean batch size."""
    clients = [make_client(name, handle, engine, cfg, md) for _ in range(n)]
    barrier = threading.Barrier(n + 1)
    lat: list[list[float]] = [[] for _ in range(n)]
    batch: list[list[int]] = [[] for _ in range(n)]
    errors: list[str] = []
    ends = [0.0] * n

    def robot(k: int) -> None:
        c = clients[k]
        try:
            for _ in range(warmup):
                c.act(images, state, instruction)
        except Exception as e:  # noqa: BLE001
            errors.append(f"{type(e).__name__}: {e}")
        barrier.wait()
        if errors:
            return
        try:
            for _ in range(chunks):
                t0 = time.perf_counter()
                _, _, bs = c.act(images, state, instruction)
                lat[k].append(1000 * (time.perf_counter() - t0))
                if bs is not None:
                    batch[k].append(bs)
        except Exception as e:  # noqa: BLE001
            errors.append(f"{type(e).__name__}: {e}")
        ends[k] = time.perf_counter()

    m = getattr(engine, "metrics", None)
    with concurrent.futures.ThreadPoolExecutor(n, thread_name_prefix="robot") as pool:
        futs = [pool.submit(robot, k) for k in range(n)]
        barrier.wait()
        b0 = (getattr(m, "batches", None), getattr(m, "batch_sum", None))
        t0 = time.perf_counter()
        for f in futs:
            f.result()
    b1 = (getattr(m, "batches", None), getattr(m, "batch_sum", None))
    for c in clients:
        c.close()
    if errors:
        raise RuntimeError(f"{len(errors)} robot(s) failed: {errors[0]}")
    wall = max(ends) - t0
    total = sum(len(x) for x in lat)
    bs_all = [b for x in batch for b in x]
    out = {
        "sessions": n,
        "chunks": total,
        "wall_s": wall,
        "chunks_per_s": total / wall,
        "actions_per_s": total * md.action_horizon / wall,
        "latency_ms": pct([v for x in lat for v in x]),
        "mean_batch_size": float(np.mean(bs_all)) if bs_all else None,
    }
    if None not in b0 and None not in b1 and b1[0] > b0[0]:
        out["forward_passes"] = int(b1[0] - b0[0])
        out["requests_per_forward"] = (b1[1] - b0[1]) / (b1[0] - b0[0])
    return out


# ----------------------------------------------------------------------------------------------- output
def fmt(x: Any, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def table(res: dict[str, Any]) -> str:
    L = []
    comp = res["compile"]
    L.append(
        f"W2-VLA latency benchmark: {res['source']} ({res['params_b']:.3f}B params), {res['device']}, "
        f"{res['dtype']}, {'compiled (' + comp['mode'] + ')' if comp['active'] else 'eager'}, "
        f"torch threads {res['threads']} (interop {res['interop_threads']}), OMP_WAIT_POLICY "
        f"{os.environ.get('OMP_WAIT_POLICY', 'unset')}, malloc {'tuned' if res['malloc_tuned'] else 'default'}, "
        f"load avg {res['load_avg_start']}"
    )
    if comp["requested"]:
        L.append(f"compile: {comp['note']}")
    ip = res["inprocess"]
    L.append("")
    L.append(
        f"In process: Engine.infer_staged, batch 1, {ip['chunks']} chunks after {ip['warmup']} warm-up, "
        f"chunk = {res['chunk_len']} actions x {res['action_dim']}"
    )
    L.append(f"  {'stage':<20}{'p50 ms':>10}{'p90 ms':>10}{'p99 ms':>10}")
    for s in STAGES:
        d = ip["stages_ms"][s]
        L.append(f"  {s:<20}{fmt(d['p50'], 3):>10}{fmt(d['p90'], 3):>10}{fmt(d['p99'], 3):>10}")
    c = res["chunk_latency_ms"]
    L.append(f"  {'chunk (total)':<20}{fmt(c['p50'], 3):>10}{fmt(c['p90'], 3):>10}{fmt(c['p99'], 3):>10}")
    r = res["rate_hz"]
    L.append(
        f"  action generation rate = {res['chunk_len']} / {fmt(c['p50'], 2)} ms = {fmt(r['p50'], 1)} actions/s "
        f"(at p90 {fmt(r['p90'], 1)}, at p99 {fmt(r['p99'], 1)}); > {res['target_hz']:g} Hz: "
        f"{'YES' if res['verified_80hz'] else 'NO'}"
    )
    m = res["memory"]
    dev_mem = (
        f"device: weights {fmt(m['weights_mib'], 0)} MiB, peak allocated {fmt(m['peak_allocated_mib'], 0)} MiB, "
        f"peak reserved {fmt(m['peak_reserved_mib'], 0)} MiB; "
        if m["peak_allocated_mib"] is not None
        else ""
    )
    L.append(f"  memory: {dev_mem}host peak RSS {fmt(m['host_peak_rss_mib'], 0)} MiB")
    if res["transports"]:
        L.append("")
        how = (
            "each request after an in-process engine.act"
            if res.get("baseline") == "interleaved"
            else "the in-process engine.act block first"
        )
        L.append(f"Transports: 1 session back to back, payload {res['payload']['desc']}, {how} (server max_wait_ms 0)")
        L.append(
            f"  {'transport':<10}{'rt p50':>9}{'p90':>9}{'p99':>9}{'server':>9}{'ovh p50':>9}{'p90':>8}"
            f"{'p99':>8}{'inproc':>9}{'rt-inp':>8}{'bare':>7}{'ours':>7}{'bare0':>7}   floor p50 (FLOORS_MS)      "
            f"ovh <= floor+1 ms   ovh <= 1 ms"
        )
        for name, t in res["transports"].items():
            if "skipped" in t:
                L.append(f"  {name:<10}skipped: {t['skipped']}")
                continue
            rt, o = t["round_trip_ms"], t["overhead_pct_ms"]
            fl = t["floor_ms"]
            L.append(
                f"  {name:<10}{fmt(rt['p50']):>9}{fmt(rt['p90']):>9}{fmt(rt['p99']):>9}"
                f"{fmt(t['server_total_ms']['p50']):>9}{fmt(o['p50']):>9}{fmt(o['p90']):>8}{fmt(o['p99']):>8}"
                f"{fmt(t['inproc_act_ms']['p50']):>9}{fmt(t['overhead_vs_inproc_ms']):>8}"
                f"{fmt(t['bare']['overhead_pct_ms']['p50'] if 'bare' in t else None):>7}"
                f"{fmt(t.get('overhead_over_bare_ms')):>7}"
                f"{fmt(t['bare_no_compute']['overhead_pct_ms']['p50'] if 'bare_no_compute' in t else None):>7}   "
                f"{fl['lo']:.2f}-{fl['hi']:.2f} ms{'':<15}{'yes' if t['within_1ms_of_floor'] else 'NO':<20}"
                f"{'yes' if t['overhead_le_1ms'] else 'NO'}"
            )
        L.append(
            "  (ms; server = the reply's receipt-to-chunk time; ovh = round trip - server, per request; "
            "rt-inp = rt p50 - inproc p50;"
        )
        L.append(
            "   bare = the same transport with a minimal server that spends the same compute per request "
            "(no decode, no engine), ovh p50; ours = ovh - bare;"
        )
        L.append("   bare0 = that bare transport with no compute between request and reply, back to back)")
        w = res.get("thread_wake_us")
        if w:
            L.append(
                f"  thread wake on this machine (lock release -> the waiting thread running, {w['n']} times): "
                f"p50 {w['p50']:.0f} us (p10 {w['p10']:.0f}, p90 {w['p90']:.0f}); every reply pays one"
            )
    par = res["parallel"]
    if par.get("runs"):
        L.append("")
        L.append(
            f"Sessions in parallel: {par['transport']}, server max_batch {par['max_batch']}, max_wait_ms "
            f"{par['max_wait_ms']:g}, {par['chunks_per_session']} chunks per session"
        )
        L.append(
            f"  {'sessions':<10}{'chunks/s':>10}{'actions/s':>11}{'lat p50':>10}{'p90':>10}{'p99':>10}"
            f"{'mean batch':>12}"
        )
        for k, p in par["runs"].items():
            if "skipped" in p:
                L.append(f"  {k:<10}skipped: {p['skipped']}")
                continue
            lt = p["latency_ms"]
            L.append(
                f"  {k:<10}{fmt(p['chunks_per_s'], 1):>10}{fmt(p['actions_per_s'], 1):>11}{fmt(lt['p50']):>10}"
                f"{fmt(lt['p90']):>10}{fmt(lt['p99']):>10}{fmt(p['mean_batch_size']):>12}"
            )
    if res["notes"]:
        L.append("")
        L += [f"note: {n}" for n in res["notes"]]
    return "\n".join(L)


def plot(res: dict[str, Any], path: Path) -> str:
    """Save the PNG; returns "matplotlib" or "pil"."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ip = res["inprocess"]["stages_ms"]
    stages = [(s, ip[s]["p50"]) for s in STAGES]
    trans = [
        (n, t["round_trip_ms"]["p50"], t["overhead_ms"], t["floor_ms"]["hi"])
        for n, t in res["transports"].items()
        if "skipped" not in t
    ]
    par = [
        (int(k), p["actions_per_s"], p.get("mean_batch_size"))
        for k, p in res["parallel"].get("runs", {}).items()
        if "skipped" not in p
    ]
    title = (
        f"W2-VLA {res['preset']} on {res['device']} ({res['dtype']}, "
        f"{'compiled' if res['compile']['active'] else 'eager'}, {res['threads']} threads): "
        f"{res['actions_per_s']:.0f} actions/s"
    )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_pil(path, title, stages, trans, par)
    ncol = 1 + bool(trans) + bool(par)
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 4.2), squeeze=False)
    ax = axes[0][0]
    left = 0.0
    colors = plt.get_cmap("tab10").colors
    for i, (s, v) in enumerate(stages):
        ax.barh([0], [v], left=left, color=colors[i % 10], label=f"{s} {v:.2f}")
        left += v
    c = res["chunk_latency_ms"]
    ax.barh([1], [c["p50"]], color="0.5")
    ax.errorbar([c["p50"]], [1], xerr=[[0], [max(0.0, c["p90"] - c["p50"])]], color="k", capsize=4)
    ax.text(c["p50"], 1.3, f"p50 {c['p50']:.2f}, p90 {c['p90']:.2f}, p99 {c['p99']:.2f} ms", fontsize=7)
    ax.set_yticks([0, 1], ["stages p50", "chunk p50..p90"])
    ax.set_ylim(-0.6, 1.7)
    ax.set_xlabel("ms")
    ax.set_title("in process: stages (p50)")
    ax.legend(fontsize=7, loc="lower right")
    col = 1
    if trans:
        ax = axes[0][col]
        col += 1
        names = [t[0] for t in trans]
        ax.bar(names, [t[1] - t[2] for t in trans], color="0.6", label="server (receipt to chunk)")
        ax.bar(
            names,
            [t[2] for t in trans],
            bottom=[t[1] - t[2] for t in trans],
            color="tab:red",
            label="transport overhead",
        )
        inp = [res["transports"][n]["inproc_act_ms"]["p50"] for n in names]
        ax.plot(names, inp, "k_", markersize=28, mew=2, label="engine.act in process")
        for i, t in enumerate(trans):
            ax.text(i, t[1], f"+{t[2]:.2f}", ha="center", va="bottom", fontsize=8)
        ax.set_ylabel("round trip p50, ms")
        ax.set_title("per transport (1 session, back to back)")
        ax.legend(fontsize=7, loc="lower right")
    if par:
        ax = axes[0][col]
        ks = [p[0] for p in par]
        ax.bar([str(k) for k in ks], [p[1] for p in par], color="tab:blue")
        for i, p in enumerate(par):
            if p[2] is not None:
                ax.text(i, p[1], f"batch {p[2]:.1f}", ha="center", va="bottom", fontsize=8)
        ax.set_xlabel("sessions in parallel")
        ax.set_ylabel("actions/s (all sessions)")
        ax.set_title(f"batching ({res['parallel']['transport']})")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return "matplotlib"


def _plot_pil(path: Path, title: str, stages, trans, par) -> str:
    from PIL import Image, ImageDraw

    rows = [(f"stage {s}", v, "ms") for s, v in stages]
    rows += [(f"{n} round trip", rt, "ms") for n, rt, _, _ in trans]
    rows += [(f"{n} overhead", o, "ms") for n, _, o, _ in trans]
    rows += [(f"{k} sessions", a, "actions/s") for k, a, _ in par]
    w, rh = 900, 22
    img = Image.new("RGB", (w, 40 + rh * len(rows)), "white")
    d = ImageDraw.Draw(img)
    d.text((10, 10), title, fill="black")
    groups: dict[str, float] = {}
    for _, v, unit in rows:
        groups[unit] = max(groups.get(unit, 0.0), v if math.isfinite(v) else 0.0)
    for i, (label, v, unit) in enumerate(rows):
        y = 36 + i * rh
        d.text((10, y + 4), label, fill="black")
        scale = (w - 420) / (groups[unit] or 1.0)
        d.rectangle([220, y + 3, 220 + max(1, int(v * scale)), y + rh - 3], fill=(70, 110, 180))
        d.text((w - 190, y + 4), f"{v:.2f} {unit}", fill="black")
    img.save(path)
    return "pil"


# ----------------------------------------------------------------------------------------------- main
_REEXEC = False  # set when run as a script: then --omp-wait-policy may re-execute the process


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    if a.omp_wait_policy != "env" and os.environ.get("OMP_WAIT_POLICY", "").lower() != a.omp_wait_policy:
        if _REEXEC:
            env = {**os.environ, "OMP_WAIT_POLICY": a.omp_wait_policy.upper()}
            sys.stdout.flush()
            sys.stderr.flush()
            os.execve(sys.executable, [sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]], env)
        print(
            f"latency.py: note: --omp-wait-policy {a.omp_wait_policy} needs a fresh process; "
            f"set OMP_WAIT_POLICY={a.omp_wait_policy.upper()} in the environment instead (ignored)",
            file=sys.stderr,
        )
    logging.basicConfig(
        level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    try:
        return _main(a)
    except BenchError as e:
        print(f"latency.py: error: {e}", file=sys.stderr)
        return 2


def _main(a: argparse.Namespace) -> int:
    def progress(msg: str) -> None:
        if not a.json_only:
            print(msg, file=sys.stderr, flush=True)

    notes: list[str] = []
    device = resolve_device(a.device)  # before anything heavy: --device cuda without CUDA stops here
    if a.compile and device.type != "cuda" and a.compile_backend == "inductor":
        notes.append("--compile on CPU: inductor without CUDA graphs (CUDA graphs need a GPU)")
    from w2vla_client.tuning import tune_malloc

    # Server and client share this process, so one call tunes both sides, as w2vla-serve and a robot would.
    malloc = {"applied": False, "reason": "--no-malloc-tuning"} if a.no_malloc_tuning else tune_malloc()
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(a.threads)
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel work
        torch.set_num_interop_threads(a.threads)
    la0 = load_avg()
    progress(
        f"torch {torch.__version__}: {a.threads} intra-op threads (was {prev_threads}), "
        f"{os.cpu_count()} CPUs, load avg {la0}"
    )

    from w2vla_server.config import ServerConfig

    setup = build_setup(a, device, notes)
    from w2vla_server.engine import Engine

    n_params = param_count(setup.model)
    progress(f"model: {setup.source}, {n_params / 1e9:.3f}B params, {setup.dtype} on {device}")

    base_kw: dict[str, Any] = {
        "host": "127.0.0.1",
        "device": str(device),
        "dtype": str(setup.dtype).replace("torch.", ""),
        "grpc_port": None,
        "http_port": None,
        "zenoh_listen": ("tcp/127.0.0.1:0",),
        "seed": None,
    }
    if a.max_batch is not None:
        base_kw["max_batch"] = a.max_batch
    # The in-process engine is the server's (`w2vla-serve --dtype/--compile`): it casts the weights to the serving
    # dtype, runs W2VLA.predict_chunk under its autocast and, with compile, has the action head compile its Euler
    # loop. The other engines below share the model, and so its head's compiled loop.
    if a.compile and a.compile_backend not in torch.compiler.list_backends(exclude_tags=()):
        raise BenchError(
            f"--compile-backend: expected a torch.compile backend (inductor, aot_eager, eager, ...), "
            f"got {a.compile_backend!r}"
        )
    try:
        cfg0 = ServerConfig(
            **base_kw, compile=a.compile, compile_mode=a.compile_mode, compile_backend=a.compile_backend
        )
    except ValueError as e:
        raise BenchError(f"--compile-mode/--compile-backend: {e}") from None
    eng0 = Engine(setup.model, cfg0)
    mem_weights = memory_mib(device)  # the model on its device in the serving dtype, nothing run yet
    md = eng0.metadata
    size = a.payload_size or md.image_size
    images, state, hist = observation_parts(md, size, a.seed)
    instruction = "pick up the red cube and put it in the bowl"
    from w2vla_client.types import Observation

    obs_stateless = Observation(images=images, state=state, instruction=instruction, wrist_history=hist, stateless=True)

    comp = CompileState(requested=a.compile)
    eager_fallback = contextlib.ExitStack()  # holds head.eager_sampling() open when compiling failed
    if a.compile:
        comp.mode, comp.backend = eng0.compile_mode, a.compile_backend
        progress(f"compiling the action head's Euler loop (mode {comp.mode}, backend {comp.backend}) ...")
        try:
            comp.compile_s, comp.max_abs_diff = compile_check(eng0, obs_stateless)
            comp.active = True
            comp.note = (
                f"torch.compile(Euler loop, mode={comp.mode!r}, backend={comp.backend!r}): first 3 chunks "
                f"{comp.compile_s:.1f} s, max |compiled - eager| = {comp.max_abs_diff:.3g} on one chunk"
            )
            if not comp.max_abs_diff < (5e-2 if setup.dtype != torch.float32 else 1e-3):
                notes.append(f"compiled and eager chunks differ by {comp.max_abs_diff:.3g}")
        except Exception as e:
            eager_fallback.enter_context(eng0.model.action_head.eager_sampling())
            comp.note = f"torch.compile failed ({type(e).__name__}: {str(e).splitlines()[0][:300]}); eager instead"
            notes.append(comp.note)
            log.debug("compile failure", exc_info=True)
        progress(f"  {comp.note}")

    # The in-process engine is started like a server's (it warms up on its worker thread and idles there), then
    # infer_staged runs on this thread. Started matters on a loaded 2-core machine: with a second OpenMP team
    # alive, libgomp throttles its spin-wait (README, "OpenMP spin-wait"); a never-started engine can measure
    # 10-100x slower than the same server under the same load.
    progress("in-process engine: warming up ...")
    eng0.start(wait=True, timeout=900)
    if not eng0.ready:
        raise BenchError(f"the in-process engine did not become ready (state {eng0.state!r})")

    progress(f"in process: {a.warmup} warm-up + {a.chunks} chunks ...")
    rec = run_inprocess(eng0, obs_stateless, a.chunks, a.warmup, progress)
    mem = memory_mib(device)
    mem_info = {
        "weights_mib": mem_weights["device_allocated"],
        "peak_allocated_mib": mem["device_peak_allocated"],
        "peak_reserved_mib": mem["device_peak_reserved"],
        "host_peak_rss_mib": mem["host_peak_rss"],
    }
    horizon = md.action_horizon
    total = pct(rec["total"])
    rate = {k: horizon / (total[k] / 1000.0) for k in ("p50", "p90", "p99")}
    stages_pct = {s: pct(rec[s]) for s in STAGES}
    sums_ok = all(s <= t + 1e-6 for s, t in zip(rec["stage_sum"], rec["total"], strict=False))

    res: dict[str, Any] = {
        "source": setup.source,
        "preset": setup.preset,
        "checkpoint": setup.checkpoint,
        "params_b": n_params / 1e9,
        "device": str(device),
        "device_name": (
            torch.cuda.get_device_name(device)
            if device.type == "cuda"
            else (platform.processor() or platform.machine())
        ),
        "dtype": str(setup.dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "compile": dataclasses.asdict(comp),
        "load_avg_start": la0,
        "target_hz": a.target_hz,
        "malloc": malloc,
        "chunk_len": horizon,
        "action_dim": md.action_dim,
        "inprocess": {
            "chunks": a.chunks,
            "warmup": a.warmup,
            "stages_ms": stages_pct,
            "stage_sum_within_total": sums_ok,
        },
        "chunk_latency_ms": total,
        "rate_hz": rate,
        "actions_per_s": rate["p50"],
        "stages": {s: stages_pct[s]["p50"] for s in STAGES},
        "payload": {
            "bytes": payload_bytes(images, state),
            "views": len(images),
            "size": size,
            "desc": f"{len(images)} x {size}x{size}x3 uint8"
            f"{'' if state is None else f' + state({state.size})'} = "
            f"{payload_bytes(images, state) / 1000:.1f} KB",
        },
        "transports": {},
        "parallel": {},
        "notes": notes,
        "memory": mem_info,
        "baseline": a.baseline,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY") or "unset (libgomp default: spin, then sleep)",
        "malloc_tuned": bool(malloc.get("applied"))
        or bool(os.environ.get("MALLOC_MMAP_THRESHOLD_") and os.environ.get("MALLOC_TRIM_THRESHOLD_")),
    }
    eng0.close(timeout=10)
    res["verified_80hz"] = bool(math.isfinite(rate["p50"]) and rate["p50"] > a.target_hz)
    progress(f"  chunk p50 {total['p50']:.2f} ms -> {rate['p50']:.1f} actions/s")

    # ---- transports, back to back (no batching wait: one client at a time)
    if a.transports:
        res["thread_wake_us"] = thread_wake_us()
        if payload_bytes(images, state) < FLOOR_PAYLOAD_BYTES // 2:
            notes.append(
                f"payload {res['payload']['desc']} is smaller than the floors' 301 KB; "
                "--payload-size 224 sends frames of that size (the server resizes them)"
            )
        if not res["malloc_tuned"]:
            notes.append(
                "glibc malloc not tuned (--no-malloc-tuning or not glibc; w2vla_client.tuning: "
                "MALLOC_MMAP_THRESHOLD_=16777216 MALLOC_TRIM_THRESHOLD_=268435456 lower protobuf/gRPC cost)"
            )
        cfg1 = ServerConfig(
            **{
                **base_kw,
                "max_wait_ms": 0.0,
                "openpi_view_map": tuple((f"observation/{v}", v) for v in md.required_views)
                + (("observation/state", "state"), ("prompt", "instruction")),
            }
        )
        eng1 = Engine(setup.model, cfg1)
        progress("server (back to back): warming up ...")
        eng1.start(wait=True, timeout=600)
        if not eng1.ready:
            raise BenchError(f"the server engine did not become ready (state {eng1.state!r})")
        try:
            with running_transports(eng1, cfg1, a.transports, notes) as handles:
                for name in a.transports:
                    h = handles[name]
                    if isinstance(h, str):
                        res["transports"][name] = {"skipped": h.split(": ", 1)[1]}
                        continue
                    progress(f"transport {name}: {a.warmup} warm-up + {a.chunks} requests ...")
                    try:
                        t = run_transport(
                            name, h, eng1, cfg1, md, images, state, instruction, a.chunks, a.warmup, a.baseline
                        )
                    except Exception as e:
                        msg = f"{name}: client failed ({type(e).__name__}: {str(e).splitlines()[0][:300]})"
                        notes.append(msg)
                        res["transports"][name] = {"skipped": msg}
                        log.debug("transport failure", exc_info=True)
                        continue
                    if name in BARE_TRANSPORTS and not a.no_bare:
                        try:
                            work_s = t["server_total_ms"]["p50"] / 1000.0
                            nbytes = payload_bytes(images, state)
                            t["bare"] = run_bare(name, nbytes, work_s, a.chunks, a.warmup)
                            t["overhead_over_bare_ms"] = t["overhead_ms"] - t["bare"]["overhead_pct_ms"]["p50"]
                            # The same bare transport with no compute between request and reply: what the
                            # inference in between (cold caches, sleeping threads) adds to the transport alone.
                            t["bare_no_compute"] = run_bare(name, nbytes, 0.0, a.chunks, a.warmup)
                        except Exception as e:  # noqa: BLE001 - a baseline must never cost the numbers
                            notes.append(f"{name}: bare baseline failed ({type(e).__name__}: {str(e)[:200]})")
                    res["transports"][name] = t
                    progress(
                        f"  round trip p50 {t['round_trip_ms']['p50']:.2f} ms, overhead p50 "
                        f"{t['overhead_ms']:.2f} ms"
                        + (f", bare {name} p50 {t['bare']['overhead_pct_ms']['p50']:.2f} ms" if "bare" in t else "")
                    )
        finally:
            eng1.close(timeout=10)

    # ---- sessions in parallel (the production batching defaults)
    if a.sessions:
        ptr = a.parallel_transport
        usable = [
            t
            for t in a.transports
            if t in ("grpc", "http", "zenoh") and "skipped" not in res["transports"].get(t, {"skipped": 1})
        ]
        if ptr == "auto":
            ptr = "grpc" if "grpc" in usable else (usable[0] if usable else "inproc")
        if ptr not in ("grpc", "http", "zenoh", "inproc"):
            raise BenchError(f"--parallel-transport: expected auto, grpc, http, zenoh or inproc, got {ptr!r}")
        kw = dict(base_kw)
        if a.max_wait_ms is not None:
            kw["max_wait_ms"] = a.max_wait_ms
        kw["max_sessions"] = max(64, 2 * max(a.sessions))
        kw["max_batch"] = kw.get("max_batch", ServerConfig().max_batch)
        cfg2 = ServerConfig(**kw)
        if max(a.sessions) > cfg2.max_batch:
            notes.append(f"{max(a.sessions)} sessions > max_batch {cfg2.max_batch}: batches are capped")
        eng2 = Engine(setup.model, cfg2)
        progress(f"server (parallel, max_batch {cfg2.max_batch}, max_wait_ms {cfg2.max_wait_ms:g}): warming up ...")
        eng2.start(wait=True, timeout=600)
        if not eng2.ready:
            raise BenchError(f"the server engine did not become ready (state {eng2.state!r})")
        par: dict[str, Any] = {
            "transport": ptr,
            "max_batch": cfg2.max_batch,
            "max_wait_ms": cfg2.max_wait_ms,
            "chunks_per_session": a.chunks,
            "runs": {},
        }
        try:
            with running_transports(eng2, cfg2, [] if ptr == "inproc" else [ptr], notes) as handles:
                h = handles.get(ptr)
                for n in a.sessions:
                    if isinstance(h, str):
                        par["runs"][str(n)] = {"skipped": h}
                        continue
                    progress(f"parallel: {n} session(s) x {a.chunks} chunks over {ptr} ...")
                    try:
                        p = run_parallel(
                            ptr, h, eng2, cfg2, md, images, state, instruction, n, a.chunks, min(a.warmup, 3)
                        )
                    except Exception as e:  # noqa: BLE001
                        msg = f"parallel {n} over {ptr}: failed ({type(e).__name__}: {str(e).splitlines()[0][:300]})"
                        notes.append(msg)
                        par["runs"][str(n)] = {"skipped": msg}
                        continue
                    par["runs"][str(n)] = p
                    progress(
                        f"  {p['chunks_per_s']:.1f} chunks/s, {p['actions_per_s']:.0f} actions/s, mean batch "
                        f"{fmt(p['mean_batch_size'])}"
                    )
        finally:
            eng2.close(timeout=10)
        res["parallel"] = par

    eager_fallback.close()
    res["load_avg_end"] = load_avg()
    if a.plot is None or a.plot.lower() != "none":
        path = (
            Path(a.plot) if a.plot else Path(tempfile.gettempdir()) / f"w2vla-latency-{setup.preset}-{device.type}.png"
        )
        try:
            res["plot"] = {"path": str(path), "backend": plot(res, path)}
        except Exception as e:  # noqa: BLE001 - a plot must never cost the numbers
            notes.append(f"plot not saved ({type(e).__name__}: {e})")
    if not a.json_only:
        print(table(res), flush=True)
        if "plot" in res:
            print(f"plot: {res['plot']['path']} ({res['plot']['backend']})", flush=True)
    print(json.dumps(rounded(summary(res)), sort_keys=False), flush=True)
    return 0 if res["verified_80hz"] else 1


def summary(res: dict[str, Any]) -> dict[str, Any]:
    """The final JSON line: the headline keys first, then the details."""

    def p3(d: dict) -> dict:
        return {k: d[k] for k in ("p50", "p90", "p99")}

    trans = {}
    for name, t in res["transports"].items():
        if "skipped" in t:
            trans[name] = {"skipped": t["skipped"]}
            continue
        trans[name] = {
            "round_trip_ms": p3(t["round_trip_ms"]),
            "overhead_ms": t["overhead_ms"],
            "overhead_p90_ms": t["overhead_pct_ms"]["p90"],
            "overhead_p99_ms": t["overhead_pct_ms"]["p99"],
            "server_total_p50_ms": t["server_total_ms"]["p50"],
            "inproc_act_p50_ms": t["inproc_act_ms"]["p50"],
            "overhead_vs_inproc_ms": t["overhead_vs_inproc_ms"],
            "floor_ms": [t["floor_ms"]["lo"], t["floor_ms"]["hi"]],
            "within_1ms_of_floor": t["within_1ms_of_floor"],
            "overhead_le_1ms": t["overhead_le_1ms"],
            "baseline": t["baseline"],
            "n": t["round_trip_ms"]["n"],
            **(
                {
                    "bare_overhead_ms": t["bare"]["overhead_pct_ms"]["p50"],
                    "overhead_over_bare_ms": t["overhead_over_bare_ms"],
                }
                if "bare" in t
                else {}
            ),
            **(
                {"bare_no_compute_overhead_ms": t["bare_no_compute"]["overhead_pct_ms"]["p50"]}
                if "bare_no_compute" in t
                else {}
            ),
        }
    par = dict(res["parallel"])
    if par.get("runs"):
        par["runs"] = {
            k: (
                v
                if "skipped" in v
                else {
                    "chunks_per_s": v["chunks_per_s"],
                    "actions_per_s": v["actions_per_s"],
                    "latency_ms": p3(v["latency_ms"]),
                    "mean_batch_size": v["mean_batch_size"],
                    **({"requests_per_forward": v["requests_per_forward"]} if "requests_per_forward" in v else {}),
                    "chunks": v["chunks"],
                }
            )
            for k, v in par["runs"].items()
        }
    ip = res["inprocess"]
    return {
        "actions_per_s": res["actions_per_s"],
        "chunk_latency_ms": p3(res["chunk_latency_ms"]),
        "stages": res["stages"],
        "transports": trans,
        "parallel": par,
        "verified_80hz": res["verified_80hz"],
        "device": res["device"],
        "preset": res["preset"],
        "threads": res["threads"],
        "device_name": res["device_name"],
        "dtype": res["dtype"],
        "compile": {
            k: res["compile"][k]
            for k in ("requested", "active", "mode", "backend", "compile_s", "max_abs_diff", "note")
        },
        "checkpoint": res["checkpoint"],
        "params_b": res["params_b"],
        "memory": res["memory"],
        "chunk_len": res["chunk_len"],
        "rate_hz": res["rate_hz"],
        "target_hz": res["target_hz"],
        "chunks": ip["chunks"],
        "warmup": ip["warmup"],
        "stages_p99": {s: ip["stages_ms"][s]["p99"] for s in STAGES},
        "stage_sum_within_total": ip["stage_sum_within_total"],
        "payload_bytes": res["payload"]["bytes"],
        "thread_wake_us": res.get("thread_wake_us"),
        "malloc_tuned": res["malloc_tuned"],
        "omp_wait_policy": res["omp_wait_policy"],
        "load_avg": [res["load_avg_start"], res.get("load_avg_end")],
        "torch": res["torch"],
        "plot": res.get("plot", {}).get("path"),
        "notes": res["notes"],
    }


if __name__ == "__main__":
    _REEXEC = True
    sys.exit(main())
