"""The official LIBERO W2 evaluation client's logic, end to end, in a real LIBERO scene against ``--starvla-port``.

    # against a running server (the client reads RUN/config.yaml and RUN/dataset_statistics.json, as the official one)
    w2vla-serve --ckpt CKPT --starvla-port 10093 --no-http &
    python -m w2vla_server.transports.starvla_ws export --ckpt CKPT --out RUN  # writes RUN/checkpoints/w2vla.pt + the two files
    MUJOCO_GL=egl python benchmarks/libero_official_client.py --port 10093 --pt RUN/checkpoints/w2vla.pt --chunks 4
    # self-contained: a randomly initialised tiny LIBERO-shaped checkpoint (7-D actions, 8-D state), served in process
    MUJOCO_GL=egl python benchmarks/libero_official_client.py --self-serve --chunks 3

What runs is the loop of ``examples/LIBERO/eval_files/eval_libero_w2.py`` with the client of
``model2libero_interface_w2.py`` (yyyyu120/W2-VLA; written here from the facts recorded in docs/official/libero.md
and docs/official/serving.md, not copied): the env is reset to a fixed init state and settles for 10 dummy actions;
every step the agentview and eye-in-hand frames (256 px, rotated 180 degrees) are resized to 224 with
``cv2.INTER_AREA``, the wrist frame is pushed into a ``wrist_history_frames`` deque (front-padded with its first
frame) sent as ``wrist_views``, the 8-D state (eef position, axis-angle, two finger joints) is adapted to the policy's
state dim; every ``action_horizon`` steps one ``predict_action`` goes over the websocket (msgpack-numpy);
``normalized_actions[0]`` is clipped to [-1, 1], its gripper channel rounded at 0.5, un-normalized with the run's
min/max where ``mask``; the env takes ``[world_vector, rotation_delta, 1 - 2 * (open_gripper > 0.5)]``.

Prints one line per chunk and, last, one JSON line: chunks, env steps, success, the client-side round trip per chunk
(p50/max, ms), the env's step time (p50, ms: physics + two renders) and the reset time. A random checkpoint is not
expected to succeed; success is reported, not asserted. Wall times depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

RESIZE = 224  # the official client's image_size


class StarVLAWire:
    """The official ``WebsocketClientPolicy`` on the wire: compression off, no size cap, the server's metadata map
    first, then one msgpack-numpy frame each way per ``predict_action``; a text frame is the server's error."""

    def __init__(self, host: str, port: int, api_key: str | None = None) -> None:
        from websockets.sync.client import connect

        from w2vla_server.transports.openpi_ws import packer, unpackb

        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._unpackb = unpackb
        self._pk = packer()
        self.ws = connect(
            f"ws://{host}:{port}",
            compression=None,
            max_size=None,
            proxy=None,
            additional_headers=headers,
            open_timeout=10,
        )
        self.metadata = unpackb(self.ws.recv())

    def predict_action(self, query: dict) -> dict:
        self.ws.send(self._pk.pack(query))
        r = self.ws.recv()
        if isinstance(r, str):
            raise RuntimeError(f"Error in inference server:\n{r}")
        return self._unpackb(r)

    def close(self) -> None:
        self.ws.close()


def read_run(pt: str | os.PathLike[str]) -> tuple[dict, dict]:
    """What the client's ``read_mode_config`` reads: ``<pt>.parents[1]/config.yaml`` and ``dataset_statistics.json``."""
    import yaml

    run = Path(pt).parents[1]
    for name in ("config.yaml", "dataset_statistics.json"):
        if not (run / name).is_file():
            raise FileNotFoundError(
                f"--pt {pt}: expected {run / name} (python -m w2vla_server.transports.starvla_ws export)"
            )
    return yaml.safe_load((run / "config.yaml").read_text()), json.loads((run / "dataset_statistics.json").read_text())


class OfficialLiberoClient:
    """The LIBERO W2 ``ModelClient``: resize, wrist history, state adaptation, one request per chunk, un-normalize."""

    def __init__(self, wire: Any, pt: str | os.PathLike[str], unnorm_key: str | None = None) -> None:
        cfg, stats = read_run(pt)
        if unnorm_key is None:
            if len(stats) != 1:
                raise ValueError(f"unnorm_key: the run has several statistics {list(stats)}; name one")
            unnorm_key = next(iter(stats))
        self.stats = stats[unnorm_key]["action"]
        am = cfg["framework"]["action_model"]
        data = cfg.get("datasets", {}).get("vla_data", {})
        self.chunk = int(am["action_horizon"])
        self.state_dim = int(am.get("state_dim", 0) or 0)
        inc = data.get("include_state", False)
        self.uses_state = inc.strip().lower() in {"true", "1", "yes", "y"} if isinstance(inc, str) else bool(inc)
        self.frames = max(1, int(data.get("wrist_history_frames", 1)))
        view = (
            cfg["framework"].get("jepa_predictor", {}).get("prediction_view", data.get("jepa_prediction_view", "wrist"))
        )
        self.view = str(view).strip().lower()
        self.wire = wire
        self.lang: str | None = None
        self.main_hist: deque = deque(maxlen=self.frames)
        self.wrist_hist: deque = deque(maxlen=self.frames)
        self.raw: np.ndarray | None = None
        self.latencies_ms: list[float] = []

    def reset(self, lang: str) -> None:
        self.lang = lang
        self.main_hist.clear()
        self.wrist_hist.clear()

    @staticmethod
    def resize(img: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.resize(img, (RESIZE, RESIZE), interpolation=cv2.INTER_AREA)

    def _clip(self, hist: deque) -> list[np.ndarray]:
        h = list(hist)
        return h[-self.frames :] if len(h) >= self.frames else [h[0]] * (self.frames - len(h)) + h

    def _adapt_state(self, example: dict) -> None:
        if not self.uses_state:
            example.pop("state", None)
            return
        if self.state_dim <= 0 or "state" not in example:
            return
        s = np.asarray(example["state"])
        d = s.shape[-1]
        if d == self.state_dim:
            return
        if self.state_dim == 7 and d == 8:  # drop one finger joint: [xyz, axis-angle, gripper]
            s = np.concatenate([s[..., :6], s[..., 7:8]], axis=-1)
        elif self.state_dim == 8 and d == 7:
            s = np.concatenate([s[..., :6], np.zeros_like(s[..., :1]), s[..., 6:7]], axis=-1)
        elif d > self.state_dim:
            s = s[..., : self.state_dim]
        else:
            s = np.concatenate([s, np.zeros((*s.shape[:-1], self.state_dim - d), s.dtype)], axis=-1)
        example["state"] = s.astype(np.float32)

    def unnormalize(self, norm: np.ndarray) -> np.ndarray:
        st = self.stats
        mask = st.get("mask", np.ones_like(st["min"], dtype=bool))
        hi, lo = np.asarray(st["max"]), np.asarray(st["min"])
        norm = np.clip(norm, -1, 1)
        norm[:, 6] = np.where(norm[:, 6] < 0.5, 0, 1)
        return np.where(mask, 0.5 * (norm + 1) * (hi - lo) + lo, norm)

    def step(self, example: dict, step: int) -> dict[str, np.ndarray]:
        lang = example.get("lang")
        if lang != self.lang:
            self.reset(lang)
        images = [self.resize(im) for im in example["image"]]
        example["image"] = images
        self._adapt_state(example)
        if self.view == "main" and self.frames > 1 and images:
            self.main_hist.append(images[0])
            example["main_views"] = [self._clip(self.main_hist)]
        elif self.view == "wrist" and self.frames > 1 and len(images) >= 2:
            self.wrist_hist.append(images[1])
            example["wrist_views"] = [self._clip(self.wrist_hist)]
        if step % self.chunk == 0:
            query = {
                "examples": [example],
                "do_sample": False,
                "use_ddim": True,
                "num_ddim_steps": 10,
                "_eval_metadata": {"task_description": lang, "step": int(step), "chunk": int(step // self.chunk)},
            }
            t = time.perf_counter()
            r = self.wire.predict_action(query)
            self.latencies_ms.append((time.perf_counter() - t) * 1e3)
            if not r.get("ok", True):
                err = r.get("error", {})
                raise RuntimeError(f"Policy server inference failed: {err.get('message', str(err))}")
            self.raw = self.unnormalize(np.asarray(r["data"]["normalized_actions"][0], dtype=np.float32))
        assert self.raw is not None
        a = self.raw[step % self.chunk]
        return {"world_vector": a[:3], "rotation_delta": a[3:6], "open_gripper": a[6:7]}


def to_env_action(raw_action: dict[str, np.ndarray]) -> np.ndarray:
    """``[world_vector, rotation_delta, 1 - 2 * (open_gripper > 0.5)]`` (robosuite: -1 opens, +1 closes)."""
    wv = np.asarray(raw_action["world_vector"], np.float32).reshape(-1)
    rot = np.asarray(raw_action["rotation_delta"], np.float32).reshape(-1)
    og = np.asarray(raw_action["open_gripper"], np.float32).reshape(-1)
    if wv.size != 3 or rot.size != 3 or og.size != 1:
        raise ValueError(f"raw action sizes: expected 3 + 3 + 1, got {wv.size} + {rot.size} + {og.size}")
    return np.concatenate([wv, rot, [1.0 - 2.0 * float(og[0] > 0.5)]]).astype(np.float32)


def run_episode(env: Any, client: OfficialLiberoClient, trial: int, max_steps: int) -> dict[str, Any]:
    """``eval_libero_w2.py``'s episode: client reset, init state ``trial`` (the env settles), then policy steps."""
    lang = env.spec.prompt
    client.reset(lang)
    t = time.perf_counter()
    obs = env.reset(trial)  # env.reset(); set_init_state(init_states[trial]); 10 dummy steps
    reset_s = time.perf_counter() - t
    step_ms, actions, success, step = [], [], False, 0
    for step in range(max_steps):  # noqa: B007 - read after the loop
        example = {
            "image": [obs["images"]["main"], obs["images"]["wrist"]],
            "state": obs["state"][None].astype(np.float64),
            "lang": lang,
        }
        a = to_env_action(client.step(example, step=step))
        actions.append(a)
        t = time.perf_counter()
        obs, _, done, _, info = env.step(a)
        step_ms.append((time.perf_counter() - t) * 1e3)
        if done:
            success = True
            break
    return {
        "trial": trial,
        "success": success,
        "steps": step + 1,
        "chunks": len(client.latencies_ms),
        "actions": np.stack(actions),
        "reset_s": reset_s,
        "env_step_ms": step_ms,
    }


def make_env(suite: str, task: int | str, render_size: int = 256, render: str = "fast") -> Any:
    """The LIBERO env as the official script renders it: 256 px (``LIBERO_ENV_RESOLUTION``), rotated 180 degrees,
    not resized (the client resizes), the env taking robosuite's gripper value (the client binarizes)."""
    from w2vla_sim.libero_env import LiberoEnv

    return LiberoEnv(suite, task, size=render_size, render_size=render_size, render=render, gripper="env")


@contextlib.contextmanager
def self_served(tmp: Path, transports: tuple[str, ...] = ("starvla",)):
    """A randomly initialised tiny checkpoint shaped like LIBERO (7-D actions, 8-D state, 20 Hz) served in this
    process on ``transports`` (port 0 each); yields ``(server, pt)`` (``server.handles["starvla"].port``)."""
    from w2vla_server.testing import start_server, tiny_libero_run

    ckpt, pt = tiny_libero_run(tmp)
    with start_server(ckpt=ckpt, transports=transports, seed=0) as srv:
        yield srv, pt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=10093)
    p.add_argument(
        "--pt", default=None, help="RUN/checkpoints/<x>.pt (the client reads RUN/config.yaml and statistics)"
    )
    p.add_argument("--api-key", default=None)
    p.add_argument("--self-serve", action="store_true", help="serve a random tiny LIBERO-shaped checkpoint in process")
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", default="0")
    p.add_argument("--trial", type=int, default=0, help="fixed init state (default 0)")
    p.add_argument("--chunks", type=int, default=3, help="chunks to run (default 3)")
    p.add_argument("--render", choices=("fast", "official"), default="fast")
    p.add_argument("--render-size", type=int, default=256)
    a = p.parse_args(argv)
    if not a.self_serve and not a.pt:
        p.error("--pt is required unless --self-serve")
    with contextlib.ExitStack() as stack:
        if a.self_serve:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="w2vla-libero-")))
            srv, pt = stack.enter_context(self_served(tmp))
            host, port = "127.0.0.1", srv.handles["starvla"].port
        else:
            host, port, pt = a.host, a.port, a.pt
        t = time.perf_counter()
        env = make_env(a.suite, a.task, a.render_size, a.render)
        construct_s = time.perf_counter() - t
        stack.callback(env.close)
        wire = StarVLAWire(host, port, a.api_key)
        stack.callback(wire.close)
        client = OfficialLiberoClient(wire, pt)
        r = run_episode(env, client, a.trial, a.chunks * client.chunk)
        for k, lat in enumerate(client.latencies_ms):
            print(f"chunk {k}: round trip {lat:.1f} ms", flush=True)
        lat = np.asarray(client.latencies_ms)
        out = {
            "suite": a.suite,
            "task": env.spec.name,
            "prompt": env.spec.prompt,
            "trial": a.trial,
            "render": a.render,
            "render_size": a.render_size,
            "chunks": r["chunks"],
            "action_horizon": client.chunk,
            "steps": r["steps"],
            "success": r["success"],
            "chunk_round_trip_ms": {"p50": round(float(np.median(lat)), 1), "max": round(float(lat.max()), 1)},
            "env_step_ms_p50": round(float(np.median(r["env_step_ms"])), 1),
            "reset_s": round(r["reset_s"], 2),
            "env_construct_s": round(construct_s, 2),
            "server_env": wire.metadata.get("env"),
        }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
