"""The policy server's configuration: one frozen dataclass, one comment per field.

    >>> from w2vla_server.config import ServerConfig
    >>> cfg = ServerConfig(grpc_port=0, http_port=None, max_batch=4)
    >>> cfg.host, cfg.enabled_transports()
    ('127.0.0.1', ('grpc',))

`w2vla-serve` (w2vla_server/args.py) builds it from its flags; tests build it directly (w2vla_server/testing.py).
Overrides go through `dataclasses.replace`; `__post_init__` raises `ValueError` naming the field and the value and
never rewrites input. Port convention for every transport: an int >= 1 is that port, 0 asks the OS for a free one
(the real port is logged and exposed by the running transport), None switches the transport off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from w2vla_core.config import COMPILE_MODES, CUDA_GRAPH_MODES

RTC_SCHEDULES = ("exp", "linear", "ones", "zeros")
STARVLA_ACTIONS = ("normalized", "robot")
# Serving dtypes (`ServerConfig.dtype`, `w2vla-serve --dtype`). The torch.compile modes of the action head's Euler
# loop (`compile_mode`) are the core's (w2vla_core.config; the CUDA-graph ones need a CUDA device).
DTYPES = ("float32", "bfloat16", "float16")
# The largest request any transport accepts (ServerConfig.max_message_bytes, `--max-message-mb`).
DEFAULT_MAX_MESSAGE_BYTES = 32 * 1024 * 1024
# Unset per-client quotas are this fraction of the global cap: 16 of 64 sessions, 32 of 128 connections.
CLIENT_SHARE = 4


def _check(cond: bool, name: str, value: Any, expected: str) -> None:
    if not cond:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _port(name: str, value: int | None) -> None:
    _check(
        value is None or (isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 65535),
        name,
        value,
        "None (off), 0 (free port) or a port in [1, 65535]",
    )


@dataclass(frozen=True)
class ServerConfig:
    """Everything `w2vla-serve` can be told; the model itself comes from the checkpoint."""

    # Address every transport binds to (loopback unless told otherwise: the server has no TLS).
    host: str = "127.0.0.1"
    # gRPC port: 0 = a free port, None = gRPC off.
    grpc_port: int | None = 50051
    # HTTP (FastAPI) port: 0 = a free port, None = HTTP off (`--no-http`).
    http_port: int | None = 8000
    # openpi-compatible websocket port: 0 = a free port, None = off (the default).
    openpi_port: int | None = None
    # StarVLA websocket dialect port: 0 = a free port, None = off (the default).
    starvla_port: int | None = None
    # StarVLA dialect: what `data` carries. "normalized" (the official W2-VLA server's reply: `normalized_actions`,
    # the client unnormalizes) or "robot" (`actions` in robot units as well, for clients that read them).
    starvla_actions: str = "normalized"
    # StarVLA dialect: `unnorm_key` names accepted besides the checkpoint's own (its dataset name, else model id).
    starvla_unnorm_keys: tuple[str, ...] = ()
    # StarVLA dialect: most examples in one message (each can take a session); the transport uses the smaller of
    # this and the per-client session quota (`starvla_examples_per_message`), checked before any session is taken.
    starvla_max_examples: int = 16
    # Open connections per websocket transport (openpi, StarVLA: each port its own count); one more handshake gets
    # HTTP 429 RESOURCE_EXHAUSTED.
    ws_max_connections: int = 128
    # Open connections of one client (peer address) per websocket transport; None = ws_max_connections / 4.
    ws_max_connections_per_client: int | None = None
    # A websocket connection that sends no message for this long is closed (typed error text frame, then close
    # 1008), freeing its sessions and its connection slot, seconds; 0 = never.
    ws_idle_timeout_s: float = 60.0
    # Serve Zenoh queryables.
    zenoh: bool = False
    # Zenoh listen endpoints, e.g. ("tcp/127.0.0.1:7447",); empty = tcp/<host>:7447 (tests pass port 0).
    zenoh_listen: tuple[str, ...] = ()
    # Zenoh connect endpoints (a router or peers); empty = none.
    zenoh_connect: tuple[str, ...] = ()
    # Key-expression prefix of the Zenoh queryables (`<prefix>/act`, `<prefix>/metadata`, `<prefix>/sessions/...`).
    zenoh_prefix: str = "w2vla"
    # openpi observation key -> our view name / "state" / "instruction" / "" (ignored), as (key, target) pairs;
    # empty = the openpi transport's built-in LIBERO/ALOHA table.
    openpi_view_map: tuple[tuple[str, str], ...] = ()
    # A pause (s) between an openpi connection's calls that starts a new episode (fresh wrist history); None = the
    # transport's default, max(3 s, 2 x chunk duration); 0 = never by pause (a new prompt or episode_start still).
    openpi_episode_gap_s: float | None = None
    # HTTP read deadlines (s): the request line and headers, and the whole body (408 when exceeded; 0 = none).
    http_header_timeout_s: float = 10.0
    http_body_timeout_s: float = 30.0
    # Processes that parse large JSON act bodies off the event loop (json.loads holds the GIL); 0 = a thread.
    http_json_workers: int = 1
    # Open HTTP connections in all and of one client host; one more is answered 429 (typed error) and closed.
    http_max_connections: int = 256
    http_max_connections_per_client: int = 64
    # Requests of one client host refused as bad input (400 / 413) per second, after a burst of 4x this; past it,
    # its requests get 429 before their bodies are read (0 = no budget).
    http_client_errors_per_s: float = 10.0
    # Torch device of the model ("cpu", "cuda", "cuda:1").
    device: str = "cpu"
    # Weights and compute dtype: "float32", or "bfloat16" / "float16" (every weight cast to it, the forward under
    # torch.autocast in it). Chunks leave the engine as float32 whatever this is.
    dtype: str = "float32"
    # torch.compile the action head's Euler loop (all steps in one graph) at warm-up.
    compile: bool = False
    # Its torch.compile mode; None = "reduce-overhead" (CUDA graphs) on CUDA, "default" elsewhere. The CUDA-graph
    # modes need a CUDA device.
    compile_mode: str | None = None
    # Its torch.compile backend: "inductor" (generated kernels); "aot_eager" / "eager" trace only (tests).
    compile_backend: str = "inductor"
    # Most requests one forward pass takes (across sessions).
    max_batch: int = 8
    # Longest a queued request waits for batch-mates, ms (skipped when every recently active session is in).
    max_wait_ms: float = 2.0
    # Requests waiting for the worker at most; one more gets RESOURCE_EXHAUSTED.
    max_queue: int = 64
    # Default deadline of one act() call, seconds (a transport's own deadline wins when shorter).
    request_timeout_s: float = 30.0
    # Sessions idle longer than this are evicted, seconds.
    session_ttl_s: float = 300.0
    # Most live sessions; one more create gets RESOURCE_EXHAUSTED.
    max_sessions: int = 64
    # Most live sessions of one client (gRPC, HTTP and the websocket transports key clients by host, one quota
    # across them; Zenoh passes no owner and shares one pool bounded by max_sessions alone); None = max_sessions / 4
    # (at least 1).
    max_sessions_per_client: int | None = None
    # An act for an unknown (e.g. evicted) session id creates it afresh (reply flags session_recreated)
    # instead of failing with NOT_FOUND.
    recreate_sessions: bool = False
    # Bearer token every transport requires (`authorization: Bearer <token>`); None = no auth.
    token: str | None = None
    # TLS for gRPC, HTTP (HTTPS) and the websocket transports (wss): the server's certificate chain and private key,
    # PEM files; both or neither. Zenoh has its own TLS endpoints (tls/<host>:<port> with its config).
    tls_cert: str | None = None
    tls_key: str | None = None
    # Euler steps of the flow-matching head; None = the checkpoint's `action_head.num_inference_steps`.
    num_steps: int | None = None
    # Scale of the initial flow noise (a_0 = s * N(0, I)); None = the checkpoint's `action_head.inference_noise_scale`
    # (1 unless the checkpoint sets it; the bundled one sets 0: the same chunk for the same observation).
    noise_scale: float | None = None
    # Base seed: when set, each request's noise is derived from (seed, session id, step), so replies are
    # reproducible (tests); None = fresh noise per request.
    seed: int | None = None
    # Run warm-up forwards before reporting ready.
    warmup: bool = True
    # Largest accepted request message, bytes; larger ones get INVALID_ARGUMENT naming the size. gRPC's own hard
    # limit is set to twice this (beyond it grpc core answers RESOURCE_EXHAUSTED itself).
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    # Longest accepted instruction, UTF-8 bytes.
    max_instruction_bytes: int = 2048
    # Largest accepted image side, pixels (frames are resized to the model's sizes on the server).
    max_image_side: int = 4096
    # RTC: default clip on the guidance weight (beta) when a request leaves max_guidance at 0.
    rtc_max_guidance: float = 5.0
    # RTC: soft-mask schedule over the overlap ("exp", "linear", "ones", "zeros" = hard mask).
    rtc_schedule: str = "exp"
    # gRPC data calls (Act, Stream, sessions) served at once; each open Stream holds one. The server runs this many
    # threads plus 24 for health, metadata and reflection, which have their own budget (transports.grpc_service).
    grpc_max_workers: int = 32
    # gRPC server reflection (`grpcurl list` / `describe` without the .proto files); reveals only the API schema.
    grpc_reflection: bool = True
    # gRPC admission: health/metadata/reflection calls at once (a budget data calls cannot take); data calls and
    # open Streams of one peer address; a unary call whose message has not arrived, and an idle Stream, are
    # cancelled after these seconds (0 = never).
    grpc_max_control_calls: int = 16
    grpc_max_calls_per_peer: int = 16
    grpc_max_streams_per_peer: int = 8
    grpc_message_timeout_s: float = 10.0
    grpc_idle_timeout_s: float = 60.0
    # On shutdown, how long in-flight requests may take to finish, seconds.
    drain_timeout_s: float = 10.0
    # Model id reported in Metadata; empty = derived from the checkpoint directory or preset.
    model_id: str = ""

    def __post_init__(self) -> None:
        _check(isinstance(self.host, str) and bool(self.host), "host", self.host, "a non-empty host name or address")
        for name in ("grpc_port", "http_port", "openpi_port", "starvla_port"):
            _port(name, getattr(self, name))
        _check(
            self.starvla_actions in STARVLA_ACTIONS,
            "starvla_actions",
            self.starvla_actions,
            f"one of {STARVLA_ACTIONS}",
        )
        _check(
            isinstance(self.starvla_unnorm_keys, tuple)
            and all(isinstance(k, str) and k for k in self.starvla_unnorm_keys),
            "starvla_unnorm_keys",
            self.starvla_unnorm_keys,
            "a tuple of non-empty names",
        )
        _check(isinstance(self.zenoh_listen, tuple), "zenoh_listen", self.zenoh_listen, "a tuple of endpoints")
        _check(isinstance(self.zenoh_connect, tuple), "zenoh_connect", self.zenoh_connect, "a tuple of endpoints")
        _check(
            bool(self.zenoh_prefix) and not self.zenoh_prefix.endswith("/"),
            "zenoh_prefix",
            self.zenoh_prefix,
            "a non-empty key expression without a trailing '/'",
        )
        _check(
            isinstance(self.openpi_view_map, tuple) and all(len(p) == 2 for p in self.openpi_view_map),
            "openpi_view_map",
            self.openpi_view_map,
            "a tuple of (openpi key, view) pairs",
        )
        _check(
            self.openpi_episode_gap_s is None
            or (math.isfinite(self.openpi_episode_gap_s) and self.openpi_episode_gap_s >= 0),
            "openpi_episode_gap_s",
            self.openpi_episode_gap_s,
            "None (the default) or seconds >= 0",
        )
        for name in ("http_header_timeout_s", "http_body_timeout_s"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v >= 0, name, v, "seconds >= 0 (0 = no deadline)")
        _check(self.http_json_workers >= 0, "http_json_workers", self.http_json_workers, ">= 0")
        v = self.http_client_errors_per_s
        _check(math.isfinite(v) and v >= 0, "http_client_errors_per_s", v, "requests per second >= 0 (0 = no budget)")
        for name in ("http_max_connections", "http_max_connections_per_client"):
            _check(getattr(self, name) >= 1, name, getattr(self, name), "an int >= 1")
        _check(
            (self.tls_cert is None) == (self.tls_key is None),
            "tls_cert" if self.tls_cert is None else "tls_key",
            None,
            "both tls_cert and tls_key (--tls-cert, --tls-key) or neither",
        )
        _check(self.dtype in DTYPES, "dtype", self.dtype, f"one of {DTYPES}")
        _check(
            self.compile_mode is None or self.compile_mode in COMPILE_MODES,
            "compile_mode",
            self.compile_mode,
            f"None (by device) or one of {COMPILE_MODES}",
        )
        _check(
            isinstance(self.compile_backend, str) and bool(self.compile_backend),
            "compile_backend",
            self.compile_backend,
            "a torch.compile backend name (inductor, aot_eager, eager)",
        )
        _check(
            not (self.compile_mode in CUDA_GRAPH_MODES and not self.device.startswith("cuda")),
            "compile_mode",
            self.compile_mode,
            f"a mode without CUDA graphs on device {self.device!r} ({CUDA_GRAPH_MODES} need a CUDA device)",
        )
        _check(self.max_batch >= 1, "max_batch", self.max_batch, ">= 1")
        _check(math.isfinite(self.max_wait_ms) and self.max_wait_ms >= 0, "max_wait_ms", self.max_wait_ms, ">= 0")
        _check(self.max_queue >= 1, "max_queue", self.max_queue, ">= 1")
        _check(
            math.isfinite(self.request_timeout_s) and self.request_timeout_s > 0,
            "request_timeout_s",
            self.request_timeout_s,
            "> 0",
        )
        _check(self.session_ttl_s > 0, "session_ttl_s", self.session_ttl_s, "> 0")
        _check(self.max_sessions >= 1, "max_sessions", self.max_sessions, ">= 1")
        for name in ("max_sessions_per_client", "ws_max_connections_per_client"):
            v = getattr(self, name)
            _check(v is None or (_is_int(v) and v >= 1), name, v, "None (a quarter of the global cap) or an int >= 1")
        _check(
            _is_int(self.ws_max_connections) and self.ws_max_connections >= 1,
            "ws_max_connections",
            self.ws_max_connections,
            "an int >= 1",
        )
        _check(
            math.isfinite(self.ws_idle_timeout_s) and self.ws_idle_timeout_s >= 0,
            "ws_idle_timeout_s",
            self.ws_idle_timeout_s,
            "seconds >= 0 (0 = never)",
        )
        _check(
            _is_int(self.starvla_max_examples) and self.starvla_max_examples >= 1,
            "starvla_max_examples",
            self.starvla_max_examples,
            "an int >= 1",
        )
        _check(
            self.token is None or (isinstance(self.token, str) and self.token != ""),
            "token",
            "<hidden>",
            "None or a non-empty string",
        )
        _check(
            self.num_steps is None or (isinstance(self.num_steps, int) and self.num_steps >= 1),
            "num_steps",
            self.num_steps,
            "None or an int >= 1",
        )
        _check(
            self.noise_scale is None
            or (
                isinstance(self.noise_scale, (int, float)) and math.isfinite(self.noise_scale) and self.noise_scale >= 0
            ),
            "noise_scale",
            self.noise_scale,
            "None or a finite number >= 0",
        )
        _check(self.max_message_bytes >= 1024, "max_message_bytes", self.max_message_bytes, ">= 1024")
        _check(self.max_instruction_bytes >= 1, "max_instruction_bytes", self.max_instruction_bytes, ">= 1")
        _check(self.max_image_side >= 1, "max_image_side", self.max_image_side, ">= 1")
        _check(
            math.isfinite(self.rtc_max_guidance) and self.rtc_max_guidance >= 0,
            "rtc_max_guidance",
            self.rtc_max_guidance,
            ">= 0",
        )
        _check(self.rtc_schedule in RTC_SCHEDULES, "rtc_schedule", self.rtc_schedule, f"one of {RTC_SCHEDULES}")
        _check(self.grpc_max_workers >= 2, "grpc_max_workers", self.grpc_max_workers, ">= 2")
        for name in ("grpc_max_control_calls", "grpc_max_calls_per_peer", "grpc_max_streams_per_peer"):
            _check(_is_int(getattr(self, name)) and getattr(self, name) >= 1, name, getattr(self, name), "an int >= 1")
        for name in ("grpc_message_timeout_s", "grpc_idle_timeout_s"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v >= 0, name, v, "seconds >= 0 (0 = never)")
        _check(self.drain_timeout_s >= 0, "drain_timeout_s", self.drain_timeout_s, ">= 0")

    @property
    def compile_mode_in_force(self) -> str:
        """The torch.compile mode the engine uses when `compile` is set (`compile_mode`, else by device)."""
        if self.compile_mode is not None:
            return self.compile_mode
        return "reduce-overhead" if self.device.startswith("cuda") and self.compile_backend == "inductor" else "default"

    @property
    def sessions_per_client(self) -> int:
        """The per-client session quota in force (`max_sessions_per_client`, or max_sessions / 4)."""
        v = self.max_sessions_per_client
        return v if v is not None else max(1, self.max_sessions // CLIENT_SHARE)

    @property
    def ws_connections_per_client(self) -> int:
        """The per-client connection cap of each websocket transport in force."""
        v = self.ws_max_connections_per_client
        return v if v is not None else max(1, self.ws_max_connections // CLIENT_SHARE)

    @property
    def starvla_examples_per_message(self) -> int:
        """Most examples a StarVLA message may carry: starvla_max_examples, at most the per-client quota."""
        return min(self.starvla_max_examples, self.sessions_per_client)

    def enabled_transports(self) -> tuple[str, ...]:
        """Names of the transports this config switches on, in start order."""
        out = []
        if self.grpc_port is not None:
            out.append("grpc")
        if self.http_port is not None:
            out.append("http")
        if self.zenoh:
            out.append("zenoh")
        if self.openpi_port is not None:
            out.append("openpi")
        if self.starvla_port is not None:
            out.append("starvla")
        return tuple(out)
