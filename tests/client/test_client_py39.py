"""The robot client on the oldest Python it declares (3.9): a fresh 3.9 venv installs `client/` from the package
index (what a robot computer does: numpy, grpcio, protobuf at whatever versions resolve for 3.9), and a
script in it talks to a real tiny server on 127.0.0.1 over gRPC and HTTP, and checks that importing the SDK
loaded no torch. Skipped when no Python 3.9 interpreter is on the machine (pyenv's 3.9 is looked up too)."""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

testing = pytest.importorskip("w2vla_server.testing")

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
import numpy as np
from w2vla_client import W2VLAClient
out = {"python": list(sys.version_info[:2])}
for transport, address in (("grpc", sys.argv[1]), ("http", sys.argv[2])):
    with W2VLAClient(address, transport, timeout_s=60.0) as c:
        md = c.metadata
        rng = np.random.default_rng(0)
        images = {v: rng.integers(0, 256, (md.image_size, md.image_size, 3), dtype=np.uint8)
                  for v in md.required_views}
        chunks = [c.act({"images": images, "state": np.zeros(md.state_dim, np.float32), "prompt": "pick the puck"})
                  for _ in range(2)]
        out[transport] = {"shape": list(chunks[-1].actions.shape), "start": [ch.start_step for ch in chunks],
                          "finite": bool(np.isfinite(chunks[-1].actions).all()),
                          "horizon": md.action_horizon, "action_dim": md.action_dim}
import google.protobuf, grpc
out["protobuf"], out["grpcio"] = google.protobuf.__version__, grpc.__version__
out["heavy"] = sorted(m for m in ("torch", "transformers", "fastapi", "w2vla_server") if m in sys.modules)
print(json.dumps(out))
"""


def _python39() -> str | None:
    cands = [os.environ.get("W2VLA_PYTHON39", ""), shutil.which("python3.9") or ""]
    cands += sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.9*/bin/python3.9")))
    cands += sorted(glob.glob("/usr/bin/python3.9")) + sorted(glob.glob("/usr/local/bin/python3.9"))
    for c in cands:
        if not c:
            continue
        try:
            r = subprocess.run(
                [c, "-c", "import sys, venv; print(sys.version_info[:2] == (3, 9))"],
                capture_output=True,
                text=True,
                timeout=30,
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if r.returncode == 0 and r.stdout.strip() == "True":
            return c
    return None


PY39 = _python39()


@pytest.fixture(scope="module")
def venv39(tmp_path_factory):
    if PY39 is None:
        pytest.skip("no Python 3.9 interpreter on this machine")
    env_dir = tmp_path_factory.mktemp("py39") / "venv"
    subprocess.run([PY39, "-m", "venv", str(env_dir)], check=True, timeout=120)
    py = env_dir / "bin" / "python"
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(ROOT / "client")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, f"pip install ./client on Python 3.9 failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return py


@pytest.mark.timeout(900)
def test_client_on_python39_against_a_real_server(venv39):
    with testing.start_server(transports=("grpc", "http"), seed=0) as srv:
        r = subprocess.run(
            [str(venv39), "-W", "error::DeprecationWarning:google", "-c", SCRIPT, srv.grpc_address, srv.http_url],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=str(venv39.parent),
        )
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["python"] == [3, 9]
    for t in ("grpc", "http"):
        o = out[t]
        assert o["shape"] == [o["horizon"], o["action_dim"]] and o["finite"], o
        assert o["start"][1] > o["start"][0], o  # the session advanced: a real server, in order
    assert out["heavy"] == [], out["heavy"]
    # What resolved on 3.9 satisfies the floors the stubs stamp (protobuf 6.x, grpcio >= 1.80).
    assert int(out["protobuf"].split(".")[0]) >= 6, out


def test_the_client_distribution_lists_every_package():
    # A subpackage missing from [tool.setuptools].packages installs fine in editable mode and breaks a real install.
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    listed = set(tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    pkg_root = ROOT / "client"
    found = {".".join(p.parent.relative_to(pkg_root).parts) for p in (pkg_root / "w2vla_client").rglob("__init__.py")}
    assert found == listed, f"missing {sorted(found - listed)}, stale {sorted(listed - found)}"
