"""The controller under a round trip that eats most of a chunk, on a simulated clock (deterministic: no wall time).

An in-process fake policy and a one-dimensional "robot" stand in for the simulator. The robot's position is the
sum of the rate actions (dim 0, a displacement per policy step) it was sent. A chunk computed from an observation
at position x0 plans, for its action i, dx_i = 1 and "where the robot is when action i is due" abs_i = x0 + i
(dim 1, a linear dim) and a gripper (dim 2). So at every tick the abs dim it sends must equal the robot's real
position:

* a new chunk played from its arrival instead of from the index its delay consumed sends abs too small by the
  delay;
* a slowed-down chunk whose rate is not scaled by the speed overshoots (the robot runs ahead of abs);
* a hold that lets playback run on (the next chunk entered past the actions the held robot never executed), or
  one that repeats the last rate (the held robot drifts), breaks it too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from w2vla_client.controller import RealtimeController, SimClock
from w2vla_client.types import ActionChunk

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_controller import HZ, metadata  # noqa: E402

H = 8  # the bundled checkpoint's horizon


class SimPolicy:
    """Answers `latency(i)` policy steps of simulated time after the observation (the first call at once)."""

    def __init__(self, clock: SimClock, latency=lambda i: 3, horizon: int = H):
        self.clock = clock
        self.latency = latency
        self.horizon = horizon
        self.metadata = metadata(horizon)
        self.calls: list[dict] = []

    def act(self, obs) -> ActionChunk:
        t_obs = self.clock.now()
        state = obs["state"] if isinstance(obs, dict) else obs.state
        x0 = float(np.asarray(state)[0])
        i = len(self.calls)
        lat = 0 if i == 0 else int(self.latency(i))
        self.calls.append(dict(t_obs=t_obs, x0=x0, lat=lat, rtc=getattr(obs, "rtc", None)))
        k = np.arange(self.horizon, dtype=np.float64)
        grip = ((x0 + k) // 5 % 2).astype(np.float64)
        actions = np.stack([np.ones(self.horizon), x0 + k, grip], -1).astype(np.float32)
        if lat:
            self.clock.sleep_until(t_obs + lat / HZ)
        return ActionChunk(actions=actions, start_step=i, request_id=f"r{i}")


class Robot:
    def __init__(self):
        self.x = 0.0

    def observe(self) -> dict:
        return {"images": {"main": np.zeros((8, 8, 3), np.uint8)}, "state": np.array([self.x]), "prompt": "go"}


def run(latency, ticks: int = 240, **kw):
    """Lockstep: tick i moves the clock, the request thread reacts, then the robot applies the tick's action."""
    clock = SimClock(HZ)
    robot = Robot()
    policy = SimPolicy(clock, latency)
    kw.setdefault("rate_dims", [0])
    kw.setdefault("step_dims", [2])
    kw.setdefault("request_margin_s", 1.0 / HZ)  # one step, as w2vla-eval sets it
    ctrl = RealtimeController(policy, control_hz=HZ, get_observation=robot.observe, clock=clock, **kw)
    sent, pos, speed = [], [], []
    try:
        ctrl.start(wait=False)
        assert ctrl.wait_for_first_chunk(10.0)
        clock.wait_idle()
        for i in range(ticks):
            if i:
                clock.advance(1)
            a = ctrl.action_at(clock.now())
            sent.append(np.array(a))
            pos.append(robot.x)
            speed.append(ctrl.stats().speed)
            robot.x += float(a[0])
    finally:
        clock.close()
        ctrl.stop()
    return ctrl.stats(), np.array(sent), np.array(pos), np.array(speed), policy


@pytest.mark.parametrize("lat", [1, 3, 4])
def test_a_new_chunk_plays_from_the_index_its_delay_consumed_and_never_runs_dry(lat):
    st, sent, pos, speed, policy = run(lambda i: lat, blend="none", min_speed=1.0)
    # requests went out early enough: not one tick without an action ahead (4 steps of delay is the limit of H=8)
    assert st.starved_ticks == 0 and st.chunks_received > 20, st
    assert np.all(speed == 1.0) and st.slowed_ticks == 0
    # the action played at every tick is the plan's action for that tick (abs == where the robot really is)
    np.testing.assert_allclose(sent[:, 1], pos, atol=1e-6)
    np.testing.assert_allclose(sent[:, 0], 1.0)
    assert st.delay_steps == lat  # the estimate is the charged delay


def test_a_chunk_placed_at_its_arrival_would_be_off_by_its_delay():
    """The invariant above is not vacuous: a chunk entered at index 0 on arrival sends abs `lat` steps behind."""
    st, sent, pos, _, policy = run(lambda i: 3, blend="none", min_speed=1.0)
    lagged = []
    for c in policy.calls[1:]:
        k = int(round((c["t_obs"]) * HZ)) + c["lat"]  # the arrival tick
        if k < len(pos):
            lagged.append(pos[k] - c["x0"])  # what index 0 on arrival would be off by
    assert lagged and min(lagged) == pytest.approx(3.0)


def test_crossfade_and_rtc_keep_the_plan_aligned():
    for blend in ("crossfade", "rtc"):
        st, sent, pos, _, policy = run(lambda i: 3, blend=blend, min_speed=1.0)
        assert st.starved_ticks == 0, (blend, st)
        np.testing.assert_allclose(sent[:, 1], pos, atol=1e-6)
        if blend == "rtc":
            rtc = [c["rtc"] for c in policy.calls[2:]]
            assert all(r is not None and r.delay_steps == 3 and 0 < r.executed_steps < H for r in rtc), rtc[:3]


def test_at_full_speed_a_delay_longer_than_half_a_chunk_starves_half_the_ticks():
    """7 steps of delay against 8-action chunks (80 ms at 80 Hz, H = 8): without slowing down the robot holds
    about half the ticks (the collapse `min_speed` removes). The hold pauses playback, so each chunk goes on from
    where the robot stopped (3.5 actions played, 3.5 held), and the held robot stands still (rate 0)."""
    st, sent, pos, speed, _ = run(lambda i: 7, blend="none", min_speed=1.0, resume_steps=0.0)
    assert 0.4 * len(sent) < st.starved_ticks < 0.6 * len(sent), st
    assert st.slowed_ticks == 0 and set(np.unique(speed)) == {0.0, 1.0}
    held = speed == 0.0
    np.testing.assert_allclose(sent[held, 0], 0.0)
    # played ticks are on the plan (a held tick repeats the abs of the last action, the robot one step past it)
    np.testing.assert_allclose(sent[~held, 1], pos[~held], atol=1e-6)


@pytest.mark.parametrize("blend", ["crossfade", "rtc", "none"])
def test_the_robot_slows_down_instead_of_starving_and_keeps_to_the_plan(blend):
    st, sent, pos, speed, policy = run(lambda i: 7, blend=blend, min_speed=0.25)
    assert st.starved_ticks == 0, st
    assert st.slowed_ticks > 0.9 * len(sent), st
    # sustainable speed for H = 8 and 7 steps of delay with a 1-step margin: 7 / (2 * 7 - 1 + 1) = 0.5
    assert speed[-100:].max() <= 0.5 + 1e-9 and st.min_speed_played >= 0.25
    assert speed[-100:].min() == pytest.approx(0.5)
    # time-stretched: the robot covers the plan's path at the slower speed, no faster (rates were scaled)
    if blend == "crossfade":  # its 2-step fade can outlast the old chunk (which then holds its last action)
        np.testing.assert_allclose(sent[:, 1], pos, atol=0.3)
    else:
        np.testing.assert_allclose(sent[:, 1], pos, atol=1e-6)
    assert np.all(sent[-100:, 0] <= 0.5 + 1e-9)
    # the gripper is a step dim: never scaled, never ramped
    assert set(np.unique(sent[:, 2])) <= {0.0, 1.0}
    if blend == "rtc":  # d and s count playback steps: at half speed 7 steps of delay consume 3.5 -> d = 4
        assert all(c["rtc"].delay_steps == 4 for c in policy.calls[3:]), [c["rtc"] for c in policy.calls[3:6]]


def test_a_reply_later_than_even_the_slowest_speed_covers_holds_still_then_resumes_on_the_plan():
    """2 steps of delay, then one reply after 30 steps: the robot slows to min_speed while the reply is overdue,
    then holds (rate 0, not the last rate replayed; playback paused), then resumes where it stopped."""
    st, sent, pos, speed, policy = run(
        lambda i: 30 if i == 6 else 2, ticks=400, blend="none", min_speed=0.25, resume_steps=0.0
    )
    assert st.starvation_events == 1 and st.starved_ticks > 5, st
    assert st.min_speed_played == pytest.approx(0.25)
    held = np.flatnonzero(speed == 0.0)  # paused ticks are the held ones
    assert len(held) == st.starved_ticks
    np.testing.assert_allclose(sent[held, 0], 0.0)  # held still
    assert np.all(np.diff(pos[held[0] : held[-1] + 2]) == 0.0)
    # on the plan on every played tick, before and after the hold (no step skipped, none replayed)
    played = speed > 0.0
    np.testing.assert_allclose(sent[played, 1], pos[played], atol=1e-6)
    # the spike is forgotten: back to full speed once the estimate has decayed
    assert speed[-20:].min() == 1.0 and st.stale_chunks == 0


def test_min_speed_is_checked():
    clock = SimClock(HZ)
    with pytest.raises(ValueError, match="min_speed"):
        RealtimeController(SimPolicy(clock), control_hz=HZ, clock=clock, min_speed=0.0)
    with pytest.raises(ValueError, match="rate_dims"):
        ctrl = RealtimeController(SimPolicy(clock), control_hz=HZ, clock=clock, rate_dims=[5])
        ctrl.action_at(0.0)
