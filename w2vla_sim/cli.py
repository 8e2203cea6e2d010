"""``w2vla-sim``: simulator tools. Subcommands ``record`` (expert demonstrations -> LeRobot dataset), ``expert``
(the scripted expert's own success rate, one JSON line per env) and ``list``.

    MUJOCO_GL=egl w2vla-sim record --env metaworld/pick-place-v3 --episodes 50 --out data/mw-pick-place \
        --size 128 --seed 0 --workers 2
    MUJOCO_GL=egl w2vla-sim record --env libero/libero_object/1 --env libero/libero_object/6 --episodes 20 \
        --out data/libero-object-2 --size 128           # two LIBERO tasks, 20 episodes each, one dataset
    MUJOCO_GL=egl w2vla-sim expert --env libero/libero_object/1 --env libero/libero_object/6 --episodes 30
    MUJOCO_GL=egl w2vla-sim record --env mt10 --episodes 50 --size 64 --out data/mt10   # Meta-World MT10's 10 tasks
    w2vla-sim list

``record`` shows a progress bar per episode on stderr and prints one JSON object as its last stdout line::

    {"episodes": 50, "successes": 50, "attempts": 50, "success_rate": 1.0, "frames": 2900, "seconds": 48.1, ...}

It exits 1 if fewer than ``--episodes`` successful episodes (per env) could be recorded within ``--max-attempts``.
``--resume`` continues an interrupted recording from ``OUT.partial/`` (`w2vla_sim.record`).

``eval_main`` is the ``w2vla-eval`` entry point: `w2vla_sim.eval`; `w2vla_sim.mt10` with ``--suite mt10``;
`w2vla_sim.libero_eval` with a LIBERO ``--suite``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")


def _parser() -> argparse.ArgumentParser:
    from w2vla_sim.envs import DEFAULT_ENV
    from w2vla_sim.record import DEFAULT_SIZE, DEFAULT_TAIL

    p = argparse.ArgumentParser(prog="w2vla-sim", description="W2-VLA simulator tools (Meta-World, gym-aloha, LIBERO).")
    p.add_argument("--log-level", default="WARNING", help="logging level (DEBUG, INFO, WARNING, ...)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("record", help="record scripted-expert demonstrations on train layouts as a LeRobot dataset")
    r.add_argument(
        "--env",
        action="append",
        default=None,
        help=f"registry name (default {DEFAULT_ENV}; see `w2vla-sim list`); repeat to record several envs with the "
        "same views, state and action (e.g. LIBERO tasks of one suite) into one dataset; mt10 = the ten MT10 envs",
    )
    r.add_argument("--episodes", type=int, required=True, help="successful episodes to write (per env)")
    r.add_argument("--out", required=True, help="dataset root folder (must not exist or be empty)")
    r.add_argument("--size", type=int, default=DEFAULT_SIZE, help=f"square image side in px (default {DEFAULT_SIZE})")
    r.add_argument(
        "--seed", type=int, default=0, help="first train layout index: layout seeds are 1000 + SEED + i (default 0)"
    )
    r.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    r.add_argument(
        "--tail", type=int, default=DEFAULT_TAIL, help=f"steps kept after the first success (default {DEFAULT_TAIL})"
    )
    r.add_argument("--max-attempts", type=int, default=None, help="layouts to try at most (default 2 * episodes + 10)")
    r.add_argument(
        "--exec-delay-max",
        type=int,
        default=0,
        metavar="D",
        help="execute the expert's action of d ~ U{0..D} env ticks earlier (per episode; rates held at 0 for the first "
        "d ticks) while recording its action for the state: demonstrations of recovering from late execution "
        "(default 0; not for gym-aloha, whose expert replays a plan)",
    )
    r.add_argument(
        "--exec-noise",
        type=float,
        default=0.0,
        metavar="S",
        help="Gaussian noise of std S on the executed dx, dy, dz (the recorded action stays clean; default 0)",
    )
    r.add_argument(
        "--overwrite",
        action="store_true",
        help="delete a non-empty --out (and an interrupted run's OUT.partial/) first",
    )
    r.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted recording of the same request: the rollouts kept in OUT.partial/ are replayed, "
        "not simulated again (--episodes, --workers, --max-attempts may change)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    x = sub.add_parser("expert", help="the scripted expert's own success rate on train layouts (nothing rendered)")
    x.add_argument(
        "--env",
        action="append",
        required=True,
        help="registry name (repeat for several envs; mt10 = the ten MT10 envs)",
    )
    x.add_argument("--episodes", type=int, required=True, help="train layouts per env")
    x.add_argument("--seed", type=int, default=0, help="first train layout index (default 0)")

    sub.add_parser("list", help="list registered environment names")
    return p


def _expand(envs: list[str] | None) -> list[str] | None:
    """``mt10`` stands for Meta-World's ten MT10 envs (`w2vla_sim.mt10.MT10_TASKS`), in their order."""
    if envs is None:
        return None
    from w2vla_sim.mt10 import SUITE, env_names

    out: list[str] = []
    for e in envs:
        out += env_names() if e == SUITE else [e]
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command in ("record", "expert"):
        args.env = _expand(args.env)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command == "list":
        from w2vla_sim.envs import list_envs

        for name in list_envs():
            print(name)
        return 0
    if args.command == "expert":
        from w2vla_sim.eval import wilson
        from w2vla_sim.record import measure_expert

        for name in args.env:
            try:
                row = measure_expert(name, args.episodes, seed=args.seed)
            except (ValueError, RuntimeError) as e:
                print(f"w2vla-sim expert: error: {e}", file=sys.stderr)
                return 2
            row["wilson95"] = [round(v, 4) for v in wilson(row["successes"], row["episodes"])]
            print(json.dumps(row), flush=True)
        return 0
    if args.command == "record":
        from w2vla_sim.envs import DEFAULT_ENV
        from w2vla_sim.record import Perturbation, record

        try:
            envs = args.env or [DEFAULT_ENV]
            perturbation = Perturbation(args.exec_delay_max, args.exec_noise)
            summary = record(
                envs[0] if len(envs) == 1 else envs,
                args.episodes,
                args.out,
                size=args.size,
                seed=args.seed,
                workers=args.workers,
                tail=args.tail,
                max_attempts=args.max_attempts,
                overwrite=args.overwrite,
                progress=not args.no_progress,
                perturbation=perturbation,
                resume=args.resume,
            )
        except (ValueError, FileExistsError, RuntimeError) as e:
            print(f"w2vla-sim record: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(summary))
        return 0 if summary["episodes"] >= args.episodes * len(envs) else 1
    raise AssertionError(args.command)  # pragma: no cover - argparse enforces the choices


def eval_main(argv: list[str] | None = None) -> int:
    """``w2vla-eval``: Meta-World / gym-aloha closed-loop evaluation (`w2vla_sim.eval`), Meta-World MT10 with
    ``--suite mt10`` (`w2vla_sim.mt10`), or LIBERO's official protocol (`w2vla_sim.libero_eval`) with another
    ``--suite``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a == "--suite" or a.startswith("--suite=") for a in argv):
        from w2vla_sim.mt10 import SUITE

        if SUITE in argv or f"--suite={SUITE}" in argv:
            from w2vla_sim.mt10 import main as mt10_main

            return mt10_main(argv)
        from w2vla_sim.libero_eval import main as libero_main

        return libero_main(argv)
    from w2vla_sim.eval import main as eval_main_

    return eval_main_(argv)


if __name__ == "__main__":
    sys.exit(main())
