"""benchmarks/closedloop.py: its hogs really run and are reaped, its flags are checked, and a short run (one layout,
a few steps) prints both conditions with values taken from the two `w2vla-demo` summaries. No success or speed
assertions: one short episode says nothing about either."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported in this process (the tests after need it)
pytest.importorskip("metaworld")

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "closedloop.py"


@pytest.fixture(scope="module")
def closedloop():
    spec = importlib.util.spec_from_file_location("w2vla_bench_closedloop", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hogs_run_while_the_block_runs_and_are_reaped_after(closedloop):

    def alive(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(") ")[-1][0] not in "ZX"  # a zombie is dead
        except FileNotFoundError:
            return False

    with closedloop.hogs(2) as procs:
        assert len(procs) == 2 and all(alive(p.pid) for p in procs)
        # under the normal scheduler even when this process runs SCHED_FIFO (a hog that inherited a real-time
        # policy would never yield its core)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(os.sched_getscheduler(p.pid) != os.SCHED_OTHER for p in procs):
            time.sleep(0.05)
        assert all(os.sched_getscheduler(p.pid) == os.SCHED_OTHER for p in procs)
    assert not any(alive(p.pid) for p in procs), [p.pid for p in procs]


@pytest.mark.parametrize(
    "args, says",
    [
        (["--order", "quiet"], "--order"),
        (["--order", "quiet,quiet"], "--order"),
        (["--hogs", "0"], "--hogs"),
        (["--", "--latency-ms", "80"], "--latency-ms"),
    ],
)
def test_bad_flags_exit_2_naming_them(closedloop, capsys, args, says):
    with pytest.raises(SystemExit) as e:
        closedloop.main(args)
    assert e.value.code == 2 and says in capsys.readouterr().err


def test_a_short_run_reports_both_conditions_from_the_demo_summaries():
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--episodes", "1", "--hogs", "1", "--order", "hog,quiet", "--json"]
        + ["--", "--max-steps", "12"],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["benchmark"] == "closedloop" and out["order"] == ["hog", "quiet"] and out["hogs"] == 1
    assert out["demo_flags"] == ["--max-steps", "12"]
    assert [r["condition"] for r in out["rows"]] == ["hog", "quiet"]
    for r in out["rows"]:
        s = out["summaries"][r["condition"]]
        assert s["episodes"] == r["episodes"] == 1 and s["max_steps"] == 12 and s["latency"] == "measured"
        assert r["successes"] == s["successes"] and r["ci95"] == s["success_ci95"]
        assert r["chunk_ms_p50"] == s["chunk_latency_ms"]["p50"] > 0 and r["starved_ticks"] == s["starved_ticks"]
    rates = {r["condition"]: r["success_rate"] for r in out["rows"]}
    assert out["gap_points"] == pytest.approx(100 * (rates["quiet"] - rates["hog"]))
    assert out["target_met"] == (out["gap_points"] <= 5)
