"""benchmarks/abuse.py: its wire helpers (hand-made HTTP/2 and websocket frames) decode as the protocols say, and
the script runs end to end in `--quick` mode with two attacks against a real tiny server, printing JSON lines with
the documented keys and consistent values. No speed assertions (timings on a shared CPU say nothing about
correctness); the attacks' outcomes asserted are the server's documented refusals."""

from __future__ import annotations

import importlib.util
import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "abuse.py"


@pytest.fixture(scope="module")
def abuse():
    spec = importlib.util.spec_from_file_location("w2vla_bench_abuse", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _fin(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_http2_frames_and_hpack_literals(abuse):
    f = abuse.h2_frame(1, 0x4, 3, b"abc")
    assert f[:3] == b"\0\0\3" and f[3:5] == b"\x01\x04" and struct.unpack(">I", f[5:9])[0] == 3 and f[9:] == b"abc"
    assert abuse._hpack_literal(":path", "/x") == b"\x00\x05:path\x02/x"
    long = abuse._hpack_literal("a", "v" * 200)  # 200 = 127 + 73: the 7-bit prefix integer continues
    assert long[:4] == b"\x00\x01a\x7f" and long[4] == 73 and long[5:] == b"v" * 200


def test_websocket_frames_round_trip(abuse):
    import numpy as np

    payload = bytes(range(256)) * 300  # > 65535: the 8-byte length
    fr = abuse.ws_frame(payload)
    assert fr[0] == 0x82 and fr[1] == 0x80 | 127 and struct.unpack(">Q", fr[2:10])[0] == len(payload)
    key = np.frombuffer(fr[10:14], np.uint8)
    body = np.frombuffer(fr[14:], np.uint8)
    assert (body ^ np.resize(key, body.size)).tobytes() == payload
    # server frames (unmasked): a fragmented binary message, a text frame, then a close with code 1008
    server = b"\x02\x02ab" + b"\x80\x01c" + b"\x81\x7e\x00\x03xyz" + b"\x88\x02\x03\xf0"
    assert abuse._ws_messages(server) == [(2, b"abc"), (1, b"xyz"), (8, b"\x03\xf0")]
    frames = abuse.WsFrames()
    assert frames.feed(server[:-2]) is None and frames.feed(server[-2:]) == 1008


def test_attack_names_are_checked(abuse):
    assert abuse.parse_attacks("sessions, oversized") == ["sessions", "oversized"]
    with pytest.raises(Exception, match="expected attacks from cpu_control, grpc_headers.*got .sessions,nope."):
        abuse.parse_attacks("sessions,nope")
    assert set(abuse.BY_NAME) >= {
        "cpu_control",
        "grpc_headers",
        "grpc_idle_streams",
        "http_slowloris",
        "http_png_bomb",
        "http_big_json",
        "http_deep_json",
        "malformed",
        "sessions",
        "openpi_idle",
        "oversized",
    }


@pytest.mark.slow
def test_quick_run_prints_a_phase_per_attack_with_the_documented_keys():
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--no-zenoh", "--attacks", "grpc_headers,malformed", "--json"],
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
    phases, summary = lines[:-1], lines[-1]
    assert [d["phase"] for d in phases] == ["quiet", "grpc_headers", "malformed"]
    assert "phase" in p.stdout and "x quiet" in p.stdout  # the table
    assert summary["summary"] is True and summary["attacks"] == ["grpc_headers", "malformed"]
    assert summary["robots"] == ["grpc-1", "grpc-2", "http-1", "openpi-1"] and summary["hz"] == 10
    assert summary["token"] is True and summary["server_alive"] is True
    assert summary["quiet_p99_ms"] == phases[0]["honest"]["p99_ms"]
    assert summary["targets_missed"] == [d["phase"] for d in phases if not d["target_met"]]
    for d in phases:
        assert d["benchmark"] == "abuse" and 0 < d["seconds"] < 30
        h = d["honest"]
        assert h["requests"] >= 1 and 0 <= h["errors"] <= h["requests"]
        assert set(h["per_robot"]) == set(summary["robots"])
        assert sum(r["requests"] for r in h["per_robot"].values()) == h["requests"]
        assert sum(r["errors"] for r in h["per_robot"].values()) == h["errors"]
        assert bool(h["first_error"]) == (h["errors"] > 0)
        if h["errors"] < h["requests"]:
            assert 0 < h["p50_ms"] <= h["p99_ms"] <= h["max_ms"]
        assert 0 < h["rps"] <= h["offered_rps"] * 1.5 and h["offered_rps"] == 40
        s = d["server"]
        assert _fin(s["cpu_cores"]) and 0 <= s["cpu_cores"] <= 64 and _fin(d["attacker_cpu_cores"])
        assert s["alive"] is True and 50 < s["peak_rss_mb"] <= s["vm_hwm_mb"] + 1
        assert s["peak_rss_with_children_mb"] >= s["peak_rss_mb"]
        for kind in ("grpc", "http"):
            pr = d["health"][kind]
            assert pr["probes"] >= 1 and 0 <= pr["failures"] <= pr["probes"] and _fin(pr["max_ms"])
        assert d["healthy"] == all(v["failures"] == 0 for v in d["health"].values())
        met = h["errors"] == 0 and d["healthy"] and (d["phase"] == "quiet" or h["p99_vs_quiet"] < 2)
        assert d["target_met"] == met
        assert d["attack"]["error"] == ""
    quiet, headers, bad = phases
    assert quiet["honest"]["p99_vs_quiet"] is None and quiet["attack"]["outcome"] == {}
    assert quiet["honest"]["quiet_before"] is None
    # the first attack's baseline is the first quiet window; the next one's, the pause just before it
    assert headers["honest"]["quiet_before"]["p99_ms"] == quiet["honest"]["p99_ms"]
    qb = bad["honest"]["quiet_before"]
    assert qb["requests"] >= 1 and 0 < qb["seconds"] < 10 and qb["p50_ms"] <= qb["p99_ms"]
    for d in (headers, bad):
        h = d["honest"]
        if h["p99_ms"] is not None:
            assert h["p99_vs_quiet"] == pytest.approx(h["p99_ms"] / h["quiet_before"]["p99_ms"], rel=0.02)
            assert h["p99_vs_first_quiet"] == pytest.approx(h["p99_ms"] / quiet["honest"]["p99_ms"], rel=0.02)
    # With the token, every unauthenticated header-only call is ended by the server, never admitted.
    o = headers["attack"]["outcome"]
    assert o["calls opened"] > 32 and o["calls ended by server"] >= o["calls opened"] - 40
    assert headers["attack"]["notes"]["status of 8 such calls"] == {"UNAUTHENTICATED": 8}
    # Malformed requests: refused as client errors (400 / INVALID_ARGUMENT), never a 5xx or another status. A
    # machine fast enough to send more than the HTTP client-error budget (a burst of 40, then 10/s) in the phase
    # also sees 429 client_errors: the budget refusing the flood unread, which it may do only after the burst.
    o = bad["attack"]["outcome"]
    assert sum(o.values()) >= 3
    budget = "http 429 client_errors"
    assert all(k.startswith("http 400") or k in ("grpc INVALID_ARGUMENT", budget) for k in o), o
    if budget in o:
        assert sum(n for k, n in o.items() if k.startswith("http 400")) >= 40, o
