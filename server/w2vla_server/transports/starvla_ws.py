"""The official W2-VLA (StarVLA-based) websocket policy server's dialect, on its own port, so the W2-VLA authors'
LIBERO and RoboTwin evaluation clients run against a W2-VLA server unchanged (facts and sources:
docs/official/serving.md).

    w2vla-serve --ckpt DIR --starvla-port 10093                       # replies as the official server does
    w2vla-serve --ckpt DIR --starvla-port 10093 --starvla-actions robot   # robot-unit `actions` as well
    python -m w2vla_server.transports.starvla_ws export --ckpt DIR --out RUN_DIR     # the files the official clients read

Wire: binary msgpack frames, numpy arrays as openpi's `msgpack_numpy` maps (`__ndarray__`, bytes keys). On connect
the server sends the handshake map `{"env": "simpler_env", "action_chunk_size": H, ...}` (the official server sends
`{"env": "simpler_env"}`; its RoboTwin client reads the optional `action_chunk_size`; the other keys are
informative and ignored by the clients). Then, one request per action chunk:

    request   {"examples": [{"image": [main, wrist] (HxWx3 uint8, or float in [0, 1]), "lang": str,
                             "wrist_views": [[history_len frames] per wrist view]?, "state": (S,) | (1, S)?}],
               "do_sample": bool, "use_ddim": bool, "num_ddim_steps": int, "unnorm_key": str | None,
               "_eval_metadata": {"task_description", "step", "chunk"}, "type"?, "request_id"?}
              (`{"type", "request_id", "payload": {...}}` with the same payload is accepted too)
    reply     {"status": "ok", "ok": True, "type": "inference_result", "request_id": ("default"),
               "data": {"normalized_actions": float32 (B, H, A), "generated_cot": ["", ...]}}
               (`--starvla-actions robot`: `data` also has `actions`, float32 (B, H, A) in robot units)
    ping      {"type": "ping", "request_id"} -> {"status": "ok", "ok": True, "type": "ping", "request_id"}
    reset     {"type": "reset"} -> {"status": "ok", "ok": True, "type": "reset", "request_id"} (ours: new episode)
    error     {"status": "error", "ok": False, "type": "inference_result" | "unknown", "request_id",
               "error": {"message", "code", "field", "expected", "got", "request_id", "session_id"}}

`normalized_actions` are the action head's output before un-normalization, as the official server returns them;
the official clients clip them to [-1, 1] and un-normalize with `dataset_statistics.json` themselves (`export`
writes that file from the checkpoint's statistics). A bad request gets the error reply and the connection stays
open; a frame that is not msgpack gets a text frame with the typed error and close 1011 (the official server sends
its traceback there). Unknown keys, a malformed `wrist_views` and an `unnorm_key` the server does not know are
refused naming the field. `do_sample`, `use_ddim` and `num_ddim_steps` are checked and ignored, as the official
model ignores them (the number of Euler steps is the server's `--num-steps`).

Wrist history: example i of a connection is one robot. With `wrist_views` (what the official clients send: the
last `history_len` wrist frames, one per env step, front-padded with the first frame) the request is stateless and
the server keeps nothing. Without it, robot i's engine session keeps the history, advanced once per request, i.e.
once per chunk (the server never sees the env steps in between), and it starts afresh on a new episode: a `reset`
message, a `lang` that differs from the robot's previous one, or `_eval_metadata.step` going back to 0 (or back).
Health, readiness, metrics and the token work as in `openpi_ws` (`GET /healthz` etc. on this port; the official
client sends `Authorization: Api-Key <token>` when given `api_key=`).

Limits (docs/security.md, "Size and rate limits"). A message carries at most `max_examples` examples (default 16;
`w2vla-serve` passes the smaller of `--starvla-max-examples` and the per-client session quota), refused before any
session is taken with RESOURCE_EXHAUSTED naming `examples`; so a connection holds at most that many sessions. The
sessions are created with the peer's address as their owner, so one client holds at most
`ServerConfig.max_sessions_per_client` of them over all its connections; a message that would take more is refused
(`sessions_per_client`) and keeps none of the sessions it made. Connection caps and the idle timeout are those of
`openpi_ws` ("Limits" there): HTTP 429 for one connection too many, text frame + close 1008 after
`idle_timeout_s` without a message.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from w2vla_client import errors
from w2vla_client.types import Observation
from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.edge import ClientErrorLog, TLSFiles, as_typed_error, error_dict
from w2vla_server.transports.openpi_ws import (
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_CONNECTIONS_PER_CLIENT,
    DEFAULT_MAX_MESSAGE_BYTES,
    IdleWatch,
    WsHandle,
    admit_connection,
    check_limits,
    close_session_quietly,
    close_with_error,
    http_probe,
    image_of,
    packer,
    peer_of,
    state_of,
    text_of,
)

try:
    from websockets.exceptions import ConnectionClosed
except ImportError as _e:  # pragma: no cover
    raise ImportError("the StarVLA transport needs websockets: pip install 'w2vla[websockets]'") from _e

log = logging.getLogger("w2vla_server.starvla")
errlog = ClientErrorLog(log, "StarVLA")  # client errors: one line each, rate-limited
connlog = ClientErrorLog(log, "StarVLA", "connection events")  # so a connection flood is a few lines

ACTIONS = ("normalized", "robot")
# Keys of a request's payload (everything the official LIBERO W2 and RoboTwin clients send).
PAYLOAD_KEYS = ("examples", "do_sample", "use_ddim", "num_ddim_steps", "unnorm_key", "_eval_metadata")
# Envelope keys: the official server reads `type` and `request_id`; `payload` is our wrapped form.
ENVELOPE_KEYS = ("type", "request_id", "payload")
EXAMPLE_KEYS = ("image", "lang", "state", "wrist_views")
TYPES = ("infer", "predict_action", "ping", "reset")
# Most examples in one message (ServerConfig.starvla_max_examples): each may take a session.
DEFAULT_MAX_EXAMPLES = 16


def _what(v: Any) -> str:
    if v is None:
        return "nothing"
    if isinstance(v, np.ndarray):
        return f"an array of shape {tuple(v.shape)}"
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)}"
    return type(v).__name__


def _unknown_keys(d: Mapping, allowed: Sequence[str], where: str) -> None:
    for k in d:
        if k not in allowed:
            name = k if isinstance(k, str) else repr(k)
            field = f"{where}.{name}" if where else name
            raise errors.invalid(
                field,
                f"keys among {list(allowed)}",
                "an unknown key",
                f"{field}: unknown key (expected keys among {list(allowed)})",
            )


# ----------------------------------------------------------------------------------------------- unnorm keys
def default_unnorm_key(engine: EngineAPI) -> str:
    """The name of the checkpoint's one set of action statistics (`checkpoint_unnorm_key`), the model id as the
    fallback."""
    from w2vla_core.official.stats import checkpoint_unnorm_key

    return checkpoint_unnorm_key(engine.checkpoint_extra, engine.metadata.model_id)


def known_unnorm_keys(engine: EngineAPI, extra: Sequence[str] = ()) -> list[str]:
    return list(dict.fromkeys([default_unnorm_key(engine), *extra]))


# ----------------------------------------------------------------------------------------------- handshake
def handshake_metadata(
    engine: EngineAPI, image_views: Sequence[str], actions: str = "normalized", unnorm_keys: Sequence[str] = ()
) -> dict:
    """The first frame: the official server's `{"env": "simpler_env"}`, `action_chunk_size` (read by the
    official RoboTwin client) and informative keys the official clients ignore."""
    md = engine.metadata
    return {
        "env": "simpler_env",
        "action_chunk_size": int(md.action_horizon),
        "server": "w2vla",
        "model_id": md.model_id,
        "model_action_dim": int(md.action_dim),
        "model_state_dim": int(md.state_dim),
        "image_views": list(image_views),
        "wrist_views": list(md.wrist_views),
        "wrist_history_frames": int(md.history_len),
        "wrist_temporal_stride": int(md.history_stride),
        "training_obs_image_size": [int(md.image_size), int(md.image_size)],
        "available_unnorm_keys": known_unnorm_keys(engine, unnorm_keys),
        "default_unnorm_key": default_unnorm_key(engine),
        "actions": actions,
        "control_hz": float(md.control_hz),
    }


# ----------------------------------------------------------------------------------------------- requests
@dataclass
class Example:
    """One validated example: the current frames per view, the instruction, the state, the client's history."""

    images: dict[str, np.ndarray]
    lang: str
    state: np.ndarray | None
    wrist_history: dict[str, np.ndarray]  # {} = no `wrist_views`: the session keeps the history


def _frame(v: Any, field: str) -> np.ndarray:
    a = image_of(v, field)
    if a.ndim != 3 or a.shape[2] != 3:
        raise errors.invalid(field, "an HxWx3 image", f"shape {tuple(a.shape)}")
    if a.dtype != np.uint8:
        raise errors.invalid(field, "uint8, or float in [0, 1]", f"dtype {a.dtype}")
    return a


def _wrist_views(v: Any, f: str, wrist_views: Sequence[str], n: int) -> dict[str, np.ndarray]:
    nv = len(wrist_views)
    if isinstance(v, np.ndarray) and v.ndim == 5:
        v = list(v)
    if not isinstance(v, (list, tuple)):
        raise errors.invalid(f, f"a list of {nv} clip(s), one per wrist view {list(wrist_views)}", _what(v))
    if len(v) != nv:
        raise errors.invalid(f, f"{nv} clip(s), one per wrist view {list(wrist_views)}", f"{len(v)} clips")
    out = {}
    for j, (view, clip) in enumerate(zip(wrist_views, v, strict=True)):
        cf = f"{f}[{j}]"
        if isinstance(clip, np.ndarray) and clip.ndim == 4:
            clip = list(clip)
        if not isinstance(clip, (list, tuple)):
            raise errors.invalid(
                cf, f"a list of {n} HxWx3 frames (the model's wrist history length), oldest first", _what(clip)
            )
        if len(clip) != n:
            raise errors.invalid(cf, f"{n} frames (the model's wrist history length)", f"{len(clip)} frames")
        frames = [_frame(x, f"{cf}[{k}]") for k, x in enumerate(clip)]
        for k, x in enumerate(frames):
            if x.shape != frames[0].shape:
                raise errors.invalid(
                    f"{cf}[{k}]", f"the shape of frame 0, {tuple(frames[0].shape)}", f"{tuple(x.shape)}"
                )
        out[view] = np.stack(frames)
    return out


def parse_example(ex: Any, i: int, image_views: Sequence[str], md) -> Example:
    f = f"examples[{i}]"
    if not isinstance(ex, Mapping):
        raise errors.invalid(f, 'a map {"image": [...], "lang": str, "wrist_views"?, "state"?}', _what(ex))
    _unknown_keys(ex, EXAMPLE_KEYS, f)
    wrist = {}
    if ex.get("wrist_views") is not None:
        wrist = _wrist_views(ex["wrist_views"], f"{f}.wrist_views", md.wrist_views, md.history_len)
    imgs = ex.get("image")
    if isinstance(imgs, np.ndarray) and imgs.ndim == 4:
        imgs = list(imgs)
    elif isinstance(imgs, np.ndarray) and imgs.ndim == 3:
        imgs = [imgs]
    # With `wrist_views`, `image` may hold the main views only (the current wrist frame is the clip's last).
    main_only = [v for v in image_views if v not in md.wrist_views]
    if not isinstance(imgs, (list, tuple)):
        raise errors.invalid(
            f"{f}.image", f"a list of {len(image_views)} images ordered {list(image_views)}", _what(imgs)
        )
    if wrist and len(imgs) == len(main_only) and len(main_only) < len(image_views):
        views = main_only
    elif len(imgs) == len(image_views):
        views = list(image_views)
    else:
        raise errors.invalid(
            f"{f}.image", f"{len(image_views)} images ordered {list(image_views)}", f"{len(imgs)} images"
        )
    images = {v: _frame(im, f"{f}.image[{j}]") for j, (v, im) in enumerate(zip(views, imgs, strict=True))}
    for v, clip in wrist.items():
        images.setdefault(v, clip[-1])
    if "lang" not in ex:
        raise errors.invalid(f"{f}.lang", "the task instruction (a string)", "nothing")
    lang = text_of(ex["lang"], f"{f}.lang")
    state = ex.get("state")
    if state is not None:
        state = state_of(state, f"{f}.state")
        if md.state_dim == 0:
            state = None  # the official model reads `state` only when it was trained with one
    return Example(images=images, lang=lang, state=state, wrist_history=wrist)


def _bool_arg(payload: Mapping, key: str) -> None:
    v = payload.get(key)
    if v is not None and not isinstance(v, (bool, np.bool_)):
        raise errors.invalid(key, "a bool", _what(v))


def check_payload(payload: Mapping, known_keys: Sequence[str]) -> int | None:
    """Validate the payload's keys and model kwargs; returns `_eval_metadata.step` (None without it)."""
    _unknown_keys(payload, PAYLOAD_KEYS, "")
    _bool_arg(payload, "do_sample")
    _bool_arg(payload, "use_ddim")
    n = payload.get("num_ddim_steps")
    if n is not None and (isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1):
        raise errors.invalid("num_ddim_steps", "an int >= 1", repr(n)[:40])
    key = payload.get("unnorm_key")
    if key is not None:
        if isinstance(key, bytes):
            key = text_of(key, "unnorm_key")
        if not isinstance(key, str) or key not in known_keys:
            got = repr(key)[:60] if isinstance(key, str) else _what(key)
            raise errors.invalid(
                "unnorm_key",
                f"one of {list(known_keys)} (or None)",
                got,
                f"unnorm_key: {got} is not a key this server knows; known keys: {list(known_keys)} (or None "
                "for the checkpoint's statistics)",
            )
    meta = payload.get("_eval_metadata")
    if meta is None:
        return None
    if not isinstance(meta, Mapping):
        raise errors.invalid("_eval_metadata", "a map", _what(meta))
    step = meta.get("step")
    if step is None:
        return None
    if isinstance(step, (bool, np.bool_)) or not isinstance(step, (int, np.integer)) or step < 0:
        raise errors.invalid("_eval_metadata.step", "an int >= 0 (the env step)", repr(step)[:40])
    return int(step)


def _field_in_example(
    err: errors.W2VLAError, i: int, image_views: Sequence[str], wrist_views: Sequence[str]
) -> errors.W2VLAError:
    """Engine errors name our fields (`images['wrist']`); say which example field that was."""
    if isinstance(err, errors.InvalidObservationError) and err.field and not err.field.startswith("examples["):
        where = err.field
        for j, v in enumerate(image_views):
            if err.field == f"images[{v!r}]":
                where = f"image[{j}] ({err.field})"
        for j, v in enumerate(wrist_views):
            if err.field == f"wrist_history[{v!r}]":
                where = f"wrist_views[{j}] ({err.field})"
        err.field = f"examples[{i}].{where}"
        err.message = f"examples[{i}]: {err.message}"
    return err


@dataclass
class _Robot:
    """Example index i of one connection."""

    lang: str | None = None
    step: int = 0  # requests (chunks) in this episode
    session_id: str | None = None  # the engine session keeping the history of requests without `wrist_views`
    session_next: int = 0  # that session's next step


_ADVANCED = (errors.InferenceError, errors.DeadlineExceededError)  # raised after the session took the step


def serve_starvla(
    engine: EngineAPI,
    host: str = "127.0.0.1",
    port: int = 10093,
    token: str | None = None,
    *,
    image_views: Sequence[str] | None = None,
    actions: str = "normalized",
    unnorm_keys: Sequence[str] = (),
    max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES,
    max_examples: int = DEFAULT_MAX_EXAMPLES,
    max_connections: int | None = DEFAULT_MAX_CONNECTIONS,
    max_connections_per_client: int | None = DEFAULT_MAX_CONNECTIONS_PER_CLIENT,
    idle_timeout_s: float | None = DEFAULT_IDLE_TIMEOUT_S,
    tls: TLSFiles | None = None,
) -> WsHandle:
    """Serve `engine` in the official W2-VLA server's dialect on its own thread; returns once listening (port 0
    picks one). `image_views`: which view each position of `example["image"]` is (default: main views, then wrist
    views). `actions`: "normalized" (the official reply) or "robot" (robot-unit `actions` as well).
    `unnorm_keys`: `unnorm_key` names accepted besides the checkpoint's own. `max_examples`, `max_connections`,
    `max_connections_per_client`, `idle_timeout_s` (0 or None: never): see "Limits" in the module docstring.
    `tls`: serve wss:// with this certificate and key."""
    if actions not in ACTIONS:
        raise ValueError(f"actions: expected one of {ACTIONS}, got {actions!r}")
    if isinstance(max_examples, bool) or not isinstance(max_examples, int) or max_examples < 1:
        raise ValueError(f"max_examples: expected an int >= 1, got {max_examples!r}")
    idle_s = check_limits(max_connections, max_connections_per_client, idle_timeout_s)
    md = engine.metadata
    views = tuple(image_views) if image_views is not None else tuple(md.main_views) + tuple(md.wrist_views)
    known = known_unnorm_keys(engine, tuple(unnorm_keys))
    hello = handshake_metadata(engine, views, actions, tuple(unnorm_keys))
    handle = WsHandle("starvla", host, tls=tls)

    async def process_request(conn, request):
        r = http_probe(engine, token, handle, conn, request)
        if r is not None or "websocket" not in request.headers.get("Upgrade", "").lower():
            return r  # None without an upgrade: the websocket layer answers 426
        r = admit_connection(engine, handle, conn, max_connections, max_connections_per_client)
        if r is None:
            handle.admit(conn, peer_of(conn))
        return r

    async def handler(conn) -> None:
        pk = packer()
        robots: list[_Robot] = []
        last_eval_step: list[int | None] = [None]
        owner = peer_of(conn)  # the key of this client's session quota
        watch = IdleWatch(engine, handle, conn, idle_s)
        connlog("starvla: %s connected", conn.remote_address)

        def new_episode(r: _Robot) -> None:
            r.step = 0
            if r.session_id is not None and r.session_next:
                engine.reset_session(r.session_id)  # a quick locked dict update, no inference
                r.session_next = 0

        async def infer(req_id: Any, msg: Mapping) -> dict:
            engine.check_ready()  # a server that cannot serve says so first (UNAVAILABLE: retry), whatever was sent
            payload = msg.get("payload")
            if payload is not None:
                if not isinstance(payload, Mapping):
                    raise errors.invalid("payload", "a map", _what(payload))
                _unknown_keys(msg, ENVELOPE_KEYS, "")
            else:
                payload = {k: v for k, v in msg.items() if k not in ENVELOPE_KEYS}
            eval_step = check_payload(payload, known)
            examples = payload.get("examples")
            if not isinstance(examples, (list, tuple)) or not examples:
                raise errors.invalid("examples", "a non-empty list of examples", _what(examples))
            if len(examples) > max_examples:  # before anything is parsed or any session is taken
                engine.count_error(errors.ResourceExhaustedError.code)
                raise errors.ResourceExhaustedError(
                    f"examples: at most {max_examples} examples per message (each may hold a session), got "
                    f"{len(examples)} (example i of a connection is robot i: spread more robots over connections)",
                    field="examples",
                    expected=f"<= {max_examples} examples per message",
                    got=f"{len(examples)} examples",
                )
            parsed = [parse_example(ex, i, views, md) for i, ex in enumerate(examples)]
            while len(robots) < len(parsed):
                robots.append(_Robot())
            restart = eval_step is not None and (
                eval_step == 0 or (last_eval_step[0] is not None and eval_step <= last_eval_step[0])
            )
            if eval_step is not None:
                last_eval_step[0] = eval_step
            obs = []
            created: list[_Robot] = []  # sessions this message made: given back if it is refused
            try:
                for i, ex in enumerate(parsed):
                    r = robots[i]
                    if restart or (r.lang is not None and ex.lang != r.lang):
                        new_episode(r)
                    if not ex.wrist_history and r.session_id is None:
                        s = engine.create_session("", owner=owner)
                        r.session_id, r.session_next = s.session_id, s.next_step
                        created.append(r)
            except BaseException:
                for r in created:
                    if r.session_id is not None:
                        await close_session_quietly(engine, r.session_id)
                    r.session_id, r.session_next = None, 0
                raise
            for i, ex in enumerate(parsed):
                r = robots[i]
                r.lang = ex.lang
                if ex.wrist_history:
                    sid, step = "", r.step
                else:
                    sid, step = r.session_id or "", r.session_next
                obs.append(
                    Observation(
                        images=ex.images,
                        instruction=ex.lang,
                        state=ex.state,
                        session_id=sid,
                        step=step,
                        timestamp=time.time(),
                        wrist_history=ex.wrist_history,
                        stateless=bool(ex.wrist_history),
                    )
                )
            results = await asyncio.gather(*(engine.act_async(o, normalized=True) for o in obs), return_exceptions=True)
            for o, r, res in zip(obs, robots, results, strict=False):
                if o.session_id and (not isinstance(res, BaseException) or isinstance(res, _ADVANCED)):
                    r.session_next += 1
                if not isinstance(res, BaseException):
                    r.step += 1
            for i, res in enumerate(results):
                if isinstance(res, BaseException):
                    raise _field_in_example(as_typed_error(res, log, context="starvla infer"), i, views, md.wrist_views)
            norm = np.stack([np.asarray(c.actions, dtype=np.float32) for c in results])  # (B, H, A)
            data: dict[str, Any] = {"normalized_actions": norm, "generated_cot": [""] * len(results)}
            if actions == "robot":
                data["actions"] = np.asarray(engine.unnormalize_actions(norm), dtype=np.float32)
            return {"status": "ok", "ok": True, "type": "inference_result", "request_id": req_id, "data": data}

        try:
            await conn.send(pk.pack(hello))
            while True:
                try:
                    raw = await conn.recv()
                except ConnectionClosed:
                    break
                watch.busy()
                handle.inflight += 1
                try:
                    if isinstance(raw, str):
                        raise errors.invalid("message", "a binary msgpack frame", "a text frame")
                    msg = await handle.unpack(raw)
                    if not isinstance(msg, Mapping):
                        raise errors.invalid("message", "a msgpack map", type(msg).__name__)
                except Exception as e:  # noqa: BLE001 - not even a message: text frame + close 1011
                    handle.inflight -= 1
                    err = as_typed_error(e, log, context="starvla decode")
                    errlog.client_error("starvla: %s -> %s: %s", conn.remote_address, err.code, err)
                    await close_with_error(conn, err)
                    break
                req_id = msg.get("request_id", "default")
                if not isinstance(req_id, (str, int)):
                    req_id = str(req_id)
                mtype = msg.get("type", "infer")
                try:
                    if handle.draining:
                        raise errors.ServerUnavailableError(
                            "server is shutting down", field="server", expected="serving", got="draining"
                        )
                    if mtype == "ping":
                        reply = {"status": "ok", "ok": True, "type": "ping", "request_id": req_id}
                    elif mtype == "reset":
                        for r in robots:
                            new_episode(r)
                        reply = {"status": "ok", "ok": True, "type": "reset", "request_id": req_id}
                    elif mtype in ("infer", "predict_action"):
                        reply = await infer(req_id, msg)
                    else:
                        err = errors.invalid(
                            "type", f"one of {list(TYPES)}", repr(mtype)[:60], f"Unsupported message type {mtype!r}"
                        )
                        reply = {
                            "status": "error",
                            "ok": False,
                            "type": "unknown",
                            "request_id": req_id,
                            "error": error_dict(as_typed_error(err, log)),
                        }
                except Exception as e:  # noqa: BLE001 - every failure becomes one typed error reply
                    err = as_typed_error(e, log, context="starvla infer")
                    errlog.client_error("starvla: %s -> %s: %s", conn.remote_address, err.code, err)
                    reply = {
                        "status": "error",
                        "ok": False,
                        "type": "inference_result",
                        "request_id": req_id,
                        "error": error_dict(err),
                    }
                finally:
                    handle.inflight -= 1
                try:
                    await conn.send(pk.pack(reply))
                except ConnectionClosed:
                    connlog("starvla: %s left before its reply", conn.remote_address)
                    break
                watch.idle()
        finally:
            watch.stop()
            sessions = [r.session_id for r in robots if r.session_id is not None]
            for sid in sessions:
                await close_session_quietly(engine, sid)
            connlog("starvla: %s closed (%d robots, %d sessions)", conn.remote_address, len(robots), len(sessions))

    handle.start(port, handler, process_request, max_message_bytes)
    log.debug("StarVLA websocket listening on %s", handle.url)
    return handle


# ----------------------------------------------------------------------------------------------- client files
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m w2vla_server.transports.starvla_ws")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write the config.yaml / dataset_statistics.json the official clients read")
    e.add_argument("--ckpt", required=True, help="checkpoint directory (w2vla-train output)")
    e.add_argument("--out", required=True, help="run directory to write")
    e.add_argument("--unnorm-key", help="statistics key (default: the checkpoint's dataset name, else its dir name)")
    a = ap.parse_args(argv)
    from w2vla_core.official.convert import write_client_files  # the one place for official file formats

    pt = write_client_files(a.ckpt, a.out, a.unnorm_key)
    print(pt)
    return 0


__all__ = ["handshake_metadata", "parse_example", "serve_starvla"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
