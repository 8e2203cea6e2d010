"""The official W2-VLA evaluation clients against a real server on 127.0.0.1 (port 0): test clients that send
what `examples/LIBERO/eval_files/model2libero_interface_w2.py` and `examples/Robotwin/eval_files/
model2robotwin_interface.py` (yyyyu120/W2-VLA) send and post-process the reply as they do (written from the facts
in docs/official/serving.md, not copied), run episode loops over several chunks, a second episode and a `lang`
change on one connection, against tiny LIBERO-shaped (7-D actions, 8-D state, one wrist view, 8 history frames)
and RoboTwin-shaped (14-D, head + left/right wrists, 4 frames at stride 2) checkpoints with normalization stats.
The clients read `config.yaml` / `dataset_statistics.json` written by
`w2vla_core.official.convert.write_client_files` (what `python -m w2vla_server.transports.starvla_ws export` runs)."""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
yaml = pytest.importorskip("yaml")

from support import StarVLAStyleClient

from w2vla_client.types import Observation
from w2vla_core.official.convert import write_client_files

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

LIBERO_KEY = "libero_10_no_noops"
ROBOTWIN_KEY = "robotwin_aloha"
RESIZE = 224  # the clients cv.resize every frame to 224x224; the fake env renders at 224, so resizing is a no-op


# ----------------------------------------------------------------------------------------------- wire
def OfficialWire(port: int) -> StarVLAStyleClient:  # noqa: N802 - stands for the official client class
    """`deployment/model_server/tools/websocket_policy_client.py`: compression off, no size cap, the handshake map
    first, then one msgpack-numpy frame each way per `predict_action`; a text frame is the server's error."""
    return StarVLAStyleClient(port, api_key=None)


def read_run(pt: Path) -> tuple[dict, dict]:
    """What the clients' `read_mode_config` reads: `<pt>.parents[1]/config.yaml` and `dataset_statistics.json`."""
    run = Path(pt).parents[1]
    return yaml.safe_load((run / "config.yaml").read_text()), json.loads((run / "dataset_statistics.json").read_text())


def checked(response: dict) -> dict:
    if not response.get("ok", True):
        err = response.get("error", {})
        raise RuntimeError(f"Policy server inference failed: {err.get('message', str(err))}")
    return response["data"]


class LiberoW2Client:
    """The LIBERO W2 `ModelClient`: one wrist frame pushed per env step into a deque of `wrist_history_frames`,
    front-padded with the first frame, cleared on `reset` and when `lang` changes; `wrist_views` = [clip]; a request
    every `action_horizon` env steps; `data["normalized_actions"][0]`, clipped to [-1, 1], channel 6 rounded at
    0.5, un-normalized with `dataset_statistics.json[key]["action"]` min/max where `mask`."""

    def __init__(self, port: int, pt: Path) -> None:
        cfg, stats = read_run(pt)
        assert len(stats) == 1  # unnorm_key None: the only key
        self.stats = next(iter(stats.values()))["action"]
        am, data = cfg["framework"]["action_model"], cfg.get("datasets", {}).get("vla_data", {})
        self.chunk = am["action_horizon"]
        self.frames = max(1, int(data.get("wrist_history_frames", 1)))
        view = cfg["framework"].get("jepa_predictor", {}).get("prediction_view", "wrist")
        self.view = str(data.get("jepa_prediction_view", view) if view is None else view)
        self.uses_state, self.state_dim = bool(data.get("include_state", False)), int(am.get("state_dim", 0) or 0)
        self.wire = OfficialWire(port)
        self.lang = None
        self.wrist = deque(maxlen=self.frames)
        self.raw = None
        self.replies: list[dict] = []
        self.sent: list[dict] = []

    def reset(self, lang) -> None:
        self.lang = lang
        self.wrist.clear()

    @staticmethod
    def unnormalize(norm: np.ndarray, st: dict) -> np.ndarray:
        mask = st.get("mask", np.ones_like(st["min"], dtype=bool))
        hi, lo = np.array(st["max"]), np.array(st["min"])
        norm = np.clip(norm, -1, 1)
        norm[:, 6] = np.where(norm[:, 6] < 0.5, 0, 1)
        return np.where(mask, 0.5 * (norm + 1) * (hi - lo) + lo, norm)

    def step(self, example: dict, step: int) -> np.ndarray:
        lang = example.get("lang")
        if lang != self.lang:
            self.reset(lang)
        images = list(example["image"])
        example["image"] = images
        if not self.uses_state:
            example.pop("state", None)
        elif self.state_dim and np.asarray(example["state"]).shape[-1] != self.state_dim:
            raise AssertionError("the fixture's state already has the policy's dim")
        if self.view == "wrist" and self.frames > 1 and len(images) >= 2:
            self.wrist.append(images[1])
            h = list(self.wrist)
            example["wrist_views"] = [
                h[-self.frames :] if len(h) >= self.frames else [h[0]] * (self.frames - len(h)) + h
            ]
        query = {
            "examples": [example],
            "do_sample": False,
            "use_ddim": True,
            "num_ddim_steps": 10,
            "_eval_metadata": {"task_description": lang, "step": int(step), "chunk": int(step // self.chunk)},
        }
        if step % self.chunk == 0:
            r = self.wire.predict_action(query)
            data = checked(r)
            self.replies.append(r)
            self.sent.append(example)
            norm = np.asarray(data["normalized_actions"][0], dtype=np.float32)
            self.raw = self.unnormalize(norm, self.stats)
        return self.raw[step % self.chunk]


class RobotwinClient:
    """The RoboTwin `ModelClient`: `action_chunk_size` from the handshake (else future_action_window_size + 1);
    left/right wrist deques of span (frames - 1) * stride + 1, front-padded, sampled at the stride; `image` =
    [head, left, right]; `state` popped; `unnorm_key` sent; `data["actions"]` if present, else
    `normalized_actions` clipped and un-normalized where `mask`; the 14-D action reordered."""

    ORDER = [0, 1, 2, 3, 4, 5, 12, 6, 7, 8, 9, 10, 11, 13]

    def __init__(self, port: int, pt: Path, unnorm_key=None) -> None:
        cfg, stats = read_run(pt)
        self.unnorm_key = unnorm_key
        key = unnorm_key if unnorm_key is not None else next(iter(stats))
        self.stats = stats[key]["action"]
        data = cfg.get("datasets", {}).get("vla_data", {})
        self.frames = max(1, int(data.get("wrist_history_frames", 1) or 1))
        self.stride = max(1, int(data["wrist_temporal_stride"]))
        self.span = (self.frames - 1) * self.stride + 1
        self.left, self.right = deque(maxlen=self.span), deque(maxlen=self.span)
        self.wire = OfficialWire(port)
        self.chunk = (
            self.wire.metadata.get("action_chunk_size")
            or int(cfg["framework"]["action_model"]["future_action_window_size"]) + 1
        )
        self.lang = None
        self.raw = None
        self.replies: list[dict] = []

    def reset(self, lang) -> None:
        self.lang = lang
        self.left.clear()
        self.right.clear()
        self.raw = None

    def _clip(self, h: deque) -> list:
        clip = list(h)
        if len(clip) < self.span:
            clip = [clip[0]] * (self.span - len(clip)) + clip
        sampled = clip[-self.span :][:: self.stride]
        assert len(sampled) == self.frames
        return [f.copy() for f in sampled]

    def step(self, example: dict, step: int) -> np.ndarray:
        lang = example.get("lang")
        if lang != self.lang:
            self.reset(lang)
        images = list(example["image"])
        if len(images) >= 3:
            self.left.append(images[1])
            self.right.append(images[2])
            example["wrist_views"] = [self._clip(self.left), self._clip(self.right)]
        example["image"] = images
        ex = example.copy()
        ex.pop("state")
        query = {"examples": [ex], "do_sample": False, "use_ddim": True, "num_ddim_steps": 10}
        query["unnorm_key"] = self.unnorm_key
        if self.chunk is None or step % self.chunk == 0 or self.raw is None:
            r = self.wire.predict_action(query)
            checked(r)
            data = r.get("data", {})
            self.replies.append(r)
            if "actions" in data:
                self.raw = np.asarray(data["actions"][0], dtype=np.float32)
            else:
                st = self.stats
                mask = st.get("mask", np.ones_like(st["min"], dtype=bool))
                hi, lo = np.asarray(st["max"], np.float32), np.asarray(st["min"], np.float32)
                n = np.clip(np.asarray(data["normalized_actions"][0], dtype=np.float32), -1, 1)
                self.raw = np.where(mask, 0.5 * (n + 1) * (hi - lo) + lo, n)
        return self.raw[step % self.chunk][self.ORDER]


# ----------------------------------------------------------------------------------------------- fixtures
def _checkpoint(path: Path, key: str, **overrides) -> Path:
    import torch

    from w2vla_core.config import get_config
    from w2vla_core.model import W2VLA
    from w2vla_server.testing import tiny_normalizers

    ah = dataclasses.replace(get_config("tiny").action_head, **overrides.pop("action_head"))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = W2VLA.from_preset("tiny", action_head=ah, **overrides).eval()
    from w2vla_core.checkpoint import save_checkpoint

    return save_checkpoint(model, path, normalizers=tiny_normalizers(model.cfg), extra={"dataset": f"/data/{key}/"})


@pytest.fixture(scope="module")
def libero(tmp_path_factory):
    from w2vla_server.testing import start_server

    root = tmp_path_factory.mktemp("libero")
    ckpt = _checkpoint(root / "ckpt", LIBERO_KEY, action_head={"action_dim": 7, "state_dim": 8})
    pt = write_client_files(ckpt, root / "run")
    with start_server(ckpt=ckpt, transports=("starvla",), seed=0, max_batch=2) as srv:
        yield srv, pt


@pytest.fixture(scope="module")
def robotwin(tmp_path_factory):
    from w2vla_server.testing import start_server

    root = tmp_path_factory.mktemp("robotwin")
    ckpt = _checkpoint(
        root / "ckpt",
        ROBOTWIN_KEY,
        main_views=("head",),
        wrist_views=("left", "right"),
        history_len=4,
        history_stride=2,
        action_head={"action_dim": 14, "state_dim": 0},
    )
    pt = write_client_files(ckpt, root / "run")
    with start_server(ckpt=ckpt, transports=("starvla",), seed=0, starvla_actions="robot") as srv:
        yield srv, pt


def env_obs(episode: int, t: int, n_images: int = 2, state_dim: int = 8) -> list:
    """A fake env's frames at 224 (uint8) and state (float64, as LIBERO's obs concatenation gives)."""
    rng = np.random.default_rng(1000 * episode + t)
    images = [rng.integers(0, 256, (RESIZE, RESIZE, 3), dtype=np.uint8) for _ in range(n_images)]
    return images, rng.uniform(-1, 1, state_dim)


def libero_example(episode: int, t: int, lang: str) -> dict:
    images, state = env_obs(episode, t)
    return {"image": images, "state": np.expand_dims(state, axis=0), "lang": lang}


def run_libero_episode(client: LiberoW2Client, episode: int, lang: str, steps: int, reset: bool = True) -> list:
    if reset:
        client.reset(lang)  # eval_libero_w2.py resets the client at every episode start; it sends nothing
    return [client.step(libero_example(episode, t, lang), step=t) for t in range(steps)]


# ----------------------------------------------------------------------------------------------- LIBERO
def test_libero_w2_client_episode_loop(libero):
    srv, pt = libero
    eng = srv.engine
    stats = read_run(pt)[1][LIBERO_KEY]["action"]
    lo, hi = np.array(stats["min"]), np.array(stats["max"])
    c = LiberoW2Client(srv.handles["starvla"].port, pt)
    try:
        assert c.wire.metadata["env"] == "simpler_env" and c.wire.metadata["action_chunk_size"] == 8
        assert c.chunk == 8 and c.frames == 8 and c.uses_state
        acts = run_libero_episode(c, 1, "put the bowl on the plate", 20)  # chunks at env steps 0, 8, 16
        first_of_ep2 = len(c.replies)
        acts += run_libero_episode(c, 2, "put the bowl on the plate", 20)  # same task, next episode
        acts += run_libero_episode(c, 3, "open the top drawer", 12, reset=False)  # lang change resets it
        assert len(acts) == 52 and len(c.replies) == 8
    finally:
        c.wire.close()
    for r in c.replies:
        assert r["status"] == "ok" and r["ok"] is True and r["type"] == "inference_result"
        assert r["request_id"] == "default" and set(r["data"]) == {"normalized_actions", "generated_cot"}
        assert (
            r["data"]["normalized_actions"].shape == (1, 8, 7) and r["data"]["normalized_actions"].dtype == np.float32
        )
        assert r["data"]["generated_cot"] == [""]
    a = np.stack(acts)
    assert a.shape == (52, 7) and np.all(a >= lo - 1e-5) and np.all(a <= hi + 1e-5)
    assert set(np.round((a[:, 6] - lo[6]) / (hi[6] - lo[6]), 5)) <= {0.5, 1.0}  # the rounded gripper
    # the history the client sent is the last 8 env steps: chunk 2 of episode 1 (env step 16) holds steps 9..16
    clip = c.sent[2]["wrist_views"][0]
    assert len(clip) == 8 and all(
        np.array_equal(f, libero_example(1, t, "")["image"][1]) for f, t in zip(clip, range(9, 17), strict=False)
    )
    # one call per chunk: chunk k of an episode is the engine's stateless step k with the client's clip
    for k, r in enumerate(c.replies[:3]):
        ex = c.sent[k]
        ref = eng.act(
            Observation(
                images={"main": ex["image"][0], "wrist": ex["image"][1]},
                instruction=ex["lang"],
                state=ex["state"].reshape(-1).astype(np.float32),
                wrist_history={"wrist": np.stack(ex["wrist_views"][0])},
                stateless=True,
                step=k,
            ),
            normalized=True,
        )
        np.testing.assert_allclose(r["data"]["normalized_actions"][0], ref.actions, atol=1e-5, rtol=0)
    # episode 2's first chunk is what a fresh connection gets for the same observation
    fresh = LiberoW2Client(srv.handles["starvla"].port, pt)
    try:
        run_libero_episode(fresh, 2, "put the bowl on the plate", 1)
    finally:
        fresh.wire.close()
    np.testing.assert_array_equal(
        c.replies[first_of_ep2]["data"]["normalized_actions"], fresh.replies[0]["data"]["normalized_actions"]
    )
    assert not np.allclose(
        c.replies[first_of_ep2 + 1]["data"]["normalized_actions"], fresh.replies[0]["data"]["normalized_actions"]
    )


def test_w2vla_serve_on_an_official_run_directory_serves_the_official_libero_client(tmp_path):
    """The whole path a user of the official code takes: an official run directory (here `w2vla-convert --to
    official` of a tiny LIBERO-shaped checkpoint), served by the `w2vla-serve --ckpt RUN_DIR` process as it is, and
    the official LIBERO W2 client's episode loop against its --starvla-port."""
    import os
    import re
    import subprocess
    import sys
    import time

    from w2vla_core.official.cli import main as convert_main
    from w2vla_server.testing import tiny_libero_run

    ckpt, _ = tiny_libero_run(tmp_path / "tiny")
    run_dir = tmp_path / "libero_run"
    assert convert_main(["--to", "official", str(ckpt), str(run_dir)]) == 0
    (pt,) = (run_dir / "checkpoints").glob("steps_*_pytorch_model.pt")
    proc = subprocess.Popen(
        [sys.executable, "-m", "w2vla_server", "--ckpt", str(run_dir), "--starvla-port", "0", "--no-grpc"]
        + ["--no-http"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1"),
    )
    log: list[str] = []
    try:
        port = None
        deadline = time.monotonic() + 120
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            log.append(line)
            m = re.search(r"starvla listening on ws://127\.0\.0\.1:(\d+)", line)
            port = int(m.group(1)) if m else None
        assert port is not None, "".join(log)
        while not any(" ready" in x for x in log):  # the engine's warm-up ends with "ready (warm-up ...)"
            line = proc.stderr.readline()
            assert line, "".join(log)
            log.append(line)
        assert any("from official run directory" in x for x in log), "".join(log)
        c = LiberoW2Client(port, pt)
        try:
            assert c.wire.metadata["action_chunk_size"] == 8 and c.uses_state and c.frames == 8
            acts = run_libero_episode(c, 1, "put the bowl on the plate", 20)
            acts += run_libero_episode(c, 2, "open the top drawer", 9)
        finally:
            c.wire.close()
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    assert len(c.replies) == 5  # env steps 0, 8, 16 of episode 1; 0, 8 of episode 2
    for r in c.replies:
        assert r["ok"] is True and r["data"]["normalized_actions"].shape == (1, 8, 7)
        assert np.isfinite(r["data"]["normalized_actions"]).all()
    stats = read_run(pt)[1]["libero_spatial_no_noops"]["action"]
    lo, hi = np.array(stats["min"]), np.array(stats["max"])
    a = np.stack(acts)
    assert a.shape == (29, 7) and np.all(a >= lo - 1e-5) and np.all(a <= hi + 1e-5)
    assert proc.returncode == 0, "".join(log)


def test_libero_client_without_wrist_views_gets_a_fresh_session_history_per_episode(libero, tmp_path):
    """A checkpoint config with `wrist_history_frames: 1` makes the client send no `wrist_views`: the server's
    session history then advances once per chunk and restarts at the next episode."""
    srv, pt = libero
    eng = srv.engine
    run = tmp_path / "run1"
    (run / "checkpoints").mkdir(parents=True)
    cfg, stats = read_run(pt)
    cfg["datasets"]["vla_data"]["wrist_history_frames"] = 1
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    (run / "dataset_statistics.json").write_text(json.dumps(stats))
    (run / "checkpoints" / "x.pt").write_bytes(b"")
    before = set(eng.sessions._sessions)  # noqa: SLF001 - to learn this connection's session id
    c = LiberoW2Client(srv.handles["starvla"].port, run / "checkpoints" / "x.pt")
    try:
        run_libero_episode(c, 1, "stack the cups", 20)
        (sid,) = set(eng.sessions._sessions) - before  # noqa: SLF001
        run_libero_episode(c, 2, "stack the cups", 8)
    finally:
        c.wire.close()
    assert all("wrist_views" not in ex for ex in c.sent) and len(c.replies) == 4

    def obs(ex, step):
        return Observation(
            images={"main": ex["image"][0], "wrist": ex["image"][1]},
            instruction=ex["lang"],
            state=ex["state"].reshape(-1).astype(np.float32),
            session_id=sid,
            step=step,
        )

    got = eng.unnormalize_actions(c.replies[3]["data"]["normalized_actions"][0])
    from w2vla_server.testing import reference_chunk

    np.testing.assert_allclose(got, reference_chunk(eng, [obs(c.sent[3], 0)]), atol=1e-4, rtol=0)
    leaky = reference_chunk(eng, [obs(ex, k) for k, ex in enumerate(c.sent)])  # episode 1's frames in the clip
    assert not np.allclose(got, leaky, atol=1e-3)


def test_libero_errors_name_the_field(libero):
    srv, pt = libero
    w = OfficialWire(srv.handles["starvla"].port)
    try:
        ex = libero_example(1, 0, "pick")
        ex["wrist_views"] = [[ex["image"][1]] * 7]
        with pytest.raises(RuntimeError, match=r"examples\[0\]\.wrist_views\[0\]: expected 8 frames .*got 7 frames"):
            checked(w.predict_action({"examples": [ex]}))
        ex["wrist_views"] = [[ex["image"][1]] * 8, [ex["image"][1]] * 8]
        r = w.predict_action({"examples": [ex]})
        assert r["error"]["field"] == "examples[0].wrist_views" and r["error"]["got"] == "2 clips"
        ex["wrist_views"] = [[ex["image"][1]] * 7 + [np.zeros((224, 224), np.uint8)]]
        assert w.predict_action({"examples": [ex]})["error"]["field"] == "examples[0].wrist_views[0][7]"
        del ex["wrist_views"]
        with pytest.raises(RuntimeError, match="temperature: unknown key"):
            checked(w.predict_action({"examples": [ex], "temperature": 0.7}))
        with pytest.raises(RuntimeError, match=r"examples\[0\]\.main_views: unknown key"):
            checked(w.predict_action({"examples": [{**ex, "main_views": [ex["image"][:1] * 8]}]}))
        with pytest.raises(RuntimeError, match=rf"unnorm_key: 'bridge_orig' .*known keys: \['{LIBERO_KEY}'\]"):
            checked(w.predict_action({"examples": [ex], "unnorm_key": "bridge_orig"}))
        r = w.predict_action({"examples": [ex], "unnorm_key": LIBERO_KEY, "do_sample": False})
        assert r["ok"] and r["data"]["normalized_actions"].shape == (1, 8, 7)  # the connection still serves
        assert w.predict_action({"type": "ping", "request_id": 3}) == {
            "status": "ok",
            "ok": True,
            "type": "ping",
            "request_id": 3,
        }
    finally:
        w.close()


# ----------------------------------------------------------------------------------------------- RoboTwin
def test_robotwin_client_episode_loop(robotwin):
    srv, pt = robotwin
    eng = srv.engine
    stats = read_run(pt)[1][ROBOTWIN_KEY]["action"]
    lo, hi = np.array(stats["min"]), np.array(stats["max"])
    c = RobotwinClient(srv.handles["starvla"].port, pt, unnorm_key=ROBOTWIN_KEY)
    try:
        assert c.chunk == 8 and c.frames == 4 and c.stride == 2 and c.span == 7
        out = []
        for ep, lang in ((1, "stack blocks"), (2, "place the cup")):
            c.reset("")  # RoboTwin's reset_model; the lang change resets it again in step()
            for t in range(12):
                images, state = env_obs(ep, t, n_images=3, state_dim=14)
                out.append(c.step({"lang": lang, "image": images, "state": state}, step=t))
        assert len(c.replies) == 4 and np.stack(out).shape == (24, 14)
    finally:
        c.wire.close()
    for r in c.replies:
        d = r["data"]
        assert set(d) == {"normalized_actions", "actions", "generated_cot"} and d["actions"].shape == (1, 8, 14)
        np.testing.assert_allclose(d["actions"], eng.unnormalize_actions(d["normalized_actions"]), rtol=0, atol=0)
        n = np.clip(d["normalized_actions"][0], -1, 1)
        mine = np.where(stats["mask"], 0.5 * (n + 1) * (hi - lo) + lo, n)
        assert np.all(mine >= lo - 1e-5) and np.all(mine <= hi + 1e-5)
    # the server used the client's strided clips: chunk 1 (env step 8) sampled steps 2, 4, 6, 8 of each wrist
    images8, _ = env_obs(1, 8, n_images=3, state_dim=14)
    ref_clips = {
        v: np.stack([env_obs(1, t, 3, 14)[0][j] for t in (2, 4, 6, 8)]) for j, v in ((1, "left"), (2, "right"))
    }
    ref = eng.act(
        Observation(
            images={"head": images8[0], "left": images8[1], "right": images8[2]},
            instruction="stack blocks",
            wrist_history=ref_clips,
            stateless=True,
            step=1,
        ),
        normalized=True,
    )
    np.testing.assert_allclose(c.replies[1]["data"]["normalized_actions"][0], ref.actions, atol=1e-5, rtol=0)
    assert eng.metadata.history_len == 4 and len(eng.sessions) == 0  # stateless all along


def test_robotwin_client_with_unnorm_key_none_and_a_wrong_one(robotwin):
    srv, pt = robotwin
    c = RobotwinClient(srv.handles["starvla"].port, pt, unnorm_key=None)
    try:
        images, state = env_obs(5, 0, n_images=3, state_dim=14)
        assert c.step({"lang": "x", "image": images, "state": state}, step=0).shape == (14,)
        c.unnorm_key = "aloha_agilex"
        c.raw = None
        with pytest.raises(RuntimeError, match=rf"unnorm_key: 'aloha_agilex' .*known keys: \['{ROBOTWIN_KEY}'\]"):
            c.step({"lang": "x", "image": images, "state": state}, step=1)
    finally:
        c.wire.close()
