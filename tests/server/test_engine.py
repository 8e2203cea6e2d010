"""The engine in process: staged path == predict_chunk, preprocessing and normalization, stateless == session mode,
batching, bounded queue, deadlines, drain, failures, metrics, asyncio bridge."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import threading
import time

import numpy as np
import pytest
import torch

from w2vla_client.errors import (
    DeadlineExceededError,
    InferenceError,
    InvalidObservationError,
    ResourceExhaustedError,
    ServerUnavailableError,
    SessionError,
)
from w2vla_core.batch import random_batch
from w2vla_core.checkpoint import load_checkpoint
from w2vla_core.data.history import clip_indices
from w2vla_server.config import ServerConfig
from w2vla_server.engine import Engine, request_noise, request_seed
from w2vla_server.testing import make_observation, reference_chunk, tiny_checkpoint, tiny_model


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return load_checkpoint(tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", seed=1))


@pytest.fixture(scope="module")
def engine(ckpt):
    eng = Engine(ckpt, ServerConfig(seed=11, max_batch=4, max_wait_ms=30)).start()
    yield eng
    eng.close()


def test_staged_path_equals_predict_chunk(engine):
    model = engine.model
    b = random_batch(model.cfg, 3, training=False, seed=5)
    b = dataclasses.replace(b, instructions=["pick", "place the red cube into the bin now", "open it"])
    noise = torch.randn(3, 8, 4, generator=torch.Generator().manual_seed(0))
    staged, times = engine.infer_staged(b, noise=noise)
    assert torch.equal(staged, model.predict_chunk(b, noise=noise))
    staged_g, _ = engine.infer_staged(b, generator=torch.Generator().manual_seed(4), num_steps=2)
    assert torch.equal(staged_g, model.predict_chunk(b, generator=torch.Generator().manual_seed(4), num_steps=2))
    assert (
        times.batch_size == 3
        and min(times.vlm_ms, times.wrist_encoder_ms, times.predictor_adapter_ms, times.action_head_ms) > 0
    )


def test_act_matches_in_process_reference_with_normalization(engine, ckpt):
    md = engine.metadata
    sid = engine.create_session().session_id
    obs = [make_observation(md, sid, t, seed=100 + t, size=48) for t in range(3)]  # 48 px: resized on the server
    for o in obs:
        chunk = engine.act(o)
    assert chunk.start_step == 2 and chunk.session_id == sid and chunk.request_id
    np.testing.assert_allclose(chunk.actions, reference_chunk(engine, obs), atol=1e-4)
    assert chunk.actions.dtype == np.float32 and chunk.actions.shape == (md.action_horizon, md.action_dim)


def test_stateless_mode_equals_session_mode(engine):
    md = engine.metadata
    sid = engine.create_session().session_id
    obs = [make_observation(md, sid, t, seed=200 + t) for t in range(3)]
    for o in obs:
        chunk = engine.act(o)
    idx = clip_indices(2, md.history_len, md.history_stride, 0, 2)
    hist = {v: np.stack([obs[i].images[v] for i in idx]) for v in md.wrist_views}
    st = dataclasses.replace(obs[2], session_id="", stateless=True, wrist_history=hist)
    # seeds derive from (seed, session, step): the stateless reply uses session "", so compare with fixed noise
    a = engine.infer_staged(
        engine.preprocessor.collate(
            [(engine.preprocessor.prepare(st), engine.preprocessor.prepare(st).wrist_history)], "cpu"
        ),
        noise=request_noise(request_seed(11, sid, 2), 8, 4)[None],
    )[0]
    np.testing.assert_allclose(engine.action_norm.unnormalize(a[0].numpy()), chunk.actions, atol=1e-4)
    assert engine.act(st).session_id == ""  # and the engine serves it
    with pytest.raises(InvalidObservationError) as ei:
        engine.act(dataclasses.replace(st, wrist_history={v: h[:3] for v, h in hist.items()}))
    assert ei.value.field == "wrist_history['wrist']" and "(8, H, W, 3)" in ei.value.expected


def _obs(md, sid="", **kw):
    return dataclasses.replace(make_observation(md, sid, 0), **kw)


@pytest.mark.parametrize(
    "change, field, got",
    [
        (lambda o: {"images": {**o.images, "main": o.images["main"].astype(np.float32)}}, "images['main']", "float32"),
        (lambda o: {"images": {**o.images, "main": np.zeros((64, 64, 4), np.uint8)}}, "images['main']", "(64, 64, 4)"),
        (lambda o: {"images": {**o.images, "main": np.zeros((64, 64), np.uint8)}}, "images['main']", "(64, 64)"),
        (
            lambda o: {"images": {**o.images, "main": np.zeros((5000, 4, 3), np.uint8)}},
            "images['main']",
            "(5000, 4, 3)",
        ),
        (lambda o: {"images": {"main": o.images["main"]}}, "images", "missing ['wrist']"),
        (lambda o: {"images": {**o.images, "top": o.images["main"]}}, "images", "unknown ['top']"),
        (lambda o: {"state": np.array([0, np.nan, 0, 0], np.float32)}, "state", "NaN/Inf at index [1]"),
        (lambda o: {"state": np.array([0, 0, np.inf, 0], np.float32)}, "state", "NaN/Inf at index [2]"),
        (lambda o: {"state": np.zeros(3, np.float32)}, "state", "(3,)"),
        (lambda o: {"state": np.zeros(4, np.int64)}, "state", "int64"),
        (lambda o: {"state": None}, "state", "None"),
        (lambda o: {"instruction": "x" * 3000}, "instruction", "3000 bytes"),
        (lambda o: {"instruction": "bad \udcff"}, "instruction", "U+DCFF"),
        (lambda o: {"instruction": b"\xff\xfe"}, "instruction", "0xff"),
        (lambda o: {"session_id": ""}, "session_id", "''"),
        (lambda o: {"step": -1}, "step", "-1"),
    ],
)
def test_bad_observations_name_field_expected_got(engine, change, field, got):
    md = engine.metadata
    sid = engine.create_session().session_id
    o = _obs(md, sid)
    bad = dataclasses.replace(o, **change(o))
    with pytest.raises(InvalidObservationError) as ei:
        engine.act(bad)
    e = ei.value
    assert e.code == "INVALID_ARGUMENT" and e.field == field and got in e.got and e.expected, e.__dict__
    assert e.request_id
    assert engine.act(o).start_step == 0  # the session was not touched: step 0 is still next


def test_unknown_session_and_step_order(engine):
    md = engine.metadata
    with pytest.raises(SessionError) as ei:
        engine.act(_obs(md, "no-such-session"))
    assert ei.value.code == "NOT_FOUND" and ei.value.session_id == "no-such-session"
    sid = engine.create_session().session_id
    engine.act(_obs(md, sid))
    with pytest.raises(SessionError) as ei:
        engine.act(_obs(md, sid))  # duplicate step 0
    assert ei.value.code == "FAILED_PRECONDITION"
    engine.reset_session(sid)
    assert engine.act(_obs(md, sid)).start_step == 0
    engine.close_session(sid)
    with pytest.raises(SessionError, match="closed"):
        engine.act(_obs(md, sid))


def test_batching_across_sessions(engine, ckpt):
    md = engine.metadata
    n = 8
    sids = [engine.create_session().session_id for _ in range(n)]
    obs = {
        s: [make_observation(md, s, t, seed=1000 * k + t, instruction=f"task {'x ' * k}") for t in range(3)]
        for k, s in enumerate(sids)
    }
    out: dict[str, list] = {s: [] for s in sids}
    barrier = threading.Barrier(n)

    def run(s: str) -> None:
        for o in obs[s]:
            barrier.wait()
            out[s].append(engine.act(o))

    threads = [threading.Thread(target=run, args=(s,)) for s in sids]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    sizes = [c.timings.batch_size for s in sids for c in out[s]]
    assert max(sizes) > 1 and max(sizes) <= 4, sizes
    for s in sids:
        np.testing.assert_allclose(out[s][-1].actions, reference_chunk(engine, obs[s]), atol=1e-4)
    t = out[sids[0]][-1].timings
    assert t.total_ms >= t.vlm_ms + t.action_head_ms and t.queue_ms >= 0


def test_bounded_queue_refuses_without_touching_the_session(ckpt):
    eng = Engine(ckpt, ServerConfig(max_batch=1, max_queue=2, max_wait_ms=0, warmup=False)).start()
    try:
        md = eng.metadata
        sids = [eng.create_session().session_id for _ in range(12)]
        futs, refused = [], []
        for s in sids:
            try:
                futs.append(eng.submit(make_observation(md, s, 0)))
            except ResourceExhaustedError as e:
                assert e.field == "queue" and e.code == "RESOURCE_EXHAUSTED"
                refused.append(s)
        assert refused and futs
        for f in futs:
            eng.result(f)
        for s in refused:  # the refused step was not consumed
            assert eng.act(make_observation(md, s, 0)).start_step == 0
    finally:
        eng.close()


def test_deadline_drain_and_unavailable(ckpt):
    eng = Engine(ckpt, ServerConfig(max_batch=8, max_wait_ms=400, warmup=False))
    md = eng.metadata
    with pytest.raises(ServerUnavailableError, match="not started"):
        eng.act(_obs(md, "x"))
    eng.start()
    a, b = eng.create_session().session_id, eng.create_session().session_id
    eng.act(_obs(md, b))  # b is now an active session, so a's request waits up to 400 ms for it
    with pytest.raises(DeadlineExceededError) as ei:
        eng.act(_obs(md, a), timeout_s=0.05)  # cancelled while queued
    assert ei.value.code == "DEADLINE_EXCEEDED" and ei.value.request_id
    assert "w2vla_requests_cancelled_total 1" in eng.metrics_text()
    fut = eng.submit(dataclasses.replace(_obs(md, b), step=1))
    t0 = time.perf_counter()
    eng.close()  # drains: the queued request still completes
    assert eng.result(fut).start_step == 1 and time.perf_counter() - t0 < 5
    with pytest.raises(ServerUnavailableError, match="shut"):
        eng.act(dataclasses.replace(_obs(md, a), step=1))
    assert not eng.ready


def test_act_async_bridges_to_the_worker(engine):
    md = engine.metadata
    sids = [engine.create_session().session_id for _ in range(3)]

    async def main():
        loop_thread = threading.get_ident()
        chunks = await asyncio.gather(*(engine.act_async(make_observation(md, s, 0)) for s in sids))
        assert threading.get_ident() == loop_thread
        return chunks

    chunks = asyncio.run(main())
    assert [c.session_id for c in chunks] == sids


def test_act_async_deadline_and_a_caller_that_goes_away(ckpt):
    eng = Engine(ckpt, ServerConfig(max_batch=8, max_wait_ms=400, warmup=False)).start()
    try:
        md = eng.metadata
        a, b, c = (eng.create_session().session_id for _ in range(3))
        eng.act(_obs(md, b))  # b is active: requests of a and c wait up to 400 ms for batch-mates

        async def main():
            with pytest.raises(DeadlineExceededError) as ei:
                await eng.act_async(_obs(md, a), timeout_s=0.05)
            assert ei.value.field == "timeout" and ei.value.request_id
            task = asyncio.ensure_future(eng.act_async(_obs(md, c)))
            await asyncio.sleep(0.05)
            task.cancel()  # e.g. the websocket closed
            with pytest.raises(asyncio.CancelledError):
                await task
            # the loop stays usable and the engine answers the next request
            return await eng.act_async(dataclasses.replace(_obs(md, b), step=1))

        assert asyncio.run(main()).start_step == 1
        assert "w2vla_requests_cancelled_total 2" in eng.metrics_text()  # neither queued request ran
    finally:
        eng.close()


class Exploding(torch.nn.Module):
    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.armed = False

    def forward(self, *args):
        if self.armed:
            raise RuntimeError("boom: a secret internal detail")
        return self.inner(*args)


def test_internal_errors_are_typed_and_logged_with_request_id(caplog):
    model = tiny_model(0)
    model.adapter = Exploding(model.adapter)
    eng = Engine(model, ServerConfig(max_wait_ms=0)).start()
    try:
        md = eng.metadata
        sid = eng.create_session().session_id
        model.adapter.armed = True
        with caplog.at_level(logging.ERROR, logger="w2vla_server.engine"), pytest.raises(InferenceError) as ei:
            eng.act(make_observation(md, sid, 0))
        e = ei.value
        assert e.code == "INTERNAL" and e.request_id and "boom" not in str(e)
        assert e.request_id in caplog.text and "boom" in caplog.text  # the traceback stays in the log
        model.adapter.armed = False
        assert eng.act(make_observation(md, sid, 1)).start_step == 1  # still serving, history intact
        assert 'w2vla_errors_total{code="INTERNAL"} 1' in eng.metrics_text()
    finally:
        eng.close()


def test_failed_warmup_refuses_requests():
    model = tiny_model(0)
    model.adapter = Exploding(model.adapter)
    model.adapter.armed = True
    eng = Engine(model, ServerConfig()).start(wait=True, timeout=30)
    assert eng.state == "failed" and not eng.ready
    with pytest.raises(ServerUnavailableError, match="warm up"):
        eng.create_session()
    eng.close()


def test_metrics_text(engine):
    text = engine.metrics_text()
    for needle in (
        "w2vla_requests_total",
        'w2vla_errors_total{code="INVALID_ARGUMENT"}',
        'w2vla_request_latency_seconds_bucket{le="+Inf"}',
        "w2vla_batch_size_count",
        "w2vla_sessions ",
        'w2vla_stage_seconds_total{stage="vlm"}',
        "w2vla_ready 1",
    ):
        assert needle in text, needle


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="max_batch"):
        ServerConfig(max_batch=0)
    with pytest.raises(ValueError, match="grpc_port"):
        ServerConfig(grpc_port=70000)
    with pytest.raises(ValueError, match="rtc_schedule"):
        ServerConfig(rtc_schedule="cosine")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device"):
            Engine(tiny_model(0), ServerConfig(device="cuda:0"))


def test_observe_only_extends_history_without_inference(engine):
    md = engine.metadata
    sid = engine.create_session().session_id
    obs = [make_observation(md, sid, t, seed=300 + t) for t in range(5)]
    for o in obs[:-1]:
        r = engine.act(dataclasses.replace(o, observe_only=True))
        assert r.actions.shape == (0, md.action_dim) and r.start_step == o.step and r.timings.batch_size == 0
    chunk = engine.act(obs[-1])
    # The chunk at step 4 sees the frames of steps 0..3 that were only observed: the same as acting every step.
    np.testing.assert_allclose(chunk.actions, reference_chunk(engine, obs), atol=1e-4)
    with pytest.raises(SessionError):  # observe-only steps keep the ordering rules (step 4 is done)
        engine.act(dataclasses.replace(obs[-1], observe_only=True))
    with pytest.raises(InvalidObservationError, match="observe_only"):
        engine.act(dataclasses.replace(make_observation(md, "", 0, stateless=True), observe_only=True))


def test_chunk_future_wait_done_wakes_on_every_way_of_finishing():
    from w2vla_server.engine.core import _ChunkFuture

    f = _ChunkFuture("r", "s")
    t0 = time.perf_counter()
    assert not f.wait_done(0.05) and time.perf_counter() - t0 >= 0.04  # pending: times out
    threading.Timer(0.05, f.set_result, args=("chunk",)).start()
    assert f.wait_done(5.0) and f.result(0) == "chunk"
    assert f.wait_done(0)  # stays done for any later waiter
    g = _ChunkFuture("r", "s")
    g.set_exception(ValueError("x"))
    assert g.wait_done(0) and isinstance(g.exception(0), ValueError)
    h = _ChunkFuture("r", "s")
    assert h.cancel() and h.wait_done(0)


def test_noise_scale_zero_gives_the_same_chunk_for_the_same_observation(ckpt):
    assert ckpt.model.cfg.action_head.inference_noise_scale == 1.0

    def two_sessions(cfg: ServerConfig) -> tuple[Engine, list[np.ndarray]]:
        eng = Engine(ckpt, cfg).start()  # no seed: fresh noise for every request
        try:
            md, out = eng.metadata, []
            for _ in range(2):
                sid = eng.create_session().session_id
                for t in range(2):
                    chunk = eng.act(dataclasses.replace(make_observation(md, sid, t, seed=300 + t), session_id=sid))
                out.append(chunk.actions)
            return eng, out
        finally:
            eng.close()

    eng, (a, b) = two_sessions(ServerConfig(max_batch=1))
    assert eng.noise_scale == 1.0 and not np.array_equal(a, b)  # the checkpoint's scale: fresh noise, new chunk
    eng, (a, b) = two_sessions(ServerConfig(max_batch=1, noise_scale=0.0))
    assert eng.noise_scale == 0.0
    np.testing.assert_array_equal(a, b)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="noise_scale"):
            ServerConfig(noise_scale=bad)
