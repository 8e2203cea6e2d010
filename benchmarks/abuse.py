"""Abuse benchmark: every attack of docs/security.md against one real server while 4 honest robots act at 10 Hz.

    python benchmarks/abuse.py                                   # all attacks, 8 s each, about 3 min
    python benchmarks/abuse.py --attacks http_slowloris,sessions --attack-s 5
    python benchmarks/abuse.py --quick --json                    # smoke test: small counts, 2 s per attack
    python benchmarks/abuse.py --no-token --strict               # a server without a token; exit 1 on a miss

The script starts `python -m w2vla_server --ckpt w2vla_sim/assets/tiny` in a child process with gRPC, HTTP,
openpi, StarVLA (and Zenoh when installed) on free ports of 127.0.0.1, with a random `--token` unless
`--no-token`, and with short deadlines (`--server-deadlines`, below) so that each one fires inside an attack
window. Then a second child process, the *observer*, runs the honest side: 4 robots (2 `W2VLAClient` over gRPC,
1 `W2VLAClient` over HTTP, 1 `openpi-client` over the openpi websocket), each sending one observation every
100 ms (10 Hz, a skipped tick when a reply is late), plus health probes every 250 ms (a gRPC `grpc.health.v1`
Check on a kept channel and an HTTP `GET /healthz` on a fresh connection, 1 s deadline each) and the server's
memory every 100 ms (`VmRSS` of the server and of its child processes, `VmHWM`). The honest side runs in its own
process so that the attackers' Python threads do not share its GIL.

Phases, in order: `quiet` (`--quiet-s`, no attack: the baseline), then each attack for `--attack-s` seconds,
each but the first preceded by a quiet window of `--pause-s` seconds (its own baseline: on a shared machine the
load moves during a run, so an attack's p99 is compared with the quiet p99 just before it; the ratio against the
first quiet window is in the JSON too) and followed by `--settle-s` seconds that count nowhere. Every attacker
comes from its own loopback address (127.0.0.11, 127.0.0.12, ...): another host for the server's per-client
limits, as an abuser on the robot network is. Attacks that need a valid caller (bodies that must be parsed,
sessions) send the token: the worst case. Request and connection floods are capped at `--rate` per second.
Everything stays on 127.0.0.0/8; counts and time are bounded (a request in flight when the window closes is
waited for, at most 60 s).

Attacks (`--attacks a,b` picks some; `cpu_control` is not an attack but the control the others are read against):

- cpu_control: one process spinning on a core for the window, nothing sent: what CPU contention alone does.
- grpc_headers: HTTP/2 HEADERS of unary `Act` calls with no token and no message, 200 open at once (more than the
  32 concurrent data calls), re-opened as the server ends them.
- grpc_idle_streams: 64 `Stream` calls with the token (when there is one) that never send a message.
- http_slowloris: 200 connections; half send a request head 1 byte/s, half a head with `content-length: 100000`
  and then 1 body byte/s.
- http_png_bomb: JSON acts carrying a 13000 x 13000 1-bit PNG (about 20 KB base64) as an image, 2 senders.
- http_big_json: a 20 MiB JSON act (a nested-list wrist history), back to back.
- http_deep_json: JSON nested 100,000 deep, unclosed, and an object 5,000 deep, 2 senders.
- malformed: JSON acts with dims 2^64, "1e30", (0, 2^62, 2^62), 9 dims, a dtype spec, 65 views, a step past
  int64, huge ints, NaN/inf timestamps, a null or empty body, broken JSON; gRPC acts (protobuf, with the token)
  with shapes (0, 2^62, 2^62), 2^31, 70 dims, int64 max.
- sessions: HTTP sessions until the per-client quota refuses, a StarVLA message with 100 examples, then more of
  both; meanwhile a fresh client on 127.0.0.1 creates and closes a session every second.
- openpi_idle: 500 openpi websocket connections that send nothing, topped up as the server closes or refuses them.
- oversized: HTTP bodies declared at 1 GiB, chunked HTTP bodies past 32 MiB, openpi frames declared at 40 MiB,
  gRPC messages declared at 100 MiB.

Output: a table with one row per phase, and with `--json` one JSON line per phase and a final summary line. A
phase meets the target when the honest robots had no errors, their p99 round trip stayed under 2x the quiet p99,
and every health probe was answered within 1 s. Exit status: 0 (1 with `--strict` when a target is missed, 2 on
a usage or start-up problem).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import math
import os
import platform
import re
import resource
import secrets
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
try:  # an editable install provides these; a bare copy of the repository may not
    import w2vla_client  # noqa: F401
except ImportError:  # pragma: no cover - depends on the install
    for p in (REPO, REPO / "server", REPO / "client"):
        sys.path.insert(0, str(p))

MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "16777216", "MALLOC_TRIM_THRESHOLD_": "268435456"}  # w2vla_client.tuning
HZ = 10.0
PROBE_DEADLINE_S = 1.0
ACT = "/w2vla.v1.PolicyService/Act"
STREAM = "/w2vla.v1.PolicyService/Stream"
# Deadlines the spawned server gets by default, so each fires inside an attack window (the shipped defaults,
# 10 / 30 / 10 / 60 / 60 s, would outlast it): --server-deadlines default keeps the shipped ones.
SHORT_DEADLINES = [
    "--http-header-timeout-s",
    "2",
    "--http-body-timeout-s",
    "3",
    "--grpc-message-timeout-s",
    "2",
    "--grpc-idle-timeout-s",
    "3",
    "--ws-idle-timeout-s",
    "3",
]


class AbuseError(Exception):
    """A usage or start-up problem (exit status 2)."""


# ----------------------------------------------------------------------------------------------- helpers
def pct(xs: Sequence[float]) -> dict[str, float | None]:
    if not len(xs):
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(xs, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def rounded(x: Any, nd: int = 2) -> Any:
    if isinstance(x, float):
        return None if not math.isfinite(x) else round(x, nd)
    if isinstance(x, dict):
        return {k: rounded(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v, nd) for v in x]
    return x


class Rate:
    """At most `per_s` events per second (shared by the threads of one attack)."""

    def __init__(self, per_s: float) -> None:
        self.gap = 1.0 / per_s
        self.next = time.monotonic()
        self.lock = threading.Lock()

    def wait(self, stop: threading.Event) -> bool:
        with self.lock:
            now = time.monotonic()
            t = max(self.next, now)
            self.next = t + self.gap
        if t > now:
            return not stop.wait(t - now)
        return not stop.is_set()


def tcp(port: int, src: str, timeout: float = 5.0) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout, source_address=(src, 0))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def http_request(
    port: int,
    src: str,
    method: str,
    path: str,
    body: bytes = b"",
    headers: dict[str, str] | None = None,
    timeout: float = 30.0,
) -> tuple[int, bytes]:
    """One HTTP/1.1 request on a fresh connection from `src`; -> (status, body). Raw sockets: httpx cannot pick a
    source address per request as cheaply, and this is also what an abuser writes."""
    h = {"host": f"127.0.0.1:{port}", "connection": "close", **(headers or {})}
    if body or method in ("POST", "PUT"):
        h.setdefault("content-length", str(len(body)))
    head = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items()) + "\r\n"
    with tcp(port, src, timeout) as s:
        s.settimeout(timeout)
        with contextlib.suppress(OSError):  # the server may reply (413) and close before the body is sent
            s.sendall(head.encode() + body)
        return read_reply(s)


def read_reply(s: socket.socket) -> tuple[int, bytes]:
    buf = b""
    while b"\r\n\r\n" not in buf:
        try:
            chunk = s.recv(65536)
        except OSError:
            chunk = b""
        if not chunk:
            break
        buf += chunk
    head, _, rest = buf.partition(b"\r\n\r\n")
    m = re.match(rb"HTTP/1\.[01] (\d{3})", head)
    if not m:
        return 0, buf[:200]
    n = re.search(rb"(?im)^content-length:\s*(\d+)", head)
    want = int(n.group(1)) if n else None
    while want is not None and len(rest) < want:
        try:
            chunk = s.recv(65536)
        except OSError:
            break
        if not chunk:
            break
        rest += chunk
    return int(m.group(1)), rest


def error_field(body: bytes) -> str:
    try:
        d = json.loads(body)
        return str(d.get("field", "")) if isinstance(d, dict) else ""
    except ValueError:
        return ""


# ----------------------------------------------------------------------------------------------- HTTP/2 by hand
def _hpack_literal(name: str, value: str) -> bytes:
    """HPACK "literal header field without indexing, new name", no Huffman coding (RFC 7541 6.2.2)."""

    def string(s: str) -> bytes:
        b = s.encode()
        if len(b) < 127:
            return bytes([len(b)]) + b
        n, out = len(b) - 127, bytearray([127])
        while n >= 128:
            out.append(n % 128 + 128)
            n //= 128
        out.append(n)
        return bytes(out) + b

    return b"\x00" + string(name) + string(value)


def h2_frame(kind: int, flags: int, stream: int, payload: bytes = b"") -> bytes:
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload


class H2Flood:
    """One HTTP/2 connection to the gRPC port that opens calls (HEADERS, no message) and records when the server
    ends each one (trailers with END_STREAM, or RST_STREAM). It answers SETTINGS and PING as a client must; no
    HPACK decoding: the status codes of such calls come from `grpc_status_sample`."""

    def __init__(self, port: int, src: str, path: str, token: str | None) -> None:
        self.sock = tcp(port, src)
        self.port, self.path, self.token = port, path, token
        self.lock = threading.Lock()
        self.next_id = 1
        self.opened: dict[int, float] = {}
        self.close_s: list[float] = []
        self.rst = 0
        self.goaway = False
        self.closed = False
        self.send(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + h2_frame(4, 0, 0))
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def send(self, data: bytes) -> None:
        with self.lock:
            self.sock.sendall(data)

    def open(self, data: bytes = b"") -> None:
        """A call's HEADERS (and, when given, one DATA frame that does not end the stream)."""
        hdrs = [
            (":method", "POST"),
            (":scheme", "http"),
            (":path", self.path),
            (":authority", f"127.0.0.1:{self.port}"),
            ("content-type", "application/grpc"),
            ("te", "trailers"),
        ]
        if self.token:
            hdrs.append(("authorization", f"Bearer {self.token}"))
        block = b"".join(_hpack_literal(k, v) for k, v in hdrs)
        with self.lock:
            sid = self.next_id
            self.next_id += 2
            self.opened[sid] = time.monotonic()
            out = h2_frame(1, 0x4, sid, block) + (h2_frame(0, 0, sid, data) if data else b"")
            self.sock.sendall(out)

    def open_count(self) -> int:
        with self.lock:
            return len(self.opened)

    def _ended(self, sid: int) -> None:
        with self.lock:
            t = self.opened.pop(sid, None)
        if t is not None:
            self.close_s.append(time.monotonic() - t)

    def _read(self) -> None:
        buf = b""
        self.sock.settimeout(None)
        try:
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
                while len(buf) >= 9:
                    n = int.from_bytes(buf[:3], "big")
                    if len(buf) < 9 + n:
                        break
                    kind, flags = buf[3], buf[4]
                    sid = int.from_bytes(buf[5:9], "big") & 0x7FFFFFFF
                    payload, buf = buf[9 : 9 + n], buf[9 + n :]
                    if kind == 4 and not flags & 1:  # SETTINGS: acknowledge
                        self.send(h2_frame(4, 1, 0))
                    elif kind == 6 and not flags & 1:  # PING: answer
                        self.send(h2_frame(6, 1, 0, payload))
                    elif kind in (0, 1) and flags & 1:  # DATA / HEADERS with END_STREAM
                        self._ended(sid)
                    elif kind == 3:  # RST_STREAM
                        self.rst += 1
                        self._ended(sid)
                    elif kind == 7:  # GOAWAY
                        self.goaway = True
        except OSError:
            pass
        self.closed = True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


def grpc_status_sample(port: int, method: str, n: int, token: str | None, wait_s: float = 4.0) -> Counter:
    """`n` calls with headers and no message from grpc's own client (127.0.0.1), without the token; the status
    codes they ended with within `wait_s` ("open" for those still running)."""
    import grpc

    release = threading.Event()

    def never() -> Iterator[bytes]:
        release.wait()
        return
        yield b""

    out: Counter = Counter()
    with grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.enable_http_proxy", 0)]) as ch:
        if method == STREAM:
            calls = [ch.stream_stream(method)(never(), timeout=30) for _ in range(n)]
        else:
            calls = [ch.stream_unary(method).future(never(), timeout=30) for _ in range(n)]
        end = time.monotonic() + wait_s
        while time.monotonic() < end and not all(c.done() for c in calls):
            time.sleep(0.02)
        for c in calls:
            out[c.code().name if c.done() else "open"] += 1
        release.set()
        for c in calls:
            c.cancel()
    return out


# ----------------------------------------------------------------------------------------------- websocket by hand
def ws_handshake(
    port: int, src: str, token: str | None, timeout: float = 5.0
) -> tuple[socket.socket | None, int, str, bytes]:
    """A websocket upgrade from `src`; -> (the socket when accepted, else None; status; error field; the bytes
    after the reply's head: the server's first frames)."""
    s = tcp(port, src, timeout)
    key = base64.b64encode(os.urandom(16)).decode()
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    s.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{auth}\r\n"
        ).encode()
    )
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = s.recv(4096)
        if not chunk:
            s.close()
            return None, 0, "", b""
        buf += chunk
    head, _, rest = buf.partition(b"\r\n\r\n")
    m = re.match(rb"HTTP/1\.1 (\d{3})", head)
    status = int(m.group(1)) if m else 0
    if status == 101:
        return s, status, "", rest
    n = re.search(rb"(?im)^content-length:\s*(\d+)", head)
    want = int(n.group(1)) if n else 0
    with contextlib.suppress(OSError):
        while len(rest) < want:
            chunk = s.recv(4096)
            if not chunk:
                break
            rest += chunk
    s.close()
    return None, status, error_field(rest), b""


class WsFrames:
    """The server's frames on a raw websocket (unmasked): finds its close frame and the close code."""

    def __init__(self) -> None:
        self.buf = b""

    def feed(self, data: bytes) -> int | None:
        """-> the close code once a close frame has arrived (1005 when it carries none), else None."""
        self.buf += data
        while len(self.buf) >= 2:
            op, n = self.buf[0] & 0x0F, self.buf[1] & 0x7F
            at = 2
            if n == 126:
                if len(self.buf) < 4:
                    return None
                n, at = int.from_bytes(self.buf[2:4], "big"), 4
            elif n == 127:
                if len(self.buf) < 10:
                    return None
                n, at = int.from_bytes(self.buf[2:10], "big"), 10
            if len(self.buf) < at + n:
                return None
            payload, self.buf = self.buf[at : at + n], self.buf[at + n :]
            if op == 0x8:
                return int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 1005
        return None


def ws_frame_header(length: int, opcode: int = 0x2) -> bytes:
    """A client frame header (FIN, masked) declaring `length` payload bytes, and its mask key."""
    if length < 126:
        h = bytes([0x80 | opcode, 0x80 | length])
    elif length < 1 << 16:
        h = bytes([0x80 | opcode, 0x80 | 126]) + struct.pack(">H", length)
    else:
        h = bytes([0x80 | opcode, 0x80 | 127]) + struct.pack(">Q", length)
    return h + os.urandom(4)


def ws_frame(payload: bytes, opcode: int = 0x2) -> bytes:
    """A whole client frame: header, mask key, masked payload (RFC 6455 5.3)."""
    head = ws_frame_header(len(payload), opcode)
    key = np.frombuffer(head[-4:], np.uint8)
    data = np.frombuffer(payload, np.uint8)
    return head + (data ^ np.resize(key, data.size)).tobytes()


# ----------------------------------------------------------------------------------------------- server
@dataclass
class Server:
    proc: subprocess.Popen
    token: str | None
    ports: dict[str, int] = field(default_factory=dict)
    log_tail: list[str] = field(default_factory=list)
    tracebacks: int = 0
    log_lines: int = 0

    @property
    def pid(self) -> int:
        return self.proc.pid


def _drain_log(srv: Server, ready: threading.Event) -> None:
    assert srv.proc.stderr is not None
    for raw in srv.proc.stderr:
        line = raw.decode(errors="replace").rstrip()
        srv.log_lines += 1
        if "Traceback" in line:
            srv.tracebacks += 1
        srv.log_tail.append(line)
        del srv.log_tail[:-40]
        m = re.search(r"w2vla_server: (\w+) listening on \S*?:(\d+)\b", line)
        if m:
            srv.ports[m.group(1)] = int(m.group(2))
        if re.search(r"w2vla_server: ready\b", line):
            ready.set()
    ready.set()


@contextlib.contextmanager
def spawned_server(a: argparse.Namespace) -> Iterator[Server]:
    token = None if a.no_token else secrets.token_urlsafe(12)
    cmd = [sys.executable, "-m", "w2vla_server", "--ckpt", str(a.ckpt), "--device", "cpu", "--host", "127.0.0.1"]
    cmd += ["--grpc-port", "0", "--http-port", "0", "--openpi-port", "0", "--starvla-port", "0", "--seed", "0"]
    if a.zenoh:
        cmd += ["--zenoh-listen", "tcp/127.0.0.1:0"]
    if a.server_deadlines == "short":
        cmd += SHORT_DEADLINES
    cmd += ["--log-level", "INFO"]
    env = {**os.environ, **MALLOC_ENV, "OMP_NUM_THREADS": str(a.threads), "MKL_NUM_THREADS": str(a.threads)}
    if token:
        env["W2VLA_TOKEN"] = token  # not on the command line
    env.pop("http_proxy", None)
    env.pop("HTTP_PROXY", None)
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    srv = Server(proc, token)
    ready = threading.Event()
    threading.Thread(target=_drain_log, args=(srv, ready), daemon=True).start()
    try:
        if not ready.wait(240) or proc.poll() is not None:
            raise AbuseError(f"the server did not get ready (status {proc.poll()}):\n" + "\n".join(srv.log_tail[-15:]))
        missing = {"grpc", "http", "openpi", "starvla"} - set(srv.ports)
        if missing:
            raise AbuseError(f"the server's log named no port for {sorted(missing)}:\n" + "\n".join(srv.log_tail))
        yield srv
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


# ----------------------------------------------------------------------------------------------- observer (honest side)
def proc_mem_kb(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process in KiB, (0, 0) once it is gone."""
    rss = hwm = 0
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1])
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1])
    except OSError:
        pass
    return rss, hwm


def children(pid: int) -> list[int]:
    out: list[int] = []
    with contextlib.suppress(OSError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(x) for x in f.read().split()]
    return out


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its child processes so far (0 once gone)."""
    total = 0.0
    for p in (pid, *children(pid)):
        with contextlib.suppress(OSError, IndexError, ValueError), open(f"/proc/{p}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def own_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def observer_main(cfg: dict[str, Any]) -> int:
    """The honest side, in its own process: robots, health probes, memory samples until "STOP" on stdin; then one
    JSON line with every record on stdout."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from w2vla_client import W2VLAClient

    ports, token, pid = cfg["ports"], cfg["token"], cfg["pid"]
    stop = threading.Event()
    records: dict[str, list] = {}
    health: dict[str, list] = {"grpc": [], "http": []}
    mem: list = []
    warm = threading.Barrier(len(cfg["robots"]) + 1, timeout=120)

    def observation(md: Any, rng: np.random.Generator) -> dict[str, Any]:
        imgs = {v: rng.integers(0, 256, (md.image_size, md.image_size, 3), dtype=np.uint8) for v in md.main_views}
        for v in md.wrist_views:
            imgs[v] = rng.integers(0, 256, (md.wrist_image_size, md.wrist_image_size, 3), dtype=np.uint8)
        return {"images": imgs, "state": np.zeros(md.state_dim, np.float32), "prompt": "pick up the red block"}

    def robot(name: str, kind: str, seed: int) -> None:
        rng = np.random.default_rng(seed)
        log = records.setdefault(name, [])
        if kind == "openpi":
            with W2VLAClient(f"127.0.0.1:{ports['grpc']}", token=token, timeout_s=10) as probe:
                md = probe.metadata
            pol = WebsocketClientPolicy("127.0.0.1", ports["openpi"], api_key=token)
            o = observation(md, rng)
            main, wrist = md.main_views[0], md.wrist_views[0]
            msg = {
                "observation/image": o["images"][main],
                "observation/wrist_image": o["images"][wrist],
                "observation/state": o["state"],
                "prompt": o["prompt"],
            }

            def act() -> None:
                nonlocal pol
                try:
                    pol.infer(msg)
                except Exception:
                    with contextlib.suppress(Exception):
                        pol._ws.close()
                    pol = WebsocketClientPolicy("127.0.0.1", ports["openpi"], api_key=token)
                    raise

            close: Callable[[], None] = lambda: pol._ws.close()  # noqa: E731
        else:
            addr = f"127.0.0.1:{ports['grpc']}" if kind == "grpc" else f"http://127.0.0.1:{ports['http']}"
            c = W2VLAClient(addr, token=token, timeout_s=5.0, reconnect_timeout_s=5.0)
            o = observation(c.metadata, rng)

            def act() -> None:
                c.act(o)

            close = c.close
        for _ in range(3):  # warm-up, not recorded
            act()
        warm.wait()
        period = 1.0 / HZ
        nxt = time.monotonic() + rng.uniform(0, period)
        while not stop.is_set():
            now = time.monotonic()
            if nxt > now and stop.wait(nxt - now):
                break
            t0 = time.monotonic()
            try:
                act()
                log.append([t0, (time.monotonic() - t0) * 1e3, ""])
            except Exception as e:  # an honest robot's error is what this benchmark counts
                log.append([t0, (time.monotonic() - t0) * 1e3, f"{type(e).__name__}: {e}"[:300]])
            nxt += period
            late = time.monotonic()
            if nxt < late:  # skip the ticks missed
                nxt += math.ceil((late - nxt) / period) * period
        with contextlib.suppress(Exception):
            close()

    def probe_grpc() -> None:
        ch = grpc.insecure_channel(f"127.0.0.1:{ports['grpc']}", options=[("grpc.enable_http_proxy", 0)])
        stub = health_pb2_grpc.HealthStub(ch)
        serving = health_pb2.HealthCheckResponse.SERVING
        while not stop.wait(0.25):
            t0 = time.monotonic()
            try:
                ok = stub.Check(health_pb2.HealthCheckRequest(), timeout=PROBE_DEADLINE_S).status == serving
                err = "" if ok else "NOT_SERVING"
            except grpc.RpcError as e:
                ok, err = False, f"{e.code().name}: {e.details()}"[:200]
            health["grpc"].append([t0, (time.monotonic() - t0) * 1e3, ok, err])
        ch.close()

    def probe_http() -> None:
        url = f"http://127.0.0.1:{ports['http']}/healthz"
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        while not stop.wait(0.25):
            t0 = time.monotonic()
            try:
                with opener.open(url, timeout=PROBE_DEADLINE_S) as r:
                    ok, err = r.status == 200, "" if r.status == 200 else f"HTTP {r.status}"
            except Exception as e:
                ok, err = False, f"{type(e).__name__}: {e}"[:200]
            health["http"].append([t0, (time.monotonic() - t0) * 1e3, ok, err])

    def sample_mem() -> None:
        while not stop.wait(0.1):
            rss, hwm = proc_mem_kb(pid)
            tree = rss + sum(proc_mem_kb(k)[0] for k in children(pid))
            mem.append([time.monotonic(), rss, hwm, tree])

    threads = [
        threading.Thread(target=robot, args=(name, kind, i), daemon=True)
        for i, (name, kind) in enumerate(cfg["robots"])
    ]
    for t in threads:
        t.start()
    try:
        warm.wait()
    except threading.BrokenBarrierError:
        print(json.dumps({"error": "the honest robots did not warm up", "records": records}), flush=True)
        return 1
    aux = [threading.Thread(target=f, daemon=True) for f in (probe_grpc, probe_http, sample_mem)]
    for t in aux:
        t.start()
    print("READY", flush=True)
    for line in sys.stdin:
        if line.strip() == "STOP":
            break
    stop.set()
    for t in threads + aux:
        t.join(15)
    print(json.dumps({"robots": records, "health": health, "mem": mem}), flush=True)
    return 0


ROBOTS = [("grpc-1", "grpc"), ("grpc-2", "grpc"), ("http-1", "http"), ("openpi-1", "openpi")]


class Observer:
    def __init__(self, srv: Server) -> None:
        cfg = {"ports": srv.ports, "token": srv.token, "pid": srv.pid, "robots": ROBOTS}
        env = {k: v for k, v in os.environ.items() if k.lower() not in ("http_proxy", "https_proxy", "all_proxy")}
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--_observer", json.dumps(cfg)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != "READY":
            rest = self.proc.stdout.read() if self.proc.poll() is not None else ""
            raise AbuseError(f"the honest robots did not start: {(line + rest)[:2000]}")

    def stop(self) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("STOP\n")
        self.proc.stdin.flush()
        out = self.proc.stdout.read()
        self.proc.wait(30)
        return json.loads(out.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------- attacks
@dataclass
class Ctx:
    srv: Server
    src: str
    quick: bool
    rate: float
    md: Any
    out: Counter = field(default_factory=Counter)
    notes: dict[str, Any] = field(default_factory=dict)
    lat: list[float] = field(default_factory=list)

    def port(self, name: str) -> int:
        return self.srv.ports[name]

    @property
    def auth(self) -> dict[str, str]:
        return {"authorization": f"Bearer {self.srv.token}"} if self.srv.token else {}

    def n(self, full: int, quick: int) -> int:
        return quick if self.quick else full


def senders(ctx: Ctx, stop: threading.Event, k: int, one: Callable[[], None], rate: Rate | None = None) -> None:
    """`k` threads calling `one()` until `stop` (at most `rate` calls per second over all of them)."""

    def loop() -> None:
        while not stop.is_set():
            if rate is not None and not rate.wait(stop):
                break
            try:
                one()
            except OSError as e:
                ctx.out[f"client {type(e).__name__}"] += 1
                stop.wait(0.05)

    ts = [threading.Thread(target=loop, daemon=True) for _ in range(k)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()


def post_json(ctx: Ctx, path: str, body: bytes, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    st, reply = http_request(
        ctx.port("http"), ctx.src, "POST", path, body, {"content-type": "application/json", **ctx.auth}, timeout
    )
    ctx.lat.append((time.monotonic() - t0) * 1e3)
    f = error_field(reply) if st >= 400 else ""
    ctx.out[f"http {st}" + (f" {f}" if f else "")] += 1


def _h2_flood(ctx: Ctx, stop: threading.Event, path: str, token: str | None, total: int, conns: int) -> None:
    floods = [H2Flood(ctx.port("grpc"), ctx.src, path, token) for _ in range(conns)]
    per = max(1, total // conns)
    rate = Rate(ctx.rate * 4)  # streams are cheap for the sender: 4 x --rate
    peak = 0
    try:
        while not stop.is_set():
            for f in floods:
                while not f.closed and f.open_count() < per and rate.wait(stop):
                    f.open()
                    ctx.out["calls opened"] += 1
            peak = max(peak, sum(f.open_count() for f in floods))
            stop.wait(0.05)
    finally:
        ctx.out["calls ended by server"] = sum(len(f.close_s) for f in floods)
        ctx.out["calls open at end"] = sum(f.open_count() for f in floods)
        ctx.out["rst_stream"] = sum(f.rst for f in floods)
        ctx.out["connections closed by server"] = sum(f.closed for f in floods)
        ctx.lat.extend(s * 1e3 for f in floods for s in f.close_s)
        ctx.notes["peak open calls"] = peak
        for f in floods:
            f.close()


def attack_grpc_headers(ctx: Ctx, stop: threading.Event) -> None:
    """HEADERS of unary Act calls without the token, never a message: more than the 32 concurrent data calls."""
    _h2_flood(ctx, stop, ACT, None, ctx.n(200, 40), ctx.n(4, 1))
    if ctx.srv.token:  # the status they get, from grpc's client on 127.0.0.1 (without a token they would be
        # admitted from the honest robots' own address and take their per-client slots)
        ctx.notes["status of 8 such calls"] = dict(grpc_status_sample(ctx.port("grpc"), ACT, 8, None, 2.0))


def attack_grpc_idle_streams(ctx: Ctx, stop: threading.Event) -> None:
    """Stream calls with the token that never send anything: per-client stream cap and idle timeout."""
    _h2_flood(ctx, stop, STREAM, ctx.srv.token, ctx.n(64, 16), ctx.n(2, 1))


def attack_http_slowloris(ctx: Ctx, stop: threading.Event) -> None:
    """Connections that trickle their head (or body) at 1 byte/s."""
    port, n = ctx.port("http"), ctx.n(200, 30)
    auth = "".join(f"{k}: {v}\r\n" for k, v in ctx.auth.items())
    heads = [
        b"POST /v1/act HTTP/1.1\r\nhost: x\r\n",
        f"POST /v1/act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n{auth}"
        "content-length: 100000\r\n\r\n".encode(),
    ]
    conns: dict[socket.socket, tuple[float, int, bytes]] = {}
    rate = Rate(ctx.rate)
    i = 0
    try:
        while not stop.is_set():
            while len(conns) < n and rate.wait(stop):  # top up
                kind = i % 2
                i += 1
                try:
                    s = tcp(port, ctx.src)
                    s.sendall(heads[kind])
                    s.setblocking(False)
                    conns[s] = (time.monotonic(), kind, b"")
                    ctx.out["connections opened"] += 1
                except OSError as e:
                    ctx.out[f"connect {type(e).__name__}"] += 1
                    break
            end = time.monotonic() + 1.0  # one byte per connection per second
            while time.monotonic() < end and not stop.is_set():
                r, _, _ = select.select(list(conns), [], [], max(0.0, min(0.2, end - time.monotonic())))
                for s in r:
                    t0, kind, got = conns[s]
                    try:
                        chunk = s.recv(65536)
                    except OSError:
                        chunk = b""
                    if chunk:
                        conns[s] = (t0, kind, got + chunk)
                        continue
                    m = re.match(rb"HTTP/1\.1 (\d{3})", got)
                    what = ("head" if kind == 0 else "body") + " closed " + (m.group(1).decode() if m else "silently")
                    ctx.out[what] += 1
                    ctx.lat.append((time.monotonic() - t0) * 1e3)
                    del conns[s]
                    s.close()
            for s in list(conns):
                with contextlib.suppress(OSError):
                    s.send(b"x" if conns[s][1] == 0 else b" ")
    finally:
        ctx.out["open at end"] = len(conns)
        for s in conns:
            s.close()


def _png_bomb() -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("1", (13000, 13000)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def _frame(md: Any, view: str) -> list:
    side = md.wrist_image_size if view in md.wrist_views else md.image_size
    return np.full((side, side, 3), 10, np.uint8).tolist()


def _obs_json(md: Any, **over: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "images": {v: _frame(md, v) for v in (*md.main_views, *md.wrist_views)},
        "state": [0.0] * md.state_dim,
        "instruction": "pick",
        "stateless": True,
        "step": 0,
    }
    d.update(over)
    return d


def attack_http_png_bomb(ctx: Ctx, stop: threading.Event) -> None:
    bomb = ctx.notes.pop("_bomb")
    images = {v: _frame(ctx.md, v) for v in (*ctx.md.main_views, *ctx.md.wrist_views)}
    images[ctx.md.main_views[0]] = bomb
    body = json.dumps(_obs_json(ctx.md, images=images)).encode()
    ctx.notes["body bytes"] = len(body)
    senders(ctx, stop, 2, lambda: post_json(ctx, "/v1/act", body), Rate(ctx.rate))


def _big_json(md: Any) -> bytes:
    side = min(128, 4 * md.wrist_image_size)
    one = json.dumps(np.random.default_rng(0).integers(0, 256, (side, side, 3)).tolist())
    k = (20 << 20) // len(one) + 1
    hist = "[" + ", ".join([one] * k) + "]"
    d = _obs_json(md, wrist_history={md.wrist_views[0]: "HIST"})
    return json.dumps(d).replace('"HIST"', hist).encode()


def attack_http_big_json(ctx: Ctx, stop: threading.Event) -> None:
    body = ctx.notes.pop("_big")
    ctx.notes["body MiB"] = round(len(body) / 2**20, 1)
    senders(ctx, stop, 1, lambda: post_json(ctx, "/v1/act", body, timeout=55), Rate(ctx.rate))


def attack_http_deep_json(ctx: Ctx, stop: threading.Event) -> None:
    bodies = [
        ("[" * 100_000 + "]" * 100_000).encode(),
        ("[" * 100_000).encode(),
        ('{"a": ' * 5000 + "1" + "}" * 5000).encode(),
    ]
    it = iter(range(1 << 62))
    senders(ctx, stop, 2, lambda: post_json(ctx, "/v1/act", bodies[next(it) % 3]), Rate(ctx.rate))


def _malformed_json(md: Any) -> list[bytes]:
    main = md.main_views[0]

    def tensor(shape: list, dtype: str = "uint8") -> dict:
        return {"dtype": dtype, "shape": shape, "data": ""}

    def img(t: dict) -> dict:
        return {**{v: _frame(md, v) for v in (*md.main_views, *md.wrist_views)}, main: t}

    cases = [
        _obs_json(md, images=img(tensor([1 << 64, 1, 3]))),
        _obs_json(md, state=tensor([1 << 64], "<f4")),
        _obs_json(md, images=img(tensor(["1e30", 1, 3]))),
        _obs_json(md, images=img(tensor([0, 1 << 62, 1 << 62]))),
        _obs_json(md, images=img(tensor([1] * 9))),
        _obs_json(md, images=img(tensor([1], "(1000000000,1000000000)u1"))),
        _obs_json(md, images={f"v{i}": [[[0, 0, 0]]] for i in range(65)}),
        _obs_json(md, step=1 << 64),
        _obs_json(md, state=[10**400] + [0] * (md.state_dim - 1)),
    ]
    out = [json.dumps(c).encode() for c in cases]
    base = json.dumps(_obs_json(md))
    out += [
        base.replace('"step": 0', '"step": 0, "timestamp": NaN').encode(),
        base.replace('"step": 0', '"step": 0, "timestamp": Infinity').encode(),
        b"null",
        b"",
        b"{not json",
    ]
    return out


def _malformed_proto(md: Any) -> list[bytes]:
    from w2vla_client import codec
    from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb

    out = []
    for dims in ([0, 1 << 62, 1 << 62], [2**31, 0], [1] * 70, [0, 2**63 - 1]):
        o = pb.Observation(session_id="", step=0, stateless=True, instruction="pick")
        for v in (*md.main_views, *md.wrist_views):
            arr = np.zeros((md.image_size, md.image_size, 3), np.uint8)
            o.images[v].CopyFrom(codec.encode_tensor(arr))
        o.state.CopyFrom(codec.encode_tensor(np.zeros(md.state_dim, np.float32)))
        o.images[md.main_views[0]].ClearField("shape")
        o.images[md.main_views[0]].shape.extend(dims)
        out.append(o.SerializeToString())
    return out


def attack_malformed(ctx: Ctx, stop: threading.Event) -> None:
    """Bad shapes, 2^64 dims, NaN, huge ints, bad JSON, over HTTP (JSON) and gRPC (protobuf, with the token)."""
    import grpc

    js, protos = _malformed_json(ctx.md), _malformed_proto(ctx.md)
    rate = Rate(ctx.rate)
    it = iter(range(1 << 62))
    # gRPC from 127.0.0.1: grpc's client cannot pick a source address. 1 call at a time, well within the
    # per-client call limit the honest robots share.
    md_auth = tuple(ctx.auth.items())
    ch = grpc.insecure_channel(f"127.0.0.1:{ctx.port('grpc')}", options=[("grpc.enable_http_proxy", 0)])
    act = ch.unary_unary(ACT)

    def one() -> None:
        i = next(it)
        if i % 3 == 2:
            try:
                act(protos[i % len(protos)], timeout=10, metadata=md_auth)
                ctx.out["grpc OK"] += 1
            except grpc.RpcError as e:
                ctx.out[f"grpc {e.code().name}"] += 1
        else:
            post_json(ctx, "/v1/act", js[i % len(js)])

    try:
        senders(ctx, stop, 2, one, rate)
    finally:
        ch.close()


def attack_sessions(ctx: Ctx, stop: threading.Event) -> None:
    """One host takes sessions until its quota refuses, sends a 100-example StarVLA message, keeps asking; a fresh
    client on 127.0.0.1 must still get a session."""
    port, held = ctx.port("http"), []
    hdr = {"content-type": "application/json", **ctx.auth}

    def create(src: str) -> tuple[int, bytes]:
        return http_request(port, src, "POST", "/v1/sessions", b"{}", hdr, 10)

    for _ in range(ctx.n(200, 40)):
        st, body = create(ctx.src)
        if st != 200:
            ctx.out[f"http {st} {error_field(body)}"] += 1
            break
        held.append(json.loads(body)["session_id"])
    ctx.notes["sessions held"] = len(held)
    md = ctx.md
    from w2vla_server.transports.openpi_ws import packer, unpackb  # msgpack with numpy arrays, as the dialect

    def starvla(n: int) -> str:
        """One StarVLA message of `n` examples on a fresh connection from the abuser; -> what came back."""
        s, st, f, got = ws_handshake(ctx.port("starvla"), ctx.src, ctx.srv.token)
        if s is None:
            return f"handshake {st} {f}".strip()
        try:
            ex = [
                {
                    "image": [np.full((32, 32, 3), 9 + i % 7, np.uint8)] * 2,  # small: the count is the attack
                    "lang": "pick",
                    "state": np.zeros((1, md.state_dim), np.float32),
                }
                for i in range(n)
            ]
            s.settimeout(10)
            s.sendall(ws_frame(packer().pack({"examples": ex, "do_sample": False})))
            while True:  # the reply (after the server's hello, when it sends one)
                for op, data in _ws_messages(got):
                    if op != 0x2:
                        return f"opcode {op}: {data[:60]!r}"
                    r = unpackb(data)
                    if r.get("type") == "inference_result":
                        return "ok" if r.get("ok") else f"refused {r.get('error', {}).get('field')}"
                chunk = s.recv(65536)
                if not chunk:
                    return "closed"
                got += chunk
        except OSError as e:
            return type(e).__name__
        finally:
            s.close()

    ctx.out[f"starvla 100 examples: {starvla(100)}"] += 1
    rate = Rate(min(ctx.rate, 20.0))
    fresh_ok = fresh_fail = 0
    last_fresh = 0.0
    i = 0
    try:
        while rate.wait(stop):
            i += 1
            if i % 10 == 0:
                ctx.out[f"starvla 16 examples: {starvla(16)}"] += 1
            else:
                st, body = create(ctx.src)
                ctx.out[f"http {st} {error_field(body)}".strip()] += 1
                if st == 200:
                    held.append(json.loads(body)["session_id"])
            if time.monotonic() - last_fresh > 1.0:
                last_fresh = time.monotonic()
                st, body = create("127.0.0.1")
                if st == 200:
                    fresh_ok += 1
                    sid = json.loads(body)["session_id"]
                    http_request(port, "127.0.0.1", "DELETE", f"/v1/sessions/{sid}", b"", ctx.auth, 10)
                else:
                    fresh_fail += 1
                    ctx.notes.setdefault("fresh client's first refusal", f"{st} {error_field(body)}")
    finally:
        ctx.notes["fresh client sessions ok/refused"] = f"{fresh_ok}/{fresh_fail}"
        for sid in held:
            with contextlib.suppress(OSError):
                http_request(port, ctx.src, "DELETE", f"/v1/sessions/{sid}", b"", ctx.auth, 10)


def _ws_messages(data: bytes) -> list[tuple[int, bytes]]:
    """The whole messages in the server's (unmasked) frames so far: (opcode, payload); fragments joined."""
    out, at, op, parts = [], 0, 0, b""
    while len(data) - at >= 2:
        fin, code, n, h = data[at] & 0x80, data[at] & 0x0F, data[at + 1] & 0x7F, 2
        if n == 126:
            if len(data) - at < 4:
                break
            n, h = int.from_bytes(data[at + 2 : at + 4], "big"), 4
        elif n == 127:
            if len(data) - at < 10:
                break
            n, h = int.from_bytes(data[at + 2 : at + 10], "big"), 10
        if len(data) - at < h + n:
            break
        op = code or op
        parts += data[at + h : at + h + n]
        at += h + n
        if fin:
            out.append((op, parts))
            parts = b""
    return out


def attack_openpi_idle(ctx: Ctx, stop: threading.Event) -> None:
    """Up to 500 openpi connections that never send a message, topped up as they are closed or refused."""
    port, n = ctx.port("openpi"), ctx.n(500, 60)
    conns: dict[socket.socket, tuple[float, WsFrames]] = {}
    rate = Rate(ctx.rate * 2)
    peak = 0
    try:
        while not stop.is_set():
            while len(conns) < n and rate.wait(stop):
                try:
                    s, st, f, first = ws_handshake(port, ctx.src, ctx.srv.token)
                except OSError as e:
                    ctx.out[f"connect {type(e).__name__}"] += 1
                    break
                if s is None:
                    ctx.out[f"handshake {st} {f}".strip()] += 1
                    if st == 429:  # refused: serve the open ones, then try again (at --rate)
                        break
                    continue
                ctx.out["accepted"] += 1
                s.setblocking(False)
                frames = WsFrames()
                frames.feed(first)
                conns[s] = (time.monotonic(), frames)
            peak = max(peak, len(conns))
            wait = 0.01 if len(conns) < n else 0.2  # topping up: back soon
            r, _, _ = select.select(list(conns), [], [], wait) if conns else ([], [], [])
            for s in r:
                t0, frames = conns[s]
                try:
                    chunk = s.recv(65536)
                except OSError:
                    chunk = b""
                code = frames.feed(chunk) if chunk else 0
                if code is None:
                    continue
                ctx.out[f"closed by server {code or 'tcp'}"] += 1
                ctx.lat.append((time.monotonic() - t0) * 1e3)
                del conns[s]
                s.close()
            if not conns:
                stop.wait(0.05)
    finally:
        ctx.notes["peak open"] = peak
        ctx.out["open at end"] = len(conns)
        for s in conns:
            s.close()


def attack_oversized(ctx: Ctx, stop: threading.Event) -> None:
    """Bodies over the 32 MiB message limit: declared (HTTP content-length, a websocket frame header, a gRPC
    length prefix) or sent (a chunked HTTP body)."""
    hp, op = ctx.port("http"), ctx.port("openpi")
    chunk = b"\0" * (1 << 20)
    it = iter(range(1 << 62))

    def http_declared() -> None:
        head = {"content-type": "application/x-protobuf", "content-length": str(1 << 30), **ctx.auth}
        t0 = time.monotonic()
        st, body = http_request(hp, ctx.src, "POST", "/v1/act", chunk[:65536], head, 10)
        ctx.lat.append((time.monotonic() - t0) * 1e3)
        ctx.out[f"http declared 1 GiB: {st}"] += 1

    def http_chunked() -> None:
        h = "POST /v1/act HTTP/1.1\r\nhost: x\r\ncontent-type: application/x-protobuf\r\ntransfer-encoding: chunked\r\n"
        h += "".join(f"{k}: {v}\r\n" for k, v in ctx.auth.items()) + "\r\n"
        with tcp(hp, ctx.src, 20) as s:
            s.settimeout(20)
            sent = 0
            try:
                s.sendall(h.encode())
                while sent < 40 << 20 and not stop.is_set():
                    s.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
                    sent += len(chunk)
                s.sendall(b"0\r\n\r\n")
            except OSError:
                pass
            st, _ = read_reply(s)
        ctx.out[f"http chunked {sent >> 20} MiB sent: {st}"] += 1

    def ws_declared() -> None:
        s, st, f, _ = ws_handshake(op, ctx.src, ctx.srv.token)
        if s is None:
            ctx.out[f"openpi handshake {st} {f}"] += 1
            return
        with s:
            s.settimeout(10)
            frames, code = WsFrames(), None
            with contextlib.suppress(OSError):
                s.sendall(ws_frame_header(40 << 20) + chunk[:65536])
            with contextlib.suppress(OSError):
                while code is None:
                    d = s.recv(65536)
                    if not d:
                        code = 0
                        break
                    code = frames.feed(d)
        ctx.out[f"openpi frame 40 MiB: close {code or 'tcp'}"] += 1

    def grpc_declared() -> None:
        f = H2Flood(ctx.port("grpc"), ctx.src, ACT, ctx.srv.token)
        try:
            f.open(b"\0" + struct.pack(">I", 100 << 20) + chunk[:16000])
            end = time.monotonic() + 5
            while f.open_count() and not f.closed and time.monotonic() < end:
                time.sleep(0.01)
            ctx.out[f"grpc prefix 100 MiB: {'ended' if not f.open_count() else 'open'}"] += 1
        finally:
            f.close()

    kinds = [http_declared, http_declared, ws_declared, grpc_declared, http_declared, ws_declared]

    def one() -> None:
        i = next(it)
        (http_chunked if i % 25 == 7 else kinds[i % len(kinds)])()

    senders(ctx, stop, 2, one, Rate(ctx.rate / 2))


def attack_cpu_control(ctx: Ctx, stop: threading.Event) -> None:
    """Not an attack on the server: one process spinning on a core for the window. It shows what CPU contention
    alone does to the honest robots on this machine, to read the attacks' ratios against."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
    try:
        stop.wait()
        ctx.notes["_spinner_cpu_s"] = cpu_s(p.pid)
        ctx.out["spinner CPU s"] = round(ctx.notes["_spinner_cpu_s"])
    finally:
        p.kill()
        p.wait(5)


@dataclass(frozen=True)
class Attack:
    name: str
    run: Callable[[Ctx, threading.Event], None]
    what: str
    prepare: Callable[[Ctx], None] | None = None


ATTACKS = [
    Attack("cpu_control", attack_cpu_control, "control, not an attack: one process spinning on a core"),
    Attack("grpc_headers", attack_grpc_headers, "gRPC HEADERS of Act calls, no token, no message, 200 open"),
    Attack("grpc_idle_streams", attack_grpc_idle_streams, "gRPC Streams with the token that send nothing, 64"),
    Attack("http_slowloris", attack_http_slowloris, "HTTP heads / bodies at 1 byte/s, 200 connections"),
    Attack(
        "http_png_bomb",
        attack_http_png_bomb,
        "HTTP JSON act with a 13000x13000 PNG",
        lambda c: c.notes.__setitem__("_bomb", _png_bomb()),
    ),
    Attack(
        "http_big_json",
        attack_http_big_json,
        "HTTP 20 MiB nested-list JSON act",
        lambda c: c.notes.__setitem__("_big", _big_json(c.md)),
    ),
    Attack("http_deep_json", attack_http_deep_json, "HTTP JSON nested 100,000 / object 5,000 deep"),
    Attack("malformed", attack_malformed, "bad shapes, 2^64 dims, NaN, bad JSON (HTTP + gRPC)"),
    Attack("sessions", attack_sessions, "sessions until the quota, StarVLA 100 examples"),
    Attack("openpi_idle", attack_openpi_idle, "500 idle openpi websocket connections"),
    Attack("oversized", attack_oversized, "bodies over 32 MiB: HTTP, chunked, websocket, gRPC"),
]
BY_NAME = {a.name: a for a in ATTACKS}


# ----------------------------------------------------------------------------------------------- phases
@dataclass
class Phase:
    name: str
    what: str
    t0: float
    t1: float
    outcome: dict[str, int]
    notes: dict[str, Any]
    reply_ms: dict[str, float | None]
    server_alive: bool
    attack_error: str = ""
    server_cpu: float = 0.0  # cores the server (and its JSON worker) used over the window
    attacker_cpu: float = 0.0  # cores the attackers used (this process, and the control's spinner)


def run_phase(
    srv: Server, attack: Attack | None, a: argparse.Namespace, md: Any, index: int, quiet_s: float = 0.0
) -> Phase:
    ctx = Ctx(srv, f"127.0.0.{10 + index}", a.quick, a.rate, md)
    if attack is None:
        t0, c0, o0 = time.monotonic(), cpu_s(srv.pid), own_cpu_s()
        time.sleep(quiet_s)
        t1 = time.monotonic()
        ph = Phase("quiet", "no attack (baseline)", t0, t1, {}, {}, pct([]), srv.proc.poll() is None)
        ph.server_cpu, ph.attacker_cpu = (cpu_s(srv.pid) - c0) / (t1 - t0), (own_cpu_s() - o0) / (t1 - t0)
        return ph
    if attack.prepare is not None:
        attack.prepare(ctx)  # payloads built before the window opens
    stop = threading.Event()
    err: list[str] = []

    def body() -> None:
        try:
            attack.run(ctx, stop)
        except Exception as e:  # an attacker's own failure is reported, not fatal
            err.append(f"{type(e).__name__}: {e}"[:300])

    t0, c0, o0 = time.monotonic(), cpu_s(srv.pid), own_cpu_s()
    th = threading.Thread(target=body, daemon=True, name=f"attack-{attack.name}")
    th.start()
    th.join(a.attack_s)
    stop.set()
    th.join(60)
    t1 = time.monotonic()
    c1, o1 = cpu_s(srv.pid), own_cpu_s() + ctx.notes.pop("_spinner_cpu_s", 0.0)
    if th.is_alive():
        err.append("the attack did not stop within 60 s")
    notes = {k: v for k, v in ctx.notes.items() if not k.startswith("_")}
    time.sleep(a.settle_s)
    ph = Phase(
        attack.name,
        attack.what,
        t0,
        t1,
        dict(ctx.out),
        notes,
        pct(ctx.lat),
        srv.proc.poll() is None,
        "; ".join(err),
    )
    ph.server_cpu, ph.attacker_cpu = (c1 - c0) / (t1 - t0), (o1 - o0) / (t1 - t0)
    return ph


def summarize(
    ph: Phase, rec: dict[str, Any], ref: dict[str, Any] | None, rss0_kb: int, first_quiet_p99: float | None = None
) -> dict[str, Any]:
    """One phase's figures; `ref` is the summary of the quiet window just before it (None for a quiet one)."""
    lat: list[float] = []
    errs: list[tuple[float, str, str]] = []
    per: dict[str, Any] = {}
    for name, rows in rec["robots"].items():
        mine = [r for r in rows if ph.t0 <= r[0] < ph.t1]
        ok = [r[1] for r in mine if not r[2]]
        bad = [(r[0], name, r[2]) for r in mine if r[2]]
        lat += ok
        errs += bad
        q = pct(ok)
        per[name] = {"requests": len(mine), "errors": len(bad), "p50_ms": q["p50"], "p99_ms": q["p99"]}
    errs.sort()
    q = pct(lat)
    p99 = q["p99"]
    ref_p99 = ref["honest"]["p99_ms"] if ref else None
    ratio = p99 / ref_p99 if p99 is not None and ref_p99 else None
    ratio_first = p99 / first_quiet_p99 if p99 is not None and first_quiet_p99 else None
    health: dict[str, Any] = {}
    healthy = True
    for kind, rows in rec["health"].items():
        mine = [r for r in rows if ph.t0 <= r[0] < ph.t1]
        fails = [r for r in mine if not r[2] or r[1] > PROBE_DEADLINE_S * 1e3]
        health[kind] = {
            "probes": len(mine),
            "failures": len(fails),
            "max_ms": max((r[1] for r in mine), default=None),
            "first_failure": fails[0][3] or f"{fails[0][1]:.0f} ms" if fails else "",
        }
        healthy = healthy and bool(mine) and not fails
    mem = [r for r in rec["mem"] if ph.t0 <= r[0] < ph.t1 + 0.5]
    peak = max((r[1] for r in mem), default=0)
    tree = max((r[3] for r in mem), default=0)
    hwm = max((r[2] for r in mem), default=0)
    n_err = len(errs)
    met = n_err == 0 and healthy and ph.server_alive and (ph.name == "quiet" or (ratio is not None and ratio < 2.0))
    return rounded(
        {
            "benchmark": "abuse",
            "phase": ph.name,
            "what": ph.what,
            "seconds": ph.t1 - ph.t0,
            "honest": {
                "requests": len(lat) + n_err,
                "errors": n_err,
                "first_error": f"{errs[0][1]}: {errs[0][2]}" if errs else "",
                "p50_ms": q["p50"],
                "p99_ms": p99,
                "max_ms": q["max"],
                "p99_vs_quiet": ratio,
                "p99_vs_first_quiet": ratio_first,
                "quiet_before": None
                if ref is None
                else {k: ref["honest"][k] for k in ("requests", "rps", "p50_ms", "p99_ms")}
                | {
                    "seconds": ref["seconds"],
                    "healthy": ref["healthy"],
                    "server_cpu_cores": ref["server"]["cpu_cores"],
                },
                "rps": (len(lat) + n_err) / (ph.t1 - ph.t0),
                "offered_rps": HZ * len(per),
                "per_robot": per,
            },
            "server": {
                "alive": ph.server_alive,
                "peak_rss_mb": peak / 1024,
                "peak_rss_over_start_mb": (peak - rss0_kb) / 1024 if peak else None,
                "peak_rss_with_children_mb": tree / 1024,
                "vm_hwm_mb": hwm / 1024,
                "cpu_cores": ph.server_cpu,
            },
            "attacker_cpu_cores": ph.attacker_cpu,
            "healthy": healthy,
            "health": health,
            "attack": {
                "outcome": ph.outcome,
                "notes": ph.notes,
                "reply_or_close_ms": ph.reply_ms,
                "error": ph.attack_error,
            },
            "target_met": met,
        }
    )


def outcome_text(d: dict[str, Any], width: int = 70) -> str:
    out = d["attack"]["outcome"]
    txt = ", ".join(f"{k}: {v}" for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v)
    if d["attack"]["error"]:
        txt = f"ATTACK FAILED ({d['attack']['error']}) " + txt
    return txt if len(txt) <= width else txt[: width - 3] + "..."


def fmt(x: Any, nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def print_table(rows: list[dict[str, Any]]) -> None:
    hdr = (
        f"{'phase':<18} {'rps':>5} {'err':>4} {'p50':>6} {'p99':>6} {'q p99':>6} {'x quiet':>7} {'rss MB':>7} "
        f"{'+kids':>6} {'srv cpu':>7} {'atk cpu':>7} {'health':>6} {'probe':>6} {'target':>6}  attack outcome"
    )
    print(hdr)
    print("-" * len(hdr))
    for d in rows:
        h, s = d["honest"], d["server"]
        hz = max((v["max_ms"] or 0 for v in d["health"].values()), default=0)
        print(
            f"{d['phase']:<18} {fmt(h['rps']):>5} {h['errors']:>4} {fmt(h['p50_ms'], 0):>6} {fmt(h['p99_ms'], 0):>6} "
            f"{fmt((h['quiet_before'] or {}).get('p99_ms'), 0):>6} "
            f"{fmt(h['p99_vs_quiet'], 2):>7} {fmt(s['peak_rss_mb'], 0):>7} "
            f"{fmt(s['peak_rss_with_children_mb'] - s['peak_rss_mb'], 0):>6} "
            f"{fmt(s['cpu_cores'], 2):>7} {fmt(d['attacker_cpu_cores'], 2):>7} "
            f"{'ok' if d['healthy'] else 'NO':>6} {fmt(hz, 0):>6} {'met' if d['target_met'] else 'MISSED':>6}  "
            f"{outcome_text(d)}"
        )
    for d in rows:
        per = d["honest"]["per_robot"]
        print(f"  {d['phase']}: p99 per robot " + ", ".join(f"{k} {fmt(v['p99_ms'], 0)}" for k, v in per.items()))
    for d in rows:
        if d["honest"]["first_error"]:
            print(f"  {d['phase']}: first honest error: {d['honest']['first_error']}")
        for kind, v in d["health"].items():
            if v["failures"]:
                print(
                    f"  {d['phase']}: {kind} health: {v['failures']}/{v['probes']} failed, first {v['first_failure']}"
                )
        if d["attack"]["notes"]:
            print(f"  {d['phase']}: {json.dumps(d['attack']['notes'])}")


def metadata(srv: Server) -> Any:
    from w2vla_client import W2VLAClient

    with W2VLAClient(f"127.0.0.1:{srv.ports['grpc']}", token=srv.token, timeout_s=30) as c:
        return c.metadata


def parse_attacks(s: str) -> list[str]:
    names = [x.strip() for x in s.split(",") if x.strip()]
    bad = [n for n in names if n not in BY_NAME]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected attacks from {', '.join(BY_NAME)}, got {s!r}")
    return names


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="benchmarks/abuse.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--attacks", type=parse_attacks, default=list(BY_NAME), help="comma-separated (default: all)")
    ap.add_argument("--attack-s", type=float, default=8.0, help="seconds per attack (default 8; --quick 2)")
    ap.add_argument("--quiet-s", type=float, default=10.0, help="seconds of the quiet baseline (default 10; --quick 3)")
    ap.add_argument(
        "--pause-s",
        type=float,
        default=4.0,
        help="quiet window before each attack after the first, its baseline (default 4; --quick 2)",
    )
    ap.add_argument("--settle-s", type=float, default=1.0, help="pause after each attack, not counted (default 1)")
    ap.add_argument("--rate", type=float, default=100.0, help="requests or connections per second per attack (100)")
    ap.add_argument("--quick", action="store_true", help="smoke test: small counts, short phases")
    ap.add_argument("--no-token", action="store_true", help="serve without a token (default: a random one)")
    ap.add_argument(
        "--server-deadlines",
        choices=("short", "default"),
        default="short",
        help="short (2-3 s, to fire inside an attack window; default) or the shipped defaults",
    )
    ap.add_argument("--ckpt", default=str(REPO / "w2vla_sim" / "assets" / "tiny"), help="checkpoint (bundled tiny)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server (default 1)")
    ap.add_argument("--no-zenoh", dest="zenoh", action="store_false", help="do not start the Zenoh transport")
    ap.add_argument("--json", action="store_true", help="also print one JSON line per phase and a summary line")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a phase misses the target")
    ap.add_argument("--_observer", help=argparse.SUPPRESS)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    if a._observer:
        return observer_main(json.loads(a._observer))
    if a.quick:
        a.attack_s = min(a.attack_s, 2.0)
        a.quiet_s = min(a.quiet_s, 3.0)
        a.pause_s = min(a.pause_s, 2.0)
        a.settle_s = min(a.settle_s, 0.5)
    if a.zenoh:
        try:
            import zenoh  # noqa: F401
        except ImportError:
            a.zenoh = False
    t_start = time.monotonic()
    la0 = os.getloadavg()
    try:
        with spawned_server(a) as srv:
            md = metadata(srv)
            obs = Observer(srv)
            rss0 = proc_mem_kb(srv.pid)[0]
            phases = [run_phase(srv, None, a, md, 0, a.quiet_s)]
            refs = []  # the quiet window right before each attack: its baseline under the machine's load then
            for i, name in enumerate(a.attacks, 1):
                refs.append(phases[0] if i == 1 else run_phase(srv, None, a, md, 0, a.pause_s))
                print(f"[abuse +{time.monotonic() - t_start:.0f}s] {name}", file=sys.stderr, flush=True)
                phases.append(run_phase(srv, BY_NAME[name], a, md, i))
                if srv.proc.poll() is not None:
                    break
            rec = obs.stop()
            alive = srv.proc.poll() is None
            tracebacks, log_lines = srv.tracebacks, srv.log_lines
    except AbuseError as e:
        print(f"abuse.py: {e}", file=sys.stderr)
        return 2
    rows: list[dict[str, Any]] = []
    quiet = summarize(phases[0], rec, None, rss0)
    qp99 = quiet["honest"]["p99_ms"]
    rows.append(quiet)
    rows += [
        summarize(ph, rec, summarize(ref, rec, None, rss0), rss0, qp99)
        for ph, ref in zip(phases[1:], refs, strict=True)
    ]
    missed = [d["phase"] for d in rows if not d["target_met"]]
    print(
        f"4 honest robots at {HZ:g} Hz ({', '.join(n for n, _ in ROBOTS)}, offered {HZ * len(ROBOTS):g} req/s); "
        f"token: {'yes' if not a.no_token else 'no'}; server deadlines: {a.server_deadlines}; "
        f"{a.attack_s:g} s per attack; ms are the honest round trips, 'probe' the slowest health probe"
    )
    print_table(rows)
    print(
        f"server log: {log_lines} lines, {tracebacks} tracebacks; server alive at the end: {alive}; "
        f"load average {la0[0]:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; "
        f"{time.monotonic() - t_start:.0f} s in all"
    )
    print("target met in every phase" if not missed else f"target missed in: {', '.join(missed)}")
    if a.json:
        for d in rows:
            print(json.dumps(d))
        print(
            json.dumps(
                rounded(
                    {
                        "benchmark": "abuse",
                        "summary": True,
                        "attacks": a.attacks,
                        "attack_s": a.attack_s,
                        "quiet_s": a.quiet_s,
                        "hz": HZ,
                        "robots": [n for n, _ in ROBOTS],
                        "token": not a.no_token,
                        "server_deadlines": a.server_deadlines,
                        "quiet_p99_ms": qp99,
                        "targets_missed": missed,
                        "server_alive": alive,
                        "server_tracebacks": tracebacks,
                        "server_log_lines": log_lines,
                        "cpus": os.cpu_count(),
                        "load_avg": [la0[0], os.getloadavg()[0]],
                        "python": platform.python_version(),
                        "total_s": time.monotonic() - t_start,
                    }
                )
            )
        )
    return 1 if a.strict and missed else 0


if __name__ == "__main__":
    sys.exit(main())
