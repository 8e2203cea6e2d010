"""Meta-World v3 adapter (single Sawyer arm): seeded layouts, fast two-view rendering, the shipped experts.

    MUJOCO_GL=egl python -c "
    from w2vla_sim.metaworld_env import MetaWorldEnv
    env = MetaWorldEnv('pick-place-v3', size=128); obs = env.reset(seed=1000); expert = env.make_expert(); expert.reset()
    for t in range(500):
        obs, r, done, trunc, info = env.step(expert.act())
        if done or trunc: break
    print(t + 1, info['success'], obs['images']['main'].shape, obs['state'])"

What the adapter fixes (Meta-World 3.1.1, ``Farama-Foundation/Metaworld``; each point checked on the project's VM):

- **Layouts.** ``gym.make("Meta-World/MT1")`` cycles through a fixed list of 50 object/goal vectors and ignores
  ``reset(seed=...)``. Here the Sawyer env is built directly, given an MT1-style task once (goal observable),
  then unfrozen and re-seeded per episode (``_freeze_rand_vec=False``, ``seeded_rand_vec=True``,
  ``seed(s)``), so one integer fixes a fresh layout. Train seeds are >= 1000 and eval seeds 0..999
  (:mod:`w2vla_sim.layouts`); :func:`fixed_layouts` gives the 50 MT1 vectors to check against.
- **Views.** ``main`` = camera ``corner`` flipped upright (it renders upside-down), ``wrist`` = ``gripperPOV``
  (it moves with the hand; Meta-World's hand orientation is fixed, so it acts as a wrist camera). Both go
  through one :class:`~w2vla_sim.render.FastRenderer` (shadows, reflections, MSAA off): about 10 ms a view at
  128 px on this CPU.
- **Image size.** ``size`` defaults to 224 (the 4B preset's VLM input). ``w2vla-sim record`` defaults to 128:
  the tiny preset resizes to 64 (VLM) and 32 (V-JEPA) by exact factors 2 and 4, and frames stay small.
- **State / action.** ``state`` = ``obs[0:4]`` (hand xyz in m, gripper opening in [0, 1]); action 4-D
  ``[dx, dy, dz, grip]`` in [-1, 1] (1.0 is about 1 cm per step; grip +1 closes, -1 opens), clipped here.
- **Rate.** 80 Hz (frame_skip 5 x 0.0025 s), reported as ``spec.fps``. Success is ``info["success"]``.
- **The first frame.** ``reset`` places the goal marker (a site) after the env's last forward pass, so a frame
  rendered straight after it drew the marker where an earlier layout had it (one frame per episode: the first
  step's forward pass moves it). ``reset`` recomputes the kinematics before rendering.
"""

from __future__ import annotations

import logging
import pickle
import warnings
from typing import Any

import mujoco
import numpy as np

from w2vla_sim.base import EnvSpec, Expert, Observation, SimEnv, StepResult
from w2vla_sim.render import FastRenderer

log = logging.getLogger(__name__)

DEFAULT_TASK = "pick-place-v3"
DEFAULT_MAIN_CAMERA = "corner"
DEFAULT_WRIST_CAMERA = "gripperPOV"
UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner4"})  # render upside-down in Meta-World 3.1 (seen in its renders)
STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper_opening")
ACTION_NAMES = ("dx", "dy", "dz", "grip")

# Language instruction per task (MT10 first, then other common ones); others fall back to the task name.
INSTRUCTIONS: dict[str, str] = {
    "reach-v3": "reach the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "door-open-v3": "open the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button from the top",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "button-press-v3": "press the button",
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the ball and dunk it into the basket",
    "bin-picking-v3": "pick up the puck and place it into the other bin",
    "box-close-v3": "pick up the lid and put it on the box",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "door-close-v3": "close the door",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-v3": "press the handle down",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-v3": "slide the plate into the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grab the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
}


def instruction_for(task: str) -> str:
    """The language instruction for a Meta-World task name (falls back to the words of the name)."""
    if task in INSTRUCTIONS:
        return INSTRUCTIONS[task]
    words = task.removesuffix("-v3").replace("-", " ")
    return f"perform the task: {words}"


def task_names() -> list[str]:
    """All Meta-World v3 task names (imports metaworld)."""
    from metaworld import env_dict

    return list(env_dict.ALL_V3_ENVIRONMENTS)


def fixed_layouts(task: str = DEFAULT_TASK, seed: int = 0) -> np.ndarray:
    """The 50 fixed layout vectors ``gym.make("Meta-World/MT1", env_name=task, seed=seed)`` cycles through."""
    import metaworld

    tasks = metaworld.MT1(task, seed=seed).train_tasks
    return np.stack([pickle.loads(t.data)["rand_vec"] for t in tasks])


class MetaWorldEnv(SimEnv):
    """One Meta-World v3 task with seeded layouts, ``main`` + ``wrist`` views and 4-D delta actions."""

    def __init__(
        self,
        task: str = DEFAULT_TASK,
        size: int = 224,
        *,
        height: int | None = None,
        width: int | None = None,
        main_camera: str = DEFAULT_MAIN_CAMERA,
        wrist_camera: str = DEFAULT_WRIST_CAMERA,
        flip_main: bool | None = None,
        max_episode_steps: int = 500,
        render: bool = True,
        prompt: str | None = None,
    ) -> None:
        from metaworld import env_dict
        from metaworld.types import Task

        if task not in env_dict.ALL_V3_ENVIRONMENTS:
            import difflib

            close = difflib.get_close_matches(task, list(env_dict.ALL_V3_ENVIRONMENTS), n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"metaworld task: unknown {task!r}{hint}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps: expected >= 1, got {max_episode_steps}")
        self.task = task
        h, w = height or size, width or size
        cls = env_dict.ALL_V3_ENVIRONMENTS[task]
        env = cls(render_mode=None)
        # An MT1-style task (goal observable, as MT1 sets it), then unfreeze so each seed draws a fresh layout.
        kwargs = {k: v for k, v in env_dict.ML1_ARGS_KWARGS[task]["kwargs"].items() if k != "task_id"}
        placeholder = np.zeros_like(env._random_reset_space.low)  # replaced at the first reset
        env.set_task(
            Task(
                env_name=task,
                data=pickle.dumps(dict(kwargs, rand_vec=placeholder, env_cls=cls, partially_observable=False)),
            )
        )
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = max(int(env.max_path_length), max_episode_steps)
        self._env = env
        cams = {env.model.camera(i).name for i in range(env.model.ncam)}
        for role, cam in (("main_camera", main_camera), ("wrist_camera", wrist_camera)):
            if cam not in cams:
                raise ValueError(f"{role}: expected one of {sorted(cams)}, got {cam!r}")
        self.main_camera = main_camera
        self.wrist_camera = wrist_camera
        self.flip_main = main_camera in UPSIDE_DOWN_CAMERAS if flip_main is None else flip_main
        self._renderer = FastRenderer(env.model, h, w) if render else None
        self.spec = EnvSpec(
            name=f"metaworld/{task}",
            fps=1.0 / float(env.dt),
            views=("main", "wrist"),
            wrist_views=("wrist",),
            image_size=(h, w),
            state_names=STATE_NAMES,
            action_names=ACTION_NAMES,
            robot_type="sawyer",
            max_episode_steps=max_episode_steps,
            prompt=prompt or instruction_for(task),
        )
        self._raw: np.ndarray | None = None
        self._steps = 0
        self._seed: int | None = None

    # ---- SimEnv
    def reset(self, seed: int) -> Observation:
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed: expected a layout seed >= 0, got {seed}")
        self._env.seed(seed)
        raw, _ = self._env.reset()
        # Meta-World moves the goal marker (model.site_pos) after its last forward pass, so without this the first
        # frame draws the goal where an earlier layout had it; kinematics updates every site and body pose the
        # renderer reads and changes no state (the physics is the same).
        mujoco.mj_kinematics(self._env.model, self._env.data)
        self._raw = raw
        self._steps = 0
        self._seed = seed
        return self._observation()

    def step(self, action: np.ndarray) -> StepResult:
        if self._raw is None:
            raise RuntimeError("step: call reset(seed) first")
        if self._steps >= self.spec.max_episode_steps:
            raise RuntimeError(f"step: episode is over ({self.spec.max_episode_steps} steps); call reset(seed)")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (4,):
            raise ValueError(f"action: expected 4 values [dx, dy, dz, grip], got shape {a.shape}")
        a = np.clip(a, -1.0, 1.0)
        raw, reward, _, _, info = self._env.step(a)
        self._raw = raw
        self._steps += 1
        success = bool(info.get("success", 0.0))
        out = dict(info, success=success, steps=self._steps, seed=self._seed)
        return self._observation(), float(reward), success, self._steps >= self.spec.max_episode_steps, out

    def render(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            return {}
        data = self._env.data
        return {
            "main": self._renderer.render(data, self.main_camera, flip=self.flip_main),
            "wrist": self._renderer.render(data, self.wrist_camera),
        }

    def make_expert(self) -> MetaWorldExpert:
        return MetaWorldExpert(self)

    @property
    def steps(self) -> int:
        return self._steps

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    # ---- Meta-World specifics
    @property
    def raw_obs(self) -> np.ndarray:
        """The full 39-D Meta-World observation (privileged: object poses and goal; for the expert only)."""
        if self._raw is None:
            raise RuntimeError("raw_obs: call reset(seed) first")
        return self._raw

    @property
    def layout(self) -> np.ndarray:
        """The current layout vector (object xyz then goal xyz for pick-place), fixed by the reset seed."""
        rv = self._env._last_rand_vec
        if rv is None:
            raise RuntimeError("layout: call reset(seed) first")
        return np.array(rv, dtype=np.float64)

    @property
    def renderer(self) -> FastRenderer | None:
        return self._renderer

    @property
    def unwrapped(self) -> Any:
        """The underlying ``SawyerXYZEnv``."""
        return self._env

    def _observation(self) -> Observation:
        assert self._raw is not None
        return {"images": self.render(), "state": self._raw[0:4].astype(np.float32), "prompt": self.spec.prompt}


class MetaWorldExpert(Expert):
    """Meta-World's shipped scripted policy for the task (``metaworld.policies.ENV_POLICY_MAP``), closed-loop."""

    def __init__(self, env: MetaWorldEnv) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if env.task not in ENV_POLICY_MAP:
            raise ValueError(f"expert: metaworld ships no policy for {env.task!r}")
        self.env = env
        self.policy = ENV_POLICY_MAP[env.task]()

    def reset(self) -> None:  # the shipped policies are stateless
        pass

    def act(self) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Constant(s) may be too high" on every step
            a = self.policy.get_action(self.env.raw_obs)
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)
