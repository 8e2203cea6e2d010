"""The interface every simulator adapter in ``w2vla_sim`` follows, and the scripted-expert interface.

    MUJOCO_GL=egl python -c "from w2vla_sim.envs import make_env; e = make_env('metaworld/pick-place-v3'); print(e.spec)"

An adapter is reset to a *layout seed* (see :mod:`w2vla_sim.layouts`) and returns observations as the plain
dict the robot client SDK takes::

    {"images": {"main": HxWx3 uint8, "wrist": HxWx3 uint8, ...}, "state": float32 (D,), "prompt": str}

``step(action)`` returns ``(obs, reward, terminated, truncated, info)`` like gymnasium, with
``info["success"]`` (bool); ``terminated`` is True once the task is solved (the simulators themselves do not
stop), ``truncated`` once ``spec.max_episode_steps`` steps have run. Stepping on after either is allowed
until the step limit (recording keeps a few frames past the first success).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from typing_extensions import Self

Observation = dict[str, Any]
StepResult = tuple[Observation, float, bool, bool, dict[str, Any]]


@dataclass(frozen=True)
class EnvSpec:
    """Static description of an adapter: what a dataset, a client or an evaluator needs to know."""

    # Registry name, e.g. "metaworld/pick-place-v3".
    name: str
    # Control rate in Hz (the rate actions must arrive at; the dataset's fps).
    fps: float
    # Image keys in obs["images"], main view(s) first.
    views: tuple[str, ...]
    # The subset of `views` that are wrist cameras.
    wrist_views: tuple[str, ...]
    # Image size (height, width) of every view.
    image_size: tuple[int, int]
    # One name per entry of obs["state"].
    state_names: tuple[str, ...]
    # One name per entry of the action vector.
    action_names: tuple[str, ...]
    # LeRobot robot_type.
    robot_type: str
    # Episode step limit.
    max_episode_steps: int
    # Language instruction of the task.
    prompt: str

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def lerobot_features(self) -> dict[str, dict[str, Any]]:
        """The ``features`` dict for ``LeRobotWriter``: one image feature per view, state and action."""
        h, w = self.image_size
        feats: dict[str, dict[str, Any]] = {}
        for v in self.views:
            feats[f"observation.images.{v}"] = {
                "dtype": "image",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
            }
        feats["observation.state"] = {"dtype": "float32", "shape": [self.state_dim], "names": list(self.state_names)}
        feats["action"] = {"dtype": "float32", "shape": [self.action_dim], "names": list(self.action_names)}
        return feats


# Delta action dimensions (a displacement per step): rates for the controller, perturbed by `w2vla-sim record`.
RATE_NAMES = frozenset({"dx", "dy", "dz", "droll", "dpitch", "dyaw", "drx", "dry", "drz"})
TRANSLATION_NAMES = frozenset({"dx", "dy", "dz"})


def rate_dims(action_names: Sequence[str]) -> list[int]:
    """Indices of the delta dimensions (``dx``, ``dy``, ``dz``, ``droll``, ... or ``delta_*``)."""
    return [i for i, n in enumerate(action_names) if n.lower() in RATE_NAMES or n.lower().startswith("delta_")]


def translation_dims(action_names: Sequence[str]) -> list[int]:
    """Indices of ``dx``, ``dy``, ``dz`` (the dimensions ``w2vla-sim record --exec-noise`` perturbs)."""
    return [i for i, n in enumerate(action_names) if n.lower() in TRANSLATION_NAMES]


class SimEnv(abc.ABC):
    """A simulator adapter (see the module docstring for the observation and step contract)."""

    spec: EnvSpec
    # Whether `make_expert()` acts on the env's current state (False: it replays a plan made at reset, so it
    # cannot label a recovery from a perturbed state; `w2vla-sim record --exec-*` refuses such an env).
    expert_closed_loop: bool = True

    @abc.abstractmethod
    def reset(self, seed: int) -> Observation:
        """Reset to the layout fixed by ``seed`` and return the first observation."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> StepResult:
        """Apply one action (``spec.action_dim`` floats) for one control period."""

    @abc.abstractmethod
    def render(self) -> dict[str, np.ndarray]:
        """Render every view of ``spec.views`` for the current state."""

    @abc.abstractmethod
    def make_expert(self) -> Expert:
        """The scripted expert for this task, bound to this env."""

    @property
    @abc.abstractmethod
    def steps(self) -> int:
        """Steps taken since the last reset."""

    def close(self) -> None:  # noqa: B027 - optional: adapters with nothing to free keep it
        """Free renderers and simulator resources."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Expert(abc.ABC):
    """A scripted demonstrator bound to one env: ``reset()`` after each ``env.reset``, then ``act()`` per step."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Prepare for the episode the env was just reset to."""

    @abc.abstractmethod
    def act(self) -> np.ndarray:
        """The expert's action for the env's current state (float32, ``spec.action_dim``)."""
