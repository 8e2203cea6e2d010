"""LIBERO adapter (Franka Panda, robosuite 1.4): the four benchmark suites with the official W2-VLA client's conventions.

    pip install -e '.[libero]'
    MUJOCO_GL=egl python -c "
    from w2vla_sim.libero_env import LiberoEnv
    env = LiberoEnv('libero_spatial', 0, size=224); obs = env.reset(seed=0)      # fixed init state 0 of task 0
    obs, r, done, trunc, info = env.step([0, 0, 0, 0, 0, 0, 1.0])                # gripper 1.0 = open
    print(env.spec.prompt, obs['images']['main'].shape, obs['state'])"

Registered as ``libero/<suite>/<task>`` (:func:`w2vla_sim.envs.make_env`), ``<task>`` a task index (0-9) or the
task's BDDL name. What the adapter fixes, taken from the official LIBERO W2 evaluation client
(``examples/LIBERO/eval_files/eval_libero_w2.py`` and ``model2libero_interface_w2.py`` of yyyyu120/W2-VLA; the
facts and their source lines are in docs/official/libero.md):

- **Episodes.** ``reset(seed)`` with ``seed`` in ``0 .. 49`` resets to the suite's fixed init state ``seed``
  (``suite.get_task_init_states(task)[seed]``, what the official protocol runs, 50 per task); seeds ``>= 1000``
  (the train split of :mod:`w2vla_sim.layouts`) draw a fresh placement from the task's BDDL regions, seeded, and
  are refused (:class:`~w2vla_sim.layouts.LayoutRefused`) if every object lands within
  :data:`SAME_LAYOUT_TOL_M` (1 mm) of a fixed init state. ``50 .. 999`` are refused (no such init state).
  Then :data:`SETTLE_STEPS` dummy actions (arm still, gripper open) let the objects fall and settle; they are not
  counted in ``steps``. ``env.seed(7)`` once at construction, as the official script.
- **Step limits.** ``spec.max_episode_steps`` = the official per-suite limit (:data:`MAX_STEPS`), policy steps
  after the settle steps.
- **Views.** ``main`` = ``agentview``, ``wrist`` = ``robot0_eye_in_hand``, rendered at ``render_size``
  (256, the official ``LIBERO_ENV_RESOLUTION``) and rotated 180 degrees (``img[::-1, ::-1]``) as the official
  client does, then resized to ``size`` with ``cv2.INTER_AREA`` (the client's 224 resize; no resize when
  ``size == render_size``). ``render="official"`` takes robosuite's own camera observations (shadows, MSAA: the
  pixels the official client sees, 0.5-1.5 s a step here); ``render="fast"`` (default) renders the same
  cameras with :class:`~w2vla_sim.render.FastRenderer` (shadows, reflections and MSAA off) and applies the same
  orientation, several times cheaper; ``render=False`` renders nothing (images are zeros).
- **State** (8-D, the official client's): ``robot0_eef_pos`` (3), ``robot0_eef_quat`` as axis-angle (3),
  ``robot0_gripper_qpos`` (2).
- **Action** (7-D, 20 Hz): ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, OSC_POSE deltas in [-1, 1] (clipped).
  ``gripper="open01"`` (default, the official convention): the last value is the *open* command in [0, 1]
  (1 = open, 0 = close) and is binarized at 0.5 into robosuite's -1 (open) / +1 (close), as the official
  client's ``_binarize_gripper_open``; ``gripper="env"``: robosuite's own value in [-1, 1] (-1 open, +1 close).
- **Success** is ``check_success()`` (the BDDL goal), ``info["success"]``.
- **Reset speed.** ``hard_reset=False`` (default) keeps one MuJoCo model between episodes (robosuite's soft
  reset, then the init state sets the whole simulator state); the official script rebuilds the model on every
  reset (``hard_reset=True``, a few seconds more per episode).
"""

from __future__ import annotations

import logging
import math
import os
import pathlib
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from w2vla_sim.base import EnvSpec, Expert, Observation, SimEnv, StepResult
from w2vla_sim.layouts import TRAIN_SEED_BASE, LayoutRefused

log = logging.getLogger(__name__)

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
TASKS_PER_SUITE = 10
# Official per-suite step limits (eval_libero_w2.py: "longest training demo has 193 / 254 / 270 / 505 steps").
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
SETTLE_STEPS = 10  # official num_steps_wait
DUMMY_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # official LIBERO_DUMMY_ACTION (robosuite gripper -1 = open)
RENDER_SIZE = 256  # official LIBERO_ENV_RESOLUTION
OFFICIAL_SEED = 7  # official Args.seed, passed to env.seed
N_INIT_STATES = 50
MAIN_CAMERA = "agentview"
WRIST_CAMERA = "robot0_eye_in_hand"
STATE_NAMES = ("eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right")  # fmt: skip
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
GRIPPER_CONVENTIONS = ("open01", "env")
RENDER_MODES = ("fast", "official")
# A train placement this close (m, every free object) to a fixed init state is refused as an evaluation layout.
# LIBERO's placement regions are small: the 50 fixed init states of a libero_object task lie 2-5 mm apart
# (nearest neighbour, largest per-object gap; libero_object 1/6/8: smallest 2.1-3.3 mm, median 4.2-5.1 mm;
# libero_spatial 0: 7.7 / 12 mm) and a fresh draw is as far from its nearest init state (libero_object median
# 5 mm). A 1 cm tolerance refused 97-100 % of fresh libero_object draws (40 seeds per task), so the tolerance is
# 1 mm: below the spacing of any two evaluation layouts, i.e. it refuses a copy of one, not a fresh draw from the
# same regions (train and evaluation layouts share LIBERO's placement distribution, as the official demos do).
SAME_LAYOUT_TOL_M = 0.001


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's (x, y, z, w) quaternion as an axis-angle 3-vector (what the official client sends as state)."""
    q = np.asarray(quat, np.float64).copy()
    q[3] = min(1.0, max(-1.0, q[3]))
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def gripper_open_to_env(open_value: float) -> float:
    """The official client's binarization: open command in [0, 1] (> 0.5 = open) to robosuite's -1 open / +1 close."""
    return 1.0 - 2.0 * float(float(open_value) > 0.5)


def official_image(raw: np.ndarray) -> np.ndarray:
    """A robosuite camera observation (upside down) as the official client feeds it: rotated 180 degrees."""
    return np.ascontiguousarray(np.asarray(raw)[::-1, ::-1])


def resize_area(img: np.ndarray, size: int) -> np.ndarray:
    """The official client's resize: ``cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)``."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    import cv2

    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def _benchmark() -> Any:
    try:
        from libero.libero import benchmark
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "libero: the LIBERO benchmark is not installed (pip install -e '.[libero]', see docs/libero.md)"
        ) from e
    return benchmark


def load_suite(suite: str) -> Any:
    """The LIBERO benchmark object of ``suite`` (one of :data:`SUITES`)."""
    if suite not in SUITES:
        raise ValueError(f"libero suite: expected one of {list(SUITES)}, got {suite!r}")
    return _benchmark().get_benchmark_dict()[suite]()


def task_names(suite: str) -> list[str]:
    """The BDDL task names of ``suite`` in the benchmark's task order (index = official task id)."""
    s = load_suite(suite)
    return [s.get_task(i).name for i in range(s.n_tasks)]


def resolve_task(suite: str, task: int | str) -> int:
    """A task index (int or digits) or a task's BDDL name, as the suite's task index."""
    names = task_names(suite)
    if isinstance(task, int) or (isinstance(task, str) and task.isdigit()):
        i = int(task)
        if not 0 <= i < len(names):
            raise ValueError(f"libero task: expected an index 0..{len(names) - 1} of {suite}, got {i}")
        return i
    if task in names:
        return names.index(task)
    import difflib

    close = difflib.get_close_matches(str(task), names, n=2, cutoff=0.4)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(f"libero task: {task!r} is not a task of {suite} (expected an index 0..9 or a task name){hint}")


class LiberoEnv(SimEnv):
    """One LIBERO task: fixed init states or seeded placements, ``main`` + ``wrist`` views, 7-D delta actions."""

    def __init__(
        self,
        suite: str = "libero_spatial",
        task: int | str = 0,
        size: int = 224,
        *,
        render_size: int = RENDER_SIZE,
        render: bool | str = "fast",
        gripper: str = "open01",
        max_episode_steps: int | None = None,
        settle_steps: int = SETTLE_STEPS,
        hard_reset: bool = False,
        prompt: str | None = None,
        height: int | None = None,
        width: int | None = None,
    ) -> None:
        if height is not None or width is not None:
            if (height or size) != (width or size):
                raise ValueError(f"libero image size: expected square views, got {height}x{width}")
            size = int(height or width or size)
        if size < 1 or render_size < 1:
            raise ValueError(f"size: expected >= 1 px, got size {size}, render_size {render_size}")
        if gripper not in GRIPPER_CONVENTIONS:
            raise ValueError(f"gripper: expected one of {GRIPPER_CONVENTIONS}, got {gripper!r}")
        if render is True:
            render = "fast"
        if render is not False and render not in RENDER_MODES:
            raise ValueError(f"render: expected one of {RENDER_MODES} or False, got {render!r}")
        if settle_steps < 0:
            raise ValueError(f"settle_steps: expected >= 0, got {settle_steps}")
        limit = MAX_STEPS.get(suite)
        max_episode_steps = limit if max_episode_steps is None else int(max_episode_steps)
        if max_episode_steps is None or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps: expected >= 1, got {max_episode_steps}")
        bench_suite = load_suite(suite)
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv
        from libero.libero.envs.env_wrapper import ControlEnv

        self.suite = suite
        self.task_id = resolve_task(suite, task)
        self.task = bench_suite.get_task(self.task_id)
        self.init_states = np.asarray(bench_suite.get_task_init_states(self.task_id))
        self.bddl_file = str(
            pathlib.Path(get_libero_path("bddl_files")) / self.task.problem_folder / self.task.bddl_file
        )
        self.size = int(size)
        self.render_size = int(render_size)
        self.render_mode = render
        self.gripper = gripper
        self.settle_steps = int(settle_steps)
        official = render == "official"
        # official: robosuite's camera observables, as the official script; otherwise no robosuite renderer at all
        # (FastRenderer renders the two cameras from the same model and data)
        self._env = (OffScreenRenderEnv if official else ControlEnv)(
            bddl_file_name=self.bddl_file,
            camera_heights=self.render_size,
            camera_widths=self.render_size,
            use_camera_obs=official,
            has_offscreen_renderer=official,
            hard_reset=hard_reset,
        )
        self._env.seed(OFFICIAL_SEED)
        self._renderer = None
        self._renderer_model = None
        self.spec = EnvSpec(
            name=f"libero/{suite}/{self.task_id}",
            fps=float(self._env.env.control_freq),
            views=("main", "wrist"),
            wrist_views=("wrist",),
            image_size=(self.size, self.size),
            state_names=STATE_NAMES,
            action_names=ACTION_NAMES,
            robot_type="franka_panda",
            max_episode_steps=max_episode_steps,
            prompt=prompt or str(self.task.language),
        )
        self._raw: dict[str, Any] | None = None
        self._steps = 0
        self._seed: int | None = None
        self.settle_actions = 0

    # ---- helpers
    @property
    def sim(self) -> Any:
        return self._env.env.sim

    @property
    def raw_observation(self) -> dict[str, Any]:
        """The last robosuite observation dict (object poses included: privileged, for experts only)."""
        if self._raw is None:
            raise RuntimeError("raw_observation: call reset(seed) first")
        return self._raw

    def _fast_render(self, camera: str) -> np.ndarray:
        import mujoco

        from w2vla_sim.render import apply_fast_render_settings

        model = self.sim.model._model
        if self._renderer is None or self._renderer_model is not model:  # a hard reset builds a new model
            if self._renderer is not None:
                self._renderer.close()
            apply_fast_render_settings(model)
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.render_size)
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.render_size)
            self._renderer = mujoco.Renderer(model, self.render_size, self.render_size)
            self._renderer_model = model
            # robosuite's camera observations show the visual meshes only (geom group 1), never the collision
            # meshes (group 0); shadows and reflections off as in w2vla_sim.render
            self._scene_option = mujoco.MjvOption()
            self._scene_option.geomgroup[:] = 0
            self._scene_option.geomgroup[1] = 1
        self._renderer.update_scene(self.sim.data._data, camera=camera, scene_option=self._scene_option)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        # mujoco.Renderer returns the image upright; robosuite's camera observation is it flipped vertically
        return np.ascontiguousarray(np.flipud(self._renderer.render()))

    def render(self) -> dict[str, np.ndarray]:
        out = {}
        for view, cam in (("main", MAIN_CAMERA), ("wrist", WRIST_CAMERA)):
            if self.render_mode == "official":
                raw = self.raw_observation[f"{cam}_image"]
            elif self.render_mode == "fast":
                raw = self._fast_render(cam)
            else:
                out[view] = np.zeros((self.size, self.size, 3), np.uint8)
                continue
            out[view] = resize_area(official_image(raw), self.size)
        return out

    def _state(self) -> np.ndarray:
        r = self.raw_observation
        return np.concatenate(
            [r["robot0_eef_pos"], quat2axisangle(r["robot0_eef_quat"]), r["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def _observation(self) -> Observation:
        return {"images": self.render(), "state": self._state(), "prompt": self.spec.prompt}

    def _object_positions(self) -> np.ndarray:
        """Positions of the task's free objects (free-joint qpos xyz), for comparing layouts."""
        import mujoco

        m = self.sim.model._model
        adr = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        q = np.asarray(self.sim.data._data.qpos)
        return np.stack([q[a : a + 3] for a in adr]) if adr else np.zeros((0, 3))

    def _init_state_positions(self) -> np.ndarray:
        """Free-object positions of every fixed init state (the flattened state is [time, qpos, qvel])."""
        import mujoco

        m = self.sim.model._model
        adr = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        return np.stack([[s[1 + a : 1 + a + 3] for a in adr] for s in self.init_states])

    def env_action(self, action: np.ndarray) -> np.ndarray:
        """The 7-D action as robosuite takes it (clipped; gripper converted from the ``open01`` convention)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(
                f"action: expected 7 values [dx, dy, dz, droll, dpitch, dyaw, gripper], got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action: expected finite values, got {a.tolist()}")
        out = np.clip(a, -1.0, 1.0)
        if self.gripper == "open01":
            out[6] = gripper_open_to_env(a[6])
        return out

    # ---- SimEnv
    def reset(self, seed: int) -> Observation:
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed: expected a layout seed >= 0, got {seed}")
        if N_INIT_STATES <= seed < TRAIN_SEED_BASE:
            raise ValueError(
                f"seed: LIBERO has {len(self.init_states)} fixed init states per task (seeds 0..{N_INIT_STATES - 1});"
                f" train placements are seeds >= {TRAIN_SEED_BASE}, got {seed}"
            )
        if seed < N_INIT_STATES:
            self._env.reset()
            raw = self._env.set_init_state(self.init_states[seed])
        else:
            self._env.seed(seed)  # LIBERO's placement samplers draw from numpy's global RNG
            raw = self._env.reset()
            pos = self._object_positions()
            ref = self._init_state_positions()
            if pos.size and ref.size:
                gap = np.abs(ref - pos[None]).max(axis=(1, 2))
                if float(gap.min()) < SAME_LAYOUT_TOL_M:
                    raise LayoutRefused(
                        f"seed {seed}: its placement is within {SAME_LAYOUT_TOL_M * 100:g} cm of fixed init state "
                        f"{int(gap.argmin())} (evaluation layouts are not used for demonstrations); use another seed"
                    )
        self._raw = raw
        dummy = np.asarray(DUMMY_ACTION, np.float64)
        for _ in range(self.settle_steps):  # official num_steps_wait: objects fall and settle
            self._raw, _, _, _ = self._env.step(dummy)
        self.settle_actions = self.settle_steps
        self._steps = 0
        self._seed = seed
        return self._observation()

    def step(self, action: np.ndarray) -> StepResult:
        if self._raw is None:
            raise RuntimeError("step: call reset(seed) first")
        if self._steps >= self.spec.max_episode_steps:
            raise RuntimeError(f"step: episode is over ({self.spec.max_episode_steps} steps); call reset(seed)")
        a = self.env_action(action)
        self._raw, reward, _, _ = self._env.step(a)
        self._steps += 1
        success = bool(self._env.check_success())
        obs = self._observation()
        truncated = self._steps >= self.spec.max_episode_steps
        info = {"success": success, "seed": self._seed, "task_id": self.task_id}
        return obs, float(reward), success, truncated, info

    @property
    def steps(self) -> int:
        return self._steps

    def make_expert(self) -> Expert:
        """The privileged waypoint expert (:class:`w2vla_sim.libero_expert.LiberoPickPlaceExpert`)."""
        from w2vla_sim.libero_expert import LiberoPickPlaceExpert

        return LiberoPickPlaceExpert(self)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        env = getattr(self, "_env", None)
        if env is not None:
            try:
                env.close()
            except Exception as e:  # robosuite's EGL teardown can fail after a context is gone; nothing to free
                log.debug("libero close: %s", e)
            self._env = None


__all__ = [
    "ACTION_NAMES",
    "DUMMY_ACTION",
    "MAX_STEPS",
    "SETTLE_STEPS",
    "STATE_NAMES",
    "SUITES",
    "LiberoEnv",
    "gripper_open_to_env",
    "load_suite",
    "official_image",
    "quat2axisangle",
    "resize_area",
    "resolve_task",
    "task_names",
]
