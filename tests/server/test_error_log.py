"""Client errors are logged as one rate-limited line per transport (`edge.ClientErrorLog`): a flood of bad requests
costs the log a few lines, not one line (or one traceback) each. Before, HTTP wrote one line per bad request (8 MB
of log in 30 s under a flood) and gRPC logged client errors only at DEBUG."""

from __future__ import annotations

import logging

import grpc
import pytest
from support import make_obs

from w2vla_client import codec
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.proto.w2vla.v1 import policy_pb2_grpc as rpc
from w2vla_server.transports import edge, grpc_service
from w2vla_server.transports.edge import ClientErrorLog


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_the_bucket_writes_a_burst_then_counts_what_it_drops(caplog):
    clock, log = Clock(), logging.getLogger("w2vla_test.errlog")
    errlog = ClientErrorLog(log, "test", burst=5, window_s=10.0, clock=clock)
    with caplog.at_level(logging.INFO, logger="w2vla_test.errlog"):
        written = [errlog.client_error("bad request %d", i) for i in range(100)]
        assert sum(written) == 5 and written[:5] == [True] * 5
        assert errlog.dropped == 95
        clock.t = 2.0  # one token back (5 per 10 s)
        assert errlog.client_error("bad request %d", 100)
        clock.t = 2.1
        assert not errlog.client_error("bad request %d", 101)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 6
    assert lines[5] == "bad request 100 (and 95 more test client errors, not logged)", lines[5]
    assert errlog.total_dropped == 96 and errlog.dropped == 1


def test_the_level_is_kept_and_a_silenced_logger_costs_nothing(caplog):
    log = logging.getLogger("w2vla_test.errlog2")
    errlog = ClientErrorLog(log, "test", burst=2, window_s=10.0, clock=Clock())
    with caplog.at_level(logging.WARNING, logger="w2vla_test.errlog2"):
        errlog.client_error("not shown")  # INFO under a WARNING logger: spends a token, writes nothing
        errlog.client_error("server draining", level=logging.WARNING)
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [(logging.WARNING, "server draining")]


def _flood_lines(caplog, logger: str, needle: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == logger and needle in r.getMessage()]


def test_an_http_flood_of_bad_requests_is_a_few_log_lines(monkeypatch, caplog):
    httpx = pytest.importorskip("httpx")
    from support import FakeEngine

    from w2vla_server.transports import http_app

    monkeypatch.setattr(http_app, "errlog", ClientErrorLog(http_app.log, "HTTP", burst=10, window_s=60.0))
    # no client-error budget: every one of the 60 bad requests is parsed and refused (and would be logged)
    handle = http_app.serve_http(FakeEngine(image_size=32), "127.0.0.1", 0, client_errors_per_s=0)
    try:
        with caplog.at_level(logging.INFO), httpx.Client(base_url=handle.url, trust_env=False, timeout=30) as c:
            for i in range(60):
                r = c.post("/v1/act", json={"images": {"main": "x"}, "state": [0.5] * i, "step": 0})
                assert r.status_code == 400, r.text
    finally:
        handle.stop(5)
    lines = _flood_lines(caplog, "w2vla_server.http", "INVALID_ARGUMENT")
    assert 1 <= len(lines) <= 10, [r.getMessage() for r in lines]
    assert not [r for r in caplog.records if r.exc_info]
    assert http_app.errlog.total_dropped >= 50


def test_a_grpc_flood_of_bad_observations_is_logged_once_each_up_to_the_budget(monkeypatch, caplog):
    from support import FakeEngine

    monkeypatch.setattr(grpc_service, "errlog", ClientErrorLog(grpc_service.log, "gRPC", burst=5, window_s=60.0))
    engine = FakeEngine(image_size=32)
    handle = grpc_service.serve_grpc(engine, "127.0.0.1", 0)
    try:
        with grpc.insecure_channel(handle.address, options=grpc_service.client_options()) as ch:
            stub = rpc.PolicyServiceStub(ch)
            sid = stub.CreateSession(pb.CreateSessionRequest(), timeout=10).session_id
            bad = codec.encode_observation(make_obs(engine, sid, step=0))
            del bad.images["wrist"]  # a required view missing: INVALID_ARGUMENT, the client's fault
            with caplog.at_level(logging.INFO):
                for _ in range(30):
                    with pytest.raises(grpc.RpcError) as e:
                        stub.Act(bad, timeout=10)
                    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        handle.stop(1.0)
    lines = _flood_lines(caplog, "w2vla_server.grpc", "INVALID_ARGUMENT")
    assert len(lines) == 5, [r.getMessage() for r in lines]  # before: none at INFO (DEBUG only)
    assert "wrist" in lines[0].getMessage() and "ipv" in lines[0].getMessage()  # what and who
    assert not [r for r in caplog.records if r.exc_info]
    assert grpc_service.errlog.total_dropped == 25


def test_every_transport_has_its_own_budget():
    from w2vla_server.transports import http_app, openpi_ws, starvla_ws, zenoh_service

    logs = [m.errlog for m in (grpc_service, http_app, openpi_ws, starvla_ws, zenoh_service)]
    assert all(isinstance(e, edge.ClientErrorLog) for e in logs)
    assert len({id(e) for e in logs}) == len(logs)
