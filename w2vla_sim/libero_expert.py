"""A scripted waypoint expert for LIBERO pick-and-place tasks (privileged: it reads the simulator's object poses).

    MUJOCO_GL=egl w2vla-sim record --env libero/libero_object/1 --episodes 20 --out /tmp/libero-obj1 --size 128
    MUJOCO_GL=egl w2vla-sim expert --env libero/libero_object/1 --env libero/libero_object/6 --episodes 30

The second command measures the expert's own success rate on train layouts without rendering (per env:
successes / episodes with a 95 % Wilson interval, mean steps to success; one JSON line each).

For demonstrations only: the policy being trained never sees what this expert reads. It solves tasks whose BDDL
goal is one ``(In <object> <container>_contain_region)`` or ``(On <object> <target>)`` with an object that a
top-down grasp holds; :data:`SUPPORTED_TASKS` lists the tasks it was measured on (success rates in
docs/results.md). A task with any other goal raises ``ValueError`` at construction; other In/On tasks get an
expert that was not measured (``w2vla-sim expert`` measures it).

Waypoints (world frame, robot0_eef_pos = the grip site between the finger pads), each a proportional step of
the OSC_POSE delta action toward the waypoint, clipped to [-1, 1] (1.0 moves the hand about 0.9 cm per 20 Hz
step in this controller); the hand keeps its start orientation (pointing down, fingers closing along world y):

1. ``approach``: above the object (its collision-geometry box, tracked every step), gripper open. The grasp
   point is the object's box centre, shifted along y (the fingers' axis, at most ``max_grasp_shift`` and never
   past the object's edge) when that keeps the open fingers clear of a neighbouring object;
2. ``descend``: down to the grasp height (``grasp_depth`` below the object's top, at least ``min_clearance``
   above its bottom);
3. ``close``: gripper closed for ``close_steps`` steps at the grasp point;
4. ``lift``: straight up to the carry height (the object's bottom ``carry_clearance`` above the target's top);
5. ``carry``: over the target's box centre at the carry height;
6. ``lower``: down until the object's bottom is ``release_height`` above the target's top;
7. ``release``: gripper open for ``release_steps`` steps, then ``retreat`` up and hold.

A phase ends when the hand is within its tolerance of the waypoint or after its step budget, so the expert
never stalls; the env's ``info["success"]`` (BDDL goal) decides success, not the expert.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from w2vla_sim.base import Expert

# The env is a w2vla_sim.libero_env.LiberoEnv (not imported here: libero_env builds this expert in make_expert).
LiberoEnv = Any

# (suite, task index) the expert's success was measured on (docs/results.md, LIBERO section).
SUPPORTED_TASKS: tuple[tuple[str, int], ...] = (
    ("libero_object", 1),  # cream cheese -> basket
    ("libero_object", 6),  # butter -> basket
    ("libero_object", 8),  # chocolate pudding -> basket
)
POS_SCALE_M = 0.05  # OSC_POSE output_max for position: action 1.0 = a 5 cm goal offset
ROT_SCALE_RAD = 0.5  # OSC_POSE output_max for rotation
OPEN, CLOSED = 1.0, 0.0  # the open01 gripper convention (LiberoEnv's default)
PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")


@dataclass(frozen=True)
class ExpertParams:
    """Tunable distances (m), gains and step budgets of :class:`LiberoPickPlaceExpert`."""

    approach_height: float = 0.08  # above the object's top
    grasp_depth: float = 0.025  # grip site below the object's top
    min_clearance: float = 0.012  # grip site above the object's bottom (fingertips clear the floor)
    carry_clearance: float = 0.06  # object's bottom above the target's top while carrying
    release_height: float = 0.02  # object's bottom above the target's top when the gripper opens
    gain: float = 30.0  # action per metre of position error
    damping: float = 60.0  # action per metre-per-step of hand velocity (keeps the OSC lag from overshooting)
    rot_gain: float = 2.0  # action per radian of orientation error (action 1.0 = a ROT_SCALE_RAD goal offset)
    tol_xy: float = 0.006
    tol_z: float = 0.008
    finger_offset: float = 0.045  # finger pad centre from the grip site along world y, gripper open
    max_grasp_shift: float = 0.015  # the grasp point may move this far along y, away from neighbouring objects
    close_steps: int = 12
    release_steps: int = 10
    phase_budget: int = 60  # steps before a phase gives up and moves on


def _goal_of(env: LiberoEnv) -> tuple[str, str, str]:
    """The task's single goal predicate as (relation, object, target body name)."""
    goal = env._env.env.parsed_problem["goal_state"]
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("in", "on"):
        raise ValueError(
            f"libero expert: expected one (In obj region) or (On obj target) goal in {env.spec.name}, got {goal}"
        )
    rel, obj, target = goal[0]
    if rel == "in":
        if not target.endswith("_contain_region"):
            raise ValueError(f"libero expert: expected an (In obj <container>_contain_region) goal, got {goal}")
        target = target[: -len("_contain_region")]
    return rel, obj, target


class _Box:
    """The world-frame axis-aligned box of an object's collision geoms (recomputed from the live simulator)."""

    def __init__(self, env: LiberoEnv, name: str) -> None:
        import mujoco

        self._env = env
        m = env.sim.model._model
        objects = env._env.env.objects_dict
        if name not in objects:
            raise ValueError(f"libero expert: object {name!r} is not in the scene (objects: {sorted(objects)})")
        root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, objects[name].root_body)
        geoms = []
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b not in (0, root):
                b = int(m.body_parentid[b])
            if b == root and (m.geom_contype[g] or m.geom_conaffinity[g]):
                geoms.append(g)
        if not geoms:
            raise ValueError(f"libero expert: object {name!r} has no collision geoms")
        self._geoms = np.asarray(geoms)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        m = self._env.sim.model._model
        d = self._env.sim.data._data
        g = self._geoms
        rot = np.asarray(d.geom_xmat)[g].reshape(-1, 3, 3)
        aabb = np.asarray(m.geom_aabb)[g]  # (center, half extents) in the geom frame
        centre = np.asarray(d.geom_xpos)[g] + np.einsum("nij,nj->ni", rot, aabb[:, :3])
        half = np.einsum("nij,nj->ni", np.abs(rot), aabb[:, 3:])
        return (centre - half).min(0), (centre + half).max(0)


def _rotation_error(target_quat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """World-frame axis-angle that takes orientation ``quat`` to ``target_quat`` (robosuite's x, y, z, w)."""
    import robosuite.utils.transform_utils as T

    err = T.quat2mat(target_quat) @ T.quat2mat(quat).T
    return np.asarray(T.quat2axisangle(T.mat2quat(err)), np.float64)


class LiberoPickPlaceExpert(Expert):
    """Waypoint pick-and-place from the simulator's object poses (see the module docstring)."""

    def __init__(self, env: LiberoEnv, params: ExpertParams | None = None) -> None:
        if env.gripper != "open01":
            raise ValueError(f"libero expert: expected the env's gripper='open01' convention, got {env.gripper!r}")
        self.env = env
        self.params = params or ExpertParams()
        self.relation, self.object_name, self.target_name = _goal_of(env)
        self._obj = _Box(env, self.object_name)
        self._target = _Box(env, self.target_name)
        others = [n for n in env._env.env.objects_dict if n not in (self.object_name, self.target_name)]
        self._others = [_Box(env, n) for n in others]
        self._shift = 0.0
        self.phase = PHASES[0]
        self.history: list[str] = []
        self._phase_steps = 0
        self._home_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._grasp_offset = 0.0  # grip site height above the object's bottom when grasped
        self._lift_xy = np.zeros(2)
        self._prev_eef: np.ndarray | None = None

    # ---- Expert
    def reset(self) -> None:
        raw = self.env.raw_observation
        self._home_quat = np.asarray(raw["robot0_eef_quat"], np.float64).copy()
        self.phase = PHASES[0]
        self.history = [self.phase]
        self._phase_steps = 0
        self._prev_eef = None
        self._shift = self._grasp_shift()

    def _grasp_shift(self) -> float:
        """The y shift of the grasp point that keeps the open fingers farthest from the other objects (xy boxes)."""
        p = self.params
        olo, ohi = self._obj.bounds()
        room = max(0.0, min(p.max_grasp_shift, p.finger_offset - (ohi[1] - olo[1]) / 2 - 0.01))
        if room == 0.0 or not self._others:
            return 0.0
        boxes = [b.bounds() for b in self._others]
        cx, cy = (olo[:2] + ohi[:2]) / 2

        def clearance(dy: float) -> float:
            best = np.inf
            for side in (-1.0, 1.0):
                fx = np.array([cx - 0.012, cx + 0.012])
                fy = cy + dy + side * p.finger_offset + np.array([-0.01, 0.01])
                for lo, hi in boxes:
                    gx = max(lo[0] - fx[1], fx[0] - hi[0], 0.0)
                    gy = max(lo[1] - fy[1], fy[0] - hi[1], 0.0)
                    best = min(best, float(np.hypot(gx, gy)))
            return best

        shifts = np.linspace(-room, room, 7)
        scores = [clearance(float(d)) for d in shifts]
        # the centre wins ties (and any shift that does not buy at least 5 mm more clearance)
        i0 = len(shifts) // 2
        i = int(np.argmax(scores))
        return float(shifts[i]) if scores[i] > scores[i0] + 0.005 else 0.0

    def act(self) -> np.ndarray:
        p = self.params
        raw = self.env.raw_observation
        eef = np.asarray(raw["robot0_eef_pos"], np.float64)
        olo, ohi = self._obj.bounds()
        tlo, thi = self._target.bounds()
        ocx, ocy = (olo[:2] + ohi[:2]) / 2
        ocy += self._shift
        tcx, tcy = (tlo[:2] + thi[:2]) / 2
        grasp_z = max(ohi[2] - p.grasp_depth, olo[2] + p.min_clearance)
        phase = self.phase
        grip = OPEN
        if phase == "approach":
            goal = np.array([ocx, ocy, ohi[2] + p.approach_height])
            done = self._near(eef, goal, p.tol_xy, 2 * p.tol_z)
        elif phase == "descend":
            goal = np.array([ocx, ocy, grasp_z])
            done = self._near(eef, goal, p.tol_xy, p.tol_z)
        elif phase == "close":
            goal = np.array([ocx, ocy, grasp_z])
            grip = CLOSED
            done = self._phase_steps >= p.close_steps
            if done:
                self._grasp_offset = float(eef[2] - olo[2])
                self._lift_xy = eef[:2].copy()
        elif phase in ("lift", "carry", "lower"):
            grip = CLOSED
            carry_z = thi[2] + p.carry_clearance + self._grasp_offset
            if phase == "lift":
                goal = np.array([*self._lift_xy, carry_z])
                done = eef[2] > carry_z - 2 * p.tol_z
            elif phase == "carry":
                goal = np.array([tcx, tcy, carry_z])
                done = self._near(eef, goal, 2 * p.tol_xy, 2 * p.tol_z)
            else:
                goal = np.array([tcx, tcy, thi[2] + p.release_height + self._grasp_offset])
                done = self._near(eef, goal, 2 * p.tol_xy, p.tol_z)
        elif phase == "release":
            goal = eef.copy()
            done = self._phase_steps >= p.release_steps
        else:  # retreat, then hold
            goal = np.array([eef[0], eef[1], thi[2] + p.carry_clearance + 0.05])
            done = False
        action = np.zeros(7, np.float32)
        vel = eef - self._prev_eef if self._prev_eef is not None else np.zeros(3)
        self._prev_eef = eef.copy()
        action[:3] = np.clip(p.gain * (goal - eef) - p.damping * vel, -1.0, 1.0)
        rot = _rotation_error(self._home_quat, np.asarray(raw["robot0_eef_quat"], np.float64))
        action[3:6] = np.clip(p.rot_gain * rot, -1.0, 1.0)
        action[6] = grip
        self._phase_steps += 1
        if phase != PHASES[-1] and (done or self._phase_steps >= p.phase_budget):
            self.phase = PHASES[PHASES.index(phase) + 1]
            self.history.append(self.phase)
            self._phase_steps = 0
        return action

    @staticmethod
    def _near(eef: np.ndarray, goal: np.ndarray, tol_xy: float, tol_z: float) -> bool:
        return bool(np.linalg.norm(eef[:2] - goal[:2]) < tol_xy and abs(eef[2] - goal[2]) < tol_z)

    def object_position(self) -> np.ndarray:
        """The object's box centre (world, m)."""
        lo, hi = self._obj.bounds()
        return (lo + hi) / 2

    def target_position(self) -> np.ndarray:
        """The target's box centre (world, m)."""
        lo, hi = self._target.bounds()
        return (lo + hi) / 2

    def describe(self) -> dict[str, Any]:
        return {"relation": self.relation, "object": self.object_name, "target": self.target_name}


__all__ = ["PHASES", "SUPPORTED_TASKS", "ExpertParams", "LiberoPickPlaceExpert"]
