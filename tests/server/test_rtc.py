"""Real-Time Chunking: the soft mask and guidance weight of the RTC paper (Black, Galliker,
Levine 2025, arXiv 2506.07339), exact VJP vs Jacobian-free guidance,
and its effect on the tiny model, in process and through the engine."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from w2vla_client.errors import InvalidObservationError, StepOrderError
from w2vla_client.types import RTC_MODES, RTCRequest
from w2vla_core.action_head import rtc
from w2vla_core.batch import random_batch
from w2vla_server.config import ServerConfig
from w2vla_server.engine import Engine
from w2vla_server.testing import make_observation, tiny_model


def test_the_wire_modes_are_the_engines_modes():
    # the server validates RTCRequest.mode against the client's list and dispatches on the core's
    assert sorted(RTC_MODES) == sorted(rtc.MODES)


def test_worked_example_linear_mask():
    w = rtc.prefix_weights(10, delay=2, executed=4, schedule="linear")
    np.testing.assert_allclose(w.numpy(), [1, 1, 4 / 5, 3 / 5, 2 / 5, 1 / 5, 0, 0, 0, 0], atol=1e-6)


def test_other_schedules_and_clipping():
    c = np.array([4 / 5, 3 / 5, 2 / 5, 1 / 5])
    exp = rtc.prefix_weights(10, 2, 4, "exp").numpy()
    np.testing.assert_allclose(exp, [1, 1, *(c * np.expm1(c) / (math.e - 1)), 0, 0, 0, 0], atol=1e-6)
    assert rtc.prefix_weights(10, 2, 4, "ones").tolist() == [1] * 6 + [0] * 4
    assert rtc.prefix_weights(10, 2, 4, "zeros").tolist() == [1, 1] + [0] * 8
    # H - s < d: the frozen prefix is clipped down to the end of the old plan
    assert rtc.prefix_weights(8, 5, 6, "exp").tolist() == [1, 1] + [0] * 6
    assert rtc.prefix_weights(8, 0, 0, "linear").tolist()[0] == pytest.approx(8 / 9)
    with pytest.raises(ValueError):
        rtc.prefix_weights(8, 2, 2, "cosine")


def test_guidance_weight_formula():
    assert rtc.guidance_weight(0.0, 5.0) == 5.0  # infinite at tau = 0, clipped to beta
    for tau in (0.25, 0.5, 0.75):
        r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
        assert rtc.guidance_weight(tau, 1e9) == pytest.approx((1 - tau) / (tau * r2))
    assert rtc.guidance_weight(0.5, 5.0) == pytest.approx(2.0)
    assert rtc.guidance_weight(0.25, 1.0) == 1.0


def test_shift_chunk_pads_with_zeros():
    prev = np.arange(12, dtype=np.float32).reshape(6, 2)
    y = rtc.shift_chunk(prev, 4).numpy()
    np.testing.assert_array_equal(y[:2], prev[4:])
    assert (y[2:] == 0).all()


class LinearHead:
    """velocity(x) = x @ M: the exact guidance is g = err @ (I + (1 - tau) M)^T, the free one g = err."""

    def __init__(self, m: torch.Tensor) -> None:
        self.m = m
        self.cfg = SimpleNamespace(num_timestep_buckets=1000)

    def velocity(self, x, bucket, context, mask, state=None):
        return x @ self.m


def test_vjp_is_the_exact_vector_jacobian_product_and_free_mode_drops_it():
    g = torch.Generator().manual_seed(0)
    h, a = 6, 3
    m = torch.randn(a, a, generator=g)
    head = LinearHead(m)
    x0 = torch.randn(1, h, a, generator=g)
    y = torch.randn(1, h, a, generator=g)
    w = rtc.prefix_weights(h, 2, 2, "exp")[None]
    ctx = torch.zeros(1, 1, 1)
    beta = 3.0
    for mode in ("vjp", "jacobian_free"):
        out = rtc.guided_sample(head, ctx, None, None, x0, w, y, [beta], num_steps=1, mode=mode)
        v = x0 @ m
        err = w[..., None] * (y - (x0 + v))  # tau = 0
        grad = err @ (torch.eye(a) + m).T if mode == "vjp" else err
        torch.testing.assert_close(out, x0 + (v + beta * grad), rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def encoded():
    model = tiny_model(0)
    b = random_batch(model.cfg, 1, training=False, seed=3)
    with torch.no_grad():
        enc = model.encode(b)
    return model, b, enc


def test_off_equals_plain_sampling(encoded):
    model, b, enc = encoded
    noise = torch.randn(1, 8, 4, generator=torch.Generator().manual_seed(1))
    plain = model.action_head.sample(enc.context, enc.context_mask, state=b.state, noise=noise)
    w, y = torch.ones(1, 8), torch.zeros(1, 8, 4)
    off = rtc.guided_sample(
        model.action_head, enc.context, enc.context_mask, b.state, noise, w, y, [5.0], num_steps=4, mode="off"
    )
    assert torch.equal(off, plain)


@pytest.mark.parametrize("mode", ["vjp", "jacobian_free"])
def test_guidance_pulls_the_frozen_prefix_onto_the_previous_plan(encoded, mode):
    model, b, enc = encoded
    head = model.action_head
    g = torch.Generator().manual_seed(2)
    n1, n2 = torch.randn(1, 8, 4, generator=g), torch.randn(1, 8, 4, generator=g)
    prev = head.sample(enc.context, enc.context_mask, state=b.state, noise=n1)
    d, s = 2, 3
    y = rtc.shift_chunk(prev[0], s)[None]
    w = rtc.prefix_weights(8, d, s, "exp")[None]
    plain = head.sample(enc.context, enc.context_mask, state=b.state, noise=n2)
    guided = rtc.guided_sample(head, enc.context, enc.context_mask, b.state, n2, w, y, [5.0], num_steps=4, mode=mode)
    far = float((plain[0, :d] - y[0, :d]).norm())
    near = float((guided[0, :d] - y[0, :d]).norm())
    assert near < 0.1 * far, (near, far)


def test_engine_rtc_end_to_end():
    eng = Engine(tiny_model(0), ServerConfig(seed=7, max_wait_ms=0)).start()
    try:
        md = eng.metadata
        sid = eng.create_session().session_id
        c0 = eng.act(make_observation(md, sid, 0))
        # a wrong reference is refused before the frame is pushed
        bad = RTCRequest(delay_steps=2, executed_steps=3, prev_chunk_start_step=5)
        with pytest.raises(StepOrderError) as ei:
            eng.act(make_observation(md, sid, 1, rtc=bad))
        assert ei.value.field == "rtc.prev_chunk_start_step" and ei.value.expected == "0"
        with pytest.raises(InvalidObservationError) as ei:
            eng.act(make_observation(md, sid, 1, rtc=RTCRequest(2, 3, 0, mode="magic")))
        assert ei.value.field == "rtc.mode"
        with pytest.raises(InvalidObservationError) as ei:
            eng.act(make_observation(md, sid, 1, rtc=RTCRequest(99, 3, 0)))
        assert ei.value.field == "rtc.delay_steps"
        d, s = 2, 3
        guided = eng.act(make_observation(md, sid, 1, rtc=RTCRequest(d, s, 0)))
        # the same request without guidance on a twin session gives the plain chunk
        twin = eng.create_session().session_id
        eng.act(make_observation(md, twin, 0))
        plain = eng.act(make_observation(md, twin, 1))
        rest = c0.actions[s : s + d]
        assert np.linalg.norm(guided.actions[:d] - rest) < 0.2 * np.linalg.norm(plain.actions[:d] - rest)
        # the guided chunk is the session's new reference
        again = eng.act(make_observation(md, sid, 2, rtc=RTCRequest(1, 1, 1, mode="jacobian_free")))
        assert again.start_step == 2
    finally:
        eng.close()


def test_engine_prefix_mode_starts_the_new_chunk_with_the_committed_actions():
    eng = Engine(tiny_model(0), ServerConfig(seed=7, max_wait_ms=0)).start()
    try:
        md = eng.metadata
        sid = eng.create_session().session_id
        c0 = eng.act(make_observation(md, sid, 0))
        d, s = 3, 2
        c1 = eng.act(make_observation(md, sid, 1, rtc=RTCRequest(d, s, 0, mode="prefix")))
        # the d actions the robot plays from the old chunk during the round trip lead the new one, unchanged
        np.testing.assert_allclose(c1.actions[:d], c0.actions[s : s + d], rtol=1e-5, atol=1e-5)
    finally:
        eng.close()
