"""HTTP transport (FastAPI + uvicorn): act, sessions, metadata, health, readiness, metrics, the OpenAPI page.

    w2vla-serve --ckpt DIR --http-port 8000          # the CLI calls serve_http(engine, host, port, token)
    curl -s localhost:8000/v1/metadata
    SID=$(curl -s -XPOST localhost:8000/v1/sessions | jq -r .session_id)
    printf '{"images": {"main": "%s", "wrist": "%s"}, "state": [0, 0, 0, 0], "instruction": "%s", "step": 0}' \
        "$(base64 -w0 main.png)" "$(base64 -w0 wrist.jpg)" "pick up the red cube" > obs.json
    curl -s localhost:8000/v1/sessions/$SID/act -H 'content-type: application/json' -d @obs.json
    curl -s -XDELETE localhost:8000/v1/sessions/$SID
    # the OpenAPI page: http://localhost:8000/docs or /redoc, offline (schema: /openapi.json); add
    # -H "authorization: Bearer $TOKEN" with --token. `state` has metadata.state_dim numbers; the views are
    # metadata.required_views. (A file, not an inline -d '...': one command-line argument is capped at 128 KiB by
    # the kernel.)

Routes (every one but /healthz, /readyz and the API docs, `/docs`, `/redoc`, `/docs/assets/*` and `/openapi.json`,
needs `Authorization: Bearer <token>` when the server has a token):

| route | body in | body out |
|---|---|---|
| `POST /v1/sessions` | optional CreateSessionRequest (JSON `{"session_id": "..."}` or protobuf) | Session |
| `POST /v1/sessions/{id}/act` | Observation (protobuf or JSON, below) | ActionChunk |
| `POST /v1/sessions/{id}/reset` | - | Session |
| `DELETE /v1/sessions/{id}` | - | 204, no body |
| `POST /v1/act` | Observation with its own `session_id`, or `"stateless": true` | ActionChunk |
| `GET /v1/metadata` | - | Metadata (JSON; protobuf with `Accept: application/x-protobuf`) |
| `GET /healthz` | - | 200 `{"status": "ok"}` while the process serves (liveness) |
| `GET /readyz` | - | 200 `{"status": "ready"}` once warm, else 503 with the typed error |
| `GET /metrics` | - | Prometheus text (`engine.metrics_text()` + this transport's reply counters) |

Content negotiation: a body sent as `application/x-protobuf` (also `application/protobuf`,
`application/octet-stream`) is a serialized `w2vla.v1` message and gets a protobuf reply; anything else is read
as JSON and gets JSON. `Accept: application/x-protobuf` / `application/json` overrides the reply's format.
Errors use the same format as the reply would: the typed `Error` as protobuf, or as the JSON object
`{"code", "message", "field", "expected", "got", "request_id", "session_id"}`, with the HTTP status of
`w2vla_client.errors` (400 bad input, 401 token, 404 session, 409 step order, 413 body too large, 429 too many
sessions, 503 warming up / shutting down, 504 deadline, 500 internal with a request id to find the traceback in
the server log). An optional `X-W2VLA-Timeout-S: <seconds>` header bounds one act call.

JSON Observation (what `POST /v1/sessions/{id}/act` takes from curl; unknown keys are rejected by name):

    {
      "images": {"<view>": IMAGE, ...},      # every view in metadata.required_views
      "state": [float, ...] | TENSOR,        # (state_dim,), omit or null when state_dim is 0
      "instruction": "text",                 # alias "prompt"
      "step": 0,                             # this session's next step (0 after create/reset)
      "timestamp": 0.0,                      # client wall time, optional
      "session_id": "...",                   # optional here (the path has it); must match when given
      "stateless": false,                    # true: send "wrist_history" yourself, the server keeps nothing
      "wrist_history": {"<wrist view>": TENSOR | nested list (h, H, W, 3) uint8},
      "rtc": {"delay_steps": 2, "executed_steps": 3, "prev_chunk_start_step": 0, "mode": "vjp",
              "max_guidance": 0.0}
    }
    IMAGE  = "<base64 of a PNG/JPEG file>"              (decoded to RGB uint8)
           | [[[r, g, b], ...], ...]                    (nested list of integers 0..255, H x W x 3)
           | TENSOR
    TENSOR = {"dtype": "|u1" | "uint8" | "<f4" | "float32" | ..., "shape": [224, 224, 3],
              "data": "<base64 of the raw row-major bytes>"}   (the proto3 JSON form of w2vla.v1.Tensor)

JSON ActionChunk: `{"actions": [[...H rows of A floats...]], "start_step", "horizon", "action_dim",
"session_id", "request_id", "server_time", "session_recreated", "timings": {"queue_ms", ..., "total_ms",
"batch_size"}}`. The reply carries `x-request-id`.

Limits (keyword arguments of `serve_http` / `build_app`, defaults in the constants below; docs/security.md has the
table). Every refusal is a typed 4xx naming the field, what was expected and what came, logged as one line:

- Request head (request line + headers): within `header_timeout_s` (10 s) of its first byte, or of the connect for
  a connection's first request, and at most `max_header_bytes` (64 KiB); else 408 / 431 and the connection closes.
  A small subclass of uvicorn's protocol class does this (`_head_guard`): uvicorn 0.58 bounds neither for httptools
  (h11 has `h11_max_incomplete_event_size`, no deadline), and its keep-alive timer runs only between requests and
  stops at the first byte.
- Connections: at most `max_connections` (256) open in all and `max_connections_per_client` (64) per client host;
  one more gets 429 with the typed RESOURCE_EXHAUSTED error (field `connections` / `connections_per_client`) and
  is closed. An idle keep-alive connection is closed after 30 s (uvicorn's keep-alive), a silent new one after
  `header_timeout_s`.
- Refused requests: a client host may have `client_errors_burst` (40) requests refused as bad input (400 / 413),
  then `client_errors_per_s` (10) a second; past that its requests get 429 RESOURCE_EXHAUSTED (field
  `client_errors`, Retry-After) before their bodies are read, so a flood of malformed bodies is not parsed.
- Body: all of it within `body_timeout_s` (30 s) of the app starting to read it, else 408 + close (the slow-upload
  "slowloris"); at most `max_message_bytes` (413). Bytes a client keeps sending after its reply (a body the route
  did not read) get `header_timeout_s` too.
- JSON: nesting at most `max_json_depth` (64) deep, at most `max_json_items` (2^23) array elements and object
  members, checked by C-speed passes over the bytes before `json.loads` (which would otherwise raise RecursionError
  at ~1000 levels); an empty or `null` body, NaN/inf timestamps and numbers outside int64/float64 are refused.
- Images (encoded PNG/JPEG or nested lists): each side at most `image_scale` (4) x the model's input size
  (max of metadata.image_size and wrist_image_size), read from the file header (PIL opens lazily) or the list's
  lengths before anything is decoded, and at most `max_image_pixels` (2^24) decoded pixels per request in all;
  at most MAX_VIEWS (64) entries in `images` / `wrist_history`. Only PNG and JPEG files are opened.
- Tensors (JSON and protobuf): at most MAX_TENSOR_NDIM (8) dims, each an integer in [0, 2^31), whose product
  (zeros counted as 1) times the item size fits `max_message_bytes`, checked before any array is made.
- Where JSON is parsed: bodies up to JSON_OFFLOAD_BYTES on the loop (image decoding, if any, on a worker thread);
  larger ones in a worker process (`json_workers`, 1; spawned on first use). Not a thread: `json.loads` and
  `np.asarray` over nested lists hold the GIL for their whole run (a 20 MiB body: ~2 s of `json.loads` and ~1 s of
  `np.asarray` on the 2-core VM, during which a worker thread kept /healthz from answering), so only another
  process keeps the loop answering.

uvicorn runs in its own thread with its own event loop (uvloop + httptools when installed); inference is
awaited through `engine.act_async`, never run on that loop. The listening socket is created here with
`IPPROTO_TCP`, so asyncio sets TCP_NODELAY on accepted connections even without uvloop (CPython's
`asyncio.base_events._set_nodelay` sets it only when `sock.proto == IPPROTO_TCP`; with a proto-0 socket, Nagle plus
delayed ACK cost ~44 ms per response in a loopback test on the project's 2-core VM).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import dataclasses
import importlib
import importlib.util
import io
import json
import logging
import math
import re
import socket
import threading
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from w2vla_client import codec, errors
from w2vla_client.codec import MAX_TENSOR_DIM, MAX_TENSOR_NDIM
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.types import ActionChunk, Observation, RTCRequest
from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.edge import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ClientErrorBudget,
    ClientErrorLog,
    TLSFiles,
    as_typed_error,
    check_token,
    client_host,
    error_dict,
    parse_proto,
)
from w2vla_server.transports.offload import ParseWorkers

try:
    from fastapi import Request  # module level: FastAPI resolves the endpoints' annotations from here
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the HTTP transport needs fastapi and uvicorn: pip install 'w2vla[http]'") from _e

log = logging.getLogger("w2vla_server.http")
errlog = ClientErrorLog(log, "HTTP")  # client errors: one line each, rate-limited

# Whole request bodies above this get 413 (two 224x224 views are ~0.3 MB; JSON nested lists ~4x bigger).
PROTO = "application/x-protobuf"
JSON_TYPE = "application/json"
PROTO_TYPES = frozenset({PROTO, "application/protobuf", "application/vnd.google.protobuf", "application/octet-stream"})
# JSON act bodies above this are parsed in a worker process (json_workers), so nested lists never stall the loop.
JSON_OFFLOAD_BYTES = 64 * 1024
PARSE_TARGET = "w2vla_server.transports.http_app:observation_from_body"  # what those processes run
# The bodies of routes that take a small message (CreateSessionRequest) are refused with 413 above this.
SMALL_BODY_BYTES = 64 * 1024
TIMEOUT_HEADER = "x-w2vla-timeout-s"

# Defaults of the limits `serve_http` / `build_app` take as keyword arguments (see the module docstring).
HEADER_TIMEOUT_S = 10.0  # the request line and headers, from their first byte (or the connect)
BODY_TIMEOUT_S = 30.0  # the whole body, from when the app starts reading it
MAX_HEADER_BYTES = 64 * 1024  # the request line and headers together
MAX_CONNECTIONS = 256  # open TCP connections in all; one more is answered 429 and closed
MAX_CONNECTIONS_PER_CLIENT = 64  # open connections of one client host (keep-alive pools count each connection)
MAX_JSON_DEPTH = 64  # arrays and objects inside each other
MAX_JSON_ITEMS = 1 << 23  # array elements and object members in one body (8,388,608)
IMAGE_SCALE = 4.0  # an encoded or nested-list image's side, as a multiple of the model's input size
MAX_IMAGE_PIXELS = 1 << 24  # decoded pixels of one request's encoded and nested-list images together (16.8 M)
CLIENT_ERRORS_PER_S = 10.0  # requests of one client host refused as bad input (400 / 413) a second, after a burst
# of ClientErrorBudget.BURST_S x this (40); then 429 before the body is read (0 = no budget)
JSON_WORKERS = 1  # processes parsing JSON bodies above JSON_OFFLOAD_BYTES; 0: a thread of this process
# Fixed limits.
FALLBACK_IMAGE_SIDE = 4096  # the image side limit when the metadata has no image size (ServerConfig.max_image_side)
MAX_VIEWS = 64  # entries of `images` and of `wrist_history`
INT64 = (-(1 << 63), (1 << 63) - 1)
IMAGE_FORMATS = ("PNG", "JPEG")  # the only decoders an encoded image reaches

_OBS_KEYS = frozenset(
    {
        "images",
        "state",
        "instruction",
        "prompt",
        "step",
        "timestamp",
        "session_id",
        "stateless",
        "wrist_history",
        "rtc",
        "observe_only",
    }
)
_RTC_KEYS = frozenset({"delay_steps", "executed_steps", "prev_chunk_start_step", "mode", "max_guidance"})
_TENSOR_KEYS = frozenset({"dtype", "shape", "data"})
# the dtype names a JSON tensor may use: the codec's strings ("<f4") and numpy's names ("float32"), each also
# without its byte-order character ("f4"); a table, so no client string reaches np.dtype's parser
_JSON_DTYPES = {name: s for s in codec.ALLOWED_DTYPES for name in (s, s[1:], np.dtype(s).name)}


@dataclasses.dataclass(frozen=True)
class JsonLimits:
    """What one JSON body may hold (a request's copy: the image side follows the engine's metadata). Picklable: it
    travels with the body to the parsing process."""

    max_depth: int = MAX_JSON_DEPTH
    max_items: int = MAX_JSON_ITEMS
    max_image_side: int = FALLBACK_IMAGE_SIDE
    max_image_pixels: int = MAX_IMAGE_PIXELS
    max_tensor_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    why_side: str = ""  # how max_image_side came about, for the error's `expected`


class _Pixels:
    """The decoded-pixel budget of one request's images."""

    __slots__ = ("cap", "used")

    def __init__(self, cap: int) -> None:
        self.cap, self.used = cap, 0

    def take(self, n: int, field: str, what: str) -> None:
        if self.used + n > self.cap:
            raise errors.invalid(
                field,
                f"at most {self.cap} decoded pixels in one request's images together",
                f"{what}: {n} pixels with {self.used} already decoded",
            )
        self.used += n


# ----------------------------------------------------------------------------------------------- JSON <-> types
def _kind(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def check_dims(shape: Any, field: str, itemsize: int, max_bytes: int) -> tuple[int, ...]:
    """A tensor shape (a JSON list, or a protobuf repeated int64) -> a tuple of ints, refused unless it has at most
    MAX_TENSOR_NDIM dims, each an integer in [0, 2^31) (a decimal string too: proto3 JSON writes int64 so), whose
    product with zeros counted as 1 times `itemsize` is at most `max_bytes`: numpy refuses larger shapes even with
    a zero dim, and the product is computed on exact ints, so nothing overflows."""
    expected = f"a list of at most {MAX_TENSOR_NDIM} integers in [0, 2^31)"
    if isinstance(shape, (str, bytes, Mapping)) or not hasattr(shape, "__len__"):
        raise errors.invalid(field, expected, _kind(shape))
    if len(shape) > MAX_TENSOR_NDIM:
        raise errors.invalid(field, expected, f"{len(shape)} dims")
    dims = []
    for d in shape:
        if isinstance(d, str) and d.isascii() and d.isdigit() and len(d) <= 10:
            d = int(d)
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= MAX_TENSOR_DIM:
            raise errors.invalid(field, expected, f"{d!r}"[:40] if isinstance(d, (int, str)) else _kind(d))
        dims.append(d)
    n = math.prod(max(d, 1) for d in dims) * itemsize
    if n > max_bytes:
        raise errors.invalid(
            field,
            f"a shape of at most {max_bytes} bytes (the body limit; zero dims counted as 1)",
            f"{tuple(dims)} of {itemsize}-byte items: {n} bytes",
        )
    return tuple(dims)


def tensor_from_json(v: Any, field: str, limits: JsonLimits | None = None) -> np.ndarray:
    """`{"dtype", "shape", "data": base64}` -> array, validated by the same codec as protobuf."""
    lim = limits or JsonLimits()
    if not isinstance(v, Mapping):
        raise errors.invalid(field, '{"dtype", "shape", "data"}', _kind(v))
    extra = sorted(set(v) - _TENSOR_KEYS)
    if extra or "data" not in v or "dtype" not in v:
        raise errors.invalid(field, 'a tensor object {"dtype", "shape", "data": base64}', f"keys {sorted(v)}"[:200])
    dtype = _JSON_DTYPES.get(v["dtype"]) if isinstance(v["dtype"], str) else None
    if dtype is None:
        raise errors.invalid(f"{field}.dtype", f"a dtype in {sorted(codec.ALLOWED_DTYPES)}", repr(v["dtype"])[:40])
    shape = check_dims(v.get("shape", []), f"{field}.shape", np.dtype(dtype).itemsize, lim.max_tensor_bytes)
    if not isinstance(v["data"], str):
        raise errors.invalid(f"{field}.data", "base64 of the raw row-major bytes", _kind(v["data"]))
    try:
        data = base64.b64decode(v["data"], validate=True)
    except (ValueError, binascii.Error):
        raise errors.invalid(f"{field}.data", "base64 of the raw row-major bytes", "invalid base64") from None
    return codec.tensor_from_wire(dtype, shape, data, field)


def _side_error(field: str, lim: JsonLimits, got: str) -> errors.InvalidObservationError:
    return errors.invalid(field, f"at most {lim.max_image_side} px per side{lim.why_side}", got)


def _decode_image(raw: bytes, field: str, lim: JsonLimits, pixels: _Pixels) -> np.ndarray:
    """A PNG/JPEG file -> RGB uint8, its size checked from the header before anything is decoded."""
    from PIL import Image

    what = "base64 of a PNG/JPEG file"
    try:
        im = Image.open(io.BytesIO(raw), formats=IMAGE_FORMATS)  # lazy: reads the header only
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):  # the warning where warnings are errors
        raise _side_error(field, lim, "an image over Pillow's decompression-bomb limit (its header)") from None
    except Exception as e:  # noqa: BLE001 - PIL raises many types for bad files
        raise errors.invalid(field, what, f"{len(raw)} bytes PIL cannot read ({type(e).__name__})") from None
    with im:
        w, h = im.size
        if not (1 <= w <= lim.max_image_side and 1 <= h <= lim.max_image_side):
            raise _side_error(field, lim, f"a {im.format} of {w} x {h} px (its header)")
        pixels.take(w * h, field, f"a {im.format} of {w} x {h} px")
        try:
            return np.asarray(im.convert("RGB"))
        except Exception as e:  # noqa: BLE001 - a truncated or corrupt stream
            raise errors.invalid(
                field, what, f"a {im.format} of {w} x {h} px PIL cannot decode ({type(e).__name__})"
            ) from None


def _list_dims(v: list) -> list[int]:
    """The lengths of a nested list along its first elements: its shape if it is rectangular."""
    dims: list[int] = []
    x: Any = v
    while isinstance(x, list) and len(dims) <= MAX_TENSOR_NDIM:
        dims.append(len(x))
        x = x[0] if x else None
    return dims


def _check_list(v: list, field: str, lim: JsonLimits, budget: _Pixels) -> None:
    """A nested-list image's side limit and its share of the pixel budget, from the lists' lengths alone."""
    dims = _list_dims(v)
    if len(dims) >= 3 and max(dims[-3], dims[-2]) > lim.max_image_side:
        raise _side_error(field, lim, f"a nested list of shape {tuple(dims)}")
    budget.take(-(-math.prod(dims) // 3), field, f"a nested list of shape {tuple(dims)}")


def image_from_json(v: Any, field: str, limits: JsonLimits | None = None, pixels: _Pixels | None = None) -> np.ndarray:
    lim = limits or JsonLimits()
    budget = pixels or _Pixels(lim.max_image_pixels)
    if isinstance(v, str):
        try:
            raw = base64.b64decode(v, validate=True)
        except (ValueError, binascii.Error):
            raise errors.invalid(field, "base64 of a PNG/JPEG file", "a string that is not base64") from None
        return _decode_image(raw, field, lim, budget)
    if isinstance(v, list):
        _check_list(v, field, lim, budget)  # before np.asarray allocates anything
        try:
            a = np.asarray(v)
        except (ValueError, TypeError, OverflowError):
            raise errors.invalid(field, "a rectangular nested list H x W x 3", "a ragged nested list") from None
        if a.size and (a.dtype.kind not in "iu" or a.min() < 0 or a.max() > 255):
            raise errors.invalid(
                field,
                "integers 0..255 (uint8)",
                f"{a.dtype} values" if a.dtype.kind not in "iu" else f"values in [{a.min()}, {a.max()}]",
            )
        return a.astype(np.uint8)
    return tensor_from_json(v, field, lim)


def state_from_json(v: Any, field: str = "state", limits: JsonLimits | None = None) -> np.ndarray | None:
    if v is None:
        return None
    if isinstance(v, list):
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise errors.invalid(field, "a flat list of numbers", "a list with non-numbers or nested lists")
        try:
            return np.asarray(v, dtype=np.float32)
        except OverflowError:  # an integer beyond float's range
            raise errors.invalid(field, "numbers within float32's range", "an integer too large") from None
    return tensor_from_json(v, field, limits)


def _utf8(s: Any, field: str) -> str:
    if not isinstance(s, str):
        raise errors.invalid(field, "a string", _kind(s))
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        raise errors.invalid(field, "UTF-8 text", "invalid UTF-8 bytes (or lone surrogate escapes)") from None
    return s


def _int(v: Any, field: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise errors.invalid(field, "an integer", f"{_kind(v)} {v!r}"[:80])
    if not INT64[0] <= v <= INT64[1]:
        raise errors.invalid(field, "an integer within int64", f"an integer of {len(str(abs(v)))} digits")
    return v


def _finite(v: Any, field: str, expected: str = "a finite number") -> float:
    """A JSON number (or, for compatibility, a numeric string) -> a finite float."""
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise errors.invalid(field, expected, _kind(v))
    try:
        f = float(v)
    except (ValueError, OverflowError):
        raise errors.invalid(
            field, expected, f"{_kind(v)} {v!r}"[:80] if isinstance(v, str) else "out of range"
        ) from None
    if not math.isfinite(f):
        raise errors.invalid(field, expected, repr(f))
    return f


def _views(m: Any, field: str, expected: str) -> Mapping:
    if not isinstance(m, Mapping):
        raise errors.invalid(field, expected, _kind(m))
    if len(m) > MAX_VIEWS:
        raise errors.invalid(field, f"at most {MAX_VIEWS} views", f"{len(m)} entries")
    return m


def _check_list_shapes(views: list[tuple[str, Any, str]], lim: JsonLimits) -> None:
    """Every nested-list image's side limit and the request's pixel budget, from the lists' lengths alone, before
    any of them is converted (image_from_json checks each again as it converts it)."""
    budget = _Pixels(lim.max_image_pixels)
    for _, v, field in views:
        if isinstance(v, list):
            _check_list(v, field, lim, budget)


def observation_from_json(d: Any, session_id: str = "", limits: JsonLimits | None = None) -> Observation:
    """The JSON body of an act request -> Observation (see the module docstring for the schema and limits)."""
    lim = limits or JsonLimits()
    pixels = _Pixels(lim.max_image_pixels)
    if not isinstance(d, Mapping):
        raise errors.invalid("body", "a JSON object (an Observation)", _kind(d))
    unknown = sorted(set(d) - _OBS_KEYS)
    if unknown:
        raise errors.invalid("body", f"keys among {sorted(_OBS_KEYS)}", f"unknown keys {unknown}"[:200])
    sid = _utf8(d.get("session_id", "") or "", "session_id")
    if session_id and sid and sid != session_id:
        raise errors.invalid("session_id", f"{session_id!r} (the session in the path)", repr(sid)[:80])
    images = _views(d.get("images"), "images", 'an object {"<view>": image}')
    hist = _views(d.get("wrist_history") or {}, "wrist_history", 'an object {"<wrist view>": (h, H, W, 3) uint8}')
    rtc = None
    if d.get("rtc") is not None:
        r = d["rtc"]
        if not isinstance(r, Mapping) or set(r) - _RTC_KEYS:
            raise errors.invalid(
                "rtc",
                f"an object with keys among {sorted(_RTC_KEYS)}",
                f"keys {sorted(r)}"[:200] if isinstance(r, Mapping) else _kind(r),
            )
        rtc = RTCRequest(
            delay_steps=_int(r.get("delay_steps", 0), "rtc.delay_steps"),
            executed_steps=_int(r.get("executed_steps", 0), "rtc.executed_steps"),
            prev_chunk_start_step=_int(r.get("prev_chunk_start_step", 0), "rtc.prev_chunk_start_step"),
            mode=_utf8(r.get("mode", "vjp") or "vjp", "rtc.mode"),
            max_guidance=_finite(r.get("max_guidance", 0.0), "rtc.max_guidance", "a number"),
        )
    ts = d.get("timestamp", 0.0)
    if isinstance(ts, str):  # numeric strings pass _finite, which the timestamp never took
        raise errors.invalid("timestamp", "a number (seconds since the epoch)", _kind(ts))
    timestamp = _finite(ts, "timestamp", "a finite number (seconds since the epoch)")
    stateless = d.get("stateless", False)
    if not isinstance(stateless, bool):
        raise errors.invalid("stateless", "true or false", _kind(stateless))
    observe_only = d.get("observe_only", False)
    if not isinstance(observe_only, bool):
        raise errors.invalid("observe_only", "true or false", _kind(observe_only))
    # The cheap fields first, then the images' shapes, and only then any pixel conversion: a request that is
    # refused costs no image work.
    instruction = _utf8(d.get("instruction", d.get("prompt", "")) or "", "instruction")
    step = _int(d.get("step", 0), "step")
    state = state_from_json(d.get("state"), "state", lim)
    views = [(_utf8(k, "images (view name)"), v, f"images[{k!r}]") for k, v in images.items()]
    views += [(_utf8(k, "wrist_history (view name)"), v, f"wrist_history[{k!r}]") for k, v in hist.items()]
    _check_list_shapes(views, lim)
    arrays = [image_from_json(v, field, lim, pixels) for _, v, field in views]
    n = len(images)
    return Observation(
        images={k: a for (k, _, _), a in zip(views[:n], arrays[:n], strict=True)},
        instruction=instruction,
        state=state,
        session_id=sid or session_id,
        step=step,
        timestamp=timestamp,
        wrist_history={k: a for (k, _, _), a in zip(views[n:], arrays[n:], strict=True)},
        stateless=stateless,
        rtc=rtc,
        observe_only=observe_only,
    )


# JSON structure before json.loads: strings carry none (after the two-byte escapes `\\` and `\"` are dropped, a
# string is quote, non-quotes, quote, which `_JSON_STRING` finds in linear time); then only brackets matter.
_JSON_STRING = re.compile(rb'"[^"]*"')
_ONE_BRACKET = bytes.maketrans(b"{}", b"[]")
_NOT_BRACKET = bytes(sorted(set(range(256)) - set(b"[]{}")))
_JSON_EXPECTED = "a JSON document (or a protobuf body with content-type application/x-protobuf)"


def check_json_structure(raw: bytes, limits: JsonLimits) -> None:
    """Refuse JSON nested deeper than `limits.max_depth` or with more than `limits.max_items` array elements and
    object members (commas outside strings, plus one), before json.loads sees it. Only C-speed bytes methods, a
    few passes (~0.3 s for a 20 MiB body on the loaded 2-core VM, a tenth of json.loads' time). The depth is exact
    for valid JSON: each pass of `replace(b"[]", b"")` removes every innermost array or object, one level; brackets
    left that do not pair up (invalid JSON) all count, so json.loads, which then says where the text is wrong,
    never recurses deeper."""
    if b"\\" in raw:
        raw = raw.replace(b"\\\\", b"").replace(b'\\"', b"")
    bare = _JSON_STRING.sub(b"", raw)
    items = bare.count(b",") + 1
    if items > limits.max_items:
        raise errors.invalid(
            "body", f"at most {limits.max_items} JSON array elements and object members", f"{items} of them"
        )
    nest = bare.translate(_ONE_BRACKET, _NOT_BRACKET)
    depth = 0
    while nest and depth <= limits.max_depth:
        inner = nest.replace(b"[]", b"")
        if len(inner) == len(nest):
            depth += nest.count(b"[")
            break
        depth, nest = depth + 1, inner
    if depth > limits.max_depth:
        raise errors.invalid("body", f"JSON nested at most {limits.max_depth} deep", f"more than {limits.max_depth}")


def parse_json(raw: bytes, limits: JsonLimits | None = None) -> Any:
    """Request bytes -> JSON value (None for an empty body), within `limits`' depth and item count; invalid UTF-8
    survives as surrogate escapes, so the string field that holds it is named later (`instruction: expected UTF-8
    text`). Errors say where, in our words (never the json module's message)."""
    if not raw.strip():
        return None
    check_json_structure(raw, limits or JsonLimits())
    try:
        return json.loads(raw.decode("utf-8", "surrogateescape"))
    except json.JSONDecodeError as e:
        got = f"invalid JSON at line {e.lineno} column {e.colno}"
    except RecursionError:  # cannot happen within max_depth; kept so it is a 400 whatever the stack
        got = "invalid JSON (nested too deeply)"
    except ValueError:  # an integer of more than sys.get_int_max_str_digits() digits
        got = "invalid JSON (a number with too many digits)"
    raise errors.invalid("body", _JSON_EXPECTED, got)


def observation_from_body(raw: bytes, session_id: str = "", limits: JsonLimits | None = None) -> Observation:
    """A JSON act body -> Observation: what the parsing process runs (a module-level function, so it pickles)."""
    if not raw.strip():
        raise errors.invalid("body", "a JSON object (an Observation)", "an empty body")
    return observation_from_json(parse_json(raw, limits), session_id, limits)


def _has_encoded_image(d: Any) -> bool:
    if not isinstance(d, Mapping):
        return False
    return any(
        isinstance(m, Mapping) and any(isinstance(v, str) for v in m.values())
        for m in (d.get("images"), d.get("wrist_history"))
    )


def check_proto_tensors(msg: pb.Observation, max_bytes: int) -> None:
    """A parsed protobuf Observation's views and tensor shapes, checked as JSON's are (`check_dims`) before the codec
    makes arrays: numpy refuses a shape like (0, 2^62, 2^62) with a ValueError, which would be a 500."""
    for field, m in (("images", msg.images), ("wrist_history", msg.wrist_history)):
        if len(m) > MAX_VIEWS:
            raise errors.invalid(field, f"at most {MAX_VIEWS} views", f"{len(m)} entries")
    tensors = [(f"images[{k!r}]", t) for k, t in msg.images.items()]
    tensors += [(f"wrist_history[{k!r}]", t) for k, t in msg.wrist_history.items()]
    if msg.HasField("state"):
        tensors.append(("state", msg.state))
    for field, t in tensors:
        itemsize = np.dtype(t.dtype).itemsize if t.dtype in codec.ALLOWED_DTYPES else 1
        check_dims(t.shape, f"{field}.shape", itemsize, max_bytes)


def chunk_to_json(c: ActionChunk) -> dict:
    a = np.asarray(c.actions, dtype=np.float32)
    return {
        "actions": a.tolist(),
        "start_step": int(c.start_step),
        "horizon": int(a.shape[0]),
        "action_dim": int(a.shape[1]) if a.ndim == 2 else 0,
        "session_id": c.session_id,
        "request_id": c.request_id,
        "server_time": c.server_time,
        "session_recreated": c.session_recreated,
        "timings": dataclasses.asdict(c.timings),
    }


def session_to_json(s) -> dict:
    return {"session_id": s.session_id, "next_step": int(s.next_step), "ttl_s": float(s.ttl_s)}


# ----------------------------------------------------------------------------------------------- the app
class _BodyTooLarge(Exception):
    """(bytes read so far, the limit)"""


class _BodyTimeout(Exception):
    """(bytes read so far, the deadline in seconds)"""


def _proto_reply(headers: Mapping[str, str]) -> bool:
    accept = headers.get("accept", "")
    if "protobuf" in accept:
        return True
    ctype = headers.get("content-type", "").split(";")[0].strip().lower()
    return ctype in PROTO_TYPES and "json" not in accept


def _proto_body(headers: Mapping[str, str]) -> bool:
    return headers.get("content-type", "").split(";")[0].strip().lower() in PROTO_TYPES


def build_app(
    engine: EngineAPI,
    token: str | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    *,
    body_timeout_s: float | None = BODY_TIMEOUT_S,
    max_json_depth: int = MAX_JSON_DEPTH,
    max_json_items: int = MAX_JSON_ITEMS,
    image_scale: float = IMAGE_SCALE,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
    json_workers: int = JSON_WORKERS,
    client_errors_per_s: float = CLIENT_ERRORS_PER_S,
    client_errors_burst: int | None = None,
):
    """The FastAPI app over `engine` (an `EngineAPI`); `serve_http` runs it. Usable with any ASGI server.

    The limits (module docstring): `body_timeout_s` (None: no deadline) bounds reading a body (408);
    `max_json_depth` / `max_json_items` a JSON body's structure; an encoded or nested-list image may have
    `image_scale` x the model's input size per side, and one request's images `max_image_pixels` decoded pixels;
    JSON act bodies above JSON_OFFLOAD_BYTES are parsed by `json_workers` processes (0: a thread, which holds the
    GIL, so the loop stalls while it parses); a client host may have `client_errors_burst` (default: 4 s of
    refill) requests refused as bad input, then `client_errors_per_s` a second, before its requests get 429 unread
    (`ClientErrorBudget`; 0 = no budget). `app.state.w2vla_close()` stops those processes."""
    from fastapi import FastAPI
    from fastapi.exceptions import RequestValidationError
    from fastapi.openapi.utils import get_openapi
    from fastapi.responses import Response
    from starlette.exceptions import HTTPException as StarletteHTTPException
    from starlette.requests import ClientDisconnect
    from starlette.routing import Match

    replies: Counter = Counter()  # (route, code) -> count, exposed on /metrics
    budget = ClientErrorBudget(client_errors_per_s, client_errors_burst)
    asyncio_timeout = getattr(asyncio, "timeout", None)  # Python 3.11+; 3.10: asyncio.wait_for

    def error_response(
        exc: BaseException, proto: bool, route: str, status: int | None = None, request_id: str = "", headers=None
    ) -> Response:
        err = as_typed_error(exc, log, request_id, context=f"HTTP {route}")
        status = status or err.http_status
        replies[(route, err.code)] += 1
        headers = {"x-request-id": err.request_id, **(headers or {})}
        if status == 401:
            headers["www-authenticate"] = "Bearer"
        elif status == 503:
            headers["retry-after"] = "1"
        elif status in (408, 413):  # the rest of the body may still be coming: the connection is not reusable
            headers["connection"] = "close"
        # one line, no traceback (as_typed_error logged ours with theirs), rate-limited
        level = logging.WARNING if status >= 500 else logging.INFO
        errlog.client_error("HTTP %s -> %d %s: %s", route, status, err.code, err, level=level)
        if proto:
            return Response(codec.encode_error(err).SerializeToString(), status, headers, PROTO)
        return Response(json.dumps(error_dict(err)), status, headers, JSON_TYPE)

    def too_large(n: Any, limit: int = max_message_bytes) -> errors.InvalidObservationError:
        return errors.InvalidObservationError(
            f"body: expected at most {limit} bytes, got {n}",
            field="body",
            expected=f"<= {limit} bytes",
            got=f"{n} bytes",
        )

    async def read_body(request: Request, limit: int = max_message_bytes) -> bytes:
        """The whole body, at most `limit` bytes (else _BodyTooLarge) within body_timeout_s (else _BodyTimeout)."""
        chunks: list[bytes] = []
        n = 0

        async def drain() -> None:
            nonlocal n
            async for part in request.stream():
                n += len(part)
                if n > limit:
                    raise _BodyTooLarge(n, limit)
                chunks.append(part)

        if body_timeout_s is None:
            await drain()
        else:
            try:
                if asyncio_timeout is not None:  # ~10 us; wait_for's task costs ~50 us more per body
                    async with asyncio_timeout(body_timeout_s):
                        await drain()
                else:  # pragma: no cover - Python 3.10
                    await asyncio.wait_for(drain(), body_timeout_s)
            except asyncio.TimeoutError:
                raise _BodyTimeout(n, body_timeout_s) from None
        return b"".join(chunks)

    def reply(
        msg_json: Any, msg_pb, proto: bool, route: str, status: int = 200, headers: dict | None = None
    ) -> Response:
        replies[(route, "OK")] += 1
        if proto:
            return Response(msg_pb().SerializeToString(), status, headers, PROTO)
        return Response(json.dumps(msg_json() if callable(msg_json) else msg_json), status, headers, JSON_TYPE)

    async def guarded(request: Request, route: str, fn):
        """The client-error budget, token, size limit, body deadline and one error schema around an endpoint body
        `fn(request, proto) -> Response` (`proto`: reply in protobuf). The probes and the docs do not come through
        here, so they need no token. A client over its budget of refused requests gets 429 before its body is
        read; each 400 / 413 it gets is charged to it."""
        proto = _proto_reply(request.headers)
        host = client_host(request.client.host) if request.client else ""
        wait = budget.retry_after_s(host)
        if wait > 0:
            hdr = {"retry-after": str(max(1, math.ceil(wait))), "connection": "close"}  # the body is not read
            return error_response(budget.refusal(wait), proto, route, 429, headers=hdr)
        resp = await _guarded(request, route, fn, proto)
        if resp.status_code in (400, 413):
            budget.charge(host)
        return resp

    async def _guarded(request: Request, route: str, fn, proto: bool):
        try:
            check_token(token, request.headers.get("authorization"))
            cl = request.headers.get("content-length")
            if cl is not None and cl.isdigit() and int(cl) > max_message_bytes:
                return error_response(too_large(int(cl)), proto, route, 413)
            return await fn(request, proto)
        except _BodyTooLarge as e:
            return error_response(too_large(f"more than {e.args[0]}", e.args[1]), proto, route, 413)
        except _BodyTimeout as e:
            n, t = e.args
            err = errors.DeadlineExceededError(
                f"body: expected the whole body within {t:g} s, got {n} bytes",
                field="body",
                expected=f"the whole body within {t:g} s",
                got=f"{n} bytes",
            )
            return error_response(err, proto, route, 408)
        except ClientDisconnect:
            errlog.client_error("HTTP %s: client disconnected before sending the whole body", route)
            replies[(route, "CLIENT_DISCONNECTED")] += 1
            return Response(status_code=499)
        except Exception as e:  # noqa: BLE001 - every failure becomes one typed error; tracebacks to the log
            return error_response(e, proto, route)

    def timeout_of(request: Request) -> float | None:
        v = request.headers.get(TIMEOUT_HEADER)
        if v is None:
            return None
        try:
            t = float(v)
            if t > 0 and np.isfinite(t):
                return t
        except ValueError:
            pass
        raise errors.invalid(TIMEOUT_HEADER, "a positive number of seconds", repr(v)[:40])

    def json_limits() -> JsonLimits:
        md = engine.metadata
        size = max(int(md.image_size or 0), int(md.wrist_image_size or 0))
        side, why = FALLBACK_IMAGE_SIDE, ""
        if size > 0:
            side, why = int(size * image_scale), f" ({image_scale:g} x the model's {size} px input)"
        return JsonLimits(max_json_depth, max_json_items, side, max_image_pixels, max_message_bytes, why)

    workers = ParseWorkers(json_workers, PARSE_TARGET) if json_workers > 0 else None

    def close() -> None:
        if workers is not None:
            workers.close()

    async def json_observation(raw: bytes, session_id: str) -> Observation:
        lim = json_limits()
        if len(raw) > JSON_OFFLOAD_BYTES:
            if workers is None:
                return await asyncio.to_thread(observation_from_body, raw, session_id, lim)
            return await workers.parse(raw, session_id, lim)
        if not raw.strip():
            raise errors.invalid("body", "a JSON object (an Observation)", "an empty body")
        d = parse_json(raw, lim)  # at most JSON_OFFLOAD_BYTES: ~ms on the loop
        if _has_encoded_image(d):  # file decoding: never on the loop
            return await asyncio.to_thread(observation_from_json, d, session_id, lim)
        return observation_from_json(d, session_id, lim)

    # -------------------------------------------------------------- endpoints
    app = FastAPI(
        title="w2vla policy server",
        version=engine.metadata.server_version or "0.1.0",
        description="W2-VLA policy server, HTTP transport. Protobuf (`application/x-protobuf`, the "
        "`w2vla.v1` messages of proto/w2vla/v1/policy.proto) or JSON bodies; see the "
        "module docstring of `w2vla_server.transports.http_app` for the JSON schema.",
        docs_url=None,  # /docs and /redoc: add_docs_pages below, with assets served from here (no CDN)
        redoc_url=None,
    )

    def allowed_methods(request: Request) -> list[str]:
        """The methods of every route whose path matches the request's (for a 405's Allow header)."""
        methods: set[str] = set()
        for route in app.router.routes:
            match, _ = route.matches(request.scope)
            if match is not Match.NONE:
                methods |= set(getattr(route, "methods", None) or ())
        return sorted(methods)

    @app.exception_handler(StarletteHTTPException)
    async def _http_exc(request: Request, exc: StarletteHTTPException):
        what = f"{request.method} {request.url.path}"[:200]
        headers = {}
        if exc.status_code == 405:
            allow = allowed_methods(request)
            headers["allow"] = ", ".join(allow)
            err: errors.W2VLAError = errors.InvalidObservationError(
                f"{what}: method not allowed; allowed: {', '.join(allow)}",
                field="method",
                expected=f"one of {', '.join(allow)}",
                got=request.method[:20],
            )
        else:
            err = (errors.SessionError if exc.status_code == 404 else errors.InvalidObservationError)(
                f"{what}: {exc.detail}",
                field="path",
                expected="a route of GET /openapi.json",
                got=what,
            )
        return error_response(err, _proto_reply(request.headers), "unknown", exc.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_exc(request: Request, exc: RequestValidationError):
        first = (exc.errors() or [{}])[0]  # our words: where and pydantic's error type, never its message or input
        where = ".".join(str(p) for p in first.get("loc", ())) or "request"
        err = errors.invalid(where[:80], "a request matching /openapi.json", str(first.get("type", "invalid"))[:40])
        return error_response(err, _proto_reply(request.headers), "unknown", 400)

    async def do_act(request: Request, proto_reply: bool, session_id: str) -> Response:
        timeout = timeout_of(request)
        if _proto_body(request.headers):
            msg = parse_proto(pb.Observation, await read_body(request), "body")
            check_proto_tensors(msg, max_message_bytes)
            obs = codec.decode_observation(msg)
            if not math.isfinite(obs.timestamp):
                raise errors.invalid("timestamp", "a finite number (seconds since the epoch)", repr(obs.timestamp))
            if session_id:
                if obs.session_id and obs.session_id != session_id:
                    raise errors.invalid(
                        "session_id", f"{session_id!r} (the session in the path)", repr(obs.session_id)[:80]
                    )
                obs = dataclasses.replace(obs, session_id=session_id)
        else:
            obs = await json_observation(await read_body(request), session_id)
        chunk = await engine.act_async(obs, timeout_s=timeout)
        return reply(
            lambda: chunk_to_json(chunk),
            lambda: codec.encode_chunk(chunk),
            proto_reply,
            "act",
            headers={"x-request-id": chunk.request_id},
        )

    act_doc = {"openapi_extra": _body_doc("Observation"), "responses": _responses("ActionChunk")}

    @app.post(
        "/v1/sessions/{session_id}/act", summary="One observation of a session in, one action chunk out", **act_doc
    )
    async def act(session_id: str, request: Request):
        return await guarded(request, "act", lambda r, p: do_act(r, p, session_id))

    @app.post("/v1/act", summary="Act with the session id in the body, or stateless (`stateless: true`)", **act_doc)
    async def act_body_session(request: Request):
        return await guarded(request, "act", lambda r, p: do_act(r, p, ""))

    @app.post(
        "/v1/sessions",
        summary="Create a session (optional client-chosen id)",
        openapi_extra=_body_doc("CreateSessionRequest", required=False),
        responses=_responses("Session"),
    )
    async def create_session(request: Request):
        async def fn(r: Request, proto: bool) -> Response:
            raw = await read_body(r, min(SMALL_BODY_BYTES, max_message_bytes))
            if _proto_body(r.headers):
                sid = parse_proto(pb.CreateSessionRequest, raw, "body").session_id
            else:
                d = parse_json(raw, json_limits()) if raw.strip() else {}  # `null` is refused, nothing is not
                if not isinstance(d, Mapping) or set(d) - {"session_id"}:
                    raise errors.invalid(
                        "body",
                        'nothing, or {"session_id": "<id>"}',
                        f"keys {sorted(d)}" if isinstance(d, Mapping) else _kind(d),
                    )
                sid = _utf8(d.get("session_id", "") or "", "session_id")
            s = engine.create_session(
                sid, owner=client_host(r.client.host) if r.client else ""
            )  # the per-client session quota
            return reply(lambda: session_to_json(s), lambda: codec.encode_session(s), proto, "sessions/create")

        return await guarded(request, "sessions/create", fn)

    @app.post(
        "/v1/sessions/{session_id}/reset",
        summary="Reset a session's history (next step 0)",
        responses=_responses("Session"),
    )
    async def reset_session(session_id: str, request: Request):
        async def fn(r: Request, proto: bool) -> Response:
            s = engine.reset_session(session_id)
            return reply(lambda: session_to_json(s), lambda: codec.encode_session(s), proto, "sessions/reset")

        return await guarded(request, "sessions/reset", fn)

    @app.delete(
        "/v1/sessions/{session_id}",
        status_code=204,
        summary="Close a session",
        responses={k: v for k, v in _responses(None).items() if k != 200},
    )
    async def close_session(session_id: str, request: Request):
        async def fn(r: Request, proto: bool) -> Response:
            engine.close_session(session_id)
            replies[("sessions/close", "OK")] += 1
            return Response(status_code=204)

        return await guarded(request, "sessions/close", fn)

    @app.get(
        "/v1/metadata",
        summary="What the served model needs (views, sizes, action dim, horizon, rate)",
        responses=_responses("Metadata"),
    )
    async def metadata(request: Request):
        async def fn(r: Request, proto: bool) -> Response:
            md = engine.metadata
            return reply(
                lambda: codec.metadata_to_dict(md),
                lambda: codec.encode_metadata(md),
                "protobuf" in r.headers.get("accept", ""),
                "metadata",
            )

        return await guarded(request, "metadata", fn)

    @app.get("/healthz", summary="Liveness: 200 while the process serves")
    async def healthz():
        return Response(b'{"status": "ok"}', 200, media_type=JSON_TYPE)

    @app.get(
        "/readyz",
        summary="Readiness: 200 once warmed up, 503 (typed error) before and while draining",
        responses={503: {"model": _models()["Error"]}},
    )
    async def readyz(request: Request):
        try:
            engine.check_ready()
        except Exception as e:  # noqa: BLE001 - not ready (or a bug): the typed error says which
            return error_response(e, _proto_reply(request.headers), "readyz")
        return Response(b'{"status": "ready"}', 200, media_type=JSON_TYPE)

    @app.get("/metrics", summary="Prometheus text: the engine's counters and histograms, HTTP reply counts")
    async def metrics(request: Request):
        async def fn(r: Request, proto: bool) -> Response:
            lines = [
                "# HELP w2vla_http_replies_total HTTP replies by route and typed code.",
                "# TYPE w2vla_http_replies_total counter",
            ]
            lines += [
                f'w2vla_http_replies_total{{route="{rt}",code="{code}"}} {n}'
                for (rt, code), n in sorted(replies.items())
            ]
            text = engine.metrics_text().rstrip("\n") + "\n" + "\n".join(lines) + "\n"
            return Response(text, 200, media_type="text/plain; version=0.0.4; charset=utf-8")

        return await guarded(request, "metrics", fn)

    def openapi():
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, model in _models().items():
                s = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(s.pop("$defs", {}))
                comps[name] = s
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    add_docs_pages(app)
    app.state.replies = replies
    app.state.w2vla_close = close
    return app


# ----------------------------------------------------------------------------------------------- OpenAPI docs
_MODELS: dict = {}


def _models() -> dict:
    """Pydantic models of the JSON bodies, for the OpenAPI page only (bodies are parsed by hand, faster)."""
    if _MODELS:
        return _MODELS
    from pydantic import BaseModel, Field

    class Tensor(BaseModel):
        """A dense array: numpy dtype string, shape, base64 of the raw row-major bytes (proto3 JSON form)."""

        dtype: str = Field(examples=["|u1", "uint8", "<f4", "float32"])
        shape: list[int] = Field(examples=[[224, 224, 3]])
        data: str = Field(description="base64 of the raw row-major bytes")

    class RTC(BaseModel):
        delay_steps: int = 0
        executed_steps: int = 0
        prev_chunk_start_step: int = 0
        mode: str = Field("vjp", description='"vjp", "jacobian_free", "prefix" or "off"')
        max_guidance: float = 0.0

    image = str | list[list[list[int]]] | Tensor

    class Observation(BaseModel):
        """One control step. An image is base64 of a PNG/JPEG file, a nested list H x W x 3 of 0..255, or a Tensor."""

        images: dict[str, image] = Field(description="every view in metadata.required_views")
        state: list[float] | Tensor | None = Field(None, description="(state_dim,) float32")
        instruction: str = Field("", description='task instruction (alias "prompt")')
        step: int = Field(0, description="this session's next step: 0 after create/reset, then +1 per request")
        timestamp: float = 0.0
        session_id: str = Field("", description="optional on /v1/sessions/{id}/act; must match the path")
        stateless: bool = False
        wrist_history: dict[str, list[list[list[list[int]]]] | Tensor] = Field(
            default_factory=dict, description="stateless mode: (h, H, W, 3) uint8 per wrist view, oldest first"
        )
        rtc: RTC | None = None

    class StageTimings(BaseModel):
        queue_ms: float = 0
        preprocess_ms: float = 0
        vlm_ms: float = 0
        wrist_encoder_ms: float = 0
        predictor_adapter_ms: float = 0
        action_head_ms: float = 0
        postprocess_ms: float = 0
        total_ms: float = 0
        batch_size: int = 1

    class ActionChunk(BaseModel):
        actions: list[list[float]] = Field(description="(H, A), unnormalized, robot action space")
        start_step: int
        horizon: int
        action_dim: int
        session_id: str
        request_id: str
        server_time: float
        session_recreated: bool
        timings: StageTimings

    class Session(BaseModel):
        session_id: str
        next_step: int
        ttl_s: float

    class CreateSessionRequest(BaseModel):
        session_id: str = Field("", description="optional: letters, digits, '-', '_', at most 64")

    class Metadata(BaseModel):
        model_id: str
        action_dim: int
        action_horizon: int
        control_hz: float
        image_size: int
        wrist_image_size: int
        main_views: list[str]
        wrist_views: list[str]
        required_views: list[str]
        history_len: int
        history_stride: int
        state_dim: int
        server_version: str
        session_ttl_s: float
        max_sessions: int

    class Error(BaseModel):
        """The typed error: which field, what was expected, what came. Never a traceback."""

        code: str = Field(examples=["INVALID_ARGUMENT"])
        message: str
        field: str = ""
        expected: str = ""
        got: str = ""
        request_id: str = ""
        session_id: str = ""

    _MODELS.update(
        Observation=Observation,
        ActionChunk=ActionChunk,
        Session=Session,
        Metadata=Metadata,
        CreateSessionRequest=CreateSessionRequest,
        Error=Error,
        Tensor=Tensor,
        RTC=RTC,
        StageTimings=StageTimings,
    )
    return _MODELS


def _ref(name: str) -> dict:
    return {"$ref": f"#/components/schemas/{name}"}


def _body_doc(name: str, required: bool = True) -> dict:
    return {
        "requestBody": {
            "required": required,
            "content": {
                JSON_TYPE: {"schema": _ref(name)},
                PROTO: {"schema": {"type": "string", "format": "binary", "description": f"serialized w2vla.v1.{name}"}},
            },
        }
    }


def _responses(name: str | None) -> dict:
    err = {"content": {JSON_TYPE: {"schema": _ref("Error")}, PROTO: {"schema": {"type": "string", "format": "binary"}}}}
    out: dict = {}
    if name:
        out[200] = {
            "content": {
                JSON_TYPE: {"schema": _ref(name)},
                PROTO: {"schema": {"type": "string", "format": "binary", "description": f"serialized w2vla.v1.{name}"}},
            }
        }
    for code, what in (
        (400, "bad input (field, expected, got)"),
        (401, "missing or wrong bearer token"),
        (404, "unknown, expired or closed session"),
        (408, "the body did not arrive within the deadline"),
        (409, "late, duplicate or gapped step"),
        (413, "body too large"),
        (429, "too many sessions"),
        (503, "warming up or shutting down"),
    ):
        out[code] = {"description": what, **err}
    return out


# ----------------------------------------------------------------------------------------------- docs pages
# /docs (Swagger UI) and /redoc (ReDoc) work on a network without internet: their JavaScript, CSS and icon come from
# this server under DOCS_ASSETS, out of the static folder of the installed `fastapi-offline` package (the `http`
# extra pins it: 1.7.7 ships Swagger UI 5.32 and ReDoc 2.5 bundles). Like /openapi.json, the pages and their
# assets need no token: they describe the API and carry no data.
DOCS_ASSETS = "/docs/assets"
DOCS_PACKAGE = "fastapi_offline"
DOCS_FILES = {  # the files the two pages load, by name, with the content type they are served with
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}
# The browser loads nothing from another origin for these pages, and refuses before any request leaves: ReDoc's
# side menu would fetch its vendor's logo from a CDN. Inline: FastAPI's page starts Swagger UI from a <script>, both
# UIs inject <style>s; ReDoc's search runs in a blob: worker and its icons are data: URLs.
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'self'"
)


def docs_assets_dir() -> Path | None:
    """The folder holding DOCS_FILES (in the installed fastapi-offline), None when it or a file is missing."""
    try:
        spec = importlib.util.find_spec(DOCS_PACKAGE)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin:
        return None
    folder = Path(spec.origin).parent / "static"
    return folder if all((folder / name).is_file() for name in DOCS_FILES) else None


def add_docs_pages(app) -> None:
    """GET /docs (+ /docs/oauth2-redirect), /redoc and DOCS_ASSETS/<file> on `app` (made with docs_url=None,
    redoc_url=None), the pages as FastAPI's own but pointing at the local assets, without Google Fonts."""
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
    from fastapi.responses import FileResponse, HTMLResponse
    from starlette.exceptions import HTTPException as StarletteHTTPException

    folder = docs_assets_dir()
    if folder is None:
        log.warning(
            "HTTP: /docs and /redoc are off: their assets (the %s package) are not installed; "
            "pip install 'w2vla[http]' (the schema is still at %s)",
            DOCS_PACKAGE.replace("_", "-"),
            app.openapi_url,
        )
    oauth2_redirect = app.swagger_ui_oauth2_redirect_url  # "/docs/oauth2-redirect", as FastAPI's own page

    def missing() -> HTMLResponse:
        return HTMLResponse(
            "<!DOCTYPE html><html><head><title>API docs unavailable</title></head><body><p>The API docs pages need "
            f"the {DOCS_PACKAGE.replace('_', '-')} package: <code>pip install 'w2vla[http]'</code>. The schema is "
            f'at <a href="{app.openapi_url}">{app.openapi_url}</a>.</p></body></html>',
            503,
            headers={"content-security-policy": DOCS_CSP},
        )

    def urls(req: Request) -> tuple[str, str]:
        root = req.scope.get("root_path", "").rstrip("/")
        return root, root + DOCS_ASSETS

    async def swagger_ui(req: Request) -> HTMLResponse:
        if folder is None:
            return missing()
        root, assets = urls(req)
        page = get_swagger_ui_html(
            openapi_url=root + app.openapi_url,
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{assets}/swagger-ui-bundle.js",
            swagger_css_url=f"{assets}/swagger-ui.css",
            swagger_favicon_url=f"{assets}/favicon.png",
            oauth2_redirect_url=root + oauth2_redirect if oauth2_redirect else None,
            init_oauth=app.swagger_ui_init_oauth,
            swagger_ui_parameters=app.swagger_ui_parameters,
        )
        page.headers["content-security-policy"] = DOCS_CSP
        return page

    async def swagger_ui_redirect(req: Request) -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    async def redoc(req: Request) -> HTMLResponse:
        if folder is None:
            return missing()
        root, assets = urls(req)
        page = get_redoc_html(
            openapi_url=root + app.openapi_url,
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{assets}/redoc.standalone.js",
            redoc_favicon_url=f"{assets}/favicon.png",
            with_google_fonts=False,
        )
        page.headers["content-security-policy"] = DOCS_CSP
        return page

    async def asset(req: Request) -> FileResponse:
        name = req.path_params["name"]
        if folder is None or name not in DOCS_FILES:  # by name only: nothing else of the folder is reachable
            raise StarletteHTTPException(404, f"no docs asset {name!r}")
        return FileResponse(
            folder / name, media_type=DOCS_FILES[name], headers={"cache-control": "public, max-age=3600"}
        )

    # add_route (GET and HEAD, outside the schema), as FastAPI adds its own docs routes
    app.add_route("/docs", swagger_ui, include_in_schema=False)
    if oauth2_redirect:
        app.add_route(oauth2_redirect, swagger_ui_redirect, include_in_schema=False)
    app.add_route("/redoc", redoc, include_in_schema=False)
    app.add_route(DOCS_ASSETS + "/{name}", asset, include_in_schema=False)


# ----------------------------------------------------------------------------------------------- serving
def _bind(host: str, port: int) -> socket.socket:
    """A listening socket made with IPPROTO_TCP, so asyncio sets TCP_NODELAY on every accepted connection."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(1024)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


def _raw_error(transport, status: int, reason: str, err: errors.W2VLAError) -> None:
    """Write a typed JSON error straight to the socket (no request to answer through the app) and close it."""
    body = json.dumps(error_dict(err)).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: {JSON_TYPE}\r\ncontent-length: {len(body)}\r\n"
        f"x-request-id: {err.request_id}\r\nconnection: close\r\n\r\n"
    )
    transport.write(head.encode("ascii") + body)
    transport.close()


class ConnectionCaps:
    """Open connections in all and per client host, with the caps they are held to (None: no cap). Touched only
    on the server's event loop thread."""

    def __init__(self, max_connections: int | None, max_per_client: int | None) -> None:
        self.max_connections, self.max_per_client = max_connections, max_per_client
        self.open = 0
        self.per_client: Counter[str] = Counter()

    def refuse(self, host: str) -> errors.W2VLAError | None:
        """The typed error refusing one more connection from `host`, or None (then call `admit`)."""
        if self.max_per_client is not None and host and self.per_client[host] >= self.max_per_client:
            n = self.max_per_client
            return errors.ResourceExhaustedError(
                f"connections_per_client: this client already has {self.per_client[host]} open HTTP connections, "
                f"at most {n}; reuse one (keep-alive) or close one first",
                field="connections_per_client",
                expected=f"<= {n} open connections per client",
                got=f"{self.per_client[host] + 1}",
            )
        if self.max_connections is not None and self.open >= self.max_connections:
            return errors.ResourceExhaustedError(
                f"connections: all {self.max_connections} HTTP connections are open; retry later",
                field="connections",
                expected=f"<= {self.max_connections} open connections",
                got=f"{self.open + 1}",
            )
        return None

    def admit(self, host: str) -> None:
        self.open += 1
        self.per_client[host] += 1

    def release(self, host: str) -> None:
        self.open -= 1
        self.per_client[host] -= 1
        if self.per_client[host] <= 0:
            del self.per_client[host]


def _peer_host(transport) -> str:
    peer = transport.get_extra_info("peername")
    return client_host(peer[0]) if isinstance(peer, (tuple, list)) and peer and isinstance(peer[0], str) else ""


def _head_guard(
    base: type, timeout_s: float | None, max_bytes: int, replies: Counter, caps: ConnectionCaps | None = None
) -> type:
    """`base` (uvicorn's H11Protocol or HttpToolsProtocol) with two bounds on each request head, which uvicorn
    lacks: it must arrive within `timeout_s` (else 408) and in at most `max_bytes` (else 431); both close the
    connection. The clock starts at the connect, then at the first byte after each request: uvicorn's keep-alive
    timer covers the silence between requests but stops at the first byte, and nothing covers a new connection.

    The state comes from what both bases keep, `self.cycle` (the current request; a new one once a head is
    complete) with its `response_complete` and `more_body`: bytes are head bytes while no request is open or the
    open one has its whole body; the clock runs while no request is being answered, so a body the route did not
    read (a slow trickle after a quick reply) gets `timeout_s` too."""

    class HeadGuard(base):  # type: ignore[misc, valid-type]
        _w2_timer: asyncio.TimerHandle | None = None
        _w2_bytes = 0
        _w2_host: str | None = None  # set while this connection is counted in `caps`

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            if caps is not None:
                host = _peer_host(transport)
                err = caps.refuse(host)
                if err is not None:
                    self._w2_refuse(429, "Too Many Requests", err)
                    return
                caps.admit(host)
                self._w2_host = host
            self._w2_arm()

        def connection_lost(self, exc) -> None:
            self._w2_disarm()
            if caps is not None and self._w2_host is not None:
                caps.release(self._w2_host)
                self._w2_host = None
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            before = self.cycle
            waiting = before is None or before.response_complete
            head = before is None or not before.more_body
            super().data_received(data)
            if self.cycle is not before:  # a head completed: a request began
                self._w2_disarm()
                self._w2_bytes = 0
                return
            if self.transport.is_closing():
                return
            if head:
                self._w2_bytes += len(data)
                if self._w2_bytes > max_bytes:
                    err = errors.invalid(
                        "headers", f"at most {max_bytes} bytes of request line and headers", f"{self._w2_bytes} bytes"
                    )
                    self._w2_refuse(431, "Request Header Fields Too Large", err)
                    return
            if waiting and self._w2_timer is None:
                self._w2_arm()

        def _w2_arm(self) -> None:
            if timeout_s is not None:
                self._w2_timer = self.loop.call_later(timeout_s, self._w2_expired, self.cycle)

        def _w2_disarm(self) -> None:
            if self._w2_timer is not None:
                self._w2_timer.cancel()
                self._w2_timer = None

        def _w2_expired(self, cycle) -> None:
            self._w2_timer = None
            if self.cycle is not cycle or self.transport.is_closing():
                return
            if not self._w2_bytes:  # silence, or the leftover of an answered body: nothing to answer
                errlog.client_error("HTTP: closed a connection idle or trickling for %g s (%s)", timeout_s, self.client)
                replies[("connection", "IDLE_CLOSED")] += 1
                self.transport.close()
                return
            err = errors.DeadlineExceededError(
                f"headers: expected the request line and headers within {timeout_s:g} s, got {self._w2_bytes} bytes",
                field="headers",
                expected=f"the request line and headers within {timeout_s:g} s",
                got=f"{self._w2_bytes} bytes",
            )
            self._w2_refuse(408, "Request Timeout", err)

        def _w2_refuse(self, status: int, reason: str, err: errors.W2VLAError) -> None:
            self._w2_disarm()
            err = as_typed_error(err, log)
            errlog.client_error("HTTP connection %s -> %d %s: %s", self.client, status, err.code, err)
            replies[("connection", err.code)] += 1
            _raw_error(self.transport, status, reason, err)

    HeadGuard.__name__ = HeadGuard.__qualname__ = f"HeadGuard{base.__name__}"
    return HeadGuard


def _protocol_class(http: Any) -> type:
    """uvicorn's `http` setting ("auto", "h11", "httptools" or a class) -> the protocol class it names."""
    if not isinstance(http, str):
        return http
    from uvicorn.config import HTTP_PROTOCOLS
    from uvicorn.importer import import_from_string

    return import_from_string(HTTP_PROTOCOLS.get(http, http))


def _guarded_protocol(
    http: Any, timeout_s: float | None, max_bytes: int, replies: Counter, caps: ConnectionCaps | None = None
) -> Any:
    """The head-guarded subclass of the protocol `http` names; `http` itself for a protocol the guard does not know
    (its state attributes are uvicorn's h11 and httptools implementations')."""
    base = _protocol_class(http)
    known = []
    for mod, name in (("h11_impl", "H11Protocol"), ("httptools_impl", "HttpToolsProtocol")):
        with contextlib.suppress(ImportError):  # httptools (or h11) not installed
            known.append(getattr(importlib.import_module(f"uvicorn.protocols.http.{mod}"), name))
    if not any(issubclass(base, k) for k in known):
        log.warning("HTTP: no head timeout or size cap for protocol %s (only uvicorn's h11 and httptools)", base)
        return http
    return _head_guard(base, timeout_s, max_bytes, replies, caps)


class HttpHandle:
    """A running HTTP server: `.port`, `.url`, `.stop(timeout_s)` (drains in-flight requests first)."""

    def __init__(self, server, thread: threading.Thread, sock: socket.socket, host: str, tls: bool = False) -> None:
        self._server, self._thread, self._sock = server, thread, sock
        self.host, self.tls = host, tls
        self.port: int = sock.getsockname()[1]
        self.app = server.config.app

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'https' if self.tls else 'http'}://{h}:{self.port}"

    def stop(self, timeout_s: float = 5.0) -> None:
        if not self._thread.is_alive():
            return
        self._server.config.timeout_graceful_shutdown = max(0.1, timeout_s - 0.5)
        self._server.should_exit = True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._server.force_exit = True
            self._thread.join(2.0)
        close = getattr(self.app.state, "w2vla_close", None)
        if close is not None:
            close()
        log.debug("HTTP server on %s stopped", self.url)

    def __enter__(self):  # -> HttpHandle
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_http(
    engine: EngineAPI,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    *,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    loop: str = "auto",
    http: Any = "auto",
    start_timeout_s: float = 15.0,
    header_timeout_s: float | None = HEADER_TIMEOUT_S,
    max_header_bytes: int = MAX_HEADER_BYTES,
    body_timeout_s: float | None = BODY_TIMEOUT_S,
    max_json_depth: int = MAX_JSON_DEPTH,
    max_json_items: int = MAX_JSON_ITEMS,
    image_scale: float = IMAGE_SCALE,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
    json_workers: int = JSON_WORKERS,
    client_errors_per_s: float = CLIENT_ERRORS_PER_S,
    client_errors_burst: int | None = None,
    max_connections: int | None = MAX_CONNECTIONS,
    max_connections_per_client: int | None = MAX_CONNECTIONS_PER_CLIENT,
    tls: TLSFiles | None = None,
) -> HttpHandle:
    """Start the HTTP transport in its own thread; returns once it accepts connections. Port 0 picks one.

    `loop` / `http` are uvicorn's ("auto" = uvloop / httptools when installed, else asyncio / h11; `http` may be a
    protocol class). `header_timeout_s` (None: none) and `max_header_bytes` bound each request head (408 / 431);
    `max_connections` / `max_connections_per_client` (per client host; None: no cap) bound open connections (one
    more is answered 429 with the typed error naming the cap, and closed); `tls`: serve HTTPS with this certificate
    and key (uvicorn's `ssl_certfile` / `ssl_keyfile`); the other limits are `build_app`'s (see the module
    docstring for all of them and their defaults)."""
    import uvicorn

    app = build_app(
        engine,
        token=token,
        max_message_bytes=max_message_bytes,
        body_timeout_s=body_timeout_s,
        max_json_depth=max_json_depth,
        max_json_items=max_json_items,
        image_scale=image_scale,
        max_image_pixels=max_image_pixels,
        json_workers=json_workers,
        client_errors_per_s=client_errors_per_s,
        client_errors_burst=client_errors_burst,
    )
    if tls is not None:
        tls.ssl_context()  # unreadable or mismatched files: a clear OSError now, not a dead server thread
    caps = ConnectionCaps(max_connections, max_connections_per_client)
    protocol = _guarded_protocol(http, header_timeout_s, max_header_bytes, app.state.replies, caps)
    sock = _bind(host, port)
    config = uvicorn.Config(
        app,
        loop=loop,
        http=protocol,
        lifespan="off",
        log_config=None,
        log_level="warning",
        access_log=False,
        timeout_keep_alive=30,
        server_header=False,
        ws="none",
        h11_max_incomplete_event_size=max_header_bytes,
        **({} if tls is None else {"ssl_certfile": tls.cert, "ssl_keyfile": tls.key}),
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(
        target=server.run, kwargs={"sockets": [sock]}, name=f"w2vla-http-{sock.getsockname()[1]}", daemon=True
    )
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            sock.close()
            raise RuntimeError(f"the HTTP server on {host}:{port} did not start (see the log)")
        time.sleep(0.005)
    handle = HttpHandle(server, thread, sock, host, tls is not None)
    log.debug("HTTP listening on %s", handle.url)
    return handle


__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "HttpHandle",
    "build_app",
    "chunk_to_json",
    "observation_from_json",
    "serve_http",
]
