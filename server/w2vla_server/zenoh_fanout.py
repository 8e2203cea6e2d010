"""Zenoh fan-out: several w2vla servers behind one Zenoh router; a robot picks a server by its metadata.

    # 1. the router (zenohd is not on PyPI: a Python zenoh session in "router" mode is the same router runtime)
    python -m w2vla_server.zenoh_fanout router --listen tcp/127.0.0.1:7447
    # 2. each GPU box: a server connected to the router, under its own key prefix, announced in the directory
    python -m w2vla_server.zenoh_fanout serve --router tcp/127.0.0.1:7447 --name gpu0 --ckpt /ckpt/a --no-grpc --no-http
    python -m w2vla_server.zenoh_fanout serve --router tcp/127.0.0.1:7447 --name gpu1 --ckpt /ckpt/b --no-grpc --no-http
    # 3. look at the fleet, then a robot picks one (Python below)
    python -m w2vla_server.zenoh_fanout list --router tcp/127.0.0.1:7447

    from w2vla_server.zenoh_fanout import connect
    client = connect(["tcp/127.0.0.1:7447"], model_id="w2vla-libero")   # a W2VLAClient on the chosen server
    chunk = client.act(obs)

Key expressions (fleet root `w2vla` by default, `--fleet`):

| key | who | what |
|---|---|---|
| `<fleet>/servers/<name>/{act,metadata,sessions/*,health,metrics}` | each server (`zenoh_service`) | the usual queryables, prefix `<fleet>/servers/<name>` |
| `<fleet>/directory/<name>` | each server (`announce`) | queryable: its Metadata (protobuf payload) + a JSON attachment `{name, prefix, sessions, max_sessions, ready}`; plus a liveliness token on the same key |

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
zenoh clients that open no port (reference/transport.md §5.4). Loopback in the examples and tests.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from w2vla_client import codec
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.types import Metadata

try:
    import zenoh
except ImportError as _e:  # pragma: no cover - depends on the install
    raise ImportError("the Zenoh fan-out needs eclipse-zenoh: pip install eclipse-zenoh==1.10.2") from _e

from .zenoh_service import resolve_endpoints, zenoh_config

log = logging.getLogger("w2vla_server.zenoh_fanout")

DEFAULT_FLEET = "w2vla"


def _check_key(name: str, value: str) -> str:
    value = value.strip("/")
    if not value or any(c in value for c in "*$?#"):
        raise ValueError(f"{name}: expected a concrete key expression such as 'w2vla' or 'gpu0', got {value!r}")
    return value


def server_prefix(fleet: str, name: str) -> str:
    """Key prefix of server `name`'s queryables: `<fleet>/servers/<name>`."""
    return f"{_check_key('fleet', fleet)}/servers/{_check_key('name', name)}"


def directory_key(fleet: str, name: str = "*") -> str:
    return f"{_check_key('fleet', fleet)}/directory/{name if name == '*' else _check_key('name', name)}"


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

    def __init__(self, engine: Any, router: Sequence[str], fleet: str, name: str, prefix: str | None = None,
                 session: Any = None) -> None:
        self.engine = engine
        self.name = _check_key("name", name)
        self.fleet = _check_key("fleet", fleet)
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
        sessions = getattr(e, "sessions", None)
        md = e.metadata
        return {"name": self.name, "prefix": self.prefix, "ready": bool(e.ready),
                "sessions": len(sessions) if sessions is not None else -1,
                "max_sessions": int(getattr(md, "max_sessions", 0) or 0)}

    def _on_query(self, query: Any) -> None:
        with query:  # finalizes the reply right away (reference/transport.md §1, item 4)
            try:
                query.reply(self.key, self._metadata,
                            encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("w2vla.v1.Metadata"),
                            attachment=json.dumps(self.info()).encode())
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


def announce(engine: Any, router: Sequence[str], name: str, fleet: str = DEFAULT_FLEET,
             prefix: str | None = None) -> Announcement:
    """Put a running server (its engine serves Zenoh under `prefix`, default `<fleet>/servers/<name>`) into the
    fleet directory reachable through `router`."""
    return Announcement(engine, router, fleet, name, prefix)


# ----------------------------------------------------------------------------------------------- robots
@dataclass(frozen=True)
class ServerEntry:
    """One server of the fleet, as its directory entry describes it."""

    name: str
    prefix: str
    metadata: Metadata
    sessions: int
    max_sessions: int
    ready: bool

    @property
    def load(self) -> float:
        """Live sessions over the cap (0 when unknown)."""
        return self.sessions / self.max_sessions if self.max_sessions > 0 and self.sessions >= 0 else 0.0


def _robot_config(router: Sequence[str]) -> Any:
    c = zenoh_config("client", [], list(router))
    return c


def discover(router: Sequence[str], fleet: str = DEFAULT_FLEET, timeout_s: float = 2.0,
             session: Any = None) -> list[ServerEntry]:
    """Every server that answers `<fleet>/directory/*` within `timeout_s` (sorted by name)."""
    own = session is None
    s = session if session is not None else zenoh.open(_robot_config(router))
    out: dict[str, ServerEntry] = {}
    try:
        replies = s.get(directory_key(fleet), timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            try:
                info = json.loads(ok.attachment.to_bytes()) if ok.attachment is not None else {}
                md = codec.decode_metadata(pb.Metadata.FromString(ok.payload.to_bytes()))
            except Exception:
                log.warning("skipping a malformed directory entry on %s", ok.key_expr, exc_info=True)
                continue
            name = str(info.get("name") or str(ok.key_expr).rsplit("/", 1)[-1])
            out[name] = ServerEntry(name=name, prefix=str(info.get("prefix") or server_prefix(fleet, name)),
                                    metadata=md, sessions=int(info.get("sessions", -1)),
                                    max_sessions=int(info.get("max_sessions", 0)), ready=bool(info.get("ready")))
    finally:
        if own:
            s.close()
    return [out[k] for k in sorted(out)]


def pick(entries: Sequence[ServerEntry], *, model_id: str | None = None, action_dim: int | None = None,
         views: Iterable[str] | None = None, require_ready: bool = True) -> ServerEntry:
    """The least loaded entry whose metadata matches (`model_id`, `action_dim`, required `views` served);
    ValueError naming what was asked and what the fleet has when none does."""
    want_views = set(views or ())
    ok = [e for e in entries
          if (model_id is None or e.metadata.model_id == model_id)
          and (action_dim is None or e.metadata.action_dim == action_dim)
          and want_views <= set(e.metadata.required_views)
          and (e.ready or not require_ready)]
    if not ok:
        have = [(e.name, e.metadata.model_id, e.metadata.action_dim, "ready" if e.ready else "not ready")
                for e in entries]
        raise ValueError(f"fleet: expected a server with model_id={model_id!r} action_dim={action_dim!r} "
                         f"views={sorted(want_views)}{' (ready)' if require_ready else ''}, got {have or 'none'}")
    return min(ok, key=lambda e: (e.load, e.sessions, e.name))


def connect(router: Sequence[str], fleet: str = DEFAULT_FLEET, *, timeout_s: float = 10.0,
            discover_timeout_s: float = 2.0, model_id: str | None = None, action_dim: int | None = None,
            views: Iterable[str] | None = None, **client_kwargs: Any) -> Any:
    """Discover, pick (see `pick`), and return a `W2VLAClient` on that server through the router
    (`client.fleet_entry` is the chosen `ServerEntry`)."""
    from w2vla_client import W2VLAClient

    entry = pick(discover(router, fleet, discover_timeout_s), model_id=model_id, action_dim=action_dim, views=views)
    client = W2VLAClient(router[0], transport="zenoh", zenoh_prefix=entry.prefix, zenoh_connect=list(router),
                         timeout_s=timeout_s, **client_kwargs)
    client.fleet_entry = entry
    log.info("robot picked %s (%s, %d sessions)", entry.name, entry.metadata.model_id, entry.sessions)
    return client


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
        print(f"{e.name:12} {e.prefix:32} {md.model_id:24} {md.action_dim:3d} {md.action_horizon:3d} "
              f"{e.sessions:4d}/{e.max_sessions:<4d} {'yes' if e.ready else 'no'}")
    print(json.dumps({"servers": [{"name": e.name, "prefix": e.prefix, "model_id": e.metadata.model_id,
                                   "sessions": e.sessions, "ready": e.ready} for e in entries]}))
    return 0 if entries else 1


def _cmd_serve(a: argparse.Namespace, rest: list[str]) -> int:
    """A w2vla-serve with Zenoh on, connected to the router under `<fleet>/servers/<name>`, announced."""
    from dataclasses import replace

    from w2vla_server.cli import build_parser, config_from_args, load_model, start_transports, stop_transports
    from w2vla_server.engine import Engine

    sa = build_parser().parse_args(rest)
    logging.basicConfig(level=sa.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = config_from_args(sa)
    prefix = server_prefix(a.fleet, a.name)
    cfg = replace(cfg, zenoh=True, zenoh_prefix=prefix, zenoh_connect=tuple(a.router) + cfg.zenoh_connect,
                  zenoh_listen=cfg.zenoh_listen or ("tcp/127.0.0.1:0",))
    model, source = load_model(sa.ckpt, sa.preset, seed=0 if sa.seed is None else sa.seed)
    engine = Engine(model, cfg).start(wait=True)
    handles = start_transports(engine, cfg)
    ann = announce(engine, a.router, a.name, a.fleet, prefix)
    print(f"{a.name}: {source} under {prefix}/* via {', '.join(a.router)}", flush=True)
    try:
        _wait_for_signal()
    finally:
        ann.close()
        engine.close(cfg.drain_timeout_s)
        stop_transports(handles, 2.0)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m w2vla_server.zenoh_fanout", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("router", help="run a Zenoh router")
    r.add_argument("--listen", action="append", default=[], help="endpoint, repeatable (tcp/127.0.0.1:7447)")
    r.add_argument("--connect", action="append", default=[], help="another router to connect to, repeatable")
    for name, help_ in (("list", "print the fleet directory"),
                        ("serve", "run an announced server; other flags are w2vla-serve's")):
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


__all__ = ["Announcement", "ServerEntry", "ZenohRouter", "announce", "connect", "directory_key", "discover",
           "main", "pick", "server_prefix", "start_router"]

if __name__ == "__main__":
    sys.exit(main())
