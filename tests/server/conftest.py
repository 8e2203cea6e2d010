"""Fixtures shared by the server tests (helpers they import are in support.py).

- `real`: the one real in-process server of this pytest session (tiny preset, seed 0, the HTTP, Zenoh, openpi and
  StarVLA transports, a token), started on first use (~10 s: building the model dominates) and stopped at the end;
  yields (RunningServer, w2vla_server.testing).
- `engine`: the FakeEngine of the module's `server` fixture ((engine, handle)), reset before and after each test,
  so tests that share one server per module start from a fresh, ready engine.
- every test starts with a full client-error log budget on every transport (`edge.ClientErrorLog`), so a test that
  looks for its log line does not depend on how many bad requests the tests before it sent.
"""

from __future__ import annotations

import sys

import pytest
from support import REAL_TOKEN, REAL_TRANSPORTS


@pytest.fixture(scope="session")
def real():
    testing = pytest.importorskip("w2vla_server.testing")
    with testing.start_server(
        transports=REAL_TRANSPORTS, seed=0, token=REAL_TOKEN, max_sessions=48, max_batch=8
    ) as srv:
        yield srv, testing


@pytest.fixture
def engine(server):
    server[0].reset_all()
    yield server[0]
    server[0].reset_all()


@pytest.fixture(autouse=True)
def _full_error_log_budgets():
    from w2vla_server.transports.edge import ClientErrorLog

    for name, module in list(sys.modules.items()):
        if name.startswith("w2vla_server.transports."):
            for value in vars(module).values():
                if isinstance(value, ClientErrorLog):
                    value.reset()
    yield
