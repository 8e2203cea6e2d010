"""openpi websocket transport: byte-compatible with openpi's protocol, so the unmodified PyPI `openpi-client`
(`WebsocketClientPolicy`) drives a W2-VLA server (the protocol of openpi's `src/openpi/serving/websocket_policy_server.py`
and `packages/openpi-client/src/openpi_client/{websocket_client_policy,msgpack_numpy}.py`,
github.com/Physical-Intelligence/openpi).

    w2vla-serve --ckpt DIR --openpi-port 8001          # CLI: serve_openpi(engine, host, port, token, key_map)

    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    policy = WebsocketClientPolicy("127.0.0.1", 8001)          # api_key="<token>" when the server has one
    policy.get_server_metadata()                                 # {"action_horizon": 16, "action_dim": 7, ...}
    out = policy.infer({"observation/image": img, "observation/wrist_image": wrist,
                        "observation/state": state, "prompt": "pick up the cube"})
    out["actions"]                                               # (H, A) float32
    # openpi's ActionChunkBroker(policy, action_horizon=N) needs N <= H (the metadata's
    # `openpi_broker_max_action_horizon`); a larger N ends in openpi-client's IndexError at step H.

The wire, exactly as openpi: on connect the server sends one binary frame, the msgpack metadata map (here our
`Metadata` fields plus `session_id` and the key table); then, in lockstep, one binary msgpack-numpy frame per
observation and one binary frame back with `actions` (H, A) float32, `server_timing` `{"infer_ms",
"prev_total_ms"}` (from the second reply on) and `policy_timing` `{"infer_ms"}` (the engine's device-synchronized
total), plus the scalars `start_step` and `request_id`. Arrays use openpi's `msgpack_numpy` encoding:
`{b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str, b"shape": shape}` with **bytes** keys
(`b"__npgeneric__"` for numpy scalars). On any error the server sends one **text** frame (the typed error: a
first line `CODE: message`, then its JSON `{"code", "message", "field", "expected", "got", "request_id", ...}`,
never a traceback) and closes with 1011, as openpi does; the client raises `RuntimeError` with that text. A
frame above `max_message_bytes` (default 32 MiB) is refused by the websocket layer with close code 1009.

Plain HTTP on the same port: `GET /healthz` -> 200 `OK` (openpi's probe), `GET /readyz` -> 200 / 503,
`GET /metrics` -> Prometheus text. With a token, the upgrade (and /metrics) need `Authorization: Bearer <token>`
or openpi's `Authorization: Api-Key <token>`; otherwise the handshake is refused with HTTP 401 and the typed
error as JSON. One engine session per connection, created during the handshake (HTTP 429 when there are too
many, or when this peer address already holds its `ServerConfig.max_sessions_per_client`) and closed when the socket
closes; each `infer` is the session's next step, and the session's wrist history
(one frame per `infer`) spans the connection's episodes until one of the episode rules below resets it.

Episodes. openpi-client 0.1.2 puts nothing on the wire for `reset()`: `WebsocketClientPolicy.reset()` is `pass`
(openpi_client/websocket_client_policy.py), and `ActionChunkBroker.reset()` (action_chunk_broker.py) and
`PolicyAgent.reset()` (runtime/agents/policy_agent.py, called by `Runtime._run_episode` before each episode,
runtime/runtime.py) only forward to it; upstream openpi's main branch is the same. Its LIBERO example
(examples/libero/main.py) never calls `reset()` at all: one connection for every task and trial, the same `prompt`
for the 50 trials of a task. So the server cannot see `reset()`; it resets the session (fresh history, the reply's
`start_step` back to 0) before an observation on the first of these:
  1. a control frame `{"__ctrl__": "episode_start" | "episode_end", "__experiment__", "__task__",
     "__episode_id__", "__success__"}` (the `episode_start()` / `episode_end()` calls of openpi pull request #919,
     in no release), answered `{"__ack__": <ctrl>, "session_id"}` as that pull request's server answers;
  2. an observation carrying `"episode_start": True` (a key any client may add to an episode's first observation;
     False or absent changes nothing; the key is reserved, not looked up in `key_map`);
  3. a `prompt` that differs from the connection's previous one (LIBERO changes task; as the StarVLA transport);
  4. a pause: more than `episode_gap_s` seconds from our previous reply to this observation. The default (None)
     is max(3 s, 2 x H / control_hz), twice the time a robot takes to play a whole chunk at the model's rate, so a
     control loop does not trip it mid-episode; 0 turns the rule off, any other number is used as given. LIBERO's
     pause between two trials of one task (video write, env reset, 10 dummy steps; estimated 1-5 s) is often
     shorter, so the default misses some: pass `episode_gap_s=1.0` there (LIBERO asks every 5 env steps, ~0.1-0.3 s
     apart), or mark episodes with 1. or 2., or open one connection per episode. The metadata frame names the
     rules in force (`openpi_episode_gap_s`, `openpi_episode_start_key`, `openpi_episode_rules`).

Limits (docs/security.md, "Size and rate limits"; both websocket transports): at most `max_connections` open
connections (default 128) and `max_connections_per_client` per peer address (default 32); one more handshake gets
HTTP 429 with the typed RESOURCE_EXHAUSTED error naming the limit (`connections` / `connections_per_client`,
expected, got). A connection that sends no message for `idle_timeout_s` (default 60 s; 0 = never) gets the typed
error (field `idle_timeout_s`) as a text frame and close 1008, which frees its session and its slot; the time a
request spends in inference does not count. /healthz, /readyz and /metrics are not counted. A frame larger than
`WsHandle.offload_bytes` (default 512 KiB) is decoded in a worker process (`offload.ParseWorkers`), so a large
nested-list frame does not stall the loop; a frame may carry at most MAX_LIST_ITEMS (2^23) numbers as nested
lists (binary msgpack-numpy arrays are not counted).

Observation keys: nested dicts are flattened with "/" (`{"images": {"cam_high": x}}` -> `images/cam_high`) and
each flat key is looked up in `key_map` (DEFAULT_KEY_MAP below: LIBERO, ALOHA, DROID); a target is a view name of
the model, `"state"` (several state keys are concatenated in table order), `"instruction"`, or None (accepted and
dropped, as openpi drops `cam_low`). Unknown keys are refused by name. Images may be HWC or CHW, uint8 or float in
[0, 1] (converted as openpi's `convert_to_uint8`). Inference is awaited through `engine.act_async` on this
transport's own event loop thread, so pings and /healthz keep answering during long calls (unlike openpi's server, which calls
`policy.infer` on its event loop).
"""

from __future__ import annotations

import asyncio
import dataclasses
import http
import json
import logging
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from w2vla_client import codec, errors
from w2vla_client.types import Observation
from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.edge import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ClientErrorLog,
    TLSFiles,
    as_typed_error,
    check_token,
    client_host,
    error_dict,
)
from w2vla_server.transports.offload import ParseWorkers

try:
    import msgpack
    from websockets.asyncio.server import serve as _ws_serve
    from websockets.exceptions import ConnectionClosed
    from websockets.frames import CloseCode
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the openpi transport needs websockets: pip install 'w2vla[websockets]'") from _e

log = logging.getLogger("w2vla_server.openpi")
errlog = ClientErrorLog(log, "openpi")  # client errors: one line each, rate-limited
connlog = ClientErrorLog(log, "openpi", "connection and episode events")  # so a connection flood is a few lines

# Defaults of the websocket transports' limits (ServerConfig.ws_max_connections, ws_max_connections_per_client,
# ws_idle_timeout_s).
DEFAULT_MAX_CONNECTIONS = 128
DEFAULT_MAX_CONNECTIONS_PER_CLIENT = 32
DEFAULT_IDLE_TIMEOUT_S = 60.0
# Frames above this are decoded in a worker process (`unpack_frame` there), so a nested-list frame cannot stall the
# loop: decoding costs up to ~0.2 us per byte (json-like nested lists), 0.1 s at 512 KiB; a frame of two 256 x 256
# images as openpi's binary arrays is 0.4 MB and decodes in microseconds here.
DEFAULT_OFFLOAD_BYTES = 512 * 1024
UNPACK_TARGET = "w2vla_server.transports.openpi_ws:unpack_frame"
# Most numbers a frame may carry as nested lists (as the HTTP transport's JSON item cap); binary arrays are not
# counted. A frame of two 224 x 224 images as nested lists is 0.3 M.
MAX_LIST_ITEMS = 1 << 23


# openpi observation key (flattened with "/") -> our target: a view name, "state", "instruction", or None (drop).
DEFAULT_KEY_MAP: dict[str, str | None] = {
    # LIBERO (openpi examples/libero/main.py): HWC uint8 224x224, state (8,)
    "observation/image": "main",
    "observation/wrist_image": "wrist",
    "observation/state": "state",
    "prompt": "instruction",
    # ALOHA (examples/aloha_real, aloha_sim): {"images": {cam: CHW uint8}}, "state" (14,)
    "images/cam_high": "main",
    "images/cam_left_wrist": "wrist",
    "images/cam_right_wrist": None,  # map it to a second wrist view when the checkpoint has one
    "images/cam_low": None,  # openpi's pi0 ignores it too
    "state": "state",
    # DROID (examples/droid/main.py): state = joint_position (7) ++ gripper_position (1)
    "observation/exterior_image_1_left": "main",
    "observation/wrist_image_left": "wrist",
    "observation/joint_position": "state",
    "observation/gripper_position": "state",
}
_RESERVED = ("state", "instruction")
# Episode boundaries (module docstring, "Episodes"): the observation flag, the control frames of openpi pull
# request #919, and the default pause rule's two terms.
EPISODE_START_KEY = "episode_start"
CTRL_KEY = "__ctrl__"
CTRL_KINDS = ("episode_start", "episode_end")
CTRL_FIELDS = (CTRL_KEY, "__experiment__", "__task__", "__episode_id__", "__success__")
EPISODE_GAP_FLOOR_S = 3.0
EPISODE_GAP_CHUNKS = 2.0
_VIEW_FIELD = re.compile(r"^images\['(.+)'\]")
_NUMERIC_KINDS = "biuf"
# dtype strings seen in frames -> np.dtype (numeric ones only, at most 64): `np.dtype(str)` costs ~15 us per array
# with caches cold from inference, a dict lookup a fraction of that.
_DTYPE_CACHE: dict[str, np.dtype] = {}


# ----------------------------------------------------------------------------------------------- msgpack-numpy
class BadArray:
    """An `__ndarray__` map that does not describe a valid numeric array (reported with its key later)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason


def pack_array(obj: Any) -> Any:
    """msgpack `default` hook with openpi's encoding (bytes keys); refuses void/object/complex dtypes."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj: dict) -> Any:
    """msgpack `object_hook`: openpi's array maps -> read-only numpy views, validated (no object dtypes)."""
    if b"__ndarray__" in obj:
        try:
            spec = obj[b"dtype"]
            dt = _DTYPE_CACHE.get(spec) if isinstance(spec, str) else None
            if dt is None:
                dt = np.dtype(spec)
                if isinstance(spec, str) and dt.kind in _NUMERIC_KINDS and len(_DTYPE_CACHE) < 64:
                    _DTYPE_CACHE[spec] = dt
            shape = tuple(int(s) for s in obj[b"shape"])
            data = obj[b"data"]
        except Exception:  # noqa: BLE001 - whatever the peer put there, it is not an array
            return BadArray("an __ndarray__ map without a valid dtype, shape and data")
        if dt.kind not in _NUMERIC_KINDS:
            return BadArray(f"a numeric dtype, got {dt.str!r}")
        if not isinstance(data, bytes) or (shape and min(shape) < 0):
            return BadArray(f"raw bytes and a non-negative shape, got shape {shape}")
        n = math.prod(shape) * dt.itemsize  # exact Python ints; np.prod costs ~15 us per call
        if n != len(data):
            return BadArray(f"{n} bytes for shape {shape} {dt.str}, got {len(data)}")
        return np.ndarray(buffer=data, dtype=dt, shape=shape)
    if b"__npgeneric__" in obj:
        try:
            dt = np.dtype(obj[b"dtype"])
            if dt.kind not in _NUMERIC_KINDS:
                return BadArray(f"a numeric scalar dtype, got {dt.str!r}")
            return dt.type(obj[b"data"])
        except Exception:  # noqa: BLE001 - whatever the peer put there, it is not a scalar
            return BadArray("an __npgeneric__ map without a valid dtype and data")
    return obj


def packer() -> msgpack.Packer:
    return msgpack.Packer(default=pack_array)


def unpackb(data: bytes) -> Any:
    """One msgpack-numpy frame -> Python; invalid UTF-8 in a str is kept as surrogate escapes (reported later by
    the key that holds it), anything else unparseable raises InvalidObservationError."""
    try:
        return msgpack.unpackb(data, object_hook=unpack_array, unicode_errors="surrogateescape")
    except Exception as e:  # noqa: BLE001 - msgpack raises ExtraData, FormatError, StackError, ValueError...
        raise errors.InvalidObservationError(
            f"message: expected one msgpack-numpy map (openpi's encoding), got {len(data)} bytes that do not "
            f"decode ({type(e).__name__}: {e})"[:300],
            field="message",
            expected="msgpack-numpy map",
            got=f"{len(data)} undecodable bytes",
        ) from None


def _numeric_leaf(v: list | tuple) -> bool:
    """Whether the first leaf of nested lists `v` is a number (a cheap test before `np.asarray` tries them all)."""
    while isinstance(v, (list, tuple)):
        if not v:
            return False
        v = v[0]
    return isinstance(v, (int, float, np.number, np.bool_))


def arrays_from_lists(obj: Any, max_items: int = MAX_LIST_ITEMS) -> Any:
    """Nested lists of numbers anywhere in a decoded frame -> numpy arrays (what the key mappers would make of
    them anyway); ragged or mixed lists, strings and arrays are left as they are. Done for every frame, whether
    decoded here or in a worker (so both give the same result); it is also what lets a worker hand back a large
    nested-list frame as arrays instead of millions of pickled ints. More than `max_items` numbers in such lists
    is refused (field `message`)."""
    count = [0]

    def walk(o: Any, depth: int) -> Any:
        if depth > 8:
            return o
        if isinstance(o, dict):
            return {k: walk(v, depth + 1) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            if not _numeric_leaf(o):
                return [walk(v, depth + 1) for v in o]
            try:
                a = np.asarray(o)
            except (ValueError, OverflowError):  # ragged, or an int beyond int64
                return o
            if a.dtype.kind not in _NUMERIC_KINDS:
                return o
            count[0] += a.size
            if count[0] > max_items:
                raise errors.invalid(
                    "message",
                    f"at most {max_items} numbers as nested lists (send arrays as msgpack-numpy binary)",
                    f"more than {max_items}",
                )
            return a
        return o

    return walk(obj, 0)


def unpack_frame(data: bytes) -> Any:
    """A whole frame: `unpackb`, then `arrays_from_lists` (what a `ParseWorkers` child runs for large frames)."""
    return arrays_from_lists(unpackb(data))


# ----------------------------------------------------------------------------------------------- conversions
def text_of(v: Any, field: str) -> str:
    """A prompt/lang value -> str; bytes are decoded as UTF-8; invalid UTF-8 is refused naming `field`."""
    if isinstance(v, bytes):
        try:
            return v.decode("utf-8")
        except UnicodeDecodeError:
            raise errors.invalid(field, "UTF-8 text", "invalid UTF-8 bytes") from None
    if isinstance(v, np.ndarray) and v.dtype.kind in "U" and v.size == 1:
        v = str(v.reshape(()))
    if isinstance(v, np.str_):
        v = str(v)
    if not isinstance(v, str):
        raise errors.invalid(field, "a string", type(v).__name__)
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise errors.invalid(field, "UTF-8 text", "invalid UTF-8 bytes") from None
    return v


def array_of(v: Any, field: str) -> np.ndarray:
    if isinstance(v, BadArray):
        raise errors.invalid(field, v.reason.split(", got ")[0], v.reason.split(", got ")[-1])
    if isinstance(v, np.generic):
        v = np.asarray(v)
    if isinstance(v, (list, tuple)):
        try:
            v = np.asarray(v)
        except ValueError:
            raise errors.invalid(field, "an array", "a ragged list") from None
    if not isinstance(v, np.ndarray) or v.dtype.kind not in _NUMERIC_KINDS:
        raise errors.invalid(
            field, "a numeric numpy array", type(v).__name__ if not isinstance(v, np.ndarray) else f"dtype {v.dtype}"
        )
    return v


def image_of(v: Any, field: str) -> np.ndarray:
    """HWC/CHW, uint8 or float in [0, 1] -> HWC; other dtypes pass through for the engine to refuse by name."""
    a = array_of(v, field)
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.ascontiguousarray(a.transpose(1, 2, 0))
    if a.dtype.kind == "f":
        if not np.isfinite(a).all():
            raise errors.invalid(field, "finite pixel values", "NaN or Inf")
        if a.size and (a.min() < 0.0 or a.max() > 1.0):
            raise errors.invalid(field, "uint8, or float in [0, 1]", f"float values in [{a.min():.3g}, {a.max():.3g}]")
        a = (255.0 * a).astype(np.uint8)
    return a


def state_of(v: Any, field: str) -> np.ndarray:
    a = array_of(v, field)
    if a.dtype.kind == "f" and a.dtype != np.float32 or a.dtype.kind in "biu":
        a = a.astype(np.float32)
    return a.reshape(-1)


def flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if not isinstance(k, str):
            raise errors.invalid(f"{prefix}{k!r}", "string keys", type(k).__name__)
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


class KeyMapper:
    """openpi observation dicts -> Observations through a key table (see the module docstring)."""

    def __init__(self, key_map: Mapping[str, str | None] | None, views: tuple[str, ...]) -> None:
        self.key_map = dict(DEFAULT_KEY_MAP if key_map is None else key_map)
        self.views = views
        # The given entries must target this model; default entries it cannot use are left to fail by name at use.
        given = {
            k: t
            for k, t in self.key_map.items()
            if key_map is not None and (k not in DEFAULT_KEY_MAP or DEFAULT_KEY_MAP[k] != t)
        }
        bad = {k: t for k, t in given.items() if t is not None and t not in _RESERVED and t not in views}
        if bad:
            raise ValueError(
                f"key_map: targets {bad} are neither views of the model {list(views)} nor {list(_RESERVED)} nor None"
            )
        self._order = {k: i for i, k in enumerate(self.key_map)}

    def observation(self, d: Any, session_id: str, step: int) -> tuple[Observation, dict[str, str]]:
        if not isinstance(d, Mapping):
            raise errors.invalid("observation", "a msgpack map of openpi observation keys", type(d).__name__)
        flat = flatten(d)
        images: dict[str, np.ndarray] = {}
        origin: dict[str, str] = {}
        states: list[tuple[int, str, np.ndarray]] = []
        instruction = ""
        for k, v in flat.items():
            if k not in self.key_map:
                raise errors.invalid(k, f"an openpi key among {sorted(self.key_map)}", "an unknown key")
            t = self.key_map[k]
            if t is None:
                continue
            if t == "instruction":
                instruction = text_of(v, k)
            elif t == "state":
                states.append((self._order[k], k, state_of(v, k)))
            else:
                if t in images:
                    raise errors.invalid(
                        k, f"one key per view (view {t!r} already came from {origin[t]!r})", "two keys"
                    )
                images[t] = image_of(v, k)
                origin[t] = k
        state = None
        if states:
            states.sort()
            state = np.concatenate([s for _, _, s in states]) if len(states) > 1 else states[0][2]
            origin["state"] = " + ".join(k for _, k, _ in states)
        return Observation(
            images=images, instruction=instruction, state=state, session_id=session_id, step=step, timestamp=time.time()
        ), origin

    def annotate(self, err: errors.W2VLAError, origin: Mapping[str, str]) -> errors.W2VLAError:
        """Name the openpi key in an engine error about one of our fields (`images['wrist']`, `state`)."""
        if not isinstance(err, errors.InvalidObservationError):
            return err
        m = _VIEW_FIELD.match(err.field or "")
        target = m.group(1) if m else ("state" if err.field == "state" else None)
        if target is None:
            return err
        if target in origin:
            err.message = f"{origin[target]} -> {err.message}"
            err.field = f"{origin[target]} ({err.field})"
        else:
            keys = [k for k, t in self.key_map.items() if t == target]
            err.message = f"{err.message} (send it under one of the openpi keys {keys})"
        return err


# ----------------------------------------------------------------------------------------------- server plumbing
def _new_loop() -> asyncio.AbstractEventLoop:
    try:
        import uvloop

        return uvloop.new_event_loop()
    except ImportError:
        return asyncio.new_event_loop()


def error_text(err: errors.W2VLAError) -> str:
    """The text frame of an error: `CODE: message` then the typed error as JSON."""
    return f"{err.code}: {err}\n{json.dumps(error_dict(err))}"


class WsHandle:
    """A websocket server on its own thread and event loop: `.port`, `.url`, `.stop(timeout_s)` (waits for
    in-flight requests, then closes every connection with 1001). Built first, then `start(...)`ed, so the
    connection handlers can hold it (`inflight`, `draining`) before the first client arrives."""

    def __init__(
        self, name: str, host: str, offload_bytes: int | None = DEFAULT_OFFLOAD_BYTES, tls: TLSFiles | None = None
    ) -> None:
        self.name, self.host = name, host
        self.tls = tls  # serve wss:// with this certificate
        self.offload_bytes = offload_bytes  # frames above are decoded by a worker process (None: never)
        self._workers: ParseWorkers | None = None
        self.port = 0
        self.inflight = 0
        self.draining = False
        # Admitted connections (handshake passed `admit`, TCP not yet closed): in all and per peer address.
        self.connections = 0
        self._per_peer: Counter[str] = Counter()
        self._watchers: set[asyncio.Task] = set()
        self._server = None
        self._error: BaseException | None = None
        self._started = threading.Event()
        self._loop = _new_loop()
        self._process_response: Callable | None = None
        self._thread: threading.Thread | None = None

    def start(
        self,
        port: int,
        handler: Callable,
        process_request: Callable,
        max_size: int | None,
        process_response: Callable | None = None,
        start_timeout_s: float = 15.0,
    ) -> WsHandle:
        self._process_response = process_response
        self._thread = threading.Thread(
            target=self._run, args=(handler, process_request, port, max_size), name=f"w2vla-{self.name}", daemon=True
        )
        self._thread.start()
        if not self._started.wait(start_timeout_s) or self._error is not None:
            what = f"the {self.name} websocket server on {self.host}:{port} did not start: {self._error}"
            if isinstance(self._error, OSError):  # a port in use: the caller's error to report, by flag
                raise OSError(self._error.errno, what)
            raise RuntimeError(what)
        return self

    async def unpack(self, data: bytes) -> Any:
        """One binary frame -> Python (`unpack_frame`): here when small, in a worker process when larger than
        `offload_bytes`, so the loop keeps serving every other connection (and /healthz) meanwhile."""
        if self.offload_bytes is None or len(data) <= self.offload_bytes:
            return unpack_frame(data)
        if self._workers is None:
            self._workers = ParseWorkers(1, UNPACK_TARGET)
        try:
            return await self._workers.parse(data)
        except errors.W2VLAError:
            raise
        except Exception as e:  # the worker died or failed: our fault, typed by the caller
            raise RuntimeError(f"decoding a {len(data)}-byte frame in the worker process failed: {e}") from e

    def room(self, peer: str, max_connections: int | None, max_per_client: int | None) -> errors.W2VLAError | None:
        """The typed error refusing one more connection from `peer`, or None when it fits both caps."""
        if max_per_client is not None and peer and self._per_peer[peer] >= max_per_client:
            return errors.ResourceExhaustedError(
                f"connections_per_client: this client already has {self._per_peer[peer]} open {self.name} "
                f"connections, at most {max_per_client}; close one first",
                field="connections_per_client",
                expected=f"<= {max_per_client} open connections per client",
                got=f"{self._per_peer[peer] + 1}",
            )
        if max_connections is not None and self.connections >= max_connections:
            return errors.ResourceExhaustedError(
                f"connections: all {max_connections} {self.name} connections are open; retry later",
                field="connections",
                expected=f"<= {max_connections} open connections",
                got=f"{self.connections + 1}",
            )
        return None

    def admit(self, conn, peer: str) -> None:
        """Count `conn` until its TCP connection is gone (whether or not its handshake completes); call it on the
        loop right after `room` said yes, with no await in between."""
        self.connections += 1
        self._per_peer[peer] += 1

        async def release() -> None:
            try:
                await conn.wait_closed()
            finally:
                self.connections -= 1
                self._per_peer[peer] -= 1
                if self._per_peer[peer] <= 0:
                    del self._per_peer[peer]

        task = asyncio.ensure_future(release())
        self._watchers.add(task)
        task.add_done_callback(self._watchers.discard)

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'wss' if self.tls else 'ws'}://{h}:{self.port}"

    def _run(self, handler, process_request, port, max_size) -> None:
        asyncio.set_event_loop(self._loop)
        try:

            async def start():
                return await _ws_serve(
                    handler,
                    self.host,
                    port,
                    compression=None,
                    max_size=max_size,
                    process_request=process_request,
                    process_response=self._process_response,
                    ping_interval=20,
                    ping_timeout=20,
                    close_timeout=5,
                    server_header="w2vla",
                    ssl=None if self.tls is None else self.tls.ssl_context(),
                )

            self._server = self._loop.run_until_complete(start())
            self.port = next(iter(self._server.sockets)).getsockname()[1]
        except BaseException as e:  # noqa: BLE001 - reported to the starting thread
            self._error = e
            self._started.set()
            return
        self._started.set()
        try:
            self._loop.run_forever()
        finally:
            self._loop.close()

    async def _shutdown(self, timeout_s: float) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        self.draining = True
        self._server.close(close_connections=False)  # stop accepting
        while self.inflight and loop.time() < deadline:
            await asyncio.sleep(0.005)
        tasks = [
            asyncio.ensure_future(c.close(CloseCode.GOING_AWAY, "server shutting down"))
            for c in list(self._server.connections)
        ]
        if tasks:
            await asyncio.wait(tasks, timeout=max(0.1, deadline - loop.time()))
        try:
            await asyncio.wait_for(self._server.wait_closed(), max(0.1, deadline - loop.time()))
        except asyncio.TimeoutError:
            log.warning("%s: connections still open after %.1f s", self.name, timeout_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._thread is None or not self._thread.is_alive():
            return
        fut = asyncio.run_coroutine_threadsafe(self._shutdown(timeout_s), self._loop)
        try:
            fut.result(timeout_s + 1.0)
        except Exception:
            log.warning("%s: shutdown did not finish cleanly", self.name, exc_info=True)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout_s)
        if self._workers is not None:
            self._workers.close()

    def __enter__(self):  # -> WsHandle
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def http_probe(engine: EngineAPI, token: str | None, handle: WsHandle, conn, request):
    """Shared `process_request` part: /healthz, /readyz, /metrics, the token, draining. Returns a Response to
    answer with, or None to go on with the websocket handshake."""
    path = request.path.split("?", 1)[0]
    if path == "/healthz":
        return conn.respond(http.HTTPStatus.OK, "OK\n")
    if path == "/readyz":
        try:
            engine.check_ready()
        except Exception as e:  # noqa: BLE001 - not ready (or a bug): the typed error says which
            err = as_typed_error(e, log, context="readyz")
            return conn.respond(err.http_status, json.dumps(error_dict(err)) + "\n")
        return conn.respond(http.HTTPStatus.OK, "READY\n")
    try:
        check_token(token, request.headers.get("Authorization"))
    except errors.AuthError as e:
        as_typed_error(e, log)
        r = conn.respond(http.HTTPStatus.UNAUTHORIZED, json.dumps(error_dict(e)) + "\n")
        r.headers["WWW-Authenticate"] = "Bearer"
        errlog.client_error("%s: refused a connection from %s: %s", handle.name, conn.remote_address, e)
        return r
    if path == "/metrics":
        return conn.respond(http.HTTPStatus.OK, engine.metrics_text())
    if handle.draining:
        return conn.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "server is shutting down\n")
    return None


def peer_of(conn) -> str:
    """The connection's peer address without the port (the owner key of its sessions and connection slots); an
    IPv4-mapped IPv6 address is given as IPv4. "" when the transport does not know it."""
    addr = getattr(conn, "remote_address", None)
    host = addr[0] if isinstance(addr, (tuple, list)) and addr else addr
    return client_host(host) if isinstance(host, str) else ""


def admit_connection(
    engine: EngineAPI, handle: WsHandle, conn, max_connections: int | None, max_per_client: int | None
) -> Any:
    """`process_request` part: a 429 Response when `conn` would exceed a connection cap, else None (the caller
    then counts it with `handle.admit`)."""
    err = handle.room(peer_of(conn), max_connections, max_per_client)
    if err is None:
        return None
    engine.count_error(err.code)
    errlog.client_error("%s: refused a connection from %s: %s", handle.name, conn.remote_address, err)
    return reject(conn, as_typed_error(err, log))


def check_limits(
    max_connections: int | None, max_connections_per_client: int | None, idle_timeout_s: float | None
) -> float | None:
    """Validate a transport's limit arguments; returns the idle timeout in force (None = never)."""
    for name, v in (("max_connections", max_connections), ("max_connections_per_client", max_connections_per_client)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{name}: expected None (no cap) or an int >= 1, got {v!r}")
    if idle_timeout_s is None:
        return None
    if isinstance(idle_timeout_s, bool) or not isinstance(idle_timeout_s, (int, float)) or not idle_timeout_s >= 0:
        raise ValueError(f"idle_timeout_s: expected None or 0 (never) or seconds > 0, got {idle_timeout_s!r}")
    return None if idle_timeout_s == 0 or math.isinf(idle_timeout_s) else float(idle_timeout_s)


class IdleWatch:
    """Closes a connection (`close_idle`) once it has sent nothing for `idle_s` while the server waits for its next
    message; the time spent on a request (between `busy()` and `idle()`) does not count. One timer per connection
    that re-arms itself, so a message costs two attribute writes."""

    def __init__(self, engine: EngineAPI, handle: WsHandle, conn, idle_s: float | None, session_id: str = "") -> None:
        self.engine, self.handle, self.conn, self.idle_s, self.session_id = engine, handle, conn, idle_s, session_id
        self._loop = asyncio.get_running_loop()
        self._last = self._loop.time()
        self._busy = False
        self._timer: asyncio.TimerHandle | None = None
        self._closing: asyncio.Future | None = None
        if idle_s is not None:
            self._timer = self._loop.call_at(self._last + idle_s, self._check)

    def busy(self) -> None:
        self._busy = True

    def idle(self) -> None:
        """A reply went out: the client's turn, the clock starts again."""
        self._busy = False
        self._last = self._loop.time()

    def _check(self) -> None:
        assert self.idle_s is not None
        now = self._loop.time()
        if self._busy or now - self._last < self.idle_s:
            self._timer = self._loop.call_at(max(now, self._last) + self.idle_s, self._check)
            return
        self._timer = None
        self._closing = asyncio.ensure_future(
            close_idle(self.engine, self.handle, self.conn, self.idle_s, self.session_id)
        )

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


async def close_idle(engine: EngineAPI, handle: WsHandle, conn, idle_timeout_s: float, session_id: str = "") -> None:
    """Close a connection that sent nothing for `idle_timeout_s`: the typed error as a text frame, then 1008."""
    err = errors.ResourceExhaustedError(
        f"idle_timeout_s: no message for {idle_timeout_s:g} s, so the server closed this connection and its "
        "sessions; reconnect to go on",
        field="idle_timeout_s",
        expected=f"a message at least every {idle_timeout_s:g} s",
        got=f"nothing for {idle_timeout_s:g} s",
        session_id=session_id,
    )
    as_typed_error(err, log)
    engine.count_error(err.code)
    connlog("%s: %s idle for %g s: closing it", handle.name, conn.remote_address, idle_timeout_s)
    await close_with_error(conn, err, CloseCode.POLICY_VIOLATION, f"idle for {idle_timeout_s:g} s (idle_timeout_s)")


def drop_session_if_refused(engine: EngineAPI) -> Callable:
    """`process_response`: a handshake that ends without an upgrade closes the session made for it."""

    async def process_response(conn, request, response):
        s = getattr(conn, "w2vla_session", None)
        if s is not None and response.status_code != http.HTTPStatus.SWITCHING_PROTOCOLS:
            conn.w2vla_session = None
            await close_session_quietly(engine, s.session_id)

    return process_response


def reject(conn, err: errors.W2VLAError):
    return conn.respond(err.http_status, json.dumps(error_dict(err)) + "\n")


async def close_with_error(
    conn,
    err: errors.W2VLAError,
    code: int = CloseCode.INTERNAL_ERROR,
    reason: str = "Error in the request; details in the previous frame.",
) -> None:
    """openpi's error path: one text frame, then close 1011 (or `code`)."""
    try:
        await conn.send(error_text(err))
        await conn.close(code, reason)
    except ConnectionClosed:
        pass


async def close_session_quietly(engine: EngineAPI, session_id: str) -> None:
    """Session ops are quick dict updates under a lock (no inference), so they run on the loop directly."""
    try:
        engine.close_session(session_id)
    except (errors.SessionError, errors.ServerUnavailableError):
        pass  # already evicted, or the engine is shutting down and takes every session with it
    except Exception:
        log.warning("closing session %s failed", session_id, exc_info=True)


# ----------------------------------------------------------------------------------------------- episodes
def episode_gap_of(md: Any, episode_gap_s: float | None) -> float | None:
    """The pause (s) that starts a new episode, or None for no pause rule: `episode_gap_s` as given, 0 for off,
    None for the default max(EPISODE_GAP_FLOOR_S, EPISODE_GAP_CHUNKS x H / control_hz)."""
    if episode_gap_s is None:
        hz = float(md.control_hz)
        chunk_s = int(md.action_horizon) / hz if hz > 0 else 0.0
        return max(EPISODE_GAP_FLOOR_S, EPISODE_GAP_CHUNKS * chunk_s)
    if isinstance(episode_gap_s, bool) or not isinstance(episode_gap_s, (int, float)) or not episode_gap_s >= 0:
        raise ValueError(f"episode_gap_s: expected None, 0 (off) or seconds > 0, got {episode_gap_s!r}")
    return None if episode_gap_s == 0 or math.isinf(episode_gap_s) else float(episode_gap_s)


def control_of(d: Mapping) -> str:
    """A `__ctrl__` frame (openpi pull request #919) -> "episode_start" | "episode_end"; anything else refused."""
    for k in d:
        if k not in CTRL_FIELDS:
            raise errors.invalid(str(k), f"a control frame key among {list(CTRL_FIELDS)}", "an unknown key")
    kind = d[CTRL_KEY]
    if isinstance(kind, bytes):
        kind = kind.decode("utf-8", "replace")
    if kind not in CTRL_KINDS:
        raise errors.invalid(CTRL_KEY, f"one of {list(CTRL_KINDS)}", repr(kind)[:60])
    return kind


def episode_flag(d: Any) -> tuple[bool, Any]:
    """Take the reserved `episode_start` key out of an observation map: (its value, the rest)."""
    if not isinstance(d, Mapping) or EPISODE_START_KEY not in d:
        return False, d
    v = d[EPISODE_START_KEY]
    if isinstance(v, np.ndarray) and v.size == 1:
        v = v.reshape(()).item()
    if not isinstance(v, (bool, np.bool_, int, np.integer)) or v not in (0, 1):
        raise errors.invalid(EPISODE_START_KEY, "true or false", repr(v)[:60])
    return bool(v), {k: x for k, x in d.items() if k != EPISODE_START_KEY}


def boundary(flag: bool, prompt: str | None, instruction: str, gap_s: float | None, max_gap_s: float | None) -> str:
    """Why this observation starts a new episode ("" when it does not)."""
    if flag:
        return f"{EPISODE_START_KEY}=true"
    if prompt is not None and instruction != prompt:
        return "a new prompt"
    if max_gap_s is not None and gap_s is not None and gap_s > max_gap_s:
        return f"a {gap_s:.2f} s pause (> {max_gap_s:g} s)"
    return ""


def episode_rules(max_gap_s: float | None) -> str:
    pause = f"more than {max_gap_s:g} s between a reply and the next observation" if max_gap_s else "off"
    return (
        "a fresh wrist history (start_step 0) on: a {'__ctrl__': 'episode_start' | 'episode_end'} frame; "
        f"an observation with {EPISODE_START_KEY!r}: True; a prompt that differs from the previous one; "
        f"a pause ({pause}). openpi-client's reset() sends nothing."
    )


# ----------------------------------------------------------------------------------------------- openpi
def metadata_frame(
    engine: EngineAPI, session_id: str, key_map: Mapping[str, str | None], max_gap_s: float | None = None
) -> dict:
    md = engine.metadata
    d = codec.metadata_to_dict(md)
    d.update(server="w2vla", protocol="openpi", session_id=session_id, openpi_key_map=dict(key_map))
    d["openpi_episode_gap_s"] = max_gap_s
    d["openpi_episode_start_key"] = EPISODE_START_KEY
    d["openpi_episode_rules"] = episode_rules(max_gap_s)
    # openpi's ActionChunkBroker(policy, action_horizon=N) indexes the served chunk up to N - 1: N must not exceed
    # the chunk length, or it raises IndexError on the (H+1)-th step with no hint of why.
    d["openpi_broker_max_action_horizon"] = int(md.action_horizon)
    d["openpi_broker_hint"] = (
        f"use openpi_client.action_chunk_broker.ActionChunkBroker(policy, action_horizon=N) "
        f"with N <= {int(md.action_horizon)}: each reply holds {int(md.action_horizon)} actions"
    )
    return d


def serve_openpi(
    engine: EngineAPI,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    key_map: Mapping[str, str | None] | None = None,
    *,
    max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES,
    episode_gap_s: float | None = None,
    max_connections: int | None = DEFAULT_MAX_CONNECTIONS,
    max_connections_per_client: int | None = DEFAULT_MAX_CONNECTIONS_PER_CLIENT,
    idle_timeout_s: float | None = DEFAULT_IDLE_TIMEOUT_S,
    tls: TLSFiles | None = None,
) -> WsHandle:
    """Serve `engine` with openpi's websocket protocol on its own thread; returns once listening (port 0 picks
    one). `key_map` replaces DEFAULT_KEY_MAP (openpi key -> view name / "state" / "instruction" / None); the CLI's
    `--openpi-key KEY=TARGET` entries are merged over DEFAULT_KEY_MAP first. `episode_gap_s`: the pause that starts
    a new episode (None: max(3 s, 2 x H / control_hz); 0: never; see "Episodes" in the module docstring).
    `max_connections`, `max_connections_per_client` (per peer address), `idle_timeout_s` (0 or None: never): see
    "Limits" in the module docstring. `tls`: serve wss:// with this certificate and key."""
    md = engine.metadata
    mapper = KeyMapper(key_map, tuple(md.main_views) + tuple(md.wrist_views))
    max_gap_s = episode_gap_of(md, episode_gap_s)
    idle_s = check_limits(max_connections, max_connections_per_client, idle_timeout_s)
    handle = WsHandle("openpi", host, tls=tls)

    async def process_request(conn, request):
        r = http_probe(engine, token, handle, conn, request)
        if r is not None:
            return r
        if "websocket" not in request.headers.get("Upgrade", "").lower():
            return None  # the websocket layer answers 426
        r = admit_connection(engine, handle, conn, max_connections, max_connections_per_client)
        if r is not None:
            return r
        try:
            conn.w2vla_session = engine.create_session("", owner=peer_of(conn))
        except Exception as e:  # noqa: BLE001 - refused with the typed error's HTTP status
            return reject(conn, as_typed_error(e, log, context="openpi create session"))
        handle.admit(conn, peer_of(conn))  # no await since `admit_connection`: the count cannot be overtaken
        return None

    async def handler(conn) -> None:
        session = getattr(conn, "w2vla_session", None)
        if session is None:  # pragma: no cover - the handshake always creates one
            await close_with_error(conn, errors.InferenceError("no session for this connection"))
            return
        sid = session.session_id
        pk = packer()
        step = session.next_step
        prev_total_ms: float | None = None
        prompt: str | None = None  # the instruction of this episode's observations so far
        replied: float | None = None  # monotonic time of the previous reply (the pause rule's start)
        connlog("openpi: %s connected, session %s", conn.remote_address, sid)

        def new_episode(why: str) -> None:
            """Fresh history for the next observation; quick locked dict updates (no inference), so on the loop."""
            nonlocal step, prompt
            if step:
                connlog("openpi: session %s: new episode after %d step(s) (%s)", sid, step, why)
            try:
                engine.reset_session(sid)
            except errors.SessionError:  # expired while the robot was away: the same id afresh
                engine.create_session(sid, owner=peer_of(conn))
            step, prompt = 0, None

        watch = IdleWatch(engine, handle, conn, idle_s, sid)
        try:
            await conn.send(pk.pack(metadata_frame(engine, sid, mapper.key_map, max_gap_s)))
            while True:
                try:
                    msg = await conn.recv()
                except ConnectionClosed:
                    break
                watch.busy()
                t0 = time.perf_counter()
                gap_s = None if replied is None else time.monotonic() - replied
                handle.inflight += 1
                origin: dict[str, str] = {}
                try:
                    if handle.draining:
                        raise errors.ServerUnavailableError(
                            "server is shutting down",
                            field="server",
                            expected="serving",
                            got="draining",
                            session_id=sid,
                        )
                    if isinstance(msg, str):
                        raise errors.invalid("message", "a binary msgpack-numpy frame", "a text frame")
                    d = await handle.unpack(msg)
                    if isinstance(d, Mapping) and CTRL_KEY in d:
                        kind = control_of(d)
                        extra = {k: repr(v)[:80] for k, v in d.items() if k != CTRL_KEY}
                        connlog("openpi: session %s: %s %s", sid, kind, extra)
                        new_episode(kind)
                        await conn.send(pk.pack({"__ack__": kind, "session_id": sid}))
                        replied = time.monotonic()
                        continue
                    flag, d = episode_flag(d)
                    obs, origin = mapper.observation(d, sid, step)
                    why = boundary(flag, prompt, obs.instruction, gap_s, max_gap_s)
                    if why:
                        new_episode(why)
                        obs = dataclasses.replace(obs, step=step)
                    prompt = obs.instruction
                    t1 = time.perf_counter()
                    chunk = await engine.act_async(obs)
                    infer_ms = (time.perf_counter() - t1) * 1e3
                    step += 1
                    timing = {"infer_ms": infer_ms}
                    if prev_total_ms is not None:
                        timing["prev_total_ms"] = prev_total_ms
                    reply = {
                        "actions": np.asarray(chunk.actions, dtype=np.float32),
                        "server_timing": timing,
                        "policy_timing": {"infer_ms": float(chunk.timings.total_ms)},
                        "start_step": int(chunk.start_step),
                        "request_id": chunk.request_id,
                    }
                    await conn.send(pk.pack(reply))
                    replied = time.monotonic()
                except ConnectionClosed:
                    connlog("openpi: session %s: client left before its reply", sid)
                    break
                except Exception as e:  # noqa: BLE001 - every failure becomes one typed error (text + 1011)
                    err = mapper.annotate(as_typed_error(e, log, context=f"openpi infer (session {sid})"), origin)
                    err.session_id = err.session_id or sid
                    errlog.client_error("openpi: session %s -> %s: %s", sid, err.code, err)
                    await close_with_error(conn, err)
                    break
                finally:
                    handle.inflight -= 1
                    watch.idle()
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        finally:
            watch.stop()
            await close_session_quietly(engine, sid)
            connlog("openpi: session %s closed", sid)

    handle.start(port, handler, process_request, max_message_bytes, process_response=drop_session_if_refused(engine))
    log.debug("openpi websocket listening on %s", handle.url)
    return handle


__all__ = [
    "DEFAULT_IDLE_TIMEOUT_S",
    "DEFAULT_KEY_MAP",
    "DEFAULT_MAX_CONNECTIONS",
    "DEFAULT_MAX_CONNECTIONS_PER_CLIENT",
    "EPISODE_START_KEY",
    "KeyMapper",
    "WsHandle",
    "pack_array",
    "packer",
    "serve_openpi",
    "unpack_array",
    "unpackb",
]
