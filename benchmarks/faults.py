"""Fault recovery benchmark: a robot (W2VLAClient + RealtimeController) through a server kill, a restart and a
network stall, against a real `w2vla-serve` process on 127.0.0.1.

    python benchmarks/faults.py                                   # the three scenarios, 3 repetitions each
    python benchmarks/faults.py --scenarios kill9 --reps 5 --blend rtc
    python benchmarks/faults.py --reps 1 --json                   # one JSON line only

Scenarios (each repetition: play `--before-s` seconds, inject the fault, play until `--after-s` seconds after the
server or the network is back):

* **kill9**: `kill -9` of the server mid-episode, then a new server on the same port.
* **restart**: SIGTERM (the server drains and exits 0) with two robots' sessions live, then a new server.
* **stall**: the robot talks to the server through a TCP proxy that stops forwarding, both ways, for `--stall-s`;
  the server keeps running (and keeps the session).

Per scenario it prints, over the repetitions (and robots): the outage (fault to server ready, or the stall),
the time from "back" (the new server's `ready` log line, or the end of the stall) to the first control tick that
plays a fresh chunk again (p50/max), the held ticks (control ticks on which the controller had no chunk to play
and held), whether every held tick sent the hold policy's action (the last action sent, or `safe_action`),
the largest tick-to-tick action change in the first second after control resumed and the largest gap the
controller had to bridge there (new chunk against the held action), sessions re-created, the step of the first
chunk after the fault, and errors: exceptions out of the control loop (must be 0) and failed requests (the
controller retried them).

Server restarts are cheap here: the script starts one helper process that imports the server's modules (torch,
transformers: the slow part of a start) and forks each server from it, so a restart costs what a real one costs
after the imports (load the checkpoint, start gRPC, warm up). The forked child runs `w2vla_server.cli.main`, the
entry point of `w2vla-serve`, unchanged. Loopback only; bounded: `--reps` repetitions, seconds each.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import platform
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "client"))  # runs from a checkout too

from w2vla_client import RealtimeController, W2VLAClient  # noqa: E402
from w2vla_client.types import ActionChunk, Metadata  # noqa: E402

DEFAULT_CKPT = ROOT / "w2vla_sim" / "assets" / "tiny"
SCENARIOS = ("kill9", "restart", "stall")

# The helper process: imports what a server start imports, then forks one `w2vla_server.cli.main(argv)` per
# "start" line on stdin, and reports "started PID" / "exited PID RC" on stdout. Nothing in it starts a thread or
# touches torch before forking.
_FORKSERVER = r"""
import os, signal, sys
from w2vla_server import cli
import torch  # noqa: F401
import w2vla_core.checkpoint, w2vla_core.model  # noqa: F401
import w2vla_server.engine, w2vla_server.launch  # noqa: F401
from w2vla_server.transports import grpc_service  # noqa: F401

def say(text):
    os.write(1, (text + "\n").encode())

def reap(*_):
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        say(f"exited {pid} {os.waitstatus_to_exitcode(status)}")

signal.signal(signal.SIGCHLD, reap)
signal.signal(signal.SIGINT, signal.SIG_IGN)
say("forkserver ready")
for line in sys.stdin:
    argv = line.split()
    if not argv:
        continue
    pid = os.fork()
    if pid == 0:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        null = os.open(os.devnull, os.O_RDWR)
        os.dup2(null, 0)
        os.dup2(null, 1)
        try:
            rc = cli.main(argv)
        except BaseException:
            import traceback
            traceback.print_exc()
            rc = 1
        sys.stderr.flush()
        os._exit(rc)
    say(f"started {pid}")
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """One forked `w2vla-serve`: its pid, when it logged `ready`, its exit code."""

    def __init__(self, pid: int, port: int) -> None:
        self.pid = pid
        self.port = port
        self.ready = threading.Event()
        self.t_ready: float | None = None
        self.exited = threading.Event()
        self.rc: int | None = None

    def signal(self, sig: int) -> float:
        """Send `sig`; returns the time it was sent."""
        t = time.monotonic()
        os.kill(self.pid, sig)
        return t

    def wait_exit(self, timeout_s: float = 30.0) -> int:
        if not self.exited.wait(timeout_s):
            raise TimeoutError(f"server pid {self.pid} still running {timeout_s} s after it was told to stop")
        assert self.rc is not None
        return self.rc

    def wait_ready(self, timeout_s: float = 120.0) -> float:
        if not self.ready.wait(timeout_s):
            raise TimeoutError(f"server pid {self.pid} not ready within {timeout_s} s")
        assert self.t_ready is not None
        return self.t_ready


class ForkServer:
    """Starts `w2vla-serve` processes fast (see the module docstring); every server's log lines are in `log`."""

    def __init__(self, ckpt: Path = DEFAULT_CKPT, extra_args: tuple[str, ...] = (), timeout_s: float = 180.0) -> None:
        self.ckpt = Path(ckpt)
        self.extra_args = tuple(extra_args)
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self.p = subprocess.Popen(
            [sys.executable, "-c", _FORKSERVER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.log: list[tuple[float, str]] = []
        self._events: queue.Queue[str] = queue.Queue()
        self._servers: dict[int, ServerProcess] = {}
        self._current: ServerProcess | None = None
        self._lock = threading.Lock()
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()
        if self._expect("forkserver ready", timeout_s) is None:
            self.close()
            raise RuntimeError("the fork server did not start; its log:\n" + self.log_text())

    def _read_stdout(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            line = line.strip()
            m = re.fullmatch(r"exited (\d+) (-?\d+)", line)
            if m:
                srv = self._servers.get(int(m.group(1)))
                if srv is not None:
                    srv.rc = int(m.group(2))
                    srv.exited.set()
                continue
            self._events.put(line)

    def _read_stderr(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            t = time.monotonic()
            with self._lock:
                self.log.append((t, line))
                cur = self._current
            if cur is not None and cur.t_ready is None and re.search(r"INFO w2vla_server: ready \(", line):
                cur.t_ready = t
                cur.ready.set()

    def _expect(self, prefix: str, timeout_s: float) -> str | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                line = self._events.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None:
                    return None
                continue
            if line.startswith(prefix):
                return line
        return None

    def start(self, port: int) -> ServerProcess:
        """Fork a server on `port` (not waiting for it to be ready)."""
        argv = ["--ckpt", str(self.ckpt), "--grpc-port", str(port), "--no-http", "--device", "cpu", "--seed", "0"]
        argv += list(self.extra_args)
        assert self.p.stdin is not None
        with self._lock:  # the `ready` line is matched to the newest server
            self.p.stdin.write(" ".join(argv) + "\n")
            self.p.stdin.flush()
            line = self._expect("started ", 30.0)
            if line is None:
                raise RuntimeError("the fork server did not start a server; its log:\n" + self.log_text())
            srv = ServerProcess(int(line.split()[1]), port)
            self._servers[srv.pid] = srv
            self._current = srv
        return srv

    def log_text(self, since: float = 0.0) -> str:
        with self._lock:
            return "".join(line for t, line in self.log if t >= since)

    def close(self) -> None:
        for srv in list(self._servers.values()):
            if not srv.exited.is_set():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(srv.pid, signal.SIGKILL)
                srv.exited.wait(5.0)
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)

    def __enter__(self) -> ForkServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StallProxy:
    """A TCP proxy on 127.0.0.1 in front of `upstream_port`; `stall(s)` stops all forwarding, both ways, for s."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream = ("127.0.0.1", int(upstream_port))
        self._lsock = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._lsock.getsockname()[1])
        self._go = threading.Event()
        self._go.set()
        self._closed = False
        self._socks: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True, name="stall-proxy-accept").start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                c, _ = self._lsock.accept()
            except OSError:
                return
            try:
                u = socket.create_connection(self.upstream, timeout=5.0)
            except OSError:
                c.close()
                continue
            u.settimeout(None)
            for s in (c, u):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._socks += [c, u]
            threading.Thread(target=self._pump, args=(c, u), daemon=True).start()
            threading.Thread(target=self._pump, args=(u, c), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(1 << 16)
                if not data:
                    break
                self._go.wait()  # stalled: the bytes wait here (and the kernel buffers what follows)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def pause(self) -> float:
        self._go.clear()
        return time.monotonic()

    def resume(self) -> float:
        self._go.set()
        return time.monotonic()

    def close(self) -> None:
        self._closed = True
        self._go.set()
        self._lsock.close()
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()


# ----------------------------------------------------------------------------------------------- one robot
@dataclass
class Call:
    t_start: float
    t_end: float
    ok: bool
    start_step: int = -1
    session_recreated: bool = False
    error: str = ""


class RecordingPolicy:
    """Passes `act` to the client and records each call's times and what came back."""

    def __init__(self, client: W2VLAClient) -> None:
        self.client = client
        self.metadata: Metadata = client.metadata
        self.calls: list[Call] = []

    def act(self, obs: Any, reconnect_timeout_s: float | None = None) -> ActionChunk:
        t0 = time.monotonic()
        try:
            ch = self.client.act(obs, reconnect_timeout_s=reconnect_timeout_s)
        except Exception as e:
            self.calls.append(Call(t0, time.monotonic(), False, error=f"{type(e).__name__}: {e}"))
            raise
        self.calls.append(Call(t0, time.monotonic(), True, ch.start_step, ch.session_recreated))
        return ch


class Robot:
    """A W2VLAClient and a RealtimeController whose push loop records every tick (time, action, starved)."""

    def __init__(self, port: int, control_hz: float, policy_hz: float, blend: str, **client_kw: Any) -> None:
        self.client = W2VLAClient(f"127.0.0.1:{port}", **client_kw)
        self.policy = RecordingPolicy(self.client)
        md = self.policy.metadata
        rng = np.random.default_rng(port)
        self._obs = {
            "images": {v: rng.integers(0, 256, (md.image_size, md.image_size, 3), np.uint8) for v in md.required_views},
            "state": np.zeros(md.state_dim, np.float32),
            "prompt": "pick up the red cube",
        }
        self.ticks: list[tuple[float, np.ndarray, bool]] = []
        self.ctrl = RealtimeController(
            self.policy,
            control_hz=control_hz,
            policy_hz=policy_hz,
            blend=blend,
            get_observation=lambda: self._obs,
            send_action=self._send,
        )

    def _send(self, a: np.ndarray) -> None:
        self.ticks.append((time.monotonic(), np.array(a, dtype=np.float64), self.ctrl.starved))

    def start(self) -> Robot:
        self.ctrl.start(timeout_s=60.0)
        return self

    def close(self) -> None:
        self.ctrl.stop()
        self.client.close()


@dataclass
class Outcome:
    """One robot through one fault."""

    scenario: str
    outage_s: float  # fault to back (server ready / stall over)
    resume_s: float  # back to the first tick that plays a chunk again (nan: never)
    held_ticks: int  # starved ticks from the fault to the resume
    hold_ok: bool  # every held tick sent the hold policy's action
    hold_max_dev: float  # largest deviation of a held tick from that action
    resume_jump: float  # largest tick-to-tick action change in the second after the resume
    resume_gap: float  # largest gap between the new chunk and the held action when control resumed
    steady_jump: float  # largest tick-to-tick change before the fault (reference)
    sessions_recreated: int  # client.sessions_recreated during the fault
    first_step: int  # start_step of the first chunk received after back
    first_obs_age_s: float  # how old that chunk's observation was when it arrived
    loop_errors: int  # exceptions out of the control loop
    failed_requests: int  # requests that failed (and were retried by the controller)
    log: list[str] = field(default_factory=list)  # the client's warnings during the fault


def analyse(robot: Robot, scenario: str, t_fault: float, t_back: float, end: float) -> Outcome:
    ticks = [x for x in robot.ticks if x[0] <= end]
    ts = np.array([x[0] for x in ticks])
    acts = np.stack([x[1] for x in ticks])
    starved = np.array([x[2] for x in ticks], dtype=bool)
    i_fault = int(np.searchsorted(ts, t_fault))
    fresh = np.nonzero((ts >= t_back) & ~starved)[0]
    i_res = int(fresh[0]) if len(fresh) else len(ts)
    resume_s = float(ts[i_res] - t_back) if len(fresh) else float("nan")
    # Held ticks between the fault and the resume, each checked against the hold policy.
    held = [i for i in range(i_fault, i_res) if starved[i]]
    safe = robot.ctrl.safe_action
    dev = 0.0
    for i in held:
        j = i - 1
        if safe is not None and not callable(safe):
            want = np.asarray(safe, dtype=np.float64)
        else:  # the last action sent before this run of held ticks
            while j >= 0 and starved[j]:
                j -= 1
            want = acts[j] if j >= 0 else acts[i]
        dev = max(dev, float(np.max(np.abs(acts[i] - want))))
    lin = ~robot.ctrl._step_mask if robot.ctrl._step_mask is not None else np.ones(acts.shape[1], bool)
    d = np.abs(np.diff(acts[:, lin], axis=0)).max(axis=1) if len(acts) > 1 else np.zeros(0)
    win = np.nonzero((ts[1:] >= ts[i_res] - 1e-9) & (ts[1:] <= ts[i_res] + 1.0))[0] if len(fresh) else []
    resume_jump = float(d[win].max()) if len(win) else float("nan")
    steady = d[: max(0, i_fault - 1)]
    calls_after = [c for c in robot.policy.calls if c.ok and c.t_end >= t_back]
    first = calls_after[0] if calls_after else None
    gaps = robot.ctrl.stats().switch_gaps
    return Outcome(
        scenario=scenario,
        outage_s=t_back - t_fault,
        resume_s=resume_s,
        held_ticks=len(held),
        hold_ok=dev <= 1e-9,
        hold_max_dev=dev,
        resume_jump=resume_jump,
        resume_gap=max(gaps[-3:]) if gaps else 0.0,
        steady_jump=float(steady.max()) if len(steady) else 0.0,
        sessions_recreated=robot.client.sessions_recreated,
        first_step=first.start_step if first else -1,
        first_obs_age_s=(first.t_end - first.t_start) if first else float("nan"),
        loop_errors=int(robot.ctrl.error is not None),
        failed_requests=sum(1 for c in robot.policy.calls if not c.ok and c.t_start >= t_fault - 1.0),
    )


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[tuple[float, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append((time.monotonic(), f"{record.levelname} {record.name}: {record.getMessage()}"))


def run_scenario(
    fs: ForkServer,
    scenario: str,
    port: int,
    server: ServerProcess,
    *,
    control_hz: float = 100.0,
    policy_hz: float = 10.0,
    blend: str = "crossfade",
    before_s: float = 1.0,
    after_s: float = 1.5,
    stall_s: float = 1.0,
    robots: int | None = None,
) -> tuple[list[Outcome], ServerProcess]:
    """One repetition of `scenario` on the running `server`; returns the outcomes and the server now running."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: expected one of {SCENARIOS}, got {scenario!r}")
    n_robots = robots if robots is not None else (2 if scenario == "restart" else 1)
    cap = _Capture()
    lg = logging.getLogger("w2vla_client")
    level = lg.level
    lg.setLevel(logging.INFO)
    lg.addHandler(cap)
    proxy = StallProxy(port) if scenario == "stall" else None
    target = proxy.port if proxy is not None else port
    bots: list[Robot] = []
    try:
        for _ in range(n_robots):
            bots.append(Robot(target, control_hz, policy_hz, blend).start())
        time.sleep(before_s)
        if scenario == "stall":
            assert proxy is not None
            t_fault = proxy.pause()
            time.sleep(stall_s)
            t_back = proxy.resume()
        else:
            t_fault = server.signal(signal.SIGKILL if scenario == "kill9" else signal.SIGTERM)
            rc = server.wait_exit(60.0)
            if scenario == "restart" and rc != 0:
                raise RuntimeError(f"the server exited {rc} after SIGTERM; its log:\n{fs.log_text(t_fault)}")
            server = fs.start(port)
            t_back = server.wait_ready()
        end = t_back + after_s
        time.sleep(max(0.0, end - time.monotonic()))
        for b in bots:
            b.ctrl.stop()
        out = []
        for b in bots:
            o = analyse(b, scenario, t_fault, t_back, end)
            o.log = [line for t, line in cap.lines if t >= t_fault]
            out.append(o)
        return out, server
    finally:
        lg.removeHandler(cap)
        lg.setLevel(level)
        for b in bots:
            b.close()
        if proxy is not None:
            proxy.close()


# ----------------------------------------------------------------------------------------------- report
def _p(values: list[float], q: float) -> float:
    v = [x for x in values if x == x]
    return float(np.percentile(v, q)) if v else float("nan")


def summarize(outcomes: list[Outcome]) -> dict[str, Any]:
    res = [o.resume_s for o in outcomes]
    return {
        "n": len(outcomes),
        "outage_s_p50": _p([o.outage_s for o in outcomes], 50),
        "outage_s_max": _p([o.outage_s for o in outcomes], 100),
        "resume_s_p50": _p(res, 50),
        "resume_s_max": float("nan") if any(r != r for r in res) else _p(res, 100),
        "never_resumed": sum(1 for r in res if r != r),
        "held_ticks_p50": _p([float(o.held_ticks) for o in outcomes], 50),
        "held_ticks_max": max((o.held_ticks for o in outcomes), default=0),
        "hold_ok": all(o.hold_ok for o in outcomes),
        "resume_jump_max": _p([o.resume_jump for o in outcomes], 100),
        "resume_gap_max": _p([o.resume_gap for o in outcomes], 100),
        "steady_jump_max": _p([o.steady_jump for o in outcomes], 100),
        "sessions_recreated": sum(o.sessions_recreated for o in outcomes),
        "first_steps": sorted({o.first_step for o in outcomes}),
        "first_obs_age_s_max": _p([o.first_obs_age_s for o in outcomes], 100),
        "loop_errors": sum(o.loop_errors for o in outcomes),
        "failed_requests": sum(o.failed_requests for o in outcomes),
    }


COLUMNS = (
    ("scenario", "{}"),
    ("n", "{}"),
    ("outage_s_p50", "{:.2f}"),
    ("resume_s_p50", "{:.2f}"),
    ("resume_s_max", "{:.2f}"),
    ("held_ticks_p50", "{:.0f}"),
    ("hold_ok", "{}"),
    ("resume_jump_max", "{:.3f}"),
    ("resume_gap_max", "{:.3f}"),
    ("steady_jump_max", "{:.3f}"),
    ("sessions_recreated", "{}"),
    ("first_steps", "{}"),
    ("loop_errors", "{}"),
    ("failed_requests", "{}"),
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ckpt", default=str(DEFAULT_CKPT), help="checkpoint to serve (default: the bundled tiny one)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {SCENARIOS}")
    ap.add_argument("--reps", type=int, default=3, help="repetitions per scenario (default 3)")
    ap.add_argument("--control-hz", type=float, default=100.0, help="the robot's control rate (default 100)")
    ap.add_argument("--policy-hz", type=float, default=10.0, help="rate of the actions in a chunk (default 10)")
    ap.add_argument("--blend", choices=("crossfade", "rtc", "none"), default="crossfade", help="controller blend")
    ap.add_argument("--before-s", type=float, default=1.0, help="seconds played before each fault (default 1)")
    ap.add_argument("--after-s", type=float, default=1.5, help="seconds played after the server is back (1.5)")
    ap.add_argument("--stall-s", type=float, default=1.0, help="length of the network stall (default 1)")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args(argv)
    scen = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    bad = [s for s in scen if s not in SCENARIOS]
    if bad or not scen:
        ap.error(f"--scenarios: expected a comma-separated subset of {SCENARIOS}, got {args.scenarios!r}")
    if args.reps < 1:
        ap.error(f"--reps: expected >= 1, got {args.reps}")
    if not Path(args.ckpt).is_dir():
        print(f"faults.py: --ckpt {args.ckpt}: no such checkpoint directory", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.ERROR)
    t0 = time.monotonic()
    results: dict[str, dict[str, Any]] = {}
    port = free_port()
    with ForkServer(Path(args.ckpt)) as fs:
        server = fs.start(port)
        server.wait_ready()
        for s in scen:
            outs: list[Outcome] = []
            for _ in range(args.reps):
                o, server = run_scenario(
                    fs,
                    s,
                    port,
                    server,
                    control_hz=args.control_hz,
                    policy_hz=args.policy_hz,
                    blend=args.blend,
                    before_s=args.before_s,
                    after_s=args.after_s,
                    stall_s=args.stall_s,
                )
                outs += o
            results[s] = summarize(outs)
    report = {
        "benchmark": "faults",
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "blend": args.blend,
        "control_hz": args.control_hz,
        "policy_hz": args.policy_hz,
        "stall_s": args.stall_s,
        "reps": args.reps,
        "wall_s": round(time.monotonic() - t0, 1),
        "scenarios": results,
    }
    if not args.json:
        head = [c for c, _ in COLUMNS]
        rows = [[f.format(s if c == "scenario" else results[s][c]) for c, f in COLUMNS] for s in results]
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
        print("  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)))
        for r in rows:
            print("  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)))
    print(json.dumps(report, default=lambda x: asdict(x) if hasattr(x, "__dataclass_fields__") else str(x)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
