"""``w2vla-demo``: serve the bundled checkpoint and run the closed-loop evaluation through the client over gRPC.

    MUJOCO_GL=egl w2vla-demo                     # 10 fresh pick-place-v3 layouts, about 1-2 minutes on a CPU
    MUJOCO_GL=egl w2vla-demo --episodes 100      # the reported figure (docs/demo.md)

The bundled checkpoint (``w2vla_sim/assets/tiny/``, what ``w2vla-serve`` serves without ``--ckpt``) is loaded
into a real server started in this process on ``127.0.0.1`` with a free gRPC port
(:func:`w2vla_server.testing.start_server`, the production engine and gRPC transport), and
:func:`w2vla_sim.eval.evaluate` drives ``metaworld/pick-place-v3`` through ``W2VLAClient`` and the
``RealtimeController`` on the simulated clock described in :mod:`w2vla_sim.eval` (measured round trips charged
in simulated time, starvation counted). Layouts are fresh evaluation seeds (``0..``), never a demonstration's.

It prints one line per episode, then the success rate and action rate, and ends with one JSON line::

    {"success_rate": 0.9, "episodes": 10, "actions_per_s": 290.5, ...}

``--ckpt DIR`` demos another checkpoint; ``--server HOST:PORT`` uses a server that is already running instead.
``--seed N`` seeds the server's flow-matching noise and gives every episode its own session, so a run with
``--latency-ms`` repeats exactly (two checkpoints compared on the same seed see the same noise per layout and step).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

DEFAULT_EPISODES = 10
ASSETS = Path(__file__).resolve().parent / "assets"


def bundled_checkpoint(preset: str = "tiny") -> Path:
    """``w2vla_sim/assets/<preset>/`` (the folder ``w2vla-serve`` serves without ``--ckpt``), or a clear error."""
    from w2vla_server.launch import bundled_checkpoint as find

    d = find(preset)
    if d is None:
        raise FileNotFoundError(
            f"no bundled checkpoint at {ASSETS / preset} (expected config.json, "
            "model.safetensors, ...); pass --ckpt DIR"
        )
    return d


def build_parser() -> argparse.ArgumentParser:
    from w2vla_sim.eval import add_eval_arguments

    p = argparse.ArgumentParser(
        prog="w2vla-demo",
        allow_abbrev=False,  # --seed seeds the server; abbreviations of --seed-offset etc. are not accepted
        description="Serve the bundled W2-VLA checkpoint and evaluate "
        "it in closed loop on fresh Meta-World layouts over gRPC.",
    )
    p.add_argument("--ckpt", default=None, help="checkpoint folder (default: the bundled w2vla_sim/assets/tiny)")
    p.add_argument("--server", default=None, help="use this running server (HOST:PORT) instead of starting one")
    p.add_argument("--device", default="cpu", help="torch device of the in-process server (default cpu)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads of the in-process server (default 1: on a small shared CPU, more "
        "threads than free cores stall OpenMP and multiply the latency; 0 = torch's default)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=None,
        metavar="N",
        help="run the demo (its in-process server and the control loop; with --server the control loop only) at "
        "nice N (-20..19; negative raises its CPU priority above other processes and needs root, CAP_SYS_NICE or "
        "a raised RLIMIT_NICE; default: leave it)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed the in-process server's flow-matching noise (from seed, session id and step) and run each "
        "episode in its own session (--session-prefix, default w2vla-demo): with --latency-ms the whole run "
        "repeats exactly (default: fresh noise every run)",
    )
    p.add_argument(
        "--noise-scale",
        type=float,
        default=None,
        help="scale of the in-process server's initial flow noise (w2vla-serve --noise-scale; default: the "
        "checkpoint's action_head.inference_noise_scale, 0 for the bundled one)",
    )
    p.add_argument(
        "--num-steps",
        type=int,
        default=None,
        help="Euler steps of the in-process server's flow-matching head (w2vla-serve --num-steps; default: the "
        "checkpoint's action_head.num_inference_steps, 2 for the bundled one)",
    )
    add_eval_arguments(p, episodes=DEFAULT_EPISODES)
    p.add_argument("--log-level", default="WARNING")
    return p


def _with_priority(summary: dict) -> dict:
    """`summary` with this process's nice and its session group's (None: no autogroup scheduling) added."""
    from w2vla_client.tuning import autogroup_nice

    summary["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    summary["autogroup_nice"] = autogroup_nice()
    return summary


def run(args: argparse.Namespace) -> dict:
    from w2vla_client import W2VLAClient
    from w2vla_sim.eval import config_from_args, evaluate

    cfg = config_from_args(args)
    for flag, value in (("--noise-scale", args.noise_scale), ("--num-steps", args.num_steps)):
        if value is not None and args.server:
            raise ValueError(f"{flag}: sets the in-process server's; start a running one with w2vla-serve {flag}")
    if args.num_steps is not None and args.num_steps < 1:
        raise ValueError(f"--num-steps: expected >= 1, got {args.num_steps}")
    if args.seed is not None and args.server:
        raise ValueError(
            "--seed: seeds the in-process server; for a running one, start it with w2vla-serve --seed N and "
            "pass --session-prefix"
        )
    if args.nice is not None:  # before the server's and the controller's threads start: they inherit it
        from w2vla_client.tuning import set_nice

        try:
            set_nice(args.nice)
        except (ValueError, OSError) as e:  # PermissionError is an OSError
            raise ValueError(f"--{e}") from None
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, session_prefix=cfg.session_prefix or "w2vla-demo", server_seed=args.seed)
    pr = None if args.quiet else (lambda s: print(s, flush=True))
    if args.server:
        with W2VLAClient(args.server, "grpc", timeout_s=30.0) as client:
            client.connect()
            return _with_priority(evaluate(client, cfg, print_fn=pr))  # the control loop's; the server has its own
    import torch

    from w2vla_server.testing import start_server

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    ckpt = Path(args.ckpt) if args.ckpt else bundled_checkpoint()
    if pr:
        pr(
            f"w2vla-demo: serving {ckpt} over gRPC on 127.0.0.1 (device {args.device}, "
            f"{torch.get_num_threads()} torch thread(s))"
        )
    with (
        start_server(
            ckpt=ckpt,
            transports=("grpc",),
            device=args.device,
            seed=args.seed,
            noise_scale=args.noise_scale,
            num_steps=args.num_steps,
        ) as srv,
        W2VLAClient(srv.grpc_address, "grpc", timeout_s=30.0) as client,
    ):
        client.connect()
        cfg = dataclasses.replace(cfg, server_noise_scale=srv.engine.noise_scale, server_num_steps=srv.engine.num_steps)
        summary = evaluate(client, cfg, print_fn=pr)
    summary["checkpoint"] = str(ckpt)
    summary["server"] = "in-process w2vla_server (gRPC, 127.0.0.1)"
    summary["server_threads"] = torch.get_num_threads()
    summary["server_seed"] = args.seed
    summary["noise_scale"] = cfg.server_noise_scale
    summary["num_steps"] = cfg.server_num_steps
    summary["session_prefix"] = cfg.session_prefix or None
    return _with_priority(summary)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=str(args.log_level).upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        summary = run(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"w2vla-demo: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        lo, hi = summary["success_ci95"]
        print(
            f"success rate {summary['success_rate']:.0%} ({summary['successes']}/{summary['episodes']} fresh "
            f"layouts, 95% CI {lo:.0%}-{hi:.0%}); action rate {summary['actions_per_s']} actions/s "
            f"(chunk of {summary['action_horizon']} per {summary['chunk_latency_ms']['p50']} ms round trip), "
            f"control {summary['control_hz']:g} Hz, starved {summary['starved_ticks']} ticks",
            flush=True,
        )
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
