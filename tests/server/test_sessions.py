"""SessionStore: ordering, padding like training, TTL, cap, isolation, RTC reference, thread safety."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from w2vla_client.errors import InvalidObservationError, ResourceExhaustedError, SessionError, StepOrderError
from w2vla_core.data.history import clip_indices
from w2vla_server.engine.sessions import SessionStore


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def frame(v: int) -> np.ndarray:
    return np.full((4, 4, 3), v % 256, np.uint8)


def store(clock=None, **kw) -> SessionStore:
    args = {"wrist_views": ("left", "right"), "history_len": 4, "history_stride": 2, "ttl_s": 10.0, "max_sessions": 3}
    args.update(kw)
    return SessionStore(clock=clock or Clock(), **args)


def push(st: SessionStore, sid: str, step: int, base: int = 0):
    return st.advance(sid, step, {"left": frame(base + step), "right": frame(100 + base + step)})


def test_clips_are_padded_exactly_like_training():
    st = store()
    sid = st.create().session_id
    for t in range(9):
        adv = push(st, sid, t)
        want = clip_indices(t, 4, 2, 0, t, "past")
        assert adv.clips["left"][:, 0, 0, 0].tolist() == want.tolist()
        assert adv.clips["right"][:, 0, 0, 0].tolist() == (want + 100).tolist()
    assert st.get(sid).next_step == 9


@pytest.mark.parametrize("bad_step, word", [(3, "duplicate"), (1, "late"), (6, "missed")])
def test_out_of_order_steps_are_rejected_and_leave_history_untouched(bad_step, word):
    st = store()
    sid = st.create().session_id
    for t in range(4):
        before = push(st, sid, t).clips
    with pytest.raises(StepOrderError) as ei:
        push(st, sid, bad_step, base=50)
    e = ei.value
    assert e.code == "FAILED_PRECONDITION" and e.field == "step" and e.expected == "4" and e.got == str(bad_step)
    assert word in e.message
    after = push(st, sid, 4).clips  # the next good step still works and sees only the good frames
    assert after["left"][:, 0, 0, 0].tolist() == clip_indices(4, 4, 2, 0, 4).tolist()
    assert before["left"][-1, 0, 0, 0] == 3


def test_first_step_must_be_zero_after_create_and_reset():
    st = store()
    sid = st.create().session_id
    with pytest.raises(StepOrderError):
        push(st, sid, 5)
    push(st, sid, 0)
    push(st, sid, 1)
    assert st.reset(sid).next_step == 0
    adv = push(st, sid, 0, base=7)  # a fresh history: the new first frame repeated
    assert adv.clips["left"][:, 0, 0, 0].tolist() == [7, 7, 7, 7]


def test_sessions_never_share_frames():
    st = store()
    a, b = st.create().session_id, st.create().session_id
    for t in range(3):
        push(st, a, t, base=10)
        push(st, b, t, base=20)
    assert set(push(st, a, 3, base=10).clips["left"][:, 0, 0, 0].tolist()) <= {10, 11, 12, 13}
    assert set(push(st, b, 3, base=20).clips["left"][:, 0, 0, 0].tolist()) <= {20, 21, 22, 23}


def test_ttl_eviction_and_expired_message():
    clock = Clock()
    st = store(clock)
    sid = st.create().session_id
    clock.t += 9.0
    push(st, sid, 0)  # use refreshes the TTL
    clock.t += 9.0
    assert st.get(sid).session_id == sid
    clock.t += 10.5
    with pytest.raises(SessionError) as ei:
        push(st, sid, 1)
    assert ei.value.code == "NOT_FOUND" and "expired" in ei.value.message and ei.value.field == "session_id"
    assert len(st) == 0 and st.evicted_total == 1


def test_cap_unknown_closed_and_bad_ids():
    st = store()
    ids = [st.create().session_id for _ in range(3)]
    with pytest.raises(ResourceExhaustedError) as ei:
        st.create()
    assert ei.value.code == "RESOURCE_EXHAUSTED" and ei.value.expected == "<= 3 live sessions"
    st.close(ids[0])
    with pytest.raises(SessionError, match="closed"):
        push(st, ids[0], 0)
    with pytest.raises(SessionError, match="unknown"):
        push(st, "nope", 0)
    with pytest.raises(InvalidObservationError) as ei:
        st.create("bad id!")
    assert ei.value.field == "session_id"
    assert st.create("robot-1").session_id == "robot-1"
    # creating an existing id resets it
    push(st, "robot-1", 0)
    assert st.create("robot-1").next_step == 0


def test_missing_wrist_view_is_rejected_before_anything_changes():
    st = store()
    sid = st.create().session_id
    with pytest.raises(InvalidObservationError) as ei:
        st.advance(sid, 0, {"left": frame(0)})
    assert ei.value.field == "images" and "right" in ei.value.got
    push(st, sid, 0)


def test_recreate_mode_accepts_any_first_step():
    st = store()
    adv = st.advance("lost-1", 42, {"left": frame(1), "right": frame(2)}, recreate=True)
    assert adv.recreated and st.get("lost-1").next_step == 43
    assert not st.advance("lost-1", 43, {"left": frame(1), "right": frame(2)}, recreate=True).recreated


def test_rtc_reference_must_match_the_held_chunk():
    st = store()
    sid = st.create().session_id
    adv = push(st, sid, 0)
    with pytest.raises(StepOrderError) as ei:
        st.advance(sid, 1, {"left": frame(1), "right": frame(1)}, rtc_prev_start=0)
    assert ei.value.field == "rtc.prev_chunk_start_step"
    chunk = np.arange(8, dtype=np.float32).reshape(4, 2)
    assert st.set_prev_chunk(sid, adv.generation, 0, chunk)
    got = st.advance(sid, 1, {"left": frame(1), "right": frame(1)}, rtc_prev_start=0)
    np.testing.assert_array_equal(got.prev_chunk, chunk)
    # a result computed before a reset never lands in the new generation
    st.reset(sid)
    assert not st.set_prev_chunk(sid, got.generation, 1, chunk)


def test_concurrent_sessions_and_racing_duplicates_are_safe():
    st = store(max_sessions=16)
    ids = [st.create().session_id for _ in range(8)]
    errors: list[BaseException] = []

    def run(k: int) -> None:
        try:
            for t in range(30):
                adv = push(st, ids[k], t, base=k * 1000)
                assert int(adv.clips["left"][-1, 0, 0, 0]) == (k * 1000 + t) % 256
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    # eight threads race to push the same step into one session: exactly one wins
    sid = st.create().session_id
    wins, losses = [], []

    def race() -> None:
        try:
            push(st, sid, 0)
            wins.append(1)
        except StepOrderError:
            losses.append(1)

    threads = [threading.Thread(target=race) for _ in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(wins) == 1 and len(losses) == 7


def test_a_session_id_with_a_trailing_newline_is_refused():
    """The id rule was `^[A-Za-z0-9_-]{1,64}$`, and `$` also matches before a final newline: "abc\\n" was a valid id
    (a different session from "abc", which a log line or a header cannot show apart)."""
    from w2vla_client.errors import InvalidObservationError
    from w2vla_server.engine.sessions import SessionStore

    SessionStore.check_id("abc")
    for bad in ("abc\n", "abc\r\n", "\nabc"):
        with pytest.raises(InvalidObservationError, match="session_id: expected 1-64 letters"):
            SessionStore.check_id(bad)
