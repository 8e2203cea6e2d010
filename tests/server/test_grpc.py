"""gRPC end to end on 127.0.0.1 port 0 against the tiny preset: sessions, concurrency (each session's own history),
every bad input with its typed error, auth, sizes, Stream, disconnects, warm-up and health."""

from __future__ import annotations

import dataclasses
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from w2vla_client import codec
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.proto.w2vla.v1 import policy_pb2_grpc as rpc
from w2vla_server.testing import auth_metadata, grpc_error, make_observation, reference_chunk, start_server
from w2vla_server.transports.grpc_service import ERROR_KEY

T = 10  # per-call deadline, seconds


@pytest.fixture(scope="module")
def srv():
    # one server for the module's many sessions, all from 127.0.0.1: no per-client quota (tests/server/test_quotas.py)
    with start_server(
        transports=("grpc",), seed=3, max_batch=4, max_wait_ms=20, max_message_bytes=1 << 20, max_sessions_per_client=64
    ) as s:
        yield s


@pytest.fixture(scope="module")
def stub(srv):
    return rpc.PolicyServiceStub(srv.grpc_channel())


def new_session(stub) -> str:
    return stub.CreateSession(pb.CreateSessionRequest(), timeout=T).session_id


def act(stub, obs, **kw):
    return codec.decode_chunk(stub.Act(codec.encode_observation(obs), timeout=T, **kw))


def rejected(fn, code: grpc.StatusCode):
    with pytest.raises(grpc.RpcError) as ei:
        fn()
    assert ei.value.code() == code, (ei.value.code(), ei.value.details())
    return grpc_error(ei.value)


def test_metadata_and_session_lifecycle(srv, stub):
    md = codec.decode_metadata(stub.GetMetadata(pb.Empty(), timeout=T))
    assert md == srv.metadata and md.required_views == ("main", "wrist") and md.action_horizon == 8
    s = stub.CreateSession(pb.CreateSessionRequest(session_id="robot-7"), timeout=T)
    assert s.session_id == "robot-7" and s.next_step == 0 and s.ttl_s == srv.config.session_ttl_s
    c = act(stub, make_observation(md, "robot-7", 0))
    assert c.start_step == 0 and c.session_id == "robot-7" and c.timings.total_ms > 0 and c.server_time > 0
    assert stub.ResetSession(pb.SessionRequest(session_id="robot-7"), timeout=T).next_step == 0
    assert act(stub, make_observation(md, "robot-7", 0)).start_step == 0
    stub.CloseSession(pb.SessionRequest(session_id="robot-7"), timeout=T)
    e = rejected(lambda: act(stub, make_observation(md, "robot-7", 1)), grpc.StatusCode.NOT_FOUND)
    assert e.code == "NOT_FOUND" and e.field == "session_id" and "closed" in e.message
    e = rejected(lambda: stub.CloseSession(pb.SessionRequest(session_id="ghost"), timeout=T), grpc.StatusCode.NOT_FOUND)
    assert e.session_id == "ghost"
    e = rejected(
        lambda: stub.CreateSession(pb.CreateSessionRequest(session_id="no spaces"), timeout=T),
        grpc.StatusCode.INVALID_ARGUMENT,
    )
    assert e.field == "session_id"


def test_concurrent_sessions_each_use_their_own_history(srv, stub):
    md = srv.metadata
    n, steps = 8, 3
    sids = [new_session(stub) for _ in range(n)]
    obs = {
        s: [make_observation(md, s, t, seed=7919 * k + t, instruction="go " * (k + 1)) for t in range(steps)]
        for k, s in enumerate(sids)
    }
    out: dict[str, list] = {s: [] for s in sids}
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)
    ch = srv.grpc_channel()  # one channel shared by all threads, like robots sharing a host

    def robot(s: str) -> None:
        st = rpc.PolicyServiceStub(ch)
        try:
            for o in obs[s]:
                barrier.wait(timeout=T)
                out[s].append(act(st, o))
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=robot, args=(s,)) for s in sids]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    assert max(c.timings.batch_size for s in sids for c in out[s]) > 1  # batching actually batches
    for s in sids:
        assert [c.start_step for c in out[s]] == list(range(steps))
        for t in range(steps):
            np.testing.assert_allclose(out[s][t].actions, reference_chunk(srv.engine, obs[s][: t + 1]), atol=1e-4)


def _replace_images(o, **images):
    return dataclasses.replace(o, images={**o.images, **images})


BAD = {
    "dtype": (lambda o: _replace_images(o, main=o.images["main"].astype(np.float32)), "images['main']", "float32"),
    "shape": (lambda o: _replace_images(o, wrist=np.zeros((32, 32, 4), np.uint8)), "images['wrist']", "(32, 32, 4)"),
    "missing view": (lambda o: dataclasses.replace(o, images={"main": o.images["main"]}), "images", "missing"),
    "unknown view": (lambda o: _replace_images(o, top=o.images["main"]), "images", "unknown ['top']"),
    "nan state": (lambda o: dataclasses.replace(o, state=np.array([0, np.nan, 0, 0], np.float32)), "state", "NaN"),
    "inf state": (lambda o: dataclasses.replace(o, state=np.array([np.inf, 0, 0, 0], np.float32)), "state", "Inf"),
    "state dim": (lambda o: dataclasses.replace(o, state=np.zeros(7, np.float32)), "state", "(7,)"),
    "long instruction": (lambda o: dataclasses.replace(o, instruction="y" * 5000), "instruction", "5000 bytes"),
}


@pytest.fixture(scope="module")
def bystander(srv, stub):
    """A session that keeps acting between the bad requests; its history must stay exactly its own."""
    sid = new_session(stub)
    return {"sid": sid, "obs": []}


def _bystander_step(srv, stub, b) -> None:
    o = make_observation(srv.metadata, b["sid"], len(b["obs"]), seed=555 + len(b["obs"]))
    b["obs"].append(o)
    c = act(stub, o)
    np.testing.assert_allclose(c.actions, reference_chunk(srv.engine, b["obs"]), atol=1e-4)


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_inputs_get_typed_errors_and_others_keep_being_served(srv, stub, bystander, case):
    make_bad, field, got = BAD[case]
    sid = new_session(stub)
    good = make_observation(srv.metadata, sid, 0)
    e = rejected(lambda: act(stub, make_bad(good)), grpc.StatusCode.INVALID_ARGUMENT)
    assert e.code == "INVALID_ARGUMENT" and e.field == field and got in e.got and e.expected and e.request_id
    _bystander_step(srv, stub, bystander)
    assert act(stub, good).start_step == 0  # the rejected request left the session at step 0


def _raw_act(ch):
    return ch.unary_unary(
        "/w2vla.v1.PolicyService/Act", request_serializer=None, response_deserializer=pb.ActionChunk.FromString
    )


def test_non_utf8_instruction(srv, stub, bystander):
    sid = new_session(stub)
    good = codec.encode_observation(make_observation(srv.metadata, sid, 0)).SerializeToString()
    bad = good + b"\x32\x03\xff\xfe\xfd"  # field 6 (instruction), length 3, not UTF-8; the last one wins
    e = rejected(lambda: _raw_act(srv.grpc_channel())(bad, timeout=T), grpc.StatusCode.INVALID_ARGUMENT)
    assert e.field == "instruction" and "UTF-8" in e.expected
    e = rejected(lambda: _raw_act(srv.grpc_channel())(b"\x0a\xff\xff\xff", timeout=T), grpc.StatusCode.INVALID_ARGUMENT)
    assert e.field == "message"
    _bystander_step(srv, stub, bystander)
    assert _raw_act(srv.grpc_channel())(good, timeout=T).start_step == 0


def test_oversized_messages(srv, stub, bystander):
    md = srv.metadata
    sid = new_session(stub)
    big = _replace_images(make_observation(md, sid, 0), main=np.zeros((700, 700, 3), np.uint8))  # 1.47 MB
    e = rejected(lambda: act(stub, big), grpc.StatusCode.INVALID_ARGUMENT)
    assert e.field == "message" and e.expected == f"<= {1 << 20} bytes" and "bytes" in e.got
    huge = _replace_images(make_observation(md, sid, 0), main=np.zeros((1200, 1200, 3), np.uint8))  # > 2x limit
    with pytest.raises(grpc.RpcError) as ei:
        act(stub, huge)
    assert ei.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # grpc core's backstop
    _bystander_step(srv, stub, bystander)
    assert act(stub, make_observation(md, sid, 0)).start_step == 0


def test_step_order_and_unknown_session(srv, stub, bystander):
    md = srv.metadata
    sid = new_session(stub)
    act(stub, make_observation(md, sid, 0))
    for step, word in ((0, "duplicate"), (3, "missed")):
        e = rejected(lambda step=step: act(stub, make_observation(md, sid, step)), grpc.StatusCode.FAILED_PRECONDITION)
        assert e.code == "FAILED_PRECONDITION" and e.field == "step" and e.expected == "1" and word in e.message
    e = rejected(lambda: act(stub, make_observation(md, "unknown-1", 0)), grpc.StatusCode.NOT_FOUND)
    assert e.field == "session_id" and "unknown" in e.message
    _bystander_step(srv, stub, bystander)
    assert act(stub, make_observation(md, sid, 1)).start_step == 1


def test_error_trailer_is_a_serialized_error(srv, stub):
    with pytest.raises(grpc.RpcError) as ei:
        act(stub, make_observation(srv.metadata, "nobody", 0))
    raw = dict(ei.value.trailing_metadata())[ERROR_KEY]
    m = pb.Error.FromString(raw)
    assert m.code == pb.NOT_FOUND and m.request_id and m.request_id in ei.value.details()


def test_stream_in_order_with_per_request_errors(srv, stub, bystander):
    md = srv.metadata
    sid = new_session(stub)
    good = [make_observation(md, sid, t, seed=40 + t) for t in range(4)]
    sent = [
        good[0],
        good[1],
        dataclasses.replace(good[2], state=np.full(4, np.nan, np.float32)),
        make_observation(md, sid, 9),
        good[2],
        good[3],
    ]
    replies = list(stub.Stream(iter(codec.encode_observation(o) for o in sent), timeout=T))
    kinds = [r.WhichOneof("result") for r in replies]
    assert kinds == ["chunk", "chunk", "error", "error", "chunk", "chunk"]
    assert [r.chunk.start_step for r in replies if r.HasField("chunk")] == [0, 1, 2, 3]
    assert replies[2].error.code == pb.INVALID_ARGUMENT and replies[2].error.field == "state"
    assert replies[3].error.code == pb.FAILED_PRECONDITION and replies[3].error.expected == "2"
    np.testing.assert_allclose(
        codec.decode_chunk(replies[-1].chunk).actions, reference_chunk(srv.engine, good), atol=1e-4
    )
    _bystander_step(srv, stub, bystander)


def test_client_deadline_mid_request_keeps_the_session_consistent(srv, stub):
    md = srv.metadata
    sid = new_session(stub)
    obs = [make_observation(md, sid, t, seed=900 + t) for t in range(3)]
    act(stub, obs[0])
    with pytest.raises(grpc.RpcError) as ei:
        act_raw = stub.Act(codec.encode_observation(obs[1]), timeout=0.001)  # gone before the chunk is ready
        del act_raw
    assert ei.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    time.sleep(0.2)  # let the server finish whatever it received
    # the frame either arrived (and is in the history) or not; both are consistent states
    deadline = time.monotonic() + 5
    while True:
        try:
            c = act(stub, obs[2])
            np.testing.assert_allclose(c.actions, reference_chunk(srv.engine, obs), atol=1e-4)
            break
        except grpc.RpcError as e:
            err = grpc_error(e)
            assert err.code == "FAILED_PRECONDITION" and err.expected == "1", err.__dict__
            c = act(stub, obs[1])
            assert c.start_step == 1
            assert time.monotonic() < deadline


def test_a_call_without_a_deadline_reaches_the_engine_as_no_timeout():
    """gRPC reports "no deadline" as ~2^63 ns remaining; passed on, a lock's wait raises OverflowError (an internal
    error on the stream) whenever the chunk is not ready yet. The engine must get None, and a caller's own deadline
    must still arrive as the seconds left."""
    from support import FakeEngine

    from w2vla_server.transports.grpc_service import serve_grpc

    seen: list = []

    class Recording(FakeEngine):
        def result(self, fut, timeout_s=None):
            seen.append(timeout_s)
            return super().result(fut, timeout_s)

    engine = Recording(delay_s=0.05)  # the chunk is never ready when result() starts waiting
    h = serve_grpc(engine, "127.0.0.1", 0)
    try:
        with grpc.insecure_channel(h.address) as ch:
            st = rpc.PolicyServiceStub(ch)
            md = engine.metadata
            sid = st.CreateSession(pb.CreateSessionRequest(), timeout=T).session_id
            reqs = [codec.encode_observation(make_observation(md, sid, t, seed=t)) for t in range(2)]
            replies = list(st.Stream(iter(reqs)))  # no timeout=: no deadline
            assert [r.WhichOneof("result") for r in replies] == ["chunk", "chunk"], replies
            assert [r.chunk.start_step for r in replies] == [0, 1]
            codec.decode_chunk(st.Act(codec.encode_observation(make_observation(md, sid, 2, seed=2)), timeout=T))
    finally:
        h.stop(1)
    assert seen[:2] == [None, None], seen
    assert 0 < seen[2] <= T + 1, seen  # gRPC rounds the deadline up a little


def test_client_cancel_while_queued():
    with start_server(transports=("grpc",), seed=1, max_batch=8, max_wait_ms=1500) as s:
        st = rpc.PolicyServiceStub(s.grpc_channel())
        md = s.metadata
        a, b = new_session(st), new_session(st)
        act(st, make_observation(md, b, 0))  # b is active: a's next request waits for it (up to 1.5 s)
        fut = st.Act.future(codec.encode_observation(make_observation(md, a, 0)), timeout=T)
        time.sleep(0.3)
        fut.cancel()
        deadline = time.monotonic() + 5
        while "w2vla_requests_cancelled_total 1" not in s.engine.metrics_text():
            assert time.monotonic() < deadline, s.engine.metrics_text()
            time.sleep(0.02)
        obs = [make_observation(md, a, 0), make_observation(md, a, 1, seed=77)]
        c = act(st, obs[1])  # the cancelled step 0 was received and kept; step 1 continues the history
        np.testing.assert_allclose(c.actions, reference_chunk(s.engine, obs), atol=1e-4)
        # the same on a stream: the client goes away while its request waits for a batch-mate
        act(st, make_observation(md, b, 1))
        stream = st.Stream(iter([codec.encode_observation(make_observation(md, a, 2))]), timeout=T)
        time.sleep(0.3)
        stream.cancel()
        while "w2vla_requests_cancelled_total 2" not in s.engine.metrics_text():
            assert time.monotonic() < deadline + 5, s.engine.metrics_text()
            time.sleep(0.02)
        assert act(st, make_observation(md, a, 3)).start_step == 3


def test_auth_ttl_and_session_cap():
    with start_server(
        transports=("grpc",),
        seed=0,
        token="s3cret",
        session_ttl_s=0.6,
        max_sessions=2,
        max_sessions_per_client=3,  # the global cap, not the per-client quota, is under test
        max_wait_ms=0,
    ) as s:
        now = [time.monotonic()]  # the store's clock, moved by hand: a stall of the machine cannot expire a session
        s.engine.sessions._clock = lambda: now[0]
        ch = s.grpc_channel()
        st = rpc.PolicyServiceStub(ch)
        md = s.metadata
        good = auth_metadata("s3cret")
        e = rejected(lambda: st.GetMetadata(pb.Empty(), timeout=T), grpc.StatusCode.UNAUTHENTICATED)
        assert e.code == "UNAUTHENTICATED" and e.field == "authorization" and e.got == "nothing"
        e = rejected(
            lambda: st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=auth_metadata("wrong")),
            grpc.StatusCode.UNAUTHENTICATED,
        )
        assert e.got == "a different token"
        e = rejected(lambda: list(st.Stream(iter([]), timeout=T)), grpc.StatusCode.UNAUTHENTICATED)
        assert e.field == "authorization"
        # health stays open for probes
        hs = health_pb2_grpc.HealthStub(ch)
        assert hs.Check(health_pb2.HealthCheckRequest(), timeout=T).status == health_pb2.HealthCheckResponse.SERVING
        a = st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=good).session_id
        st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=good)
        e = rejected(
            lambda: st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=good),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
        )
        assert e.code == "RESOURCE_EXHAUSTED" and e.expected == "<= 2 live sessions"
        assert act(st, make_observation(md, a, 0), metadata=good).start_step == 0
        now[0] += 0.59
        assert act(st, make_observation(md, a, 1), metadata=good).start_step == 1  # idle less than the TTL: kept
        now[0] += 0.61
        e = rejected(lambda: act(st, make_observation(md, a, 2), metadata=good), grpc.StatusCode.NOT_FOUND)
        assert "expired" in e.message
        assert st.CreateSession(pb.CreateSessionRequest(), timeout=T, metadata=good).session_id  # room again
        assert 'w2vla_errors_total{code="UNAUTHENTICATED"} 3' in s.engine.metrics_text()


def test_request_during_warmup_and_health_states():
    with start_server(transports=("grpc",), ready=False, seed=0) as s:
        ch = s.grpc_channel()
        st = rpc.PolicyServiceStub(ch)
        hs = health_pb2_grpc.HealthStub(ch)
        NOT, OK = health_pb2.HealthCheckResponse.NOT_SERVING, health_pb2.HealthCheckResponse.SERVING
        for name in ("", "w2vla.v1.PolicyService"):
            assert hs.Check(health_pb2.HealthCheckRequest(service=name), timeout=T).status == NOT
        rejected(lambda: hs.Check(health_pb2.HealthCheckRequest(service="nope"), timeout=T), grpc.StatusCode.NOT_FOUND)
        md = codec.decode_metadata(st.GetMetadata(pb.Empty(), timeout=T))  # metadata is known while warming up
        e = rejected(lambda: st.CreateSession(pb.CreateSessionRequest(), timeout=T), grpc.StatusCode.UNAVAILABLE)
        assert e.code == "UNAVAILABLE" and e.field == "server" and e.got == "new"
        e = rejected(lambda: act(st, make_observation(md, "x", 0)), grpc.StatusCode.UNAVAILABLE)
        watch = hs.Watch(health_pb2.HealthCheckRequest(service=""), timeout=T)
        assert next(watch).status == NOT
        s.engine.start()
        assert next(watch).status == OK
        watch.cancel()
        sid = new_session(st)
        assert act(st, make_observation(md, sid, 0)).start_step == 0
        s.engine.close()  # draining / shut down: NOT_SERVING and UNAVAILABLE, the transport still answers
        assert hs.Check(health_pb2.HealthCheckRequest(), timeout=T).status == NOT
        e = rejected(lambda: act(st, make_observation(md, sid, 1)), grpc.StatusCode.UNAVAILABLE)
        assert "shut" in e.message


@pytest.mark.parametrize("on", [True, False])
def test_server_reflection_lists_and_describes_the_policy_service(on):
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    with (
        start_server(transports=("grpc",), ready=False, grpc_reflection=on) as s,
        grpc.insecure_channel(f"127.0.0.1:{s.grpc_port}") as ch,
    ):
        db = ProtoReflectionDescriptorDatabase(ch)
        if not on:  # --no-grpc-reflection: the reflection service is not there at all
            with pytest.raises(grpc.RpcError) as e:
                db.get_services()
            assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED
            return
        assert {"w2vla.v1.PolicyService", "grpc.health.v1.Health"} <= set(db.get_services())
        # What `grpcurl describe` needs: the service's methods from the served file descriptor.
        svc = db.FindFileContainingSymbol("w2vla.v1.PolicyService").service
        methods = {m.name for srv in svc if srv.name == "PolicyService" for m in srv.method}
        assert {"Act", "Stream"} <= methods
