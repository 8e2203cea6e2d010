"""Registry of the simulator adapters: ``make_env(name, **kw)``.

    MUJOCO_GL=egl python -c "from w2vla_sim.envs import make_env, list_envs; print(list_envs()[:3]); \
env = make_env('metaworld/pick-place-v3', size=128); print(env.spec)"

Names:

- ``metaworld/<task>`` for every Meta-World v3 task (``metaworld/pick-place-v3``, ``metaworld/reach-v3``, ...):
  :class:`w2vla_sim.metaworld_env.MetaWorldEnv`; keyword arguments ``size``, ``height``, ``width``,
  ``main_camera``, ``wrist_camera``, ``max_episode_steps``, ``render``, ``prompt``.
- ``aloha/transfer-cube`` and ``aloha/insertion``: :class:`w2vla_sim.aloha_env.AlohaEnv`; keyword arguments
  ``size``, ``height``, ``width``, ``max_episode_steps``, ``render``, ``prompt``.
- ``libero/<suite>/<task>`` (the ``[libero]`` extra) for the suites ``libero_spatial``, ``libero_object``,
  ``libero_goal`` and ``libero_10``, ``<task>`` a task index 0-9 or the task's BDDL name:
  :class:`w2vla_sim.libero_env.LiberoEnv`; keyword arguments ``size``, ``render_size``, ``render``,
  ``gripper``, ``max_episode_steps``, ``settle_steps``, ``hard_reset``, ``prompt``.

Unknown names raise ``ValueError`` listing the families and the closest names ("did you mean ...").
Nothing heavy is imported until an env is made.
"""

from __future__ import annotations

import difflib
from typing import Any

from w2vla_sim.base import SimEnv

DEFAULT_ENV = "metaworld/pick-place-v3"
ALOHA_NAMES = ("aloha/transfer-cube", "aloha/insertion")
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")  # 10 tasks each
LIBERO_NAMES = tuple(f"libero/{s}/{i}" for s in LIBERO_SUITES for i in range(10))
# Meta-World's MT10 set (metaworld.env_dict.MT10_V3, in its order; w2vla_sim.mt10 evaluates it). Also the task list
# used when metaworld is not installed (for listing and hints only).
MT10_TASKS = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)


def _metaworld_tasks() -> list[str]:
    try:
        from w2vla_sim.metaworld_env import task_names

        return task_names()
    except ImportError:
        return list(MT10_TASKS)


def list_envs() -> list[str]:
    """Every registered name (Meta-World first)."""
    return [f"metaworld/{t}" for t in _metaworld_tasks()] + list(ALOHA_NAMES) + list(LIBERO_NAMES)


def _unknown(name: str) -> ValueError:
    close = difflib.get_close_matches(name, list_envs(), n=3, cutoff=0.5)
    if not close and "/" not in name:  # a bare task name: try it under each family
        close = difflib.get_close_matches(f"metaworld/{name}", list_envs(), n=3, cutoff=0.5)
        close += difflib.get_close_matches(f"aloha/{name}", list(ALOHA_NAMES), n=1, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return ValueError(
        f"env: unknown name {name!r} (expected 'metaworld/<task>-v3', {', '.join(repr(a) for a in ALOHA_NAMES)}, "
        f"'libero/<suite>/<task>'){hint}"
    )


def make_env(name: str = DEFAULT_ENV, **kwargs: Any) -> SimEnv:
    """Build the adapter registered as ``name`` with the adapter's keyword arguments."""
    family, _, task = name.partition("/")
    if family == "metaworld" and task:
        if task not in _metaworld_tasks():
            raise _unknown(name)
        from w2vla_sim.metaworld_env import MetaWorldEnv

        return MetaWorldEnv(task, **kwargs)
    if name in ALOHA_NAMES:
        from w2vla_sim.aloha_env import AlohaEnv

        return AlohaEnv(task, **kwargs)
    if family == "libero":
        suite, _, ltask = task.partition("/")
        if suite in LIBERO_SUITES and ltask:
            from w2vla_sim.libero_env import LiberoEnv

            return LiberoEnv(suite, ltask, **kwargs)
    raise _unknown(name)
