"""Start what `w2vla-serve` serves: load the model (a checkpoint, an official run directory, the bundled checkpoint
or random weights) and start or stop the transports `ServerConfig` switches on.

Each transport module is imported only when it is switched on; a missing module or dependency raises
`TransportError` with the pip command that installs it. Used by `cli`, `scale.ray_serve` and `scale.zenoh_fanout`.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import logging
from pathlib import Path
from typing import Any

from w2vla_server.config import ServerConfig
from w2vla_server.engine.api import EngineAPI

log = logging.getLogger("w2vla_server")

# transport -> (module, function, the install that brings its dependencies: the base install serves gRPC)
TRANSPORTS: dict[str, tuple[str, str, str]] = {
    "grpc": ("w2vla_server.transports.grpc_service", "serve_grpc", "pip install w2vla"),
    "http": ("w2vla_server.transports.http_app", "serve_http", "pip install 'w2vla[http]'"),
    "zenoh": ("w2vla_server.transports.zenoh_service", "serve_zenoh", "pip install 'w2vla[zenoh]'"),
    "openpi": ("w2vla_server.transports.openpi_ws", "serve_openpi", "pip install 'w2vla[websockets]'"),
    "starvla": ("w2vla_server.transports.starvla_ws", "serve_starvla", "pip install 'w2vla[websockets]'"),
}
# the third-party modules each transport imports (checked without importing them: `missing_dependency`)
REQUIRES = {
    "grpc": ("grpc", "grpc_health", "grpc_reflection", "google.protobuf"),
    "http": ("fastapi", "uvicorn", "fastapi_offline"),
    "zenoh": ("zenoh",),
    "openpi": ("websockets", "msgpack"),
    "starvla": ("websockets", "msgpack"),
}
FLAGS = {
    "grpc": "--grpc-port",
    "http": "--http-port",
    "zenoh": "--zenoh",
    "openpi": "--openpi-port",
    "starvla": "--starvla-port",
}


class TransportError(RuntimeError):
    """A transport could not be started (missing module or dependency, port in use)."""


# ----------------------------------------------------------------------------------------------- transports
def missing_dependency(name: str) -> str | None:
    """The first module transport `name` needs that is not installed (None when all are)."""
    for mod in REQUIRES[name]:
        try:
            if importlib.util.find_spec(mod) is None:
                return mod
        except ModuleNotFoundError:  # a parent package is missing
            return mod
    return None


def dependency_error(name: str) -> str | None:
    """The one-line message for transport `name` when a package it needs is missing (None when all are there)."""
    missing = missing_dependency(name)
    if missing is None:
        return None
    return f"{FLAGS[name]} needs the Python package {missing!r}, which is not installed: {TRANSPORTS[name][2]}"


def _import(name: str) -> Any:
    module, func, hint = TRANSPORTS[name]
    err = dependency_error(name)
    if err:
        raise TransportError(err)
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise TransportError(f"{FLAGS[name]}: cannot import {module} ({e}); {hint}") from None
    fn = getattr(mod, func, None) or getattr(mod, "serve", None)
    if fn is None:
        raise TransportError(f"{FLAGS[name]}: {module} has no {func}(engine, ...) function")
    return fn


def _call(fn: Any, engine: Any, cfg: ServerConfig, kwargs: dict[str, Any]) -> Any:
    """Call `fn(engine, ...)` with the keyword arguments its signature accepts (or `cfg=` if it takes one)."""
    params = inspect.signature(fn).parameters
    if "cfg" in params or "config" in params:
        return fn(engine, **{("cfg" if "cfg" in params else "config"): cfg})
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return fn(engine, **kwargs)
    return fn(engine, **{k: v for k, v in kwargs.items() if k in params})


def tls_files(cfg: ServerConfig) -> Any:
    """`edge.TLSFiles` of `--tls-cert/--tls-key`, or None (plain TCP)."""
    if cfg.tls_cert is None or cfg.tls_key is None:
        return None
    from w2vla_server.transports.edge import TLSFiles

    return TLSFiles(cfg.tls_cert, cfg.tls_key)


def transport_kwargs(name: str, cfg: ServerConfig) -> dict[str, Any]:
    """The keyword arguments each `serve_*` function gets from the config."""
    common: dict[str, Any] = {"host": cfg.host, "token": cfg.token}
    if name in ("grpc", "http", "openpi", "starvla"):
        common["tls"] = tls_files(cfg)
    if name == "grpc":
        return {
            **common,
            "port": cfg.grpc_port,
            "max_message_bytes": cfg.max_message_bytes,
            "max_workers": cfg.grpc_max_workers,
            "reflection": cfg.grpc_reflection,
            "max_control_calls": cfg.grpc_max_control_calls,
            "max_calls_per_peer": cfg.grpc_max_calls_per_peer,
            "max_streams_per_peer": cfg.grpc_max_streams_per_peer,
            "message_timeout_s": cfg.grpc_message_timeout_s,
            "idle_timeout_s": cfg.grpc_idle_timeout_s,
        }
    if name == "http":
        return {
            **common,
            "port": cfg.http_port,
            "max_message_bytes": cfg.max_message_bytes,
            "header_timeout_s": cfg.http_header_timeout_s or None,
            "body_timeout_s": cfg.http_body_timeout_s or None,
            "json_workers": cfg.http_json_workers,
            "max_connections": cfg.http_max_connections,
            "max_connections_per_client": cfg.http_max_connections_per_client,
            "client_errors_per_s": cfg.http_client_errors_per_s,
        }
    if name == "zenoh":
        listen = list(cfg.zenoh_listen) or [f"tcp/{cfg.host}:7447"]
        return {
            "listen": listen,
            "prefix": cfg.zenoh_prefix,
            "token": cfg.token,
            "connect": list(cfg.zenoh_connect),
            "max_message_bytes": cfg.max_message_bytes,
        }
    # The websocket transports' connection caps and idle timeout (docs/security.md, "Size and rate limits").
    ws = {
        "max_connections": cfg.ws_max_connections,
        "max_connections_per_client": cfg.ws_connections_per_client,
        "idle_timeout_s": cfg.ws_idle_timeout_s,
    }
    if name == "openpi":
        out = {
            **common,
            **ws,
            "port": cfg.openpi_port,
            "max_message_bytes": cfg.max_message_bytes,
            "episode_gap_s": cfg.openpi_episode_gap_s,
        }
        if cfg.openpi_view_map:  # --openpi-key entries add to (or override) openpi_ws.DEFAULT_KEY_MAP
            from w2vla_server.transports.openpi_ws import DEFAULT_KEY_MAP

            out["key_map"] = {**DEFAULT_KEY_MAP, **{k: (v or None) for k, v in cfg.openpi_view_map}}
        return out
    if name == "starvla":
        return {
            **common,
            **ws,
            "port": cfg.starvla_port,
            "max_message_bytes": cfg.max_message_bytes,
            "actions": cfg.starvla_actions,
            "unnorm_keys": cfg.starvla_unnorm_keys,
            "max_examples": cfg.starvla_examples_per_message,
        }
    raise ValueError(f"transport: expected one of {sorted(TRANSPORTS)}, got {name!r}")


def handle_address(handle: Any) -> str:
    for attr in ("url", "address", "endpoint"):
        v = getattr(handle, attr, None)
        if v:
            return str(v)
    return f"port {getattr(handle, 'port', '?')}"


def check_tls(cfg: ServerConfig) -> None:
    """TransportError naming --tls-cert/--tls-key when the files are unreadable, not PEM, encrypted or not a pair,
    and a transport that serves TLS is on. Cheap: the entry points call it before loading the model, too."""
    tls = tls_files(cfg)
    if tls is not None and any(n in ("grpc", "http", "openpi", "starvla") for n in cfg.enabled_transports()):
        try:
            tls.ssl_context()
        except OSError as e:
            raise TransportError(str(e)) from None


def preflight_error(cfg: ServerConfig) -> str | None:
    """What stops `cfg`'s transports before any weights are read (a missing package, bad TLS files), as one line,
    or None: the entry points check it before loading the model."""
    for name in cfg.enabled_transports():
        err = dependency_error(name)
        if err:
            return err
    try:
        check_tls(cfg)
    except TransportError as e:
        return str(e)
    return None


def tune_process(args: Any) -> str | None:
    """The process settings of w2vla-serve's flags, applied before any thread starts (they inherit them): the CPU
    priority (`--nice`, every thread) and glibc's malloc thresholds (unless `--no-malloc-tuning`). Returns what
    stops the server, as one line, or None."""
    from w2vla_client.tuning import set_nice, tune_malloc

    if getattr(args, "nice", None) is not None:
        try:
            set_nice(args.nice)
        except (ValueError, OSError) as e:  # PermissionError is an OSError
            return f"--{e}"
        log.info("running at nice %d", args.nice)
    if not getattr(args, "no_malloc_tuning", False):
        log.debug("malloc tuning: %s", tune_malloc())
    return None


def start_transports(engine: EngineAPI, cfg: ServerConfig) -> dict[str, Any]:
    """Start every transport `cfg` switches on; returns name -> handle (each has `.port` and `.stop(timeout_s)`).

    On a failure the ones already started are stopped and TransportError is raised.
    """
    check_tls(cfg)  # the websocket ports would load the files in their server thread (a traceback)
    handles: dict[str, Any] = {}
    try:
        for name in cfg.enabled_transports():
            fn = _import(name)
            try:
                h = _call(fn, engine, cfg, transport_kwargs(name, cfg))
            except (OSError, ValueError) as e:  # a port in use, or a bad transport option (e.g. --openpi-key)
                raise TransportError(f"{FLAGS[name]}: {e}") from None
            handles[name] = h
            log.info("%s listening on %s", name, handle_address(h))
    except BaseException:
        stop_transports(handles, 1.0)
        raise
    return handles


def stop_transports(handles: dict[str, Any], timeout_s: float = 5.0) -> None:
    for name, h in reversed(list(handles.items())):
        try:
            (getattr(h, "stop", None) or h.close)(timeout_s)
        except Exception:
            log.exception("stopping %s failed", name)


# ----------------------------------------------------------------------------------------------- model
def bundled_checkpoint(preset: str) -> Path | None:
    """`w2vla_sim/assets/<preset>/` when it holds a checkpoint (config.json), without importing w2vla_sim."""
    spec = importlib.util.find_spec("w2vla_sim")
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        d = Path(root) / "assets" / preset
        if (d / "config.json").is_file():
            return d
    return None


def load_model(
    ckpt: str | None,
    preset: str,
    seed: int = 0,
    *,
    step: int | None = None,
    unnorm_key: str | None = None,
    base_vlm: str | None = None,
    vjepa: str | None = None,
    trust_pickle: bool = False,
    device: str | None = None,
    dtype: str | None = None,
    bundled: bool = True,
) -> tuple[Any, str]:
    """A LoadedCheckpoint (or a random W2VLA of the preset) and a description of where it came from.

    `ckpt` is our checkpoint folder or an official W2-VLA run directory; `step`, `unnorm_key`, `base_vlm`, `vjepa`
    and `trust_pickle` choose the step file, the dataset statistics, the local Qwen3-VL folder and V-JEPA 2.1 .pt
    of an official one, and allow a step file with pickled objects (trusted files only). `device` and
    `dtype` ("float32" / "bfloat16" / "float16"; None = as stored) place the model; a random preset is built straight on the
    device (no host copy of a 4.97B model). `bundled=False`: random weights even where a bundled checkpoint of the
    preset exists."""
    import torch

    from w2vla_core.checkpoint import load_checkpoint

    torch_dtype = None if dtype is None else getattr(torch, dtype)
    if device is not None and device.startswith("cuda") and not torch.cuda.is_available():
        # model.to("cuda") would raise torch's AssertionError("Torch not compiled with CUDA enabled"): a traceback
        raise ValueError(
            f"--device: expected a device this torch can use, got {device!r} (torch {torch.__version__} sees no CUDA "
            "GPU); pass --device cpu, or install a CUDA build of torch"
        )
    if ckpt:
        ck = load_checkpoint(
            ckpt, step=step, unnorm_key=unnorm_key, base_vlm=base_vlm, vjepa=vjepa, trust_pickle=trust_pickle
        )
        _place(ck.model, device, torch_dtype)
        if ck.extra.get("source") == "official":
            return ck, f"official run directory {ckpt} (step {ck.extra['step']}, dataset key {ck.extra['dataset']!r})"
        return ck, f"checkpoint {ckpt}"
    if step is not None or unnorm_key is not None or vjepa is not None or base_vlm is not None or trust_pickle:
        raise ValueError(
            "--step / --unnorm-key / --base-vlm / --vjepa / --trust-pickle need --ckpt (an official run directory)"
        )
    found = bundled_checkpoint(preset) if bundled else None
    if found is not None:
        ck = load_checkpoint(found)
        _place(ck.model, device, torch_dtype)
        return ck, f"bundled checkpoint {found}"
    import dataclasses

    from w2vla_core.config import get_config
    from w2vla_core.model import W2VLA

    cfg = get_config(preset)  # ValueError naming the presets for an unknown one
    if dtype is not None:
        cfg = dataclasses.replace(cfg, vlm=dataclasses.replace(cfg.vlm, dtype=dtype))
    if bundled:
        log.warning("no --ckpt and no bundled checkpoint for preset %r: serving RANDOM weights (plumbing only)", preset)
    with torch.random.fork_rng(devices=[]), torch.device(device or "cpu"):
        torch.manual_seed(seed)
        model = W2VLA(cfg, load_pretrained=False)
    _place(model, None, torch_dtype)
    return model, f"random {preset} preset (seed {seed})"


def random_weights_refusal(ckpt: str | None, preset: str, allow_random_init: bool) -> str | None:
    """The one-line refusal for serving a paper-size preset with random weights (no --ckpt, no bundled checkpoint),
    or None when the model has weights, is the tiny preset, or `allow_random_init` is set. Reads no weights."""
    if ckpt or allow_random_init or bundled_checkpoint(preset) is not None:
        return None
    from w2vla_core.config import get_config
    from w2vla_core.pretrained import needs_pretrained_paths

    if not needs_pretrained_paths(get_config(preset)):  # ValueError naming the presets for an unknown one
        return None
    return (
        f"--preset {preset} without --ckpt would serve random weights (a random Qwen3-VL with the byte-level "
        "tokenizer and a random V-JEPA 2.1): expected --ckpt DIR (a w2vla checkpoint or an official W2-VLA run "
        "directory), or --allow-random-init to serve random weights on purpose (plumbing, benchmarks)"
    )


# The `load_model` keywords that choose which weights of --ckpt load (of an official run directory: the step file,
# the dataset_statistics.json entry, the local Qwen3-VL folder, the V-JEPA 2.1 .pt; pickled objects allowed).
# `w2vla-serve`'s flags of the same names, and fields of `scale.ray_serve.RayServeConfig`.
CHECKPOINT_CHOICE = ("step", "unnorm_key", "base_vlm", "vjepa", "trust_pickle")


def checkpoint_choice(source: Any) -> dict[str, Any]:
    """The `CHECKPOINT_CHOICE` keywords read from `source`: parsed `w2vla-serve` args or a `RayServeConfig`."""
    choice = {name: getattr(source, name, None) for name in CHECKPOINT_CHOICE}
    choice["trust_pickle"] = bool(choice["trust_pickle"])
    return choice


def load_model_from_args(args: Any, cfg: ServerConfig) -> tuple[Any, str]:
    """`load_model` with every model flag of `w2vla-serve` (`args` from `args.build_parser`, `cfg` from its
    `config_from_args`): --ckpt, --preset, --seed, --step, --unnorm-key, --base-vlm, --vjepa, --trust-pickle,
    --device, --dtype, and the --allow-random-init refusal first. The one loading path of `w2vla-serve` and `zenoh_fanout serve`.

    Raises ValueError (the refusal, an unknown preset, a bad checkpoint choice) or OSError (unreadable files)."""
    refusal = random_weights_refusal(args.ckpt, args.preset, args.allow_random_init)
    if refusal:
        raise ValueError(refusal)
    seed = 0 if args.seed is None else args.seed
    return load_model(args.ckpt, args.preset, seed=seed, device=cfg.device, dtype=cfg.dtype, **checkpoint_choice(args))


def start_transports_or_report(engine: EngineAPI, cfg: ServerConfig, prog: str) -> dict[str, Any] | None:
    """`start_transports`, or (on a TransportError) close the engine, print `prog: <error>` to stderr and return
    None: the caller exits with status 2."""
    import sys

    try:
        return start_transports(engine, cfg)
    except TransportError as e:
        engine.close(timeout=0)
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def _place(model: Any, device: str | None, dtype: Any) -> None:
    if device is not None or dtype is not None:
        model.to(device=device, dtype=dtype)


def model_of(loaded: Any) -> Any:
    """The W2VLA module of what `load_model` returned (a LoadedCheckpoint holds it in `.model`)."""
    from w2vla_core.checkpoint import LoadedCheckpoint

    return loaded.model if isinstance(loaded, LoadedCheckpoint) else loaded


def parameter_count(loaded: Any) -> int:
    """Distinct parameters of the model (tied weights once)."""
    return sum(p.numel() for p in {id(p): p for p in model_of(loaded).parameters()}.values())
