"""gym-aloha adapter (bimanual ViperX, 14-D joints, 50 Hz) and our own waypoint-based scripted expert.

    MUJOCO_GL=egl python -c "
    from w2vla_sim.aloha_env import AlohaEnv
    env = AlohaEnv('transfer-cube', size=128); obs = env.reset(seed=1000); expert = env.make_expert(); expert.reset()
    for t in range(env.spec.max_episode_steps):
        obs, r, done, trunc, info = env.step(expert.act())
        if done or trunc: break
    print(t + 1, info['success'], sorted(obs['images']), obs['state'].shape)"

What the adapter fixes (gym-aloha 0.1.5, ``huggingface/gym-aloha``; each point checked on the project's VM):

- **Views.** The stock task renders ``top``, ``angle`` and ``front_close`` at 480x640 on every step and returns
  only ``top``, ignoring ``observation_width``. Here the gym-aloha joint-control tasks are subclassed so their
  observation renders nothing, and ``main`` = ``top``, ``left_wrist``, ``right_wrist`` (the wrist cameras the
  stock env never returns) are rendered through the physics by one :class:`~w2vla_sim.render.FastRenderer`
  (shadows, reflections and MSAA off) at the requested size.
- **State / action.** ``state`` = ``agent_pos`` (14-D: 6 arm joints in rad + normalised gripper 0 closed .. 1
  open, left arm then right arm). Actions are 14-D absolute joint targets in the same layout, not clipped to
  the declared (wrong) [-1, 1] box. 50 Hz (DT 0.02 s). Success is reward 4.
- **Episode length** 400 (the registered 300 is too short: insertion succeeds at about step 360).
- **Layouts.** ``reset(seed)`` draws the object pose with gym-aloha's own samplers (``RandomState(seed)``); train
  seeds >= 1000, eval seeds 0..999 (:mod:`w2vla_sim.layouts`).

Scripted expert (:class:`AlohaScriptedExpert`, none ships): per arm a time-indexed list of waypoints
(xyz, quaternion, gripper), built from the object pose and the initial mocap poses, is linearly interpolated
and written as mocap targets in gym-aloha's end-effector (mocap) model for 400 steps; the joint positions it
reaches (grippers replaced by the normalised gripper command) are then replayed as actions in the
joint-control env, where the cameras are rendered. MuJoCo 3 made the mocap weld much softer in rotation
(its ``mj_diagApprox`` uses the body's rotational ``invweight0``), which makes the end-effector phase miss;
:func:`stiffen_mocap_welds` restores the MuJoCo 2.3.7 weld behaviour (google-deepmind/mujoco#1483).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from w2vla_sim.base import EnvSpec, Expert, Observation, SimEnv, StepResult
from w2vla_sim.render import FastRenderer

log = logging.getLogger(__name__)

TASKS = ("transfer-cube", "insertion")
EPISODE_STEPS = 400
INSTRUCTIONS = {
    "transfer-cube": "pick up the red cube with the right arm and hand it over to the left arm",
    "insertion": "pick up the red peg and the blue socket and insert the peg into the socket",
}
_ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
JOINT_NAMES = tuple(f"{side}_{j}" for side in ("left", "right") for j in _ARM_JOINTS)
PEG_LIFT = 0.008  # the peg hand meets ~8 mm higher so the peg lines up with the socket (0 -> 1/10 succeed, 0.007-0.01 -> 10/10)
CAMERAS = {"main": "top", "left_wrist": "left_wrist", "right_wrist": "right_wrist"}


def _xml(task: str, end_effector: bool) -> str:
    from gym_aloha.constants import ASSETS_DIR

    stem = {"transfer-cube": "transfer_cube", "insertion": "insertion"}[task]
    return str(ASSETS_DIR / f"bimanual_viperx_{'end_effector_' if end_effector else ''}{stem}.xml")


def sample_object_pose(task: str, seed: int) -> np.ndarray:
    """The object pose(s) of layout ``seed``: 7 (cube) or 14 (peg then socket) numbers, as gym-aloha samples them."""
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    if task == "transfer-cube":
        return np.asarray(sample_box_pose(seed), dtype=np.float64)
    return np.concatenate(sample_insertion_pose(seed)).astype(np.float64)


def stiffen_mocap_welds(model: Any) -> None:
    """Make the weld constraints use the translational ``invweight0`` for their rotational rows (MuJoCo 2.3.7).

    ``model`` is a dm_control ``physics.model`` or an ``mujoco.MjModel`` (anything with ``eq_obj1id``,
    ``eq_obj2id`` and ``body_invweight0``).
    """
    bodies = {int(b) for b in np.asarray(model.eq_obj1id)} | {int(b) for b in np.asarray(model.eq_obj2id)}
    for b in bodies:
        model.body_invweight0[b, 1] = model.body_invweight0[b, 0]


def _make_tasks() -> tuple[type, type, type, type]:
    """Subclasses of gym-aloha's tasks whose observations render nothing (and EE tasks seeded by us)."""
    from dm_control.suite import base
    from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask
    from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask

    def lean_obs(self: Any, physics: Any) -> dict[str, Any]:
        return {
            "qpos": self.get_qpos(physics),
            "qvel": self.get_qvel(physics),
            "env_state": self.get_env_state(physics),
        }

    class LeanTransfer(TransferCubeTask):
        get_observation = lean_obs

    class LeanInsertion(InsertionTask):
        get_observation = lean_obs

    class EETransfer(TransferCubeEndEffectorTask):
        object_pose: np.ndarray

        def initialize_episode(self, physics: Any) -> None:
            self.initialize_robots(physics)
            physics.named.data.qpos["red_box_joint"] = self.object_pose[:7]
            base.Task.initialize_episode(self, physics)

        get_observation = lean_obs

    class EEInsertion(InsertionEndEffectorTask):
        object_pose: np.ndarray

        def initialize_episode(self, physics: Any) -> None:
            self.initialize_robots(physics)
            physics.named.data.qpos["red_peg_joint"] = self.object_pose[:7]
            physics.named.data.qpos["blue_socket_joint"] = self.object_pose[7:14]
            base.Task.initialize_episode(self, physics)

        get_observation = lean_obs

    return LeanTransfer, LeanInsertion, EETransfer, EEInsertion


def _control_env(xml: str, task: Any) -> Any:
    from dm_control import mujoco as dm_mujoco
    from dm_control.rl import control
    from gym_aloha.constants import DT

    physics = dm_mujoco.Physics.from_xml_path(xml)
    return control.Environment(
        physics, task, float("inf"), control_timestep=DT, n_sub_steps=None, flat_observation=False
    )


class AlohaEnv(SimEnv):
    """gym-aloha TransferCube or Insertion, joint-position control, ``main`` + two wrist views."""

    expert_closed_loop = False  # AlohaScriptedExpert replays the joint trajectory it planned at reset

    def __init__(
        self,
        task: str = "transfer-cube",
        size: int = 224,
        *,
        height: int | None = None,
        width: int | None = None,
        max_episode_steps: int = EPISODE_STEPS,
        render: bool = True,
        prompt: str | None = None,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"aloha task: expected one of {TASKS}, got {task!r}")
        from gym_aloha.constants import DT

        self.task = task
        h, w = height or size, width or size
        lean_transfer, lean_insertion, _, _ = _make_tasks()
        self._task = (lean_transfer if task == "transfer-cube" else lean_insertion)()
        self._env = _control_env(_xml(task, end_effector=False), self._task)
        self.physics = self._env.physics
        self._renderer = FastRenderer(self.physics.model.ptr, h, w) if render else None
        self.spec = EnvSpec(
            name=f"aloha/{task}",
            fps=1.0 / DT,
            views=tuple(CAMERAS),
            wrist_views=("left_wrist", "right_wrist"),
            image_size=(h, w),
            state_names=JOINT_NAMES,
            action_names=JOINT_NAMES,
            robot_type="aloha",
            max_episode_steps=max_episode_steps,
            prompt=prompt or INSTRUCTIONS[task],
        )
        self._steps = 0
        self._seed: int | None = None
        self._qpos: np.ndarray | None = None
        self.object_pose: np.ndarray | None = None

    def reset(self, seed: int) -> Observation:
        from gym_aloha.tasks import sim

        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed: expected a layout seed >= 0, got {seed}")
        self.object_pose = sample_object_pose(self.task, seed)
        sim.BOX_POSE[0] = self.object_pose.copy()  # gym-aloha's joint tasks read the pose from this global
        ts = self._env.reset()
        self._qpos = np.asarray(ts.observation["qpos"], dtype=np.float64)
        self._steps = 0
        self._seed = seed
        return self._observation()

    def step(self, action: np.ndarray) -> StepResult:
        if self._qpos is None:
            raise RuntimeError("step: call reset(seed) first")
        if self._steps >= self.spec.max_episode_steps:
            raise RuntimeError(f"step: episode is over ({self.spec.max_episode_steps} steps); call reset(seed)")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (14,):
            raise ValueError(f"action: expected 14 joint targets, got shape {a.shape}")
        ts = self._env.step(a)
        self._qpos = np.asarray(ts.observation["qpos"], dtype=np.float64)
        self._steps += 1
        reward = float(ts.reward or 0.0)
        success = reward >= 4.0
        info = {"success": success, "is_success": success, "steps": self._steps, "seed": self._seed}
        return self._observation(), reward, success, self._steps >= self.spec.max_episode_steps, info

    def render(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            return {}
        data = self.physics.data.ptr
        return {view: self._renderer.render(data, cam) for view, cam in CAMERAS.items()}

    def make_expert(self) -> AlohaScriptedExpert:
        return AlohaScriptedExpert(self)

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def renderer(self) -> FastRenderer | None:
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _observation(self) -> Observation:
        assert self._qpos is not None
        return {"images": self.render(), "state": self._qpos.astype(np.float32), "prompt": self.spec.prompt}


# ---------------------------------------------------------------- scripted expert


def _quat_axis_angle(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating by ``degrees`` about ``axis``."""
    ax = np.asarray(axis, dtype=np.float64)
    ax = ax / np.linalg.norm(ax)
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([[np.cos(half)], np.sin(half) * ax])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


@dataclass(frozen=True)
class Waypoint:
    """Mocap target of one arm at control step ``t``: position, orientation (w, x, y, z), gripper 0..1."""

    t: int
    xyz: np.ndarray
    quat: np.ndarray
    grip: float


def interpolate(waypoints: list[Waypoint], t: int) -> np.ndarray:
    """8 numbers (xyz, unit quat, grip) at step ``t``, linear between the surrounding waypoints."""
    if t <= waypoints[0].t:
        w = waypoints[0]
        return np.concatenate([w.xyz, w.quat, [w.grip]])
    for a, b in itertools.pairwise(waypoints):
        if a.t <= t <= b.t:
            f = (t - a.t) / max(b.t - a.t, 1)
            q = a.quat + f * (b.quat - a.quat)
            q = q / np.linalg.norm(q)
            return np.concatenate([a.xyz + f * (b.xyz - a.xyz), q, [a.grip + f * (b.grip - a.grip)]])
    w = waypoints[-1]
    return np.concatenate([w.xyz, w.quat, [w.grip]])


def plan_waypoints(
    task: str, object_pose: np.ndarray, init_left: np.ndarray, init_right: np.ndarray
) -> tuple[list[Waypoint], list[Waypoint]]:
    """Waypoints (left, right) for one episode. ``init_*`` are the 7-D initial mocap poses (xyz, quat)."""
    l0, r0 = np.asarray(init_left, dtype=np.float64), np.asarray(init_right, dtype=np.float64)
    lq0, rq0 = l0[3:7], r0[3:7]

    def wp(t: int, xyz: Any, quat: np.ndarray, grip: float) -> Waypoint:
        return Waypoint(t, np.asarray(xyz, dtype=np.float64), np.asarray(quat, dtype=np.float64), float(grip))

    if task == "transfer-cube":
        box = object_pose[:3]
        meet = np.array([0.0, 0.5, 0.25])
        pick_q = _quat_mul(rq0, _quat_axis_angle((0, 1, 0), -60))  # right gripper tilted to grasp from above
        meet_q = _quat_axis_angle((1, 0, 0), 90)  # left gripper rolled to take the cube sideways
        left = [
            wp(0, l0[:3], lq0, 0),
            wp(100, meet + [-0.1, 0, -0.02], meet_q, 1),  # approach the meeting point, open
            wp(260, meet + [0.02, 0, -0.02], meet_q, 1),  # reach around the cube
            wp(310, meet + [0.02, 0, -0.02], meet_q, 0),  # close on it
            wp(360, meet + [-0.1, 0, -0.02], meet_q, 0),  # pull it away
            wp(400, meet + [-0.1, 0, -0.02], meet_q, 0),
        ]
        right = [
            wp(0, r0[:3], rq0, 0),
            wp(90, box + [0, 0, 0.08], pick_q, 1),  # above the cube, open
            wp(130, box + [0, 0, -0.015], pick_q, 1),  # down around it
            wp(170, box + [0, 0, -0.015], pick_q, 0),  # close
            wp(200, meet + [0.05, 0, 0], pick_q, 0),  # lift towards the meeting point
            wp(220, meet, pick_q, 0),
            wp(310, meet, pick_q, 1),  # let go once the left arm holds it
            wp(360, meet + [0.1, 0, 0], pick_q, 1),  # back off
            wp(400, meet + [0.1, 0, 0], pick_q, 1),
        ]
        return left, right
    if task == "insertion":
        peg, socket = object_pose[:3], object_pose[7:10]
        meet = np.array([0.0, 0.5, 0.15])
        lq = _quat_mul(lq0, _quat_axis_angle((0, 1, 0), 60))
        rq = _quat_mul(rq0, _quat_axis_angle((0, 1, 0), -60))
        left = [
            wp(0, l0[:3], lq0, 0),
            wp(120, socket + [0, 0, 0.08], lq, 1),  # above the socket, open
            wp(170, socket + [0, 0, -0.03], lq, 1),  # down
            wp(220, socket + [0, 0, -0.03], lq, 0),  # close
            wp(285, meet + [-0.1, 0, 0], lq, 0),  # carry to the meeting point
            wp(340, meet + [-0.05, 0, 0], lq, 0),  # push together
            wp(400, meet + [-0.04, 0, 0], lq, 0),
        ]  # 1 cm deeper than ACT's -0.05 (tonyzhaozh/act scripted_policy.py), which misses on MuJoCo 3.8
        right = [
            wp(0, r0[:3], rq0, 0),
            wp(120, peg + [0, 0, 0.08], rq, 1),
            wp(170, peg + [0, 0, -0.03], rq, 1),
            wp(220, peg + [0, 0, -0.03], rq, 0),
            wp(285, meet + [0.1, 0, PEG_LIFT], rq, 0),
            wp(340, meet + [0.05, 0, PEG_LIFT], rq, 0),
            wp(400, meet + [0.04, 0, PEG_LIFT], rq, 0),
        ]
        return left, right
    raise ValueError(f"aloha task: expected one of {TASKS}, got {task!r}")


class AlohaScriptedExpert(Expert):
    """Plans a joint trajectory in the end-effector model at ``reset()``, then replays it open-loop."""

    def __init__(self, env: AlohaEnv, steps: int = EPISODE_STEPS) -> None:
        self.env = env
        self.steps = steps
        _, _, ee_transfer, ee_insertion = _make_tasks()
        self._ee_task = (ee_transfer if env.task == "transfer-cube" else ee_insertion)()
        self._ee_env = _control_env(_xml(env.task, end_effector=True), self._ee_task)
        stiffen_mocap_welds(self._ee_env.physics.model)
        self.trajectory: np.ndarray | None = None
        self.ee_reward: float = 0.0

    def plan(self, object_pose: np.ndarray) -> np.ndarray:
        """Run the waypoints through the end-effector model; returns (steps, 14) joint targets."""
        from gym_aloha.constants import normalize_puppet_gripper_position

        self._ee_task.object_pose = np.asarray(object_pose, dtype=np.float64)
        self._ee_env.reset()
        physics = self._ee_env.physics
        init_left = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
        init_right = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
        left, right = plan_waypoints(self.env.task, self._ee_task.object_pose, init_left, init_right)
        traj = np.zeros((self.steps, 14), dtype=np.float64)
        best = 0.0
        for t in range(self.steps):
            ts = self._ee_env.step(np.concatenate([interpolate(left, t), interpolate(right, t)]))
            best = max(best, float(ts.reward or 0.0))
            q = np.asarray(ts.observation["qpos"], dtype=np.float64).copy()
            ctrl = physics.data.ctrl
            q[6] = normalize_puppet_gripper_position(ctrl[0])  # the gripper *command*, not its position
            q[13] = normalize_puppet_gripper_position(ctrl[2])
            traj[t] = q
        self.ee_reward = best
        log.debug("aloha expert planned %s: end-effector phase best reward %.0f", self.env.task, best)
        return traj

    def reset(self) -> None:
        if self.env.object_pose is None:
            raise RuntimeError("expert.reset: reset the env first")
        self.trajectory = self.plan(self.env.object_pose)

    def act(self) -> np.ndarray:
        if self.trajectory is None:
            raise RuntimeError("expert.act: call expert.reset() after env.reset(seed)")
        t = min(self.env.steps, len(self.trajectory) - 1)
        return self.trajectory[t].astype(np.float32)
