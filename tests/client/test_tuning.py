"""w2vla_client.tuning.tune_malloc: glibc's thresholds raised at run time, the environment's choice respected,
and the effect it is for (no page faults per image-sized buffer). Each case runs in a fresh interpreter: the
settings are process-wide."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")

PROBE = r"""
import json, resource, sys
from w2vla_client import tune_malloc
res = tune_malloc() if sys.argv[1] == "tune" else {"applied": False}
def faults_per_request(n=200, size=300_000):
    # Two image-sized buffers per request, touched, then both freed: with glibc's defaults the freed top of the
    # heap exceeds the (dynamic) trim threshold and is given back, so the next request faults its pages again.
    for _ in range(5):
        a = bytearray(size); b = bytearray(size); del a, b
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        a = bytearray(size); b = bytearray(size)
        a[::4096] = b"x" * len(a[::4096]); b[::4096] = b"x" * len(b[::4096])
        del a, b
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / n
res["faults_per_request"] = faults_per_request()
print(json.dumps(res))
"""


def _probe(mode: str, env: dict | None = None) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    e.update(env or {})
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, env=e, timeout=60, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_tune_malloc_applies_both_thresholds_and_image_sized_buffers_stop_faulting():
    r = _probe("tune")
    assert r["applied"] is True
    assert r["mmap_threshold"] == 16 * 1024 * 1024 and r["trim_threshold"] == 256 * 1024 * 1024
    base = _probe("default")
    # Untuned, every request pays the page faults of its buffers again (about 114 here for 2 x 300 KB); tuned,
    # the memory stays mapped and is reused.
    assert r["faults_per_request"] < 2.0, r
    assert base["faults_per_request"] > r["faults_per_request"] + 20, (base, r)


def test_a_threshold_set_in_the_environment_is_left_alone():
    r = _probe("tune", {"MALLOC_MMAP_THRESHOLD_": "1048576"})
    assert r["mmap_threshold"] == "from $MALLOC_MMAP_THRESHOLD_=1048576"
    assert r["trim_threshold"] == 256 * 1024 * 1024


def test_tune_malloc_is_exported_lazily_and_the_client_stays_thin():
    code = (
        "import sys, w2vla_client; assert 'w2vla_client.tuning' not in sys.modules; "
        "f = w2vla_client.tune_malloc; assert f.__module__ == 'w2vla_client.tuning'; "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ----------------------------------------------------------------------------------------------- set_nice
NICE_PROBE = r"""
import json, os, sys, threading
from w2vla_client import set_nice

def nice_of(tid):  # /proc/<pid>/task/<tid>/stat: field 19 is the nice value (after the parenthesised name)
    with open(f"/proc/self/task/{tid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])

stop = threading.Event()
early = threading.Thread(target=stop.wait, daemon=True)
early.start()  # a thread that exists before: Linux keeps the nice value per thread
if sys.argv[1] == "drop":
    os.setuid(65534)  # nobody: no CAP_SYS_NICE
try:
    set_nice(int(sys.argv[2]))
except PermissionError as e:
    print(json.dumps({"error": str(e)}))
    sys.exit(0)
late = []
t = threading.Thread(target=lambda: late.append(nice_of(threading.get_native_id())))
t.start(); t.join()
from w2vla_client.tuning import autogroup_nice
print(json.dumps({"early": nice_of(early.native_id), "main": nice_of(threading.get_native_id()), "late": late[0],
                  "group": autogroup_nice()}))
"""


def _nice_probe(*args: str) -> dict:
    # a session of its own: under autogroup scheduling set_nice sets the session's group, which must not be pytest's
    out = subprocess.run(
        [sys.executable, "-c", NICE_PROBE, *args], capture_output=True, text=True, timeout=60, start_new_session=True
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_set_nice_reaches_threads_started_before_and_after():
    """os.setpriority(PRIO_PROCESS, 0, n) changes only the calling thread on Linux: a thread started before it (a
    transport's, torch's) kept its priority. set_nice sets every thread's; later ones inherit."""
    cur = os.getpriority(os.PRIO_PROCESS, 0)
    if cur >= 19:
        pytest.skip("the test runs at nice 19 already: no lower priority to set")
    n = min(max(cur, 0) + 3, 19)  # lowering the priority needs no privilege
    r = _nice_probe("keep", str(n))
    assert (r["early"], r["main"], r["late"]) == (n, n, n)


def _autogroup_on() -> bool:
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip() == "1" and os.path.exists("/proc/self/autogroup")
    except OSError:
        return False


@pytest.mark.skipif(not _autogroup_on(), reason="the kernel does not group processes by session (autogroup)")
def test_set_nice_also_sets_the_sessions_autogroup():
    """With autogroup scheduling the CPU is shared first between sessions: 4 busy loops, each in a session of its
    own (benchmarks/closedloop.py's hogs), took 4/5 of the cores from a demo at nice -10, whose threads' nice only
    ordered them inside its own group. set_nice now sets the group's nice too."""
    cur = os.getpriority(os.PRIO_PROCESS, 0)
    if cur >= 19:
        pytest.skip("the test runs at nice 19 already")
    n = min(max(cur, 0) + 3, 19)
    assert _nice_probe("keep", str(n))["group"] == n


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="dropping privileges needs root")
def test_set_nice_without_the_privilege_says_what_is_missing():
    r = _nice_probe("drop", "-5")
    assert "needs root or the CAP_SYS_NICE capability" in r["error"] and "nice: setting -5" in r["error"]


def test_set_nice_refuses_a_value_out_of_range():
    from w2vla_client import set_nice

    for bad in (-21, 20, 1.5, True):
        with pytest.raises(ValueError, match=r"nice: expected an integer in -20..19"):
            set_nice(bad)
