"""Record scripted-expert demonstrations on TRAIN layouts into a LeRobot v3 dataset.

    MUJOCO_GL=egl w2vla-sim record --env metaworld/pick-place-v3 --episodes 50 --out data/mw-pick-place --size 128

(or ``python -m w2vla_sim.cli record ...``). Per episode the env is reset to the next train layout seed
(1000 + ``--seed`` + i, :mod:`w2vla_sim.layouts`), the task's expert runs until ``info["success"]`` and then
``tail`` (default 5) more steps, and the episode is kept only if it succeeded within the step limit; layouts
where the expert failed are skipped (and listed) until ``--episodes`` successful ones are written or
``max_attempts`` layout seeds have been drawn (a seed the env refuses, e.g. a LIBERO placement that copies a
fixed evaluation init state, is skipped and listed, not counted as an attempt). Frame ``t`` holds the
observation *before* action ``t``.

The dataset is written through ``w2vla_core.data.lerobot_writer.LeRobotWriter`` (images stored as images,
``use_videos=False``) with features ``observation.images.<view>`` (uint8 HxWx3 per view of the env),
``observation.state`` and ``action`` (float32), at the env's control rate (Meta-World 80 Hz, ALOHA 50 Hz, LIBERO 20 Hz),
one task string per episode (the env's language instruction). The layout seeds used go to
``DIR/meta/w2vla_layouts.json`` so evaluation can exclude them.

**Perturbed execution** (``Perturbation``; ``--exec-delay-max D``, ``--exec-noise S``): the expert's demonstrations
never leave its own states, so a policy trained on them has never seen a recovery, and a chunk played late (a
round trip of 80 ms is 6.4 ticks at 80 Hz) pushes it where it gets stuck. With a perturbation the env executes
the expert's action of ``d`` ticks earlier (``d`` drawn per episode from 0..D env ticks, what a policy round trip
of ``d`` ticks does; for the first ``d`` ticks the delta dimensions are 0, as a policy waiting for its first chunk
holds still; the gripper is delayed with the arm) plus Gaussian noise of std ``S`` on ``dx``, ``dy``, ``dz``
(clipped to [-1, 1]), while the recorded ``action`` stays the expert's action for the recorded state: the data
then holds the expert's corrections from perturbed states (DART, Laskey et al. 2017, injects noise the same way).
Draws come from the layout seed and the env name, so a dataset is the same for any worker count and the tasks of
one recording draw differently. Episodes the perturbed expert fails are skipped like any other, so the kept
delays lean towards small ones (``meta/w2vla_layouts.json`` lists each kept episode's). Only envs whose expert
acts on the current state take a perturbation (``SimEnv.expert_closed_loop``: not gym-aloha's, which replays a
plan).

**Interrupted recordings continue** (``resume=True``, ``--resume``): every rollout is also kept in
``<out>.partial/`` as it finishes (a compressed ``.npz`` per env and layout seed: the frames of a kept episode, the
outcome of a failed or refused one) beside ``run.json``, what the recording was asked for (envs, size, seed,
tail, perturbation, env options). Run the same command with ``--resume`` and those layouts are replayed from the
folder instead of simulated again; the dataset is then written from the start, so it is the one an uninterrupted
run writes. A different request is refused, naming the fields; ``--episodes``, ``--workers`` and
``--max-attempts`` may change. The folder is deleted once every env has its ``--episodes``; a recording that falls
short keeps it, so ``--resume --max-attempts N`` goes on to more layouts. ``--overwrite`` without ``--resume``
starts again. Each rollout is written where it ran (a worker process writes its own).

``workers > 1`` runs episodes in separate processes (spawned, one env each); results are consumed in seed
order, so the dataset is the same for any worker count. Image size: 128 by default (the tiny preset resizes to
64 for the VLM and 32 for V-JEPA by exact factors; the 4B preset wants 224, so record at 224 for it).
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
import zipfile
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from w2vla_sim.base import EnvSpec, Expert, SimEnv, rate_dims, translation_dims
from w2vla_sim.layouts import LayoutRefused, layout_seeds, write_layouts

log = logging.getLogger(__name__)

DEFAULT_SIZE = 128
DEFAULT_TAIL = 5
WriterFactory = Callable[..., Any]


@dataclass(frozen=True)
class Perturbation:
    """How the executed action differs from the recorded (expert) one; see the module docstring."""

    delay_max: int = 0  # env ticks: each episode executes the expert's action of d ~ U{0..delay_max} ticks earlier
    noise_std: float = 0.0  # Gaussian noise on dx, dy, dz of the executed action (actions are in [-1, 1])

    def __post_init__(self) -> None:
        if isinstance(self.delay_max, bool) or not isinstance(self.delay_max, (int, np.integer)) or self.delay_max < 0:
            raise ValueError(f"exec_delay_max: expected an integer >= 0 (env ticks), got {self.delay_max!r}")
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"exec_noise: expected a finite std >= 0, got {self.noise_std!r}")

    @property
    def active(self) -> bool:
        return self.delay_max > 0 or self.noise_std > 0

    def rng(self, seed: int, env_name: str) -> np.random.Generator:
        """The episode's draws: from the layout seed and the env name (the tasks of one recording differ)."""
        return np.random.default_rng([int(seed), zlib.crc32(env_name.encode()), 0x57A2])

    def check(self, env: SimEnv) -> None:
        """ValueError naming the option when it cannot apply to ``env`` (see ``record``)."""
        if not self.active:
            return
        spec = env.spec
        if not env.expert_closed_loop:
            raise ValueError(
                f"exec_delay_max / exec_noise: the expert of {spec.name} replays a plan made at reset, so it cannot "
                "label a recovery from a perturbed state; expected an env with a closed-loop expert (Meta-World, LIBERO)"
            )
        if self.delay_max >= spec.max_episode_steps:
            raise ValueError(
                f"exec_delay_max: expected fewer ticks than the episode limit of {spec.name} "
                f"({spec.max_episode_steps}), got {self.delay_max}"
            )
        if self.noise_std > 0 and not translation_dims(spec.action_names):
            raise ValueError(
                f"exec_noise: {spec.name} has no dx, dy, dz action dimensions to perturb "
                f"(its actions: {', '.join(spec.action_names)}), got {self.noise_std:g}"
            )


NO_PERTURBATION = Perturbation()


@dataclass
class EpisodeResult:
    """One expert rollout: its layout, outcome and (when kept) its frames in writer layout."""

    seed: int
    success: bool
    steps: int  # env steps taken (= frames recorded)
    success_step: int | None  # 1-based step at which info["success"] first held
    seconds: float
    frames: dict[str, np.ndarray] | None = field(default=None, repr=False)
    refused: bool = False  # the env refused the layout (LayoutRefused): no rollout, not an expert failure
    delay: int = 0  # the execution delay of this episode, ticks (Perturbation)


def run_expert_episode(
    env: SimEnv,
    expert: Expert,
    seed: int,
    tail: int = DEFAULT_TAIL,
    keep_frames: bool = True,
    perturbation: Perturbation = NO_PERTURBATION,
) -> EpisodeResult:
    """Roll the expert out on layout ``seed``; stop ``tail`` steps after the first success or at the limit.

    The recorded ``action`` is always the expert's for the recorded state; with ``perturbation`` the env executes
    a delayed, noisy one (module docstring)."""
    t0 = time.perf_counter()
    spec = env.spec
    try:
        obs = env.reset(seed)
    except LayoutRefused as e:
        log.info("layout seed %d refused by the env: %s", seed, e)
        return EpisodeResult(seed, False, 0, None, time.perf_counter() - t0, refused=True)
    expert.reset()
    images: dict[str, list[np.ndarray]] = {v: [] for v in spec.views}
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    labels: list[np.ndarray] = []  # every expert action so far (the delayed execution reads them)
    success_step: int | None = None
    rng = perturbation.rng(seed, spec.name)
    delay = int(rng.integers(0, perturbation.delay_max + 1)) if perturbation.delay_max else 0
    noisy = translation_dims(spec.action_names)
    rates = rate_dims(spec.action_names)
    for t in range(spec.max_episode_steps):
        action = np.asarray(expert.act(), dtype=np.float32)
        if keep_frames:
            for v in spec.views:
                images[v].append(obs["images"][v])
            states.append(np.asarray(obs["state"], dtype=np.float32))
            actions.append(action)
        executed = action
        if perturbation.active:
            labels.append(action)
            executed = labels[max(0, t - delay)].copy()
            if t < delay:  # nothing has arrived yet: hold still (rates 0), as a policy waiting for its first chunk
                executed[rates] = 0.0
            if perturbation.noise_std > 0 and noisy:
                noise = rng.normal(0.0, perturbation.noise_std, len(noisy)).astype(np.float32)
                executed[noisy] = np.clip(executed[noisy] + noise, -1.0, 1.0)
        obs, _, _, truncated, info = env.step(executed)
        if info["success"] and success_step is None:
            success_step = t + 1
        if success_step is not None and t + 1 - success_step >= tail:
            break
        if truncated:
            break
    steps = env.steps
    frames = None
    if keep_frames and success_step is not None:
        frames = {f"observation.images.{v}": np.stack(images[v]).astype(np.uint8, copy=False) for v in spec.views}
        frames["observation.state"] = np.stack(states).astype(np.float32)
        frames["action"] = np.stack(actions).astype(np.float32)
    return EpisodeResult(
        seed=seed,
        success=success_step is not None,
        steps=steps,
        success_step=success_step,
        seconds=time.perf_counter() - t0,
        frames=frames,
        delay=delay,
    )


def measure_expert(
    env_name: str, episodes: int, *, seed: int = 0, env_kwargs: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The expert's own success on ``episodes`` train layouts (seeds 1000 + ``seed`` + i), nothing written.

    Layouts the env refuses are skipped (``refused_seeds``), not counted. ``env_kwargs`` default to
    ``{"render": False}`` (no images: the expert reads the simulator). Returns ``successes``, ``episodes``,
    ``success_rate``, ``mean_success_step``, ``max_episode_steps``, ``failed_seeds``, ``refused_seeds`` and
    ``cpu_seconds`` (this process).
    """
    from w2vla_sim.envs import make_env

    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1, got {episodes}")
    if seed < 0:
        raise ValueError(f"seed: expected >= 0 (a train layout index), got {seed}")
    t0 = time.process_time()
    env = make_env(env_name, **({"render": False} if env_kwargs is None else env_kwargs))
    try:
        expert = env.make_expert()
        results: list[EpisodeResult] = []
        refused: list[int] = []
        index = seed
        while len(results) < episodes:
            if len(refused) > 10 * episodes:
                raise RuntimeError(f"measure_expert: {env_name} refused {len(refused)} train layouts in a row")
            res = run_expert_episode(env, expert, layout_seeds("train", 1, start=index)[0], tail=0, keep_frames=False)
            index += 1
            (refused.append(res.seed) if res.refused else results.append(res))
        steps = [r.success_step for r in results if r.success_step is not None]
        k = len(steps)
        return {
            "env": env.spec.name,
            "prompt": env.spec.prompt,
            "successes": k,
            "episodes": len(results),
            "success_rate": round(k / len(results), 4),
            "mean_success_step": round(float(np.mean(steps)), 1) if steps else None,
            "max_episode_steps": env.spec.max_episode_steps,
            "failed_seeds": [r.seed for r in results if not r.success],
            "refused_seeds": refused,
            "cpu_seconds": round(time.process_time() - t0, 1),
        }
    finally:
        env.close()


def default_writer_factory() -> WriterFactory:
    """``w2vla_core.data.lerobot_writer.LeRobotWriter`` (imported on first use)."""
    try:
        from w2vla_core.data.lerobot_writer import LeRobotWriter
    except ImportError as e:  # pragma: no cover - depends on the other module being present
        raise RuntimeError(
            "record: w2vla_core.data.lerobot_writer.LeRobotWriter is not importable "
            f"({e}); it writes the LeRobot v3 dataset"
        ) from e
    return LeRobotWriter


# ---- worker processes (spawned): one env + expert each
_WORKER: dict[str, Any] = {}


def _worker_init(
    env_name: str,
    env_kwargs: dict[str, Any],
    perturbation: Perturbation = NO_PERTURBATION,
    cache_root: str | None = None,
) -> None:
    from w2vla_sim.envs import make_env

    logging.basicConfig(level=logging.WARNING)
    env = make_env(env_name, **env_kwargs)
    _WORKER["env"] = env
    _WORKER["expert"] = env.make_expert()
    _WORKER["perturbation"] = perturbation
    _WORKER["cache_root"] = cache_root


def _worker_run(seed: int, tail: int) -> EpisodeResult:
    env = _WORKER["env"]
    res = run_expert_episode(env, _WORKER["expert"], seed, tail=tail, perturbation=_WORKER["perturbation"])
    if _WORKER.get("cache_root"):  # kept here, in parallel and as soon as it finishes, not when the parent gets to it
        _EpisodeCache.write(Path(_WORKER["cache_root"]), env.spec.name, res)
    return res


def _non_empty(out: Path) -> bool:
    """A file, or a folder with anything in it: something a recording would replace."""
    return out.exists() and (not out.is_dir() or any(out.iterdir()))


def _check_out(out: Path, overwrite: bool) -> None:
    if _non_empty(out) and not overwrite:
        raise FileExistsError(f"record: output {out} exists and is not empty (pass overwrite=True / --overwrite)")


def _prepare_out(out: Path, overwrite: bool) -> None:
    _check_out(out, overwrite)
    if _non_empty(out):
        if out.is_dir():
            shutil.rmtree(out)
        else:
            out.unlink()
    if out.exists():  # an empty folder: let the writer create it
        out.rmdir()
    out.parent.mkdir(parents=True, exist_ok=True)


class _EpisodeCache:
    """The finished rollouts of a recording in ``<out>.partial/`` (module docstring, "Interrupted recordings")."""

    def __init__(self, out: Path, request: dict[str, Any]) -> None:
        out = Path(os.path.abspath(out))
        self.root = out.with_name(out.name + ".partial")
        self.request = request
        self.replayed = 0

    def exists(self) -> bool:
        return self.root.is_dir()

    def start(self, resume: bool, overwrite: bool) -> None:
        """Check the request against ``run.json`` (``resume``), or start an empty folder."""
        meta = self.root / "run.json"
        if resume and meta.is_file() and not overwrite:
            try:
                have = json.loads(meta.read_text())
            except ValueError:
                have = {}
            diff = sorted(k for k in set(have) | set(self.request) if have.get(k) != self.request.get(k))
            if diff:
                raise ValueError(
                    f"resume: {self.root} holds a recording made with other {', '.join(diff)} "
                    f"({', '.join(f'{k}={have.get(k)!r}' for k in diff)}; asked for "
                    f"{', '.join(f'{k}={self.request.get(k)!r}' for k in diff)}); run the command without --resume "
                    "and with --overwrite to start again"
                )
            return
        if self.root.exists():
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True)
        tmp = meta.with_name("run.json.tmp")
        tmp.write_text(json.dumps(self.request, indent=1))
        os.replace(tmp, meta)

    @staticmethod
    def path(root: Path, env_name: str, seed: int) -> Path:
        return root / env_name.replace("/", "__") / f"{int(seed)}.npz"

    def has(self, env_name: str, seed: int) -> bool:
        return self.path(self.root, env_name, seed).is_file()

    def get(self, env_name: str, seed: int) -> EpisodeResult | None:
        """The cached rollout, or None (a file that does not read is deleted: the layout is simulated again)."""
        path = self.path(self.root, env_name, seed)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["__meta__"]))
                frames = {k: z[k] for k in z.files if k != "__meta__"} if meta["kept"] else None
            res = EpisodeResult(
                seed=int(meta["seed"]),
                success=bool(meta["success"]),
                steps=int(meta["steps"]),
                success_step=meta["success_step"],
                seconds=float(meta["seconds"]),
                frames=frames,
                refused=bool(meta["refused"]),
                delay=int(meta["delay"]),
            )
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as e:
            log.warning("record: %s does not read (%s); simulating layout %d again", path, e, seed)
            path.unlink(missing_ok=True)
            return None
        self.replayed += 1
        return res

    @staticmethod
    def write(root: Path, env_name: str, res: EpisodeResult) -> None:
        path = _EpisodeCache.path(root, env_name, res.seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        kept = bool(res.success and res.frames is not None)
        meta = {
            "seed": int(res.seed),
            "success": bool(res.success),
            "steps": int(res.steps),
            "success_step": None if res.success_step is None else int(res.success_step),
            "seconds": float(res.seconds),
            "refused": bool(res.refused),
            "delay": int(res.delay),
            "kept": kept,
        }
        arrays = dict(res.frames) if kept and res.frames is not None else {}
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(tmp, __meta__=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)  # a rollout is in the folder whole or not at all

    def put(self, env_name: str, res: EpisodeResult) -> None:
        self.write(self.root, env_name, res)

    def holds_rollouts(self) -> bool:
        return self.root.is_dir() and any(self.root.rglob("*.npz"))

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


@dataclass
class _EnvRun:
    """What one env's recording produced (kept episodes, failed and refused layout seeds, counts)."""

    spec: EnvSpec
    kept: list[EpisodeResult] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    refused: list[int] = field(default_factory=list)
    rollout_seconds: list[float] = field(default_factory=list)
    attempts: int = 0
    frames: int = 0


def _record_env(
    env: SimEnv,
    env_name: str,
    kwargs: dict[str, Any],
    writer: Any,
    episodes: int,
    seeds: list[int],
    *,
    tail: int,
    workers: int,
    progress: bool,
    perturbation: Perturbation = NO_PERTURBATION,
    cache: _EpisodeCache | None = None,
) -> _EnvRun:
    """Run ``env``'s expert on ``seeds`` in order until ``episodes`` successes, adding them to ``writer``.

    ``env`` is closed here when ``workers > 1`` (the workers build their own); the caller closes it otherwise."""
    from tqdm import tqdm

    spec = env.spec
    run = _EnvRun(spec)
    bar = tqdm(
        total=episodes, desc=f"record {spec.name}", unit="ep", file=sys.stderr, disable=not progress, dynamic_ncols=True
    )

    def consume(res: EpisodeResult) -> None:
        if res.refused:
            run.refused.append(res.seed)
            bar.set_postfix(attempts=run.attempts, failed=len(run.failed), refused=len(run.refused))
            return
        run.attempts += 1
        run.rollout_seconds.append(res.seconds)
        if res.success and len(run.kept) < episodes:
            assert res.frames is not None
            writer.add_episode(frames=res.frames, task=spec.prompt)
            run.frames += res.steps
            res.frames = None
            run.kept.append(res)
            bar.update(1)
        elif not res.success:
            run.failed.append(res.seed)
            log.info("expert failed on layout seed %d (%d steps); skipped", res.seed, res.steps)
        bar.set_postfix(attempts=run.attempts, failed=len(run.failed), s_per_ep=f"{res.seconds:.2f}")

    def cached(s: int) -> bool:
        return cache is not None and cache.has(spec.name, s)

    def keep(res: EpisodeResult) -> EpisodeResult:
        if cache is not None:
            cache.put(spec.name, res)
        return res

    def replay(s: int, pool: ProcessPoolExecutor) -> EpisodeResult:
        assert cache is not None
        res = cache.get(spec.name, s)
        # a cached file that did not read: simulate the layout now (the worker keeps it)
        return res if res is not None else pool.submit(_worker_run, s, tail).result()

    try:
        if workers == 1:
            expert: Expert | None = None
            for s in seeds:
                if len(run.kept) >= episodes:
                    break
                res = cache.get(spec.name, s) if cache is not None else None
                if res is not None:
                    consume(res)
                    continue
                if expert is None:
                    expert = env.make_expert()
                consume(keep(run_expert_episode(env, expert, s, tail=tail, perturbation=perturbation)))
        else:
            env.close()
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=ctx,
                initializer=_worker_init,
                initargs=(env_name, kwargs, perturbation, str(cache.root) if cache is not None else None),
            ) as pool:
                pending: dict[int, Future[EpisodeResult]] = {}
                nxt = 0  # index into seeds of the next result to consume, in order
                submitted = 0
                while nxt < len(seeds) and len(run.kept) < episodes:
                    # keep a window of about two episodes per worker in flight, never more than still needed
                    need = episodes - len(run.kept)
                    while submitted < len(seeds) and submitted - nxt < min(2 * workers, max(need, workers)):
                        if not cached(seeds[submitted]):
                            pending[submitted] = pool.submit(_worker_run, seeds[submitted], tail)
                        submitted += 1
                    consume(pending.pop(nxt).result() if nxt in pending else replay(seeds[nxt], pool))
                    nxt += 1
                for f in pending.values():
                    f.cancel()
    finally:
        bar.close()
    if len(run.kept) < episodes:
        log.warning("record %s: only %d/%d successful episodes after %d attempts", spec.name, len(run.kept), episodes,
                    run.attempts)  # fmt: skip
    return run


def record(
    env_name: str | Sequence[str],
    episodes: int,
    out: str | Path,
    *,
    size: int = DEFAULT_SIZE,
    seed: int = 0,
    workers: int = 1,
    tail: int = DEFAULT_TAIL,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    writer_factory: WriterFactory | None = None,
    env_kwargs: dict[str, Any] | None = None,
    perturbation: Perturbation = NO_PERTURBATION,
    resume: bool = False,
) -> dict[str, Any]:
    """Record ``episodes`` successful expert episodes of ``env_name`` into ``out``; returns the summary dict.

    With ``resume`` an interrupted recording of the same request continues from its ``<out>.partial/`` folder
    (module docstring); without it, that folder is refused unless ``overwrite``.

    ``env_name`` may be several names (same views, image size, state, action and rate, e.g. LIBERO tasks of one
    suite): ``episodes`` each, one env after the other, into one dataset (one task string per episode); the
    counts of the summary are then totals, ``env`` is the list of names and ``per_env`` has each env's counts.

    The summary has ``episodes`` (written), ``successes`` (successful attempts, = episodes), ``attempts``,
    ``success_rate`` (successes / attempts: the expert's own success rate on the layouts it tried, under the
    perturbation when there is one), ``frames``,
    ``seconds`` (wall, start-up and writing included), ``seconds_per_episode`` (wall / attempts simulated in this run),
    ``rollout_seconds_per_episode`` (mean env + expert + render time), ``out``, ``env``,
    ``size``, ``fps``, ``failed_seeds``, ``refused_seeds`` and ``replayed`` (rollouts taken from an interrupted
    run's folder).
    """
    from w2vla_sim.envs import make_env

    names = [env_name] if isinstance(env_name, str) else list(env_name)
    if not names:
        raise ValueError("env: expected at least one env name, got none")
    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if tail < 0:
        raise ValueError(f"tail: expected >= 0, got {tail}")
    if seed < 0:
        raise ValueError(f"seed: expected >= 0 (a train layout index), got {seed}")
    max_attempts = max_attempts if max_attempts is not None else 2 * episodes + 10
    if max_attempts < episodes:
        raise ValueError(f"max_attempts: expected >= episodes = {episodes}, got {max_attempts}")
    out = Path(out)
    kwargs = dict(env_kwargs or {}, size=size)
    t_start = time.perf_counter()
    request = {
        "env": names,
        "size": size,
        "seed": seed,
        "tail": tail,
        "exec_delay_max": int(perturbation.delay_max),
        "exec_noise": float(perturbation.noise_std),
        "env_kwargs": json.loads(json.dumps(env_kwargs or {}, default=repr)),
    }
    cache = _EpisodeCache(out, request)
    asked_overwrite = overwrite
    if resume and cache.exists():
        overwrite = True  # `out` holds the interrupted run's partial dataset; it is written again from the start
    elif cache.exists() and not overwrite:
        raise FileExistsError(
            f"record: {cache.root} holds the rollouts of an interrupted recording: pass --resume to continue it or "
            "--overwrite to start again"
        )
    elif resume and _non_empty(out) and not overwrite:
        raise FileExistsError(
            f"record: resume: no interrupted recording to continue ({cache.root} does not exist) and {out} is not "
            "empty (a finished recording?): pass --overwrite to record again"
        )
    _check_out(out, overwrite)  # before the (slow) env start-up; nothing is deleted until the env is up

    seeds = layout_seeds("train", max_attempts, start=seed)
    runs: list[_EnvRun] = []
    writer: Any = None
    first: EnvSpec | None = None
    try:
        for name in names:
            env = make_env(name, **kwargs)  # the spec; also the in-process env when workers == 1
            try:
                spec: EnvSpec = env.spec
                perturbation.check(env)
                if first is None:
                    first = spec
                    cache.start(resume, asked_overwrite)  # refuses another request before anything is deleted
                    _prepare_out(out, overwrite)
                    factory = writer_factory or default_writer_factory()
                    writer = factory(out, fps=float(spec.fps), features=spec.lerobot_features(),
                                     robot_type=spec.robot_type, use_videos=False)  # fmt: skip
                elif (spec.lerobot_features(), spec.fps, spec.robot_type) != (
                    first.lerobot_features(),
                    first.fps,
                    first.robot_type,
                ):
                    raise ValueError(
                        f"env: {spec.name} does not fit one dataset with {first.name} (expected the same views, image "
                        f"size, state, action, fps and robot type)"
                    )
                runs.append(
                    _record_env(
                        env,
                        name,
                        kwargs,
                        writer,
                        episodes,
                        seeds,
                        tail=tail,
                        workers=workers,
                        progress=progress,
                        perturbation=perturbation,
                        cache=cache,
                    )
                )
            finally:
                if workers == 1:
                    env.close()
    except BaseException:
        if not cache.holds_rollouts():  # nothing to resume from: leave no folder that would refuse the next run
            cache.remove()
        raise
    assert first is not None and writer is not None
    writer.finalize()

    seconds = time.perf_counter() - t_start
    kept = [r for run in runs for r in run.kept]
    failed = [s for run in runs for s in run.failed]
    refused = [s for run in runs for s in run.refused]
    attempts = sum(run.attempts for run in runs)
    rollout_seconds = [t for run in runs for t in run.rollout_seconds]
    frames_total = sum(run.frames for run in runs)
    spec = first
    one = len(runs) == 1
    extra: dict[str, Any] = {
        "size": list(spec.image_size),
        "fps": spec.fps,
        "prompt": spec.prompt if one else [run.spec.prompt for run in runs],
        "tail": tail,
        "train_index_start": seed,
        "frames": [r.steps for r in kept],
        "success_step": [r.success_step for r in kept],
        "refused_seeds": refused,
    }
    if perturbation.active:  # what the env executed differs from the recorded actions: say how
        extra["perturbation"] = {
            "exec_delay_max": perturbation.delay_max,
            "exec_noise": perturbation.noise_std,
            "delay": [r.delay for r in kept],
        }
    if not one:  # seeds[i] is episode i's layout in the env episode_env[i]
        extra["episode_env"] = [run.spec.name for run in runs for _ in run.kept]
    write_layouts(out, spec.name if one else ",".join(run.spec.name for run in runs), [r.seed for r in kept],
                  failed, extra=extra)  # fmt: skip
    short = [run.spec.name for run in runs if len(run.kept) < episodes]
    if short:  # kept: `--resume --max-attempts N` continues with more layouts instead of simulating these again
        log.warning("record: %s kept for --resume --max-attempts N (too few episodes of %s)", cache.root,
                    ", ".join(short))  # fmt: skip
    else:
        cache.remove()  # the dataset is complete
    summary: dict[str, Any] = {
        "episodes": len(kept),
        "successes": len(kept),
        "attempts": attempts,
        "success_rate": round(len(kept) / max(attempts, 1), 4),
        "frames": frames_total,
        "seconds": round(seconds, 2),
        "seconds_per_episode": round(seconds / max(attempts - cache.replayed, 1), 3),  # simulated ones
        "rollout_seconds_per_episode": round(float(np.mean(rollout_seconds)) if rollout_seconds else 0.0, 3),
        "out": str(out),
        "env": spec.name if one else [run.spec.name for run in runs],
        "size": list(spec.image_size),
        "fps": spec.fps,
        "failed_seeds": failed,
        "refused_seeds": refused,
        "replayed": cache.replayed,
    }
    if not one:
        summary["per_env"] = [
            {
                "env": run.spec.name,
                "episodes": len(run.kept),
                "attempts": run.attempts,
                "success_rate": round(len(run.kept) / max(run.attempts, 1), 4),
                "frames": run.frames,
                "failed_seeds": run.failed,
                "refused_seeds": run.refused,
            }
            for run in runs
        ]
    return summary
