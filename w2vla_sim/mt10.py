"""``w2vla-eval --suite mt10``: Meta-World MT10, one language-conditioned checkpoint on ten tasks, fresh layouts each.

    MUJOCO_GL=egl w2vla-sim record --env mt10 --episodes 50 --size 64 --seed 0 --out data/mt10   # 10 x 50 demos
    w2vla-train --preset tiny --dataset data/mt10 --state-dim 4 --out runs/mt10 ...
    w2vla-serve --ckpt runs/mt10 --grpc-port 50051 --no-http &
    MUJOCO_GL=egl w2vla-eval --suite mt10 --server 127.0.0.1:50051 --episodes 50 --out runs/eval_mt10
    MUJOCO_GL=egl w2vla-eval --suite mt10 --server 127.0.0.1:50051 --episodes 50 --out runs/eval_mt10 --resume
    MUJOCO_GL=egl w2vla-eval --suite mt10 --tasks reach-v3,2 --episodes 10 --out runs/eval_sub     # a subset

The ten tasks are Meta-World's MT10 set (``metaworld.env_dict.MT10_V3``, in its order): :data:`MT10_TASKS`. Each
task runs ``--episodes`` fresh evaluation layouts (seeds ``--seed-offset ..``, never a recorded one; see
:mod:`w2vla_sim.layouts`) through :func:`w2vla_sim.eval.evaluate`, the same closed loop as the single-task
evaluation (RealtimeController on the simulated clock, the measured round trip or ``--latency-ms`` charged in
simulated time), with the task's instruction (:data:`w2vla_sim.metaworld_env.INSTRUCTIONS`) as the prompt: the
checkpoint is told which task it is in only by the language.

Results go under ``--out``: ``episodes/<task>.jsonl`` (the run line, then one line per episode as it ends; an
interrupted run goes on with ``--resume``, and a file written by another model or settings is refused),
``summary.json``, and the bar chart ``success.png`` (success per task with its 95 % Wilson interval, the mean over
tasks in the title). stdout shows each episode, a per-task table, the mean over tasks and the pooled success; the
last line is the summary JSON. A run on fewer tasks says it is a subset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from w2vla_sim import eval as ev
from w2vla_sim.envs import MT10_TASKS  # metaworld.env_dict.MT10_V3's keys, in its order (tested)

log = logging.getLogger("w2vla_sim.mt10")

SUITE = "mt10"


def env_names(tasks: Sequence[str] = MT10_TASKS) -> list[str]:
    """The registered env names of ``tasks`` (``metaworld/<task>``), e.g. for ``w2vla-sim record``."""
    return [f"metaworld/{t}" for t in tasks]


def parse_tasks(spec: str | None) -> list[str]:
    """``--tasks``: comma-separated MT10 indices (0-9) and/or names (``reach-v3`` or ``reach``); default all ten."""
    if not spec:
        return list(MT10_TASKS)
    out: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        if part.isdigit():
            i = int(part)
            if not 0 <= i < len(MT10_TASKS):
                raise ValueError(f"--tasks: index {i} out of range (MT10 has tasks 0-{len(MT10_TASKS) - 1})")
            name = MT10_TASKS[i]
        else:
            name = part if part.endswith("-v3") else f"{part}-v3"
            if name not in MT10_TASKS:
                raise ValueError(f"--tasks: {part!r} is not an MT10 task (expected one of {', '.join(MT10_TASKS)})")
        if name not in out:
            out.append(name)
    if not out:
        raise ValueError(f"--tasks: expected MT10 task indices or names, got {spec!r}")
    return out


def summarize(per_task: Sequence[dict[str, Any]], episodes: int) -> dict[str, Any]:
    """Pooled and mean-over-tasks success from the per-task rows."""
    k = sum(p["successes"] for p in per_task)
    n = sum(p["episodes"] for p in per_task)
    lo, hi = ev.wilson(k, n)
    full = len(per_task) == len(MT10_TASKS)
    rates = [p["success_rate"] for p in per_task]
    return {
        "suite": SUITE,
        "protocol": (
            f"MT10: all {len(MT10_TASKS)} tasks x {episodes} fresh layouts"
            if full
            else f"SUBSET of MT10: {len(per_task)} of {len(MT10_TASKS)} tasks x {episodes} fresh layouts"
        ),
        "all_tasks": full,
        "successes": k,
        "episodes": n,
        "success_rate": round(k / n, 4) if n else None,
        "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_task_success": round(sum(rates) / len(rates), 4) if rates else None,
        "tasks": list(per_task),
    }


def evaluate_mt10(
    client: Any,
    cfg: ev.EvalConfig,
    out: str | os.PathLike[str],
    tasks: Sequence[str] = MT10_TASKS,
    *,
    resume: bool = False,
    print_fn: Callable[[str], Any] | None = print,
) -> dict[str, Any]:
    """``cfg.episodes`` fresh layouts of every task in ``tasks`` through ``client`` (connected); results in ``out``.

    ``cfg.env`` and ``cfg.results`` are set per task; ``resume`` continues the files under ``out``;
    ``cfg.video`` (a path whose suffix, ``.mp4`` or ``.gif``, is kept) becomes ``out/videos/<task><suffix>``."""
    outdir = Path(out)
    if cfg.session_prefix:  # "<prefix>-<task>" per task: checked for every task before hours of the first ones
        longest = max((t.removesuffix("-v3") for t in tasks), key=len)
        room = ev.SESSION_PREFIX_MAX - 1 - len(longest)
        if len(cfg.session_prefix) > room:
            raise ValueError(
                f"--session-prefix: expected at most {room} characters with --suite mt10 (each task runs in sessions "
                f"'<prefix>-<task>-<layout>', and '{longest}' is the longest task), got {len(cfg.session_prefix)} "
                f"({cfg.session_prefix!r})"
            )
    (outdir / "episodes").mkdir(parents=True, exist_ok=True)
    if not resume:
        held = sorted(p.name for p in (outdir / "episodes").glob("*.jsonl") if p.stat().st_size)
        if held:
            raise ValueError(
                f"--out {outdir}: holds results already ({', '.join(held)}); pass --resume or another --out"
            )
    suffix = (Path(cfg.video).suffix or ".mp4") if cfg.video else None
    t0 = time.perf_counter()
    rows = []
    for i, task in enumerate(tasks):
        tcfg = dataclasses.replace(
            cfg,
            env=f"metaworld/{task}",
            results=str(outdir / "episodes" / f"{task}.jsonl"),
            resume=resume,
            video=str(outdir / "videos" / f"{task}{suffix}") if suffix else None,
            session_prefix=f"{cfg.session_prefix}-{task.removesuffix('-v3')}" if cfg.session_prefix else "",
        )
        if tcfg.video:
            Path(tcfg.video).parent.mkdir(parents=True, exist_ok=True)
        if print_fn:
            print_fn(f"w2vla-eval mt10: task {i + 1}/{len(tasks)} {task}")
        s = ev.evaluate(client, tcfg, print_fn=print_fn)
        rows.append(
            {
                "task_id": MT10_TASKS.index(task),
                "task": task,
                "successes": s["successes"],
                "episodes": s["episodes"],
                "success_rate": s["success_rate"],
                "success_ci95": s["success_ci95"],
                "mean_steps_success": s["mean_steps_success"],
                "chunk_latency_ms_p50": s["chunk_latency_ms"]["p50"],
                "starved_ticks": s["starved_ticks"],
                "episodes_resumed": s["episodes_resumed"],
            }
        )
    summary = summarize(rows, cfg.episodes)
    summary.update(
        {
            "model_id": client.metadata.model_id,
            "action_horizon": int(client.metadata.action_horizon),
            "latency": "measured" if cfg.latency_s is None else f"fixed {cfg.latency_s * 1e3:g} ms",
            "seed_offset": cfg.seed_offset,
            "max_steps": cfg.max_steps,
            "wall_s": round(time.perf_counter() - t0, 1),
        }
    )
    mean = summary["mean_task_success"] or 0.0
    summary["chart"] = str(outdir / "success.png")
    summary["chart_backend"] = ev.save_success_chart(
        [r["task"].removesuffix("-v3") for r in rows],
        [r["success_rate"] for r in rows],
        [r["success_ci95"] for r in rows],
        f"{summary['protocol']}: mean over tasks {mean:.0%}",
        outdir / "success.png",
    )
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if print_fn:
        for r in rows:
            lo, hi = r["success_ci95"]
            print_fn(
                f"  {r['task_id']} {r['task']:<24} {r['successes']:>3}/{r['episodes']:<3} = {r['success_rate']:>4.0%} "
                f"[{lo:.0%}, {hi:.0%}]"
            )
        lo, hi = summary["success_ci95"]
        print_fn(
            f"w2vla-eval: {summary['protocol']}: mean over tasks {mean:.1%}; pooled {summary['successes']}/"
            f"{summary['episodes']} (95% Wilson [{lo:.1%}, {hi:.1%}]); chart {summary['chart']}"
        )
    return summary


# ----------------------------------------------------------------------------------------------- CLI
def build_parser(prog: str = "w2vla-eval") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        allow_abbrev=False,
        description="Meta-World MT10 through a W2-VLA server: every task's success and their mean.",
    )
    p.add_argument("--suite", required=True, choices=(SUITE,))
    p.add_argument("--tasks", default=None, help="comma-separated MT10 indices or names (default: all ten)")
    p.add_argument("--out", required=True, help="results directory (episodes/<task>.jsonl, summary.json, success.png)")
    ev.add_client_arguments(p)
    ev.add_eval_arguments(p, episodes=50)
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr)
    if args.env != ev.DEFAULT_ENV:
        p.error("--env: not with --suite mt10 (the suite names its tasks; use --tasks)")
    if args.results:
        p.error("--results: not with --suite mt10 (results go to OUT/episodes/<task>.jsonl)")
    from w2vla_client import W2VLAClient, errors

    pr = None if args.quiet else (lambda s: print(s, flush=True))
    try:
        tasks = parse_tasks(args.tasks)
        resume, args.resume = args.resume, False  # per task, on the files evaluate_mt10 names
        cfg = ev.config_from_args(args)
        with W2VLAClient(args.server, args.transport, token=args.token, timeout_s=args.timeout_s) as client:
            client.connect()
            summary = evaluate_mt10(client, cfg, args.out, tasks, resume=resume, print_fn=pr)
    except (ValueError, FileNotFoundError) as e:
        print(f"w2vla-eval: {e}", file=sys.stderr)
        return 2
    except errors.W2VLAError as e:
        print(f"w2vla-eval: server error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary), flush=True)
    return 0


__all__ = ["MT10_TASKS", "SUITE", "env_names", "evaluate_mt10", "main", "parse_tasks", "summarize"]

if __name__ == "__main__":
    sys.exit(main())
