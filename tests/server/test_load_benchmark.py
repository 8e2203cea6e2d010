"""benchmarks/load.py end to end with tiny numbers: it spawns a tiny-preset server, runs 1 and 2 robots for a
second each, and its JSON line has the documented fields with consistent values. Addresses off the machine are
refused. No speed assertions (timings on a shared CPU say nothing about correctness)."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "load.py"
# The server it spawns serves the bundled checkpoint when there is one (else the tiny preset's 8-action chunks).
_BUNDLED = Path(__file__).resolve().parents[2] / "w2vla_sim" / "assets" / "tiny" / "config.json"
HORIZON = json.loads(_BUNDLED.read_text())["model"]["action_head"]["action_horizon"] if _BUNDLED.is_file() else 8


@pytest.fixture(scope="module")
def load():
    spec = importlib.util.spec_from_file_location("w2vla_bench_load", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _fin(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_two_runs_report_latency_misses_throughput_and_batches(load, capsys):
    rc = load.main(["--robots", "1,2", "--hz", "20", "--seconds", "1", "--warmup", "1", "--timeout-s", "20"])
    out = capsys.readouterr().out
    assert rc == 0
    d = json.loads(out.strip().splitlines()[-1])
    assert d["benchmark"] == "load" and d["hz"] == 20 and d["robots"] == [1, 2] and d["transport"] == "grpc"
    assert "deadline = 1/20 Hz = 50.0 ms" in out
    assert [r["robots"] for r in d["runs"]] == [1, 2]
    for r in d["runs"]:
        assert r["target"] == "direct" and r["errors"] == 0
        assert r["completed"] == r["requests"] >= 1
        # Bounded: at most one request per tick of the window per robot.
        assert r["requests"] <= r["robots"] * (20 * 1 + 1)
        lat = r["latency_ms"]
        assert all(_fin(lat[k]) and lat[k] > 0 for k in ("p50", "p90", "p99"))
        assert lat["p50"] <= lat["p90"] <= lat["p99"]
        assert 0 <= r["deadline_misses"] <= r["requests"] and 0 <= r["miss_rate"] <= 1
        assert _fin(r["throughput_rps"]) and r["throughput_rps"] > 0
        assert r["actions_per_s"] == pytest.approx(r["throughput_rps"] * HORIZON, rel=1e-2)  # actions per chunk
        assert 1 <= r["mean_batch_size"] <= r["robots"]
        assert len(r["per_robot"]) == r["robots"]
        assert sum(p["requests"] for p in r["per_robot"]) == r["requests"]
        # The server's own time is inside the round trip.
        assert r["server_ms"]["p50"] <= lat["p50"]


def test_refuses_addresses_off_the_machine(load, capsys):
    assert load.main(["--server", "10.1.2.3:50051", "--seconds", "1"]) == 2
    assert "loopback" in capsys.readouterr().err
    assert load.loopback_only("127.0.0.1:50051") and load.loopback_only("http://localhost:8000")
    assert load.loopback_only("[::1]:50051")
