"""Closed-loop success quiet and under a CPU hog: `w2vla-demo` with the measured round trip, on the same layouts.

    python benchmarks/closedloop.py                                   # 30 layouts (100-129), quiet then 4 hogs
    python benchmarks/closedloop.py --episodes 100 --hogs 4 --order hog,quiet
    python benchmarks/closedloop.py --ckpt runs/pp --episodes 50 -- --blend rtc   # after --: w2vla-demo flags
    python benchmarks/closedloop.py -- --nice -10                     # the demo above the hogs' priority (root)

What it measures: `python -m w2vla_sim.demo` (the in-process gRPC server and the client's RealtimeController on
Meta-World, the world charged the *measured* round trip of every chunk, so a slow server costs success) twice on the
same fresh layouts, once on the machine as it is ("quiet") and once while `--hogs` busy-loop processes compete for
the CPU ("hog"; each spins `while True: pass` at normal priority, started before the run and killed after it). A
2-core machine with 4 hogs has a load average near 6, the load under which a shared VM's round trip triples.

Per condition: success over n episodes with its 95 % Wilson interval, chunk round trip p50/p90/max, starved ticks
(no action left), stale chunks (arrived with every action past), slowed ticks (played below full speed) and the
one-minute load average at the end. The target of the real-time stack is a hog success within 5 points of quiet:
the controller's delay estimate, slowing down and early requests absorb the longer round trip. The JSON line at
the end holds both summaries (as `w2vla-demo` prints them), `gap_points` (quiet minus hog, in percentage points)
and `target_met`.

The two conditions run one after the other, so other tenants of the machine count in both; `--order` swaps them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOG = "while True:\n    pass\n"


def _normal_scheduler() -> None:
    """A child (a hog, the demo) under the normal scheduler and on every CPU, whatever its parent's policy: a busy
    loop that inherited SCHED_FIFO would never yield its core, not even to the process that kills it."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, range(os.cpu_count() or 1))


CONDITIONS = ("quiet", "hog")


@contextlib.contextmanager
def hogs(k: int) -> Iterator[list[subprocess.Popen]]:
    """`k` busy-loop processes for the duration of the block (killed, and reaped, after it)."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", HOG],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=_normal_scheduler,
        )
        for _ in range(k)
    ]
    try:
        yield procs
    finally:
        # SIGKILL each, then reap with a bound: a hog left running would load everything after the benchmark.
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
        for p in procs:
            with contextlib.suppress(ChildProcessError, subprocess.TimeoutExpired):
                p.wait(timeout=10)


def run_demo(a: argparse.Namespace, extra: Sequence[str]) -> dict:
    """One `w2vla-demo` run in a child process; its summary (the JSON line it ends with)."""
    cmd = [sys.executable, "-m", "w2vla_sim.demo", "--episodes", str(a.episodes), "--seed-offset", str(a.seed_offset)]
    cmd += ["--quiet", "--threads", str(a.threads)]
    if a.ckpt:
        cmd += ["--ckpt", a.ckpt]
    cmd += list(extra)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT, preexec_fn=_normal_scheduler)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"w2vla-demo exited {p.returncode}: {(p.stderr or p.stdout)[-2000:]}")
    return json.loads(lines[-1])


def row(name: str, s: dict, load: float) -> dict:
    lo, hi = s["success_ci95"]
    lat = s["chunk_latency_ms"]
    return {
        "condition": name,
        "successes": s["successes"],
        "episodes": s["episodes"],
        "success_rate": s["success_rate"],
        "ci95": [lo, hi],
        "chunk_ms_p50": lat.get("p50"),
        "chunk_ms_p90": lat.get("p90"),
        "chunk_ms_max": lat.get("max"),
        "starved_ticks": s["starved_ticks"],
        "stale_chunks": s["stale_chunks"],
        "slowed_ticks": s["slowed_ticks"],
        "load_avg_1m": round(load, 2),
        "nice": s.get("nice"),  # the demo's (w2vla-demo --nice; the hogs run at 0)
        "autogroup_nice": s.get("autogroup_nice"),  # its session's group (each hog has a session of its own)
        "wall_s": s["wall_s"],
    }


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ckpt", default=None, help="checkpoint folder (default: the bundled one)")
    ap.add_argument("--episodes", type=int, default=30, help="layouts per condition (default 30)")
    ap.add_argument("--seed-offset", type=int, default=100, help="first layout (default 100)")
    ap.add_argument("--hogs", type=int, default=4, help="busy-loop processes in the hog condition (default 4)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the demo's server (default 1)")
    ap.add_argument("--order", default="quiet,hog", help="conditions in run order (default quiet,hog)")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1 :]
    ap = build_parser()
    a = ap.parse_args(argv)
    order = [c.strip() for c in a.order.split(",") if c.strip()]
    if sorted(order) != sorted(CONDITIONS):
        ap.error(f"--order: expected quiet and hog once each, comma-separated; got {a.order!r}")
    if a.episodes < 1 or a.hogs < 1:
        ap.error(f"--episodes and --hogs: expected >= 1; got {a.episodes} and {a.hogs}")
    if any(f in extra for f in ("--latency-ms", "--episodes", "--seed-offset")):
        ap.error("after --: --latency-ms, --episodes and --seed-offset are this benchmark's to set")
    rows, summaries = {}, {}
    for name in order:
        t0 = time.perf_counter()
        if not a.json:
            print(f"closedloop: {name}: {a.episodes} episodes from layout {a.seed_offset} ...", flush=True)
        with hogs(a.hogs) if name == "hog" else contextlib.nullcontext():
            s = run_demo(a, extra)
            load = os.getloadavg()[0]
        summaries[name], rows[name] = s, row(name, s, load)
        if not a.json:
            print(f"closedloop: {name} done in {time.perf_counter() - t0:.0f} s", flush=True)
    gap = round(100 * (rows["quiet"]["success_rate"] - rows["hog"]["success_rate"]), 1)
    if not a.json:
        print(
            f"{'condition':<9} {'success':>9} {'95% CI':>11} {'chunk p50':>10} {'p90':>7} {'max':>7} "
            f"{'starved':>8} {'stale':>6} {'slowed':>7} {'load':>5}"
        )
        for r in (rows[c] for c in order):
            lo, hi = r["ci95"]
            print(
                f"{r['condition']:<9} {r['successes']:>4}/{r['episodes']:<4} {lo:>5.0%}-{hi:<5.0%} "
                f"{r['chunk_ms_p50']:>8} ms {r['chunk_ms_p90']:>7} {r['chunk_ms_max']:>7} {r['starved_ticks']:>8} "
                f"{r['stale_chunks']:>6} {r['slowed_ticks']:>7} {r['load_avg_1m']:>5}"
            )
        print(f"gap quiet - hog: {gap:+g} points (target <= 5)")
    out = {
        "benchmark": "closedloop",
        "rows": [rows[c] for c in order],
        "gap_points": gap,
        "target_met": gap <= 5,
        "hogs": a.hogs,
        "order": order,
        "demo_flags": extra,
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "summaries": summaries,
    }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
