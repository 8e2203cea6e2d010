"""Recovery from faults: a robot (W2VLAClient + RealtimeController) through `kill -9` of the server mid-episode, a
SIGTERM restart with live sessions and a 1 s network stall, against real `w2vla-serve` processes
(benchmarks/faults.py, one repetition each); and the controller's fault rules on an in-process policy.

What must hold in every scenario: every held tick sent the hold policy's action (the last action sent), the control
loop raised nothing, control resumed with a fresh chunk within 2 s of the server (or the network) being back, the
resume faded in (its largest tick-to-tick change is well below the gap between the held action and the new chunk),
and after a kill or a restart the session was re-created with its history starting over at step 0.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from w2vla_client.controller import RealtimeController
from w2vla_client.types import ActionChunk

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_controller import GRIPPER, HZ, TrajectoryPolicy, observe  # noqa: E402

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "faults.py"


def _bench():
    spec = importlib.util.spec_from_file_location("faults_bench", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["faults_bench"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def served():
    fb = _bench()
    with fb.ForkServer() as fs:
        port = fb.free_port()
        server = fs.start(port)
        server.wait_ready()
        state = {"server": server}
        yield fb, fs, port, state
        with contextlib.suppress(ProcessLookupError):
            state["server"].signal(9)


@pytest.mark.parametrize("scenario", ["kill9", "restart", "stall"])
def test_the_robot_holds_then_resumes_smoothly_after_a_fault(served, scenario):
    fb, fs, port, state = served
    outcomes, state["server"] = fb.run_scenario(fs, scenario, port, state["server"], before_s=1.0, after_s=2.5)
    s = fb.summarize(outcomes)
    log = "\n".join(line for o in outcomes for line in o.log)
    assert s["loop_errors"] == 0, log
    assert s["hold_ok"], log  # every held tick sent the last action, unchanged
    assert s["never_resumed"] == 0 and s["resume_s_max"] < 2.0, (s, log)
    if s["resume_gap_max"] > 0.05:  # the new chunk disagreed with the held pose: the switch must fade, not jump
        assert s["resume_jump_max"] < 0.5 * s["resume_gap_max"], s
    if scenario in ("kill9", "restart"):
        assert s["sessions_recreated"] == s["n"] and s["first_steps"] == [0], s
        assert "re-created session" in log and "history started over" in log
    else:
        assert s["sessions_recreated"] == 0 and s["first_steps"][0] > 0, s  # the server kept the session


class RetryAwarePolicy(TrajectoryPolicy):
    """A policy whose `act` takes `reconnect_timeout_s`, as W2VLAClient.act does: records what it was given."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.budgets: list[float | None] = []

    def act(self, obs, reconnect_timeout_s=None) -> ActionChunk:
        self.budgets.append(reconnect_timeout_s)
        return super().act(obs)


def test_a_request_retries_only_while_its_reply_could_still_be_played():
    policy = RetryAwarePolicy(latency=lambda i: 0.01)
    ctrl = RealtimeController(policy, control_hz=200.0, get_observation=observe, step_dims=[GRIPPER])
    with ctrl:
        time.sleep(0.8)
    chunk_s = (policy.horizon - 1) / HZ
    later = [b for b in policy.budgets[1:] if b is not None]
    assert later, policy.budgets
    # one chunk's length less the delay estimate: never more than a chunk, less once a delay is measured
    assert all(0.0 <= b <= chunk_s + 1e-9 for b in later), (later, chunk_s)
    assert min(later) < chunk_s

    fixed = RetryAwarePolicy(latency=lambda i: 0.01)
    ctrl = RealtimeController(fixed, control_hz=200.0, get_observation=observe, request_retry_s=0.123)
    with ctrl:
        time.sleep(0.3)
    assert set(fixed.budgets) == {0.123}


class LatePolicy(TrajectoryPolicy):
    """The second request answers after its whole chunk has gone by; the third takes 0.2 s, later ones are prompt."""

    def __init__(self):
        super().__init__(latency=lambda i: 0.2 if i == 2 else 0.0)
        self.late_done = threading.Event()

    def act(self, obs):
        n = len(self.calls)
        out = super().act(obs)
        if n == 1:
            time.sleep(self.horizon / HZ + 0.3)  # longer than the chunk: every action of it is already past
            self.late_done.set()
        return out


def test_a_chunk_that_arrives_with_every_action_past_is_not_played():
    policy = LatePolicy()
    sent: list[tuple[float, np.ndarray]] = []
    ctrl = RealtimeController(
        policy,
        control_hz=200.0,
        get_observation=observe,
        send_action=lambda a: sent.append((time.monotonic(), np.array(a))),
        step_dims=[GRIPPER],
    )
    with ctrl:
        assert policy.late_done.wait(5.0)
        t_late = time.monotonic()
        time.sleep(0.6)
    st = ctrl.stats()
    assert st.stale_chunks >= 1
    # while the stale chunk was the newest, the robot kept holding: the ticks just after it came are unchanged
    window = [a for t, a in sent if t_late <= t < t_late + 0.1]
    assert window and all(np.array_equal(a, window[0]) for a in window)
    assert st.chunks_received >= 3  # and control went on with the fresh chunks after it
