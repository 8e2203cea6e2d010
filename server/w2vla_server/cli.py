"""`w2vla-serve`'s entry point: parse the flags (`args`), load the model and start the transports (`launch`),
serve until SIGTERM or SIGINT, then drain. `w2vla-serve --help` prints the usage."""

from __future__ import annotations

import logging
import signal
import sys
import threading

from w2vla_server.args import build_parser, config_from_args
from w2vla_server.launch import (
    load_model_from_args,
    preflight_error,
    random_weights_refusal,
    start_transports_or_report,
    stop_transports,
    tune_process,
)

log = logging.getLogger("w2vla_server")


# ----------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        print(f"w2vla-serve: {e}", file=sys.stderr)
        return 2
    if not cfg.enabled_transports():
        print("w2vla-serve: every transport is switched off; nothing to serve", file=sys.stderr)
        return 2
    err = preflight_error(cfg)  # before the model loads: a missing extra or a mistyped --tls-key costs no waiting
    if err:
        print(f"w2vla-serve: {err}", file=sys.stderr)
        return 2
    err = tune_process(args)  # before any thread starts (torch's, the transports'): they inherit the priority
    if err:
        print(f"w2vla-serve: {err}", file=sys.stderr)
        return 2
    if args.ray:  # the replicas load the model: refuse random weights here (the other path: load_model_from_args)
        try:
            refusal = random_weights_refusal(args.ckpt, args.preset, args.allow_random_init)
        except ValueError as e:  # an unknown preset
            refusal = str(e)
        if refusal:
            print(f"w2vla-serve: {refusal}", file=sys.stderr)
            return 2
        try:
            from w2vla_server.scale.ray_serve import serve_from_cli
        except ImportError as e:
            print(f"w2vla-serve --ray: {e}", file=sys.stderr)
            return 2
        return serve_from_cli(args, cfg)
    from w2vla_server.engine import Engine, describe

    try:  # the random-weights refusal comes first, before any weights are read
        model, source = load_model_from_args(args, cfg)
        engine = Engine(model, cfg)
    except (OSError, ValueError) as e:
        print(f"w2vla-serve: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if not stop.is_set():
            log.info("%s received: draining", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info("serving %s from %s on %s", describe(engine), source, cfg.device)
    engine.start(wait=False)
    handles = start_transports_or_report(engine, cfg, "w2vla-serve")
    if handles is None:
        return 2
    while not stop.is_set() and engine.state == "warming":
        engine.wait_ready(0.2)
    if engine.state == "failed":
        log.error("warm-up failed; shutting down")
        stop_transports(handles, 1.0)
        engine.close(timeout=0)
        return 1
    if engine.ready:
        log.info("ready (%s)", "no warm-up" if engine.warmup_s is None else f"warm-up {engine.warmup_s:.2f} s")
    while not stop.wait(0.5):
        pass
    engine.close(cfg.drain_timeout_s)  # refuses new requests, finishes in-flight ones
    stop_transports(handles, 2.0)
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
