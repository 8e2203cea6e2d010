"""`w2vla-serve`: load a checkpoint, warm up, serve it over gRPC / HTTP / Zenoh / websockets until SIGTERM.

    w2vla-serve --ckpt /tmp/w2vla-tiny --grpc-port 50051 --http-port 8000
    w2vla-serve --preset tiny --grpc-port 0 --no-http          # random tiny model (or the bundled one), free port
    python -m w2vla_server --preset tiny --no-http --zenoh --zenoh-listen tcp/127.0.0.1:7447 --token s3cret

Without `--ckpt` the bundled checkpoint of the preset (`w2vla_sim/assets/<preset>/`) is served when it exists,
else a random-weight model of the preset with a warning (fine for plumbing, useless for control).

Ports: `N` listens on N, `0` lets the OS pick a free port (the real one is in the log line), `--no-grpc` /
`--no-http` switch those off; `--openpi-port` / `--starvla-port` are off unless given; `--zenoh` (or any
`--zenoh-listen`) switches Zenoh on. Each transport module is imported only when it is switched on; a missing module
or dependency stops the server with a message naming it. One INFO line per transport gives its address.

Startup: the engine warms up on its worker thread while the transports already listen (health NOT_SERVING, act
UNAVAILABLE); "ready" is logged once warm. SIGTERM or SIGINT: the engine drains (new requests get UNAVAILABLE,
in-flight ones finish, at most `--drain-timeout-s`), the transports stop, the process exits 0.
Set MALLOC_MMAP_THRESHOLD_=16777216 MALLOC_TRIM_THRESHOLD_=268435456 in the environment for the lowest per-request
overhead (glibc then keeps large observation buffers instead of returning them to the OS per request).
"""

from __future__ import annotations

import argparse
import logging
import os

from w2vla_server.config import COMPILE_MODES, DTYPES, RTC_SCHEDULES, STARVLA_ACTIONS, ServerConfig

log = logging.getLogger("w2vla_server")


# ----------------------------------------------------------------------------------------------- arguments
def _port(s: str) -> int:
    v = int(s)
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in [0, 65535], got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    d = ServerConfig()
    ap = argparse.ArgumentParser(
        prog="w2vla-serve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    m = ap.add_argument_group("model")
    m.add_argument(
        "--ckpt",
        help="checkpoint directory (w2vla-train output) or an official W2-VLA run directory "
        "(config.yaml + checkpoints/steps_<N>_pytorch_model.pt); default: the preset's "
        "bundled one",
    )
    m.add_argument(
        "--step", type=int, help="official run directory: serve steps_<N>_pytorch_model.pt (default: the highest N)"
    )
    m.add_argument(
        "--unnorm-key",
        help="official run directory: the dataset key of dataset_statistics.json (needed when it holds several)",
    )
    m.add_argument(
        "--base-vlm",
        help="official run directory: local Qwen3-VL folder (overrides config.yaml "
        "framework.qwenvl.base_vlm; nothing is downloaded)",
    )
    m.add_argument(
        "--vjepa",
        metavar="FILE",
        help="official run directory whose step file has no V-JEPA 2.1 weights: the local .pt to take them from "
        "(default: the torch-hub cache; nothing is downloaded)",
    )
    m.add_argument(
        "--trust-pickle",
        action="store_true",
        help="official run directory: allow arbitrary pickled objects in the step file (trusted files only)",
    )
    m.add_argument("--preset", default="tiny", help="preset used without --ckpt (default: tiny)")
    m.add_argument("--device", default="auto", help="torch device: auto (cuda if available), cpu, cuda, cuda:1")
    m.add_argument("--num-steps", type=int, help="Euler steps of the action head (default: the checkpoint's)")
    m.add_argument(
        "--noise-scale",
        type=float,
        help="scale of the action head's initial noise: 0 = the same chunk for the same observation, 1 = the paper's "
        "sampling (default: the checkpoint's action_head.inference_noise_scale)",
    )
    m.add_argument("--model-id", default="", help="model id reported in Metadata")
    m.add_argument("--seed", type=int, help="derive each request's noise from (seed, session, step): reproducible")
    m.add_argument("--no-warmup", action="store_true", help="skip the warm-up forwards")
    m.add_argument(
        "--allow-random-init",
        action="store_true",
        help="serve a preset other than tiny with random weights when there is no --ckpt (refused otherwise)",
    )
    add_precision_args(ap)
    t = ap.add_argument_group("transports (N = port, 0 = a free port)")
    t.add_argument("--host", default=d.host, help="bind address (default: 127.0.0.1, loopback only)")
    t.add_argument("--grpc-port", type=_port, default=d.grpc_port, help="gRPC port (default: 50051)")
    t.add_argument("--no-grpc", action="store_true", help="switch gRPC off")
    t.add_argument(
        "--no-grpc-reflection",
        action="store_true",
        help="switch gRPC server reflection off (on by default: grpcurl list/describe work)",
    )
    for flag, field, what in (
        ("--grpc-max-control-calls", "grpc_max_control_calls", "health, metadata and reflection calls at once"),
        ("--grpc-max-calls-per-peer", "grpc_max_calls_per_peer", "data calls at once from one peer address"),
        ("--grpc-max-streams-per-peer", "grpc_max_streams_per_peer", "open Streams of one peer address"),
    ):
        t.add_argument(
            flag, type=int, default=getattr(d, field), metavar="N", help=f"gRPC: {what} (default %(default)s)"
        )
    t.add_argument(
        "--grpc-message-timeout-s",
        type=float,
        default=d.grpc_message_timeout_s,
        metavar="S",
        help="gRPC: cancel a unary call whose message has not arrived after S seconds (default %(default)s; 0 = never)",
    )
    t.add_argument(
        "--grpc-idle-timeout-s",
        type=float,
        default=d.grpc_idle_timeout_s,
        metavar="S",
        help="gRPC: close a Stream that sends nothing for S seconds (default %(default)s; 0 = never)",
    )
    t.add_argument(
        "--http-port",
        type=_port,
        default=None,
        help=f"HTTP port (default: {d.http_port} when the [http] extra is installed, else off)",
    )
    t.add_argument("--no-http", action="store_true", help="switch HTTP off")
    t.add_argument("--openpi-port", type=_port, help="openpi websocket port (off unless given)")
    t.add_argument(
        "--openpi-key",
        action="append",
        default=[],
        metavar="KEY=TARGET",
        help="map an openpi observation key to a view, 'state', 'instruction' or '' (ignore); repeatable; "
        "adds to (or overrides) the default LIBERO/ALOHA/DROID key table",
    )
    t.add_argument(
        "--http-header-timeout-s",
        type=float,
        default=d.http_header_timeout_s,
        metavar="S",
        help="HTTP: a request line and headers must arrive within S seconds, else 408 "
        f"(default {d.http_header_timeout_s:g}; 0 = none)",
    )
    t.add_argument(
        "--http-body-timeout-s",
        type=float,
        default=d.http_body_timeout_s,
        metavar="S",
        help=f"HTTP: a request body must arrive within S seconds, else 408 (default {d.http_body_timeout_s:g}; 0 = none)",
    )
    t.add_argument(
        "--http-json-workers",
        type=int,
        default=d.http_json_workers,
        metavar="N",
        help=f"HTTP: processes parsing large JSON bodies off the event loop (default {d.http_json_workers}; 0 = a thread)",
    )
    t.add_argument(
        "--http-max-connections",
        type=int,
        default=d.http_max_connections,
        metavar="N",
        help=f"HTTP: open connections in all; one more gets 429 and is closed (default {d.http_max_connections})",
    )
    t.add_argument(
        "--http-max-connections-per-client",
        type=int,
        default=d.http_max_connections_per_client,
        metavar="N",
        help=f"HTTP: open connections of one client host (default {d.http_max_connections_per_client})",
    )
    t.add_argument(
        "--http-client-errors-per-s",
        type=float,
        default=d.http_client_errors_per_s,
        metavar="R",
        help="HTTP: requests of one client host that may be refused as bad input (400/413) per second, after a "
        f"burst of 4x this; past it, 429 before the body is read (default {d.http_client_errors_per_s:g}; 0 = off)",
    )
    t.add_argument(
        "--openpi-episode-gap-s",
        type=float,
        metavar="S",
        help="a pause this long between an openpi connection's calls starts a new episode (fresh wrist history; "
        "default max(3 s, 2 x chunk duration); 0 = never by pause; LIBERO evaluation: 1.0)",
    )
    t.add_argument("--starvla-port", type=_port, help="StarVLA websocket port (off unless given)")
    t.add_argument(
        "--starvla-actions",
        choices=STARVLA_ACTIONS,
        default=d.starvla_actions,
        help="StarVLA replies: normalized_actions only (the official server's, default) or robot-unit "
        "`actions` as well",
    )
    t.add_argument(
        "--starvla-unnorm-key",
        action="append",
        default=[],
        metavar="NAME",
        help="an extra `unnorm_key` name the StarVLA dialect accepts; repeatable",
    )
    t.add_argument(
        "--starvla-max-examples",
        type=int,
        default=d.starvla_max_examples,
        metavar="N",
        help="most examples in one StarVLA message, checked before any session is taken; the per-client session "
        f"quota caps it too (default: {d.starvla_max_examples})",
    )
    t.add_argument(
        "--ws-max-connections",
        type=int,
        default=d.ws_max_connections,
        metavar="N",
        help=f"open connections per websocket port (openpi, StarVLA); one more gets HTTP 429 (default: "
        f"{d.ws_max_connections})",
    )
    t.add_argument(
        "--ws-max-connections-per-client",
        type=int,
        metavar="N",
        help="open connections of one peer address per websocket port (default: a quarter of "
        f"--ws-max-connections, {d.ws_connections_per_client})",
    )
    t.add_argument(
        "--ws-idle-timeout-s",
        type=float,
        default=d.ws_idle_timeout_s,
        metavar="S",
        help=f"close a websocket connection that sends nothing for S seconds, freeing its sessions (default: "
        f"{d.ws_idle_timeout_s:g}; 0 = never)",
    )
    t.add_argument("--zenoh", action="store_true", help="serve Zenoh queryables")
    t.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh listen endpoint, repeatable (implies --zenoh; default tcp/<host>:7447)",
    )
    t.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (a router), repeatable",
    )
    t.add_argument("--zenoh-prefix", default=d.zenoh_prefix, help="Zenoh key prefix (default: w2vla)")
    t.add_argument(
        "--token",
        default=os.environ.get("W2VLA_TOKEN"),
        help="bearer token every transport requires (default: $W2VLA_TOKEN; unset = no auth)",
    )
    t.add_argument(
        "--tls-cert",
        metavar="PEM",
        help="serve TLS on gRPC, HTTP and the websockets with this certificate chain (needs --tls-key)",
    )
    t.add_argument("--tls-key", metavar="PEM", help="the private key of --tls-cert")
    t.add_argument(
        "--max-message-mb",
        type=float,
        default=d.max_message_bytes / 2**20,
        help="largest request message, MiB (default: 32)",
    )
    e = ap.add_argument_group("engine and sessions")
    e.add_argument("--max-batch", type=int, default=d.max_batch, help="requests per forward pass (default: 8)")
    e.add_argument("--max-wait-ms", type=float, default=d.max_wait_ms, help="batching wait, ms (default: 2)")
    e.add_argument("--max-queue", type=int, default=d.max_queue, help="queued requests before 429 (default: 64)")
    e.add_argument("--request-timeout-s", type=float, default=d.request_timeout_s, help="act deadline (default: 30)")
    e.add_argument("--session-ttl-s", type=float, default=d.session_ttl_s, help="idle session TTL (default: 300)")
    e.add_argument("--max-sessions", type=int, default=d.max_sessions, help="live session cap (default: 64)")
    e.add_argument(
        "--max-sessions-per-client",
        type=int,
        metavar="N",
        help="live sessions of one client (gRPC, HTTP, openpi and StarVLA: per host, one quota across them; Zenoh "
        f"sessions share one pool) (default: a quarter of --max-sessions, {d.sessions_per_client})",
    )
    e.add_argument(
        "--recreate-sessions",
        action="store_true",
        help="an act for an unknown session id creates it (reply flags session_recreated)",
    )
    e.add_argument("--rtc-max-guidance", type=float, default=d.rtc_max_guidance, help="RTC beta default (5)")
    e.add_argument("--rtc-schedule", choices=RTC_SCHEDULES, default=d.rtc_schedule, help="RTC soft mask (exp)")
    e.add_argument("--drain-timeout-s", type=float, default=d.drain_timeout_s, help="shutdown drain limit (10)")
    r = ap.add_argument_group("Ray Serve scale-out (pip install 'ray[serve]==2.61.0'; docs/deployment.md)")
    r.add_argument("--ray", action="store_true", help="serve N replicas on Ray Serve, sessions sticky to a replica")
    r.add_argument("--replicas", type=int, default=1, help="--ray: replicas, one model each (default 1)")
    r.add_argument("--min-replicas", type=int, help="--ray: autoscaling lower bound (default: --replicas)")
    r.add_argument("--max-replicas", type=int, help="--ray: autoscaling upper bound (default: --replicas)")
    r.add_argument("--num-gpus-per-replica", type=float, default=0.0, help="--ray: GPUs per replica (default 0)")
    r.add_argument("--num-cpus-per-replica", type=float, default=1.0, help="--ray: CPUs per replica (default 1)")
    r.add_argument("--ray-address", help="--ray: join this Ray cluster (default: start a local one)")
    r.add_argument(
        "--no-recreate-on-failover",
        action="store_true",
        help="--ray: a lost session answers NOT_FOUND instead of restarting it (session_recreated)",
    )
    ap.add_argument(
        "--nice",
        type=int,
        default=None,
        metavar="N",
        help="run every thread of the server at nice N (-20..19; negative raises its CPU priority above other "
        "processes and needs root, CAP_SYS_NICE or a raised RLIMIT_NICE), as a robot's real-time stack does; with "
        "--ray it reaches the replicas of a local Ray only, not those of --ray-address (default: leave it)",
    )
    ap.add_argument(
        "--no-malloc-tuning",
        action="store_true",
        help="keep glibc's malloc thresholds (default: raise them, w2vla_client.tuning)",
    )
    ap.add_argument("--log-level", default="INFO", help="DEBUG logs one line per request")
    return ap


def add_precision_args(ap: argparse.ArgumentParser) -> None:
    """--dtype and --compile (docs/serving.md, "Dtype and compiling")."""
    p = ap.add_argument_group("dtype and compiling")
    p.add_argument(
        "--dtype",
        choices=("auto", *DTYPES),
        default="auto",
        help="weights and compute dtype: every weight is cast to it and the forward runs under torch.autocast; "
        "chunks stay float32 on the wire (default auto: bfloat16 on CUDA, float32 on CPU)",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the action head's Euler loop at warm-up (CUDA: CUDA graphs, mode reduce-overhead)",
    )
    p.add_argument(
        "--compile-mode",
        choices=COMPILE_MODES,
        help="torch.compile mode, implies --compile (default: reduce-overhead on CUDA, default on CPU; "
        "reduce-overhead and max-autotune record CUDA graphs and need CUDA)",
    )
    p.add_argument(
        "--compile-backend",
        default=ServerConfig().compile_backend,
        help="torch.compile backend, implies --compile (default inductor; aot_eager / eager trace without code generation)",
    )


def resolve_dtype(name: str, device: str) -> str:
    """--dtype auto -> bfloat16 on CUDA, float32 elsewhere."""
    if name != "auto":
        return name
    return "bfloat16" if device.startswith("cuda") else "float32"


def _pair(s: str) -> tuple[str, str]:
    key, sep, target = s.partition("=")
    if not sep or not key:
        raise ValueError(f"--openpi-key: expected KEY=TARGET, got {s!r}")
    return key, target


def resolve_device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _http_port(a: argparse.Namespace) -> int | None:
    """--http-port N serves HTTP (and fails without the [http] extra); no flag serves it on the default port only
    where fastapi and uvicorn are installed, so the base install starts with gRPC alone."""
    if a.no_http:
        return None
    if a.http_port is not None:
        return a.http_port
    from w2vla_server.launch import missing_dependency

    missing = missing_dependency("http")
    if missing:
        log.warning(
            "HTTP is off: %r is not installed (pip install 'w2vla[http]', or --no-http to silence this)", missing
        )
        return None
    return ServerConfig().http_port


def config_from_args(a: argparse.Namespace) -> ServerConfig:
    device = resolve_device(a.device)
    return ServerConfig(
        dtype=resolve_dtype(a.dtype, device),
        compile=a.compile or a.compile_mode is not None or a.compile_backend != ServerConfig().compile_backend,
        compile_mode=a.compile_mode,
        compile_backend=a.compile_backend,
        host=a.host,
        grpc_port=None if a.no_grpc else a.grpc_port,
        http_port=_http_port(a),
        grpc_reflection=not a.no_grpc_reflection,
        grpc_max_control_calls=a.grpc_max_control_calls,
        grpc_max_calls_per_peer=a.grpc_max_calls_per_peer,
        grpc_max_streams_per_peer=a.grpc_max_streams_per_peer,
        grpc_message_timeout_s=a.grpc_message_timeout_s,
        grpc_idle_timeout_s=a.grpc_idle_timeout_s,
        openpi_port=a.openpi_port,
        openpi_view_map=tuple(_pair(p) for p in a.openpi_key),
        openpi_episode_gap_s=a.openpi_episode_gap_s,
        http_header_timeout_s=a.http_header_timeout_s,
        http_body_timeout_s=a.http_body_timeout_s,
        http_json_workers=a.http_json_workers,
        http_max_connections=a.http_max_connections,
        http_max_connections_per_client=a.http_max_connections_per_client,
        http_client_errors_per_s=a.http_client_errors_per_s,
        tls_cert=a.tls_cert,
        tls_key=a.tls_key,
        starvla_port=a.starvla_port,
        starvla_actions=a.starvla_actions,
        starvla_unnorm_keys=tuple(a.starvla_unnorm_key),
        starvla_max_examples=a.starvla_max_examples,
        ws_max_connections=a.ws_max_connections,
        ws_max_connections_per_client=a.ws_max_connections_per_client,
        ws_idle_timeout_s=a.ws_idle_timeout_s,
        zenoh=a.zenoh or bool(a.zenoh_listen),
        zenoh_listen=tuple(a.zenoh_listen),
        zenoh_connect=tuple(a.zenoh_connect),
        zenoh_prefix=a.zenoh_prefix,
        device=device,
        max_batch=a.max_batch,
        max_wait_ms=a.max_wait_ms,
        max_queue=a.max_queue,
        request_timeout_s=a.request_timeout_s,
        session_ttl_s=a.session_ttl_s,
        max_sessions=a.max_sessions,
        max_sessions_per_client=a.max_sessions_per_client,
        recreate_sessions=a.recreate_sessions,
        token=a.token or None,
        num_steps=a.num_steps,
        noise_scale=a.noise_scale,
        seed=a.seed,
        warmup=not a.no_warmup,
        max_message_bytes=int(a.max_message_mb * 2**20),
        rtc_max_guidance=a.rtc_max_guidance,
        rtc_schedule=a.rtc_schedule,
        drain_timeout_s=a.drain_timeout_s,
        model_id=a.model_id,
    )
