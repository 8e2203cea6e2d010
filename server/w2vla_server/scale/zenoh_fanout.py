"""Zenoh fan-out: several w2vla servers behind one Zenoh router; a robot picks a server by its metadata.

    # 1. the router (zenohd is not on PyPI: a Python zenoh session in "router" mode is the same router runtime)
    python -m w2vla_server.scale.zenoh_fanout router --listen tcp/127.0.0.1:7447
    # 2. each GPU box: a server connected to the router, under its own key prefix, announced in the directory
    python -m w2vla_server.scale.zenoh_fanout serve --router tcp/127.0.0.1:7447 --name gpu0 --ckpt /ckpt/a --no-grpc --no-http
    python -m w2vla_server.scale.zenoh_fanout serve --router tcp/127.0.0.1:7447 --name gpu1 --ckpt /ckpt/b --no-grpc --no-http
    # 3. look at the fleet, then a robot picks one (Python below)
    python -m w2vla_server.scale.zenoh_fanout list --router tcp/127.0.0.1:7447

    from w2vla_client.discovery import connect   # robots: w2vla_client.discovery (no server install)
    client = connect(["tcp/127.0.0.1:7447"], model_id="w2vla-libero")   # a W2VLAClient on the chosen server
    chunk = client.act(obs)

Key expressions (fleet root `w2vla` by default, `--fleet`):

| key | who | what |
|---|---|---|
| `<fleet>/servers/<name>/{act,metadata,sessions/*,health,metrics}` | each server | the usual queryables |
| `<fleet>/directory/<name>` | `announce` | Metadata (protobuf) + JSON `{name, prefix, sessions, max_sessions, ready}` |

Each directory key also carries a liveliness token.

A robot queries `<fleet>/directory/*` once (`discover`), filters the entries by metadata (`model_id`, action dim,
views) and takes the least loaded one (live sessions / cap), then talks to `<fleet>/servers/<name>/...` through the
router with the ordinary `W2VLAClient(transport="zenoh")`. Sessions are per server (each keeps its robots' wrist
history), so a robot stays on the server it picked; if that server goes away its queries get "no server on the
key" (`ServerUnavailableError`) and the robot picks again (a fresh session: the history restarts). Distinct
prefixes keep every act query on exactly one server; the router only forwards, it balances nothing.

The directory key is outside the servers' prefixes on purpose: `zenoh_service` answers every key under its prefix
and rejects wildcard queries there, so a fleet-wide `*` query must not land on those queryables.

Network: everything has explicit endpoints, multicast and gossip scouting off (`zenoh_service.zenoh_config`);
servers connect to the router as peers with no listener of their own unless given `--zenoh-listen`, robots are
zenoh clients that open no port (Zenoh's `DEFAULT_CONFIG.json5` gives listen endpoints to routers and peers only).
Loopback in the examples and tests.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Iterable, Sequence
from typing import Any

from w2vla_client import codec
from w2vla_client.discovery import DEFAULT_FLEET, check_key, directory_key, discover, server_prefix

try:
    import zenoh
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the Zenoh fan-out needs eclipse-zenoh: pip install 'w2vla[zenoh]'") from _e

from w2vla_server.engine.api import EngineAPI
from w2vla_server.transports.zenoh_service import resolve_endpoints, zenoh_config

log = logging.getLogger("w2vla_server.scale.zenoh_fanout")


# ----------------------------------------------------------------------------------------------- the router
class ZenohRouter:
    """A zenoh session in router mode listening on `endpoints`: `.endpoints`, `.close()`."""

    def __init__(self, listen: Iterable[str] = ("tcp/127.0.0.1:0",), connect: Iterable[str] = ()) -> None:
        self.endpoints = resolve_endpoints(listen)
        self.session = zenoh.open(zenoh_config("router", self.endpoints, list(connect), multicast_scouting=False))
        log.info("zenoh router listening on %s", ", ".join(self.endpoints))

    @property
    def endpoint(self) -> str:
        return self.endpoints[0]

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # pragma: no cover
            log.debug("router close failed", exc_info=True)

    def __enter__(self):  # -> ZenohRouter
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_router(listen: Iterable[str] = ("tcp/127.0.0.1:0",), connect: Iterable[str] = ()) -> ZenohRouter:
    """Start a Zenoh router in this process (`tcp/127.0.0.1:0` picks a free port; see `.endpoint`)."""
    return ZenohRouter(listen, connect)


# ----------------------------------------------------------------------------------------------- servers
class Announcement:
    """A server's directory entry: a queryable + liveliness token on `<fleet>/directory/<name>` (`.close()`)."""

    def __init__(
        self,
        engine: EngineAPI,
        router: Sequence[str],
        fleet: str,
        name: str,
        prefix: str | None = None,
        session: Any = None,
    ) -> None:
        self.engine = engine
        self.name = check_key("name", name)
        self.fleet = check_key("fleet", fleet)
        self.prefix = prefix or server_prefix(fleet, name)
        self.key = directory_key(fleet, name)
        self._own = session is None
        self.session = session if session is not None else zenoh.open(zenoh_config("peer", [], list(router)))
        self._metadata = codec.encode_metadata(engine.metadata).SerializeToString()
        self._queryable = self.session.declare_queryable(self.key, self._on_query)
        self._token = self.session.liveliness().declare_token(self.key)
        log.info("announced %s (prefix %s) on %s", self.name, self.prefix, self.key)

    def info(self) -> dict:
        e = self.engine
        md = e.metadata
        return {
            "name": self.name,
            "prefix": self.prefix,
            "ready": bool(e.ready),
            "sessions": e.live_sessions,
            "max_sessions": int(getattr(md, "max_sessions", 0) or 0),
        }

    def _on_query(self, query: Any) -> None:
        with query:  # finalizes the reply right away (zenoh-python `Query.drop`)
            try:
                query.reply(
                    self.key,
                    self._metadata,
                    encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("w2vla.v1.Metadata"),
                    attachment=json.dumps(self.info()).encode(),
                )
            except Exception:
                log.warning("directory reply for %s failed", self.name, exc_info=True)

    def close(self) -> None:
        for obj in (self._token, self._queryable):
            try:
                obj.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        if self._own:
            try:
                self.session.close()
            except Exception:
                log.debug("close failed", exc_info=True)

    def __enter__(self):  # -> Announcement
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def announce(
    engine: EngineAPI, router: Sequence[str], name: str, fleet: str = DEFAULT_FLEET, prefix: str | None = None
) -> Announcement:
    """Put a running server (its engine serves Zenoh under `prefix`, default `<fleet>/servers/<name>`) into the
    fleet directory reachable through `router`."""
    return Announcement(engine, router, fleet, name, prefix)


# ----------------------------------------------------------------------------------------------- command line
def _wait_for_signal() -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass


def _cmd_router(a: argparse.Namespace) -> int:
    with start_router(a.listen or ["tcp/127.0.0.1:7447"], a.connect) as r:
        print(f"zenoh router on {', '.join(r.endpoints)}", flush=True)
        _wait_for_signal()
    return 0


def _cmd_list(a: argparse.Namespace) -> int:
    entries = discover(a.router, a.fleet, a.timeout_s)
    print(f"{'name':12} {'prefix':32} {'model_id':24} {'A':>3} {'H':>3} {'sessions':>9} ready")
    for e in entries:
        md = e.metadata
        print(
            f"{e.name:12} {e.prefix:32} {md.model_id:24} {md.action_dim:3d} {md.action_horizon:3d} "
            f"{e.sessions:4d}/{e.max_sessions:<4d} {'yes' if e.ready else 'no'}"
        )
    print(
        json.dumps(
            {
                "servers": [
                    {
                        "name": e.name,
                        "prefix": e.prefix,
                        "model_id": e.metadata.model_id,
                        "sessions": e.sessions,
                        "ready": e.ready,
                    }
                    for e in entries
                ]
            }
        )
    )
    return 0 if entries else 1


def _cmd_serve(a: argparse.Namespace, rest: list[str]) -> int:
    """A w2vla-serve with Zenoh on, connected to the router under `<fleet>/servers/<name>`, announced."""
    from dataclasses import replace

    from w2vla_server.args import build_parser, config_from_args
    from w2vla_server.engine import Engine
    from w2vla_server.launch import (
        load_model_from_args,
        preflight_error,
        start_transports_or_report,
        stop_transports,
        tune_process,
    )

    sa = build_parser().parse_args(rest)
    logging.basicConfig(level=sa.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if sa.ray:
        print("zenoh_fanout serve: --ray is not supported here (one engine per announced server)", file=sys.stderr)
        return 2
    try:
        cfg = config_from_args(sa)
    except ValueError as e:
        print(f"zenoh_fanout serve: {e}", file=sys.stderr)
        return 2
    prefix = server_prefix(a.fleet, a.name)
    cfg = replace(
        cfg,
        zenoh=True,
        zenoh_prefix=prefix,
        zenoh_connect=tuple(a.router) + cfg.zenoh_connect,
        zenoh_listen=cfg.zenoh_listen or ("tcp/127.0.0.1:0",),
    )
    err = preflight_error(cfg)
    if err:
        print(f"zenoh_fanout serve: {err}", file=sys.stderr)
        return 2
    err = tune_process(sa)
    if err:
        print(f"zenoh_fanout serve: {err}", file=sys.stderr)
        return 2
    try:
        model, source = load_model_from_args(sa, cfg)
        engine = Engine(model, cfg)
    except (OSError, ValueError) as e:
        print(f"zenoh_fanout serve: {e}", file=sys.stderr)
        return 2
    engine.start(wait=True)
    if engine.state == "failed":  # as w2vla-serve: never announce a server that cannot answer
        engine.close(timeout=0)
        print("zenoh_fanout serve: the engine's warm-up failed (see the log)", file=sys.stderr)
        return 1
    handles = start_transports_or_report(engine, cfg, "zenoh_fanout serve")
    if handles is None:
        return 2
    ann = None
    try:
        ann = announce(engine, a.router, a.name, a.fleet, prefix)
        print(f"{a.name}: {source} under {prefix}/* via {', '.join(a.router)}", flush=True)
        _wait_for_signal()
    finally:
        if ann is not None:
            ann.close()
        engine.close(cfg.drain_timeout_s)
        stop_transports(handles, 2.0)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m w2vla_server.scale.zenoh_fanout",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("router", help="run a Zenoh router")
    r.add_argument("--listen", action="append", default=[], help="endpoint, repeatable (tcp/127.0.0.1:7447)")
    r.add_argument("--connect", action="append", default=[], help="another router to connect to, repeatable")
    for name, help_ in (
        ("list", "print the fleet directory"),
        ("serve", "run an announced server; other flags are w2vla-serve's"),
    ):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--router", action="append", required=True, help="router endpoint, repeatable")
        p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet key root (default w2vla)")
        if name == "list":
            p.add_argument("--timeout-s", type=float, default=2.0)
        else:
            p.add_argument("--name", required=True, help="this server's name in the fleet (a key chunk)")
    a, rest = ap.parse_known_args(argv)
    if rest and a.cmd != "serve":
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    if a.cmd == "router":
        logging.basicConfig(level="INFO")
        return _cmd_router(a)
    if a.cmd == "list":
        return _cmd_list(a)
    return _cmd_serve(a, rest)


__all__ = ["Announcement", "ZenohRouter", "announce", "main", "start_router"]

if __name__ == "__main__":
    sys.exit(main())
