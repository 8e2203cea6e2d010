"""w2vla_sim: simulators (Meta-World, gym-aloha), expert recording, closed-loop evaluation and the demo.

    MUJOCO_GL=egl w2vla-sim record --env metaworld/pick-place-v3 --episodes 50 --out data/mw-pick-place

Modules: :mod:`w2vla_sim.envs` (``make_env`` registry), :mod:`w2vla_sim.metaworld_env`,
:mod:`w2vla_sim.aloha_env`, :mod:`w2vla_sim.layouts` (train/eval layout seeds), :mod:`w2vla_sim.record` and
:mod:`w2vla_sim.cli` (``w2vla-sim``). Importing the package selects the EGL offscreen backend for MuJoCo
(``MUJOCO_GL=egl``) unless the caller already set ``MUJOCO_GL``; it must be set before ``mujoco`` is imported.
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
