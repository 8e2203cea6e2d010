"""Process tuning for the per-step hot path: glibc malloc thresholds for image-sized buffers, CPU priority.

    >>> from w2vla_client import tune_malloc
    >>> tune_malloc()          # doctest: +SKIP
    {'applied': True, 'mmap_threshold': 16777216, 'trim_threshold': 268435456}

Every observation allocates a few buffers of 150-300 KB (the serialized message, the image bytes). glibc serves
anything above its mmap threshold (128 KiB at start) with a fresh `mmap`, so each buffer costs one page fault per
4 KiB page on first touch and a `munmap` when freed (`M_MMAP_THRESHOLD` in mallopt(3)). Measured on the project's
2-core CPU VM (Python 3.11, protobuf 7.37 upb): protobuf `SerializeToString()` of a 301 KB observation took
183-208 us with about 180 minor faults, 17 us with none once `MALLOC_MMAP_THRESHOLD_=16777216` and
`MALLOC_TRIM_THRESHOLD_=268435456` were set. `python benchmarks/latency.py --no-malloc-tuning` runs the transport
benchmark without these settings, for comparison.

`tune_malloc()` applies the same two settings at run time through `mallopt(3)`, so neither the robot's launch
script nor the server's has to export them. The cost is that freed heap goes back to the OS less eagerly (up to
256 MiB may stay mapped). It does nothing off glibc (macOS, musl) and leaves alone a threshold the environment
already sets. `w2vla-serve` calls it at start-up (`--no-malloc-tuning` to skip); a robot process calls it once.

`set_nice(n)` gives every thread of the process the nice value `n` (-20 highest priority .. 19 lowest), as a robot's
real-time stack runs its control and inference processes above the rest of the machine: under Linux's scheduler a
thread at nice -10 weighs about 9 times one at 0, so busy neighbours at normal priority barely slow it. Linux keeps
the nice value per thread (setpriority(2), NOTES): it is set on each existing thread, and threads started later
inherit it. Where the kernel groups processes by session (autogroup, sched(7)), CPU time is first shared between
the groups and a thread's nice orders it only within its own: `set_nice` then also sets the group's nice
(/proc/self/autogroup), which every process of the session shares (a terminal's, until it closes). A negative
value needs root, CAP_SYS_NICE or a raised RLIMIT_NICE; without them it raises PermissionError naming what is
missing. `w2vla-serve --nice N` and `w2vla-demo --nice N` call it before the model loads.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from typing import Dict, List, Optional, Set, Union

# mallopt(3) parameter numbers (glibc malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 16 * 1024 * 1024  # glibc caps it at 32 MiB on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD = 256 * 1024 * 1024
_ENV = {M_MMAP_THRESHOLD: "MALLOC_MMAP_THRESHOLD_", M_TRIM_THRESHOLD: "MALLOC_TRIM_THRESHOLD_"}


def _libc() -> Optional[ctypes.CDLL]:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    if not hasattr(libc, "mallopt") or not hasattr(libc, "gnu_get_libc_version"):
        return None  # not glibc (musl has no mallopt thresholds)
    return libc


def tune_malloc(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> Dict[str, Union[bool, int, str]]:
    """Raise glibc's mmap and trim thresholds for this process; returns what was applied (and why not)."""
    libc = _libc()
    if libc is None:
        return {"applied": False, "reason": "not glibc"}
    out: Dict[str, Union[bool, int, str]] = {"applied": True}
    for param, value, name in (
        (M_MMAP_THRESHOLD, mmap_threshold, "mmap_threshold"),
        (M_TRIM_THRESHOLD, trim_threshold, "trim_threshold"),
    ):
        env = os.environ.get(_ENV[param])
        if env is not None:  # the launch environment already decided; glibc read it at start-up
            out[name] = f"from ${_ENV[param]}={env}"
            continue
        if libc.mallopt(ctypes.c_int(param), ctypes.c_int(int(value))) != 1:
            out["applied"] = False
            out[name] = f"mallopt refused {value}"
        else:
            out[name] = int(value)
    return out


NICE_MIN, NICE_MAX = -20, 19


def _thread_ids() -> List[int]:
    """This process's thread ids (Linux: /proc/self/task); [0] (the calling thread) where that is not readable."""
    if sys.platform.startswith("linux"):
        try:
            return sorted(int(t) for t in os.listdir("/proc/self/task"))
        except OSError:
            pass
    return [0]


def set_nice(n: int) -> int:
    """Set nice value `n` on every thread of this process (Linux; elsewhere the process's). Returns `n`.

    Raises ValueError outside -20..19, PermissionError when the process may not raise its priority, and OSError
    on a platform without setpriority(2) (Windows)."""
    if isinstance(n, bool) or not isinstance(n, int) or not NICE_MIN <= n <= NICE_MAX:
        raise ValueError(f"nice: expected an integer in {NICE_MIN}..{NICE_MAX}, got {n!r}")
    if not hasattr(os, "setpriority"):
        raise OSError(f"nice: this platform ({sys.platform}) has no setpriority(2)")
    done: Set[int] = set()
    while True:  # a thread not yet reniced may start another one (which inherits its old value): look again
        tids = _thread_ids()
        todo = [t for t in tids if t not in done]
        if not todo:
            break
        for tid in todo:
            done.add(tid)
            try:
                os.setpriority(os.PRIO_PROCESS, tid, n)
            except ProcessLookupError:  # the thread ended meanwhile
                continue
            except PermissionError:
                raise PermissionError(
                    f"nice: setting {n} needs root or the CAP_SYS_NICE capability (thread {tid or os.getpid()} runs "
                    f"at nice {os.getpriority(os.PRIO_PROCESS, tid)}); run as root, grant the capability, or raise "
                    "RLIMIT_NICE"
                ) from None
    _set_autogroup_nice(n)
    return n


def _autogroup_enabled() -> bool:
    """Whether the kernel schedules by session groups (Linux: /proc/sys/kernel/sched_autogroup_enabled is 1)."""
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip() == "1"
    except OSError:
        return False  # not Linux, or a kernel without autogroup


def _set_autogroup_nice(n: int) -> None:
    """Under Linux's autogroup scheduling (sched(7); /proc/sys/kernel/sched_autogroup_enabled = 1) the CPU is shared
    first between sessions' groups, and a thread's nice value only orders it within its group: the group's own nice
    (/proc/self/autogroup) is what weighs against other sessions' processes. It applies to the whole session."""
    if not _autogroup_enabled():
        return
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(n))
    except PermissionError:
        raise PermissionError(
            f"nice: setting {n} on this session's scheduling group (/proc/self/autogroup) needs root or the "
            "CAP_SYS_NICE capability; run as root, grant the capability, or raise RLIMIT_NICE"
        ) from None
    except OSError:
        return  # no autogroup file in this container


def autogroup_nice() -> Optional[int]:
    """The nice value of this process's autogroup, or None where autogroup scheduling is off or absent."""
    if not _autogroup_enabled():
        return None
    try:
        with open("/proc/self/autogroup") as f:  # "/autogroup-148 nice 0"
            return int(f.read().split()[-1])
    except (OSError, ValueError, IndexError):
        return None
