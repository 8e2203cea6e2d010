"""Parsing untrusted bodies in worker processes, so a large one never stalls a transport's event loop.

`json.loads`, `msgpack.unpackb` and `np.asarray` on nested lists hold the GIL for their whole run (about 4 s for a
20 MiB nested-list body on this project's reference CPU), so a thread does not help: every other request of the
process waits. `ParseWorkers(n, "module:function")` keeps `n` child processes that run that function on what they
are sent and answer with its result:

    >>> workers = ParseWorkers(1, "w2vla_server.transports.openpi_ws:unpack_frame")   # doctest: +SKIP
    >>> value = await workers.parse(raw_bytes)                                          # doctest: +SKIP

A typed client error (`w2vla_client.errors.W2VLAError`) raised in the child is raised again in the caller; any other
exception in the child is our fault and raises RuntimeError with the child's traceback text. Children start on
first use (`python -c`, not `multiprocessing`, whose spawn start re-imports the parent's `__main__`, which
re-runs a script that starts a server without an `if __name__ == "__main__":` guard), talk over their stdin and
stdout (length-prefixed pickles; only the server writes to them), and a child that dies is replaced on the next
call (the call it was serving fails). Children run at a lower CPU priority (`WORKER_NICENESS` above the server's): a
peer's big body is parsed with the CPU inference leaves over, so it cannot take a core from the robots' requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any

from w2vla_client import errors

# How much lower the parse workers' CPU priority is than the server's (os.nice increment).
WORKER_NICENESS = 10


class ParseWorkers:
    """`n` processes running `target` ("package.module:function") on the arguments `parse` is given."""

    def __init__(self, n: int, target: str) -> None:
        if n < 1:
            raise ValueError(f"ParseWorkers: n must be >= 1, got {n}")
        module, _, func = target.partition(":")
        if not module or not func:
            raise ValueError(f"ParseWorkers: target must be 'module:function', got {target!r}")
        self.n, self.target = n, target
        self._slots: queue.Queue = queue.Queue()  # an idle child, or None: a free slot to start one in
        for _ in range(n):
            self._slots.put(None)
        self._threads = ThreadPoolExecutor(n, thread_name_prefix="w2vla-parse")  # one per child: none waits long
        self._children: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self.closed = False

    def _start(self) -> subprocess.Popen:
        code = (
            f"import sys; sys.path[:0] = {sys.path!r}; "
            f"from w2vla_server.transports.offload import worker_main; worker_main({self.target!r})"
        )
        child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        with self._lock:
            self._children.add(child)
        return child

    def call(self, *args: Any) -> Any:
        """`target(*args)` in a child, blocking (what `parse` runs on its thread)."""
        child = self._slots.get()
        ok = False
        try:
            if child is None:
                child = self._start()
            assert child.stdin is not None and child.stdout is not None
            send_frame(child.stdin, pickle.dumps(args, protocol=5))
            status, value = pickle.loads(recv_frame(child.stdout))
            ok = True
        finally:
            if not ok and child is not None:
                self._discard(child)
            self._slots.put(child if ok else None)
        if status == "ok":
            return value
        if status == "error":  # a typed client error, raised in the child
            raise value
        raise RuntimeError(f"the parsing process failed: {value}")

    def _discard(self, child: subprocess.Popen) -> None:
        with self._lock:
            self._children.discard(child)
        with contextlib.suppress(OSError):
            child.kill()
            child.wait(1.0)

    async def parse(self, *args: Any) -> Any:
        if self.closed:
            raise RuntimeError("the parsing processes are stopped")
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._threads, self.call, *args)

    def close(self) -> None:
        self.closed = True
        with self._lock:
            children, self._children = list(self._children), set()
        for child in children:
            with contextlib.suppress(OSError):
                if child.stdin is not None:
                    child.stdin.close()  # EOF: the child exits
            try:
                child.wait(1.0)
            except subprocess.TimeoutExpired:
                child.kill()
        self._threads.shutdown(wait=False)


def send_frame(f: IO[bytes], payload: bytes) -> None:
    f.write(len(payload).to_bytes(8, "little") + payload)
    f.flush()


def recv_frame(f: IO[bytes]) -> bytes:
    head = f.read(8)
    if len(head) < 8:
        raise EOFError("the parsing process exited")
    n = int.from_bytes(head, "little")
    payload = f.read(n)
    if len(payload) < n:
        raise EOFError("the parsing process exited mid-reply")
    return payload


def _resolve(target: str) -> Callable[..., Any]:
    module, _, func = target.partition(":")
    fn: Callable[..., Any] = getattr(importlib.import_module(module), func)
    return fn


def worker_main(target: str) -> None:
    """A ParseWorkers child: args in, ("ok", result) / ("error", typed error) / ("bug", traceback text) out, until
    stdin closes. Its stdout is the channel, so fd 1 is pointed at stderr (a stray print cannot corrupt it)."""
    import traceback

    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)
    fn = _resolve(target)
    inp = os.fdopen(os.dup(0), "rb")
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    while True:
        try:
            args = pickle.loads(recv_frame(inp))
        except EOFError:
            return
        try:
            answer: tuple = ("ok", fn(*args))
        except errors.W2VLAError as e:
            answer = ("error", e)
        except Exception:  # noqa: BLE001 - our bug: its traceback goes to the parent's log
            answer = ("bug", traceback.format_exc())
        send_frame(out, pickle.dumps(answer, protocol=5))


__all__ = ["WORKER_NICENESS", "ParseWorkers", "recv_frame", "send_frame", "worker_main"]
