"""StarVLA websocket dialect, on its own port, so StarVLA's LIBERO / RoboTwin evaluation clients (its
`deployment/model_server/tools/websocket_policy_client.py`) run against a W2-VLA server unchanged.

    w2vla-serve --ckpt DIR --starvla-port 10093        # CLI: serve_starvla(engine, host, port, token)

Wire (StarVLA's `WebsocketPolicyServer`, model_anchors.md §1.6): binary msgpack frames, numpy arrays as openpi's
`msgpack_numpy` maps (`__ndarray__`, bytes keys). On connect the server sends the handshake metadata map
(`env`, `ckpt_path`, `action_chunk_size`, `available_unnorm_keys`, `default_unnorm_key`, `training_data_mix`,
`training_obs_image_size`, `eval_image_contract`, `action_keys`, `state_keys`, `model_action_dim`,
`model_state_dim`, plus `image_views`: the order images are read in). Then, per message:

    request   {"type": "infer" | "predict_action" | "ping" | "reset", "request_id": str,
               "payload": {"examples": [{"image": [HxWx3 uint8 | float in [0, 1], ...], "lang": str,
                                         "state": (S,) | (1, S)}, ...],
                           "unnorm_key": ..., "do_sample": ..., ...}}
              (a dict without "payload" is the payload itself, as StarVLA's LIBERO client sends it; "type"
              defaults to "infer", "request_id" to "default")
    reply     {"status": "ok", "ok": True, "type": "inference_result", "request_id": ...,
               "data": {"actions": float32 (B, H, A), "start_steps": [...], "session_ids": [...],
                        "server_timing": {"infer_ms"}}}
    ping      {"status": "ok", "ok": True, "type": "ping", "request_id": ...}
    reset     {"status": "ok", "ok": True, "type": "reset", "request_id": ...}  (our addition: fresh histories)
    error     {"status": "error", "ok": False, "type": "inference_result" | "unknown", "request_id": ...,
               "error": {"message", "code", "field", "expected", "got", "request_id", "session_id"}}

A bad request gets the error reply and the connection stays open (StarVLA's behaviour); a frame that is not
msgpack at all gets a text frame with the typed error and close 1011 (StarVLA sends its traceback there).
Example i's images are read in `image_views` order (default: the model's main views, then its wrist views, i.e.
LIBERO's [agentview, wrist] and RoboTwin's [head, left, right]). Each example index has its own engine session
(created on first use, closed with the connection), so a batch of B parallel environments keeps B separate wrist
histories; every request is each session's next step. Per-request model kwargs (`unnorm_key`, `do_sample`,
`use_ddim`, `num_ddim_steps`, ...) are accepted and ignored: the server unnormalizes with its checkpoint's own
statistics. Health, readiness, metrics and the token work as in `openpi_ws` (`GET /healthz` etc. on this port;
StarVLA's client sends `Authorization: Api-Key <token>` when given `api_key=`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from w2vla_client import errors
from w2vla_client.types import Observation

from .auth import as_typed_error, error_dict
from .openpi_ws import (
    DEFAULT_MAX_MESSAGE_BYTES,
    WsHandle,
    close_session_quietly,
    close_with_error,
    http_probe,
    image_of,
    packer,
    state_of,
    text_of,
    unpackb,
)

try:
    from websockets.exceptions import ConnectionClosed
except ImportError as _e:  # pragma: no cover
    raise ImportError("the StarVLA transport needs websockets and msgpack: pip install websockets msgpack") from _e

log = logging.getLogger("w2vla_server.starvla")

_RESERVED_MSG = ("type", "request_id")


def _bad(field: str, expected: str, got: str) -> errors.InvalidObservationError:
    return errors.InvalidObservationError(f"{field}: expected {expected}, got {got}", field=field,
                                          expected=expected, got=got)


def handshake_metadata(engine, image_views: Sequence[str]) -> dict:
    md = engine.metadata
    return {
        "env": "w2vla_policy_server",
        "ckpt_path": md.model_id,
        "action_chunk_size": int(md.action_horizon),
        "available_unnorm_keys": [],  # the server unnormalizes with its checkpoint's statistics
        "default_unnorm_key": None,
        "training_data_mix": None,
        "training_obs_image_size": [int(md.image_size), int(md.image_size)],
        "eval_image_contract": (f"Send example['image'] as a list of {len(image_views)} HxWx3 images in the order "
                                f"{list(image_views)}; the server does not reorder camera views."),
        "accepted_transport_image_formats": ["uint8_0_255", "float32_0_1"],
        "action_keys": [],
        "state_keys": [],
        "model_action_dim": int(md.action_dim),
        "model_state_dim": int(md.state_dim),
        "image_views": list(image_views),
        "control_hz": float(md.control_hz),
        "server": "w2vla",
        "model_id": md.model_id,
    }


def example_observation(ex: Any, i: int, image_views: Sequence[str], session_id: str, step: int) -> Observation:
    f = f"examples[{i}]"
    if not isinstance(ex, Mapping):
        raise _bad(f, 'a map {"image": [...], "lang": str, "state"?}', type(ex).__name__)
    imgs = ex.get("image")
    if isinstance(imgs, np.ndarray) and imgs.ndim == 4:
        imgs = list(imgs)
    elif isinstance(imgs, np.ndarray) and imgs.ndim == 3:
        imgs = [imgs]
    if isinstance(imgs, Mapping):  # our extension: {view: image}
        images = {str(k): image_of(v, f"{f}.image[{k!r}]") for k, v in imgs.items()}
    else:
        if not isinstance(imgs, (list, tuple)):
            raise _bad(f"{f}.image", f"a list of {len(image_views)} images ordered {list(image_views)}",
                       type(imgs).__name__ if imgs is not None else "nothing")
        if len(imgs) != len(image_views):
            raise _bad(f"{f}.image", f"{len(image_views)} images ordered {list(image_views)}", f"{len(imgs)} images")
        images = {v: image_of(im, f"{f}.image[{j}]") for j, (v, im) in enumerate(zip(image_views, imgs, strict=True))}
    state = ex.get("state")
    return Observation(images=images, instruction=text_of(ex.get("lang", ""), f"{f}.lang"),
                       state=None if state is None else state_of(state, f"{f}.state"), session_id=session_id,
                       step=step, timestamp=time.time())


def _field_in_example(err: errors.W2VLAError, i: int, image_views: Sequence[str]) -> errors.W2VLAError:
    """Engine errors name our fields (`images['wrist']`); say which example and image index that was."""
    if isinstance(err, errors.InvalidObservationError) and err.field and not err.field.startswith("examples["):
        where = err.field
        for j, v in enumerate(image_views):
            if err.field == f"images[{v!r}]":
                where = f"image[{j}] ({err.field})"
        err.field = f"examples[{i}].{where}"
        err.message = f"examples[{i}]: {err.message}"
    return err


def serve_starvla(engine, host: str = "127.0.0.1", port: int = 10093, token: str | None = None, *,
                  image_views: Sequence[str] | None = None,
                  max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES) -> WsHandle:
    """Serve `engine` in StarVLA's websocket dialect on its own thread; returns once listening (port 0 picks
    one). `image_views`: which view each position of `example["image"]` is (default main views + wrist views)."""
    md = engine.metadata
    views = tuple(image_views) if image_views is not None else tuple(md.main_views) + tuple(md.wrist_views)
    handle = WsHandle("starvla", host)

    async def process_request(conn, request):
        return http_probe(engine, token, handle, conn, request)

    async def handler(conn) -> None:
        pk = packer()
        sessions: list[list] = []  # per example index: [session_id, next step]
        log.info("starvla: %s connected", conn.remote_address)

        def session_for(i: int) -> list:
            while len(sessions) <= i:
                s = engine.create_session("")  # a quick locked dict update, no inference
                sessions.append([s.session_id, s.next_step])
            return sessions[i]

        async def infer(req_id: str, msg: Mapping) -> dict:
            payload = msg.get("payload")
            if not isinstance(payload, Mapping):
                payload = {k: v for k, v in msg.items() if k not in _RESERVED_MSG}
            examples = payload.get("examples")
            if not isinstance(examples, (list, tuple)) or not examples:
                raise _bad("payload.examples", "a non-empty list of examples",
                           type(examples).__name__ if examples is not None else "nothing")
            slots = [session_for(i) for i in range(len(examples))]
            obs = [example_observation(ex, i, views, s[0], s[1])
                   for i, (ex, s) in enumerate(zip(examples, slots, strict=True))]
            t0 = time.perf_counter()
            results = await asyncio.gather(*(engine.act_async(o) for o in obs), return_exceptions=True)
            infer_ms = (time.perf_counter() - t0) * 1e3
            for s, r in zip(slots, results, strict=True):
                if not isinstance(r, BaseException):
                    s[1] += 1
            for i, r in enumerate(results):
                if isinstance(r, BaseException):
                    raise _field_in_example(as_typed_error(r, log, context="starvla infer"), i, views)
            actions = np.stack([np.asarray(r.actions, dtype=np.float32) for r in results])
            return {"status": "ok", "ok": True, "type": "inference_result", "request_id": req_id,
                    "data": {"actions": actions, "start_steps": [int(r.start_step) for r in results],
                             "session_ids": [s[0] for s in slots], "server_timing": {"infer_ms": infer_ms}}}

        try:
            await conn.send(pk.pack(handshake_metadata(engine, views)))
            while True:
                try:
                    raw = await conn.recv()
                except ConnectionClosed:
                    break
                handle.inflight += 1
                try:
                    if isinstance(raw, str):
                        raise _bad("message", "a binary msgpack frame", "a text frame")
                    msg = unpackb(raw)
                    if not isinstance(msg, Mapping):
                        raise _bad("message", "a msgpack map", type(msg).__name__)
                except Exception as e:  # noqa: BLE001 - not even a message: text frame + close 1011
                    handle.inflight -= 1
                    err = as_typed_error(e, log, context="starvla decode")
                    log.info("starvla: %s -> %s: %s", conn.remote_address, err.code, err)
                    await close_with_error(conn, err)
                    break
                req_id = msg.get("request_id", "default")
                if not isinstance(req_id, (str, int)):
                    req_id = str(req_id)
                mtype = msg.get("type", "infer")
                try:
                    if handle.draining:
                        raise errors.ServerUnavailableError("server is shutting down", field="server",
                                                            expected="serving", got="draining")
                    if mtype == "ping":
                        reply = {"status": "ok", "ok": True, "type": "ping", "request_id": req_id}
                    elif mtype == "reset":
                        for s in sessions:
                            engine.reset_session(s[0])
                            s[1] = 0
                        reply = {"status": "ok", "ok": True, "type": "reset", "request_id": req_id}
                    elif mtype in ("infer", "predict_action"):
                        reply = await infer(req_id, msg)
                    else:
                        err = _bad("type", '"infer", "predict_action", "ping" or "reset"', repr(mtype)[:60])
                        err.message = f"Unsupported message type {mtype!r}"
                        reply = {"status": "error", "ok": False, "type": "unknown", "request_id": req_id,
                                 "error": error_dict(as_typed_error(err, log))}
                except Exception as e:  # noqa: BLE001 - every failure becomes one typed error reply
                    err = as_typed_error(e, log, context="starvla infer")
                    log.info("starvla: %s -> %s: %s", conn.remote_address, err.code, err)
                    reply = {"status": "error", "ok": False, "type": "inference_result", "request_id": req_id,
                             "error": error_dict(err)}
                finally:
                    handle.inflight -= 1
                try:
                    await conn.send(pk.pack(reply))
                except ConnectionClosed:
                    log.info("starvla: %s left before its reply", conn.remote_address)
                    break
        finally:
            for s in sessions:
                await close_session_quietly(engine, s[0])
            log.info("starvla: %s closed (%d sessions)", conn.remote_address, len(sessions))

    handle.start(port, handler, process_request, max_message_bytes)
    log.debug("StarVLA websocket listening on %s", handle.url)
    return handle


__all__ = ["example_observation", "handshake_metadata", "serve_starvla"]
