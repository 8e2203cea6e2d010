"""``w2vla-eval --suite``: the official LIBERO protocol (each task from its 50 fixed init states) through the real client.

    w2vla-serve --ckpt runs/libero/ckpt --grpc-port 50051 --no-http &
    MUJOCO_GL=egl w2vla-eval --suite libero_spatial --server 127.0.0.1:50051 --out runs/eval_spatial   # 10 x 50
    MUJOCO_GL=egl w2vla-eval --suite libero_spatial --tasks 0,3 --trials 5 --out runs/eval_sub         # a subset
    MUJOCO_GL=egl w2vla-eval --suite libero_spatial --out runs/eval_spatial --resume                  # go on

For every task of ``--tasks`` (default: all ten) and every trial ``0 .. --trials - 1`` (default 50) the task's env
(:class:`w2vla_sim.libero_env.LiberoEnv`) is reset to fixed init state ``trial``, settles for the official ten
dummy steps, and runs at most the official per-suite step limit (220 / 280 / 300 / 520) with the task's
instruction as the prompt. Actions come from :class:`~w2vla_client.W2VLAClient`:

* ``--mode controller`` (default): the :class:`~w2vla_client.controller.RealtimeController` on the simulated
  clock, each chunk's measured round trip charged in simulated time (:func:`w2vla_sim.eval.run_episode`, the same
  loop as the Meta-World evaluation; see :mod:`w2vla_sim.eval` for the clock);
* ``--mode lockstep``: the official client's loop: one chunk request every ``--execution-steps`` env steps
  (default the model's action horizon), its actions applied in order, the simulation waits for the reply; the
  frames in between go to the server as ``observe_only`` observations (the wrist history keeps its spacing).

The output names the mode and whether the run is the **full protocol** (every task, 50 trials) or a **subset**.
Every episode appends one JSON line to ``OUT/episodes.jsonl`` (written as it finishes); ``--resume`` skips the
(task, trial) pairs already there and refuses a directory written for another suite, model or mode. At the end:
per-task and pooled success with 95 % Wilson intervals on stdout, ``OUT/summary.json``, a bar chart
``OUT/success.png`` (matplotlib when installed, else Pillow) and rollout videos ``OUT/videos/`` of the first
``--video-trials`` trials of each task (main | wrist, mp4 through PyAV). The last stdout line is the summary JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from w2vla_sim import eval as ev

log = logging.getLogger("w2vla_sim.libero_eval")

FULL_TRIALS = 50
MODES = ("controller", "lockstep")
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"


def parse_tasks(spec: str | None, suite: str) -> list[int]:
    """``--tasks``: comma-separated indices and/or BDDL names (default: every task of the suite), in order given."""
    from w2vla_sim.libero_env import resolve_task, task_names

    if not spec:
        return list(range(len(task_names(suite))))
    out: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        i = resolve_task(suite, part)
        if i not in out:
            out.append(i)
    if not out:
        raise ValueError(f"--tasks: expected task indices or names, got {spec!r}")
    return out


def protocol_note(suite: str, tasks: Sequence[int], trials: int, n_tasks: int = 10) -> str:
    """One line that says whether this is the full official protocol or which subset it is."""
    if len(tasks) == n_tasks and trials == FULL_TRIALS:
        return f"full official protocol: {suite}, all {n_tasks} tasks x {FULL_TRIALS} fixed init states"
    return (
        f"SUBSET of the official protocol (not comparable with published {suite} figures): tasks "
        f"{list(tasks)} of {n_tasks}, init states 0..{trials - 1} of {FULL_TRIALS}"
    )


# ----------------------------------------------------------------------------------------------- episodes
def warm_up(client: Any, spec: Any, n: int = 3) -> float:
    """A few chunk requests on blank frames in a throw-away session: the median round trip (s), the controller's
    first delay estimate (inference cost does not depend on the pixels; no env reset is spent on it)."""
    h, w = spec.image_size
    obs = {"images": {v: np.zeros((h, w, 3), np.uint8) for v in spec.views}, "state": np.zeros(spec.state_dim)}
    obs = ev._for_model(obs, int(client.metadata.state_dim))
    lat = []
    for _ in range(n):
        t = time.perf_counter()
        client.act(ev._observation(obs, spec.prompt))
        lat.append(time.perf_counter() - t)
    client.reset()
    return float(np.median(lat[1:] if len(lat) > 1 else lat))


def run_lockstep_episode(
    env: Any,
    client: Any,
    seed: int,
    execution_steps: int,
    video: ev.VideoWriter | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """The official client's loop: a chunk request every ``execution_steps`` steps, the simulation waiting."""
    md = client.metadata
    sd = int(md.state_dim)
    client.reset()
    t0 = time.perf_counter()
    obs = ev._for_model(env.reset(seed), sd)
    chunk: np.ndarray | None = None
    lat: list[float] = []
    success, steps, chunks, observe_only = False, 0, 0, 0
    limit = env.spec.max_episode_steps if max_steps is None else min(int(max_steps), env.spec.max_episode_steps)
    for i in range(limit):
        k = i % execution_steps
        if k == 0:
            w = time.perf_counter()
            chunk = np.asarray(client.act(ev._observation(obs, env.spec.prompt)).actions, np.float32)
            lat.append(time.perf_counter() - w)
            chunks += 1
        else:
            client.act(ev._observation(obs, env.spec.prompt, observe_only=True))
            observe_only += 1
        assert chunk is not None
        if video is not None:
            video.add(obs["images"])
        obs, _, _, truncated, info = env.step(chunk[min(k, len(chunk) - 1)])
        obs = ev._for_model(obs, sd)
        steps = i + 1
        if info["success"]:
            success = True
            break
        if truncated:
            break
    if video is not None:
        video.add(obs["images"], border=(40, 200, 60) if success else (220, 40, 40), repeat=int(env.spec.fps // 2))
    return {
        "success": success,
        "steps": steps,
        "chunks": chunks,
        "observe_only": observe_only,
        "starved_ticks": 0,
        "latency_ms_p50": ev._r(ev._pct(lat[1:] or lat, 50) * 1e3),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def run_controller_episode(
    env: Any, client: Any, seed: int, cfg: ev.EvalConfig, est: float, video: ev.VideoWriter | None = None
) -> dict[str, Any]:
    res, lats, _ = ev.run_episode(env, client, seed, cfg, seed, initial_delay_s=est, video=video)
    return {
        "success": res.success,
        "steps": res.steps,
        "chunks": res.chunks,
        "observe_only": res.observe_only,
        "starved_ticks": res.starved_ticks,
        "starvation_events": res.starvation_events,
        "latency_ms_p50": ev._r(ev._pct(lats[1:] or lats, 50) * 1e3),
        "wall_s": round(res.wall_s, 2),
    }


# ----------------------------------------------------------------------------------------------- results
def read_episodes(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by an interrupted write: that episode runs again
            log.warning("%s line %d: not JSON (an interrupted write); the episode runs again", path, n)
    return out


def summarize(
    episodes: Sequence[dict[str, Any]], suite: str, tasks: Sequence[int], trials: int, names: Sequence[str]
) -> dict[str, Any]:
    per_task = []
    for t in tasks:
        eps = [e for e in episodes if e["task_id"] == t and e["trial"] < trials]
        k, n = sum(bool(e["success"]) for e in eps), len(eps)
        lo, hi = ev.wilson(k, n)
        per_task.append(
            {
                "task_id": t,
                "task": names[t],
                "successes": k,
                "episodes": n,
                "success_rate": round(k / n, 4) if n else None,
                "success_ci95": [round(lo, 4), round(hi, 4)],
            }
        )
    k = sum(p["successes"] for p in per_task)
    n = sum(p["episodes"] for p in per_task)
    lo, hi = ev.wilson(k, n)
    rates = [p["success_rate"] for p in per_task if p["success_rate"] is not None]
    return {
        "suite": suite,
        "protocol": protocol_note(suite, tasks, trials),
        "full_protocol": len(tasks) == 10 and trials == FULL_TRIALS,
        "successes": k,
        "episodes": n,
        "success_rate": round(k / n, 4) if n else None,
        "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_task_success": round(float(np.mean(rates)), 4) if rates else None,
        "tasks": per_task,
    }


def save_chart(summary: dict[str, Any], path: Path) -> str:
    """Per-task success with Wilson intervals as a bar chart (:func:`w2vla_sim.eval.save_success_chart`)."""
    tasks = summary["tasks"]
    which = "full protocol" if summary["full_protocol"] else "subset"
    return ev.save_success_chart(
        [f"{p['task_id']}" for p in tasks],
        [p["success_rate"] or 0.0 for p in tasks],
        [p["success_ci95"] for p in tasks],
        f"{summary['suite']}: {summary['successes']}/{summary['episodes']} ({which})",
        path,
    )


# ----------------------------------------------------------------------------------------------- the run
def evaluate_suite(
    client: Any,
    suite: str,
    tasks: Sequence[int],
    trials: int,
    out: str | os.PathLike[str],
    *,
    mode: str = "controller",
    resume: bool = False,
    cfg: ev.EvalConfig | None = None,
    size: int = 224,
    render: str | bool = "fast",
    render_size: int = 256,
    video_trials: int = 1,
    max_steps: int | None = None,
    print_fn: Callable[[str], Any] | None = print,
    env_factory: Callable[[int], Any] | None = None,
) -> dict[str, Any]:
    """Run ``tasks`` x ``trials`` of ``suite`` through ``client`` (connected); results under ``out``."""
    from w2vla_sim.libero_env import MAX_STEPS, N_INIT_STATES, LiberoEnv, task_names

    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if not 1 <= trials <= N_INIT_STATES:
        raise ValueError(f"trials: expected 1..{N_INIT_STATES} (fixed init states per task), got {trials}")
    names = task_names(suite)
    md = client.metadata
    if int(md.action_dim) != 7:
        raise ValueError(f"the served model's action_dim is {md.action_dim}, LIBERO takes 7 (OSC_POSE delta + gripper)")
    limit = MAX_STEPS[suite] if max_steps is None else int(max_steps)
    cfg = cfg or ev.EvalConfig(env=f"libero/{suite}", episodes=1, execution_steps=None)  # lockstep: the horizon
    from dataclasses import replace

    cfg = replace(cfg, env=f"libero/{suite}", max_steps=limit)
    execution_steps = int(cfg.execution_steps or md.action_horizon)
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    run = {
        "suite": suite,
        "model_id": md.model_id,
        "mode": mode,
        "max_steps": limit,
        "size": size,
        "render": render,
        "latency": "lockstep" if mode == "lockstep" else cfg.latency_s,
        "execution_steps": execution_steps if mode == "lockstep" else cfg.execution_steps,
    }
    run_path, ep_path = outdir / RUN_FILE, outdir / EPISODES_FILE
    if run_path.is_file():
        if not resume:
            raise ValueError(f"--out {outdir}: holds a run already ({run_path}); pass --resume or another directory")
        prev = json.loads(run_path.read_text())
        for k, v in run.items():
            if prev.get(k) != v:
                raise ValueError(f"--resume {outdir}: {k} was {prev.get(k)!r} there, this run has {v!r}")
    run_path.write_text(json.dumps(run, indent=2) + "\n")
    done = {(e["task_id"], e["trial"]): e for e in read_episodes(ep_path) if e.get("suite") == suite}
    note = protocol_note(suite, tasks, trials, len(names))
    todo = [(t, i) for t in tasks for i in range(trials) if (t, i) not in done]
    if print_fn:
        how = (
            f"lockstep (the simulation waits; a chunk every {execution_steps} steps)"
            if mode == "lockstep"
            else "RealtimeController on the simulated clock (measured round trip charged in sim time)"
            if cfg.latency_s is None
            else f"RealtimeController on the simulated clock ({cfg.latency_s * 1e3:g} ms charged per chunk)"
        )
        print_fn(f"w2vla-eval: {note}")
        print_fn(
            f"w2vla-eval: model {md.model_id or '?'} (horizon {md.action_horizon}), mode {how}, step limit {limit}, "
            f"{len(todo)} episodes to run" + (f", {len(done)} already in {ep_path}" if done else "")
        )
    vid_dir = outdir / "videos"
    t_start = time.perf_counter()
    by_task: dict[int, list[int]] = {}
    for t, i in todo:
        by_task.setdefault(t, []).append(i)
    with ep_path.open("a") as f:
        for t, trial_list in by_task.items():
            env = (
                env_factory(t)
                if env_factory is not None
                else LiberoEnv(suite, t, size=size, render=render, render_size=render_size, max_episode_steps=limit)
            )
            try:
                est = warm_up(client, env.spec) if mode == "controller" else 0.0
                for i in trial_list:
                    video = None
                    tmp = vid_dir / f"task{t}_trial{i}.mp4"
                    if i < video_trials:
                        video = ev.VideoWriter(tmp, env.spec.fps, scale=1)
                    try:
                        if mode == "lockstep":
                            r = run_lockstep_episode(env, client, i, execution_steps, video, limit)
                        else:
                            r = run_controller_episode(env, client, i, cfg, est, video)
                    finally:
                        if video is not None:
                            video.close()
                    if video is not None and tmp.is_file():
                        final = tmp.with_name(f"task{t}_trial{i}_{'success' if r['success'] else 'failure'}.mp4")
                        tmp.replace(final)
                        r["video"] = str(final)
                    rec = {"suite": suite, "task_id": t, "task": names[t], "trial": i, "init_state": i, **r}
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                    done[(t, i)] = rec
                    if print_fn:
                        k = sum(bool(e["success"]) for (tt, _), e in done.items() if tt == t)
                        n = sum(1 for (tt, _) in done if tt == t)
                        print_fn(
                            f"task {t} trial {i:>2}: {'success' if r['success'] else 'FAIL   '} steps {r['steps']:>3} "
                            f"chunks {r['chunks']:>3} starved {r['starved_ticks']} ticks latency p50 "
                            f"{r['latency_ms_p50']} ms wall {r['wall_s']} s   [task {t}: {k}/{n}]"
                        )
            finally:
                if env_factory is None:  # envs from env_factory belong to the caller
                    env.close()
    summary = summarize(list(done.values()), suite, tasks, trials, names)
    summary.update(
        {
            "mode": mode,
            "model_id": md.model_id,
            "max_steps": limit,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "episodes_file": str(ep_path),
        }
    )
    summary["chart"] = str(outdir / "success.png")
    summary["chart_backend"] = save_chart(summary, outdir / "success.png")
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if print_fn:
        for p in summary["tasks"]:
            lo, hi = p["success_ci95"]
            print_fn(
                f"  task {p['task_id']}: {p['successes']:>2}/{p['episodes']:<2} = {p['success_rate'] or 0:.0%} "
                f"[{lo:.0%}, {hi:.0%}]  {p['task']}"
            )
        lo, hi = summary["success_ci95"]
        print_fn(
            f"w2vla-eval: {suite} {summary['successes']}/{summary['episodes']} = {summary['success_rate'] or 0:.1%} "
            f"(95% Wilson [{lo:.1%}, {hi:.1%}]), mean over tasks {summary['mean_task_success'] or 0:.1%}; {note}"
        )
    return summary


# ----------------------------------------------------------------------------------------------- CLI
def build_parser(prog: str = "w2vla-eval") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, allow_abbrev=False, description="The official LIBERO protocol through a W2-VLA server."
    )
    p.add_argument("--suite", required=True, choices=("libero_spatial", "libero_object", "libero_goal", "libero_10"))
    p.add_argument("--tasks", default=None, help="comma-separated task indices or names (default: all 10)")
    p.add_argument("--trials", type=int, default=FULL_TRIALS, help="fixed init states per task (default 50, all)")
    p.add_argument("--out", required=True, help="results directory (episodes.jsonl, summary.json, success.png)")
    p.add_argument("--resume", action="store_true", help="skip the episodes already in OUT/episodes.jsonl")
    p.add_argument("--mode", choices=MODES, default="controller", help="controller (default) or lockstep")
    ev.add_client_arguments(p)
    p.add_argument("--size", type=int, default=224, help="image size sent (default 224, the official resize)")
    p.add_argument("--render", choices=("fast", "official"), default="fast", help="renderer (see libero_env)")
    p.add_argument("--max-steps", type=int, default=None, help="step limit (default: the official per-suite one)")
    p.add_argument("--blend", choices=ev.BLENDS, default="crossfade")
    p.add_argument("--latency-ms", type=float, default=None, help="fixed simulated latency (controller mode)")
    p.add_argument("--execution-steps", type=int, default=None, help="actions per chunk (default: as the mode does)")
    p.add_argument("--video-trials", type=int, default=1, help="record trials 0..N-1 of each task (default 1)")
    p.add_argument("--quiet", action="store_true", help="only the final JSON line")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr)
    from w2vla_client import W2VLAClient, errors

    pr = None if args.quiet else (lambda s: print(s, flush=True))
    try:
        cfg = ev.EvalConfig(
            env=f"libero/{args.suite}",
            blend=args.blend,
            latency_s=None if args.latency_ms is None else args.latency_ms / 1e3,
            execution_steps=args.execution_steps,
        )
        tasks = parse_tasks(args.tasks, args.suite)
        with W2VLAClient(args.server, args.transport, token=args.token, timeout_s=args.timeout_s) as client:
            client.connect()
            summary = evaluate_suite(
                client,
                args.suite,
                tasks,
                args.trials,
                args.out,
                mode=args.mode,
                resume=args.resume,
                cfg=cfg,
                size=args.size,
                render=args.render,
                video_trials=args.video_trials,
                max_steps=args.max_steps,
                print_fn=pr,
            )
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"w2vla-eval: {e}", file=sys.stderr)
        return 2
    except errors.W2VLAError as e:
        print(f"w2vla-eval: server error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary), flush=True)
    return 0


__all__ = ["evaluate_suite", "main", "parse_tasks", "protocol_note", "run_lockstep_episode", "save_chart", "summarize"]

if __name__ == "__main__":
    sys.exit(main())
