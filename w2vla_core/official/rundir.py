"""Reading and writing the official W2-VLA run directory (yyyyu120/W2-VLA, StarVLA-based).

Layout (official `docs/DATA_AND_CHECKPOINTS.md`, "Checkpoint Contract"; written by
`starVLA/training/train_subtask_m2w_w2.py`)::

    RUN_DIR/config.yaml                           OmegaConf.save of the whole training config
    RUN_DIR/dataset_statistics.json               {dataset_key: {"action": {...}, "state": {...}, ...}}
    RUN_DIR/checkpoints/steps_<N>_pytorch_model.pt
    RUN_DIR/checkpoints/latest_pytorch_model.pt   (optional; a hard link or copy of the newest step file)

A step file is a `torch.save`d dict ``{"model_state_dict": ..., "jepa_predictor_state_dict": ..., "step": N,
"completed_steps": N, "optimizer_state_dict": ..., "lr_scheduler_state_dict": ..., "rng_state": ...}``
(`SubtaskM2WTrainer._save_checkpoint`) or a raw state dict; the official loader
(`starVLA/model/framework/base_framework.py::from_pretrained`, `deployment/model_server/server_policy_w2.py`)
accepts both and loads ``model_state_dict`` strictly.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

logger = logging.getLogger(__name__)

CONFIG_YAML = "config.yaml"
STATS_JSON = "dataset_statistics.json"
CHECKPOINTS = "checkpoints"
STEP_FILE = "steps_{}_pytorch_model.pt"
LATEST_FILE = "latest_pytorch_model.pt"
_STEP_RE = re.compile(r"^steps_(\d+)_pytorch_model\.pt$")


class OfficialFormatError(ValueError):
    """The directory is not a readable official run directory (the message says what is missing or wrong)."""


def is_official_run_dir(path: str | os.PathLike[str]) -> bool:
    """True when `path` looks like an official run directory (config.yaml + checkpoints/ with a step file)."""
    root = Path(path)
    if root.is_file() and _STEP_RE.match(root.name):
        root = root.parent.parent
    return (root / CONFIG_YAML).is_file() and (root / CHECKPOINTS).is_dir() and bool(available_steps(root))


def available_steps(root: str | os.PathLike[str]) -> list[int]:
    """Steps N with a `checkpoints/steps_<N>_pytorch_model.pt`, ascending."""
    d = Path(root) / CHECKPOINTS
    if not d.is_dir():
        return []
    steps = []
    for p in d.iterdir():
        m = _STEP_RE.match(p.name)
        if m and p.is_file():
            steps.append(int(m.group(1)))
    return sorted(steps)


def resolve_step_file(root: str | os.PathLike[str], step: int | None = None) -> tuple[Path, int]:
    """The step file to load and its step: `step`, or the largest available (the official servers are pointed at
    a step file by hand; "latest" here means the highest N, not `latest_pytorch_model.pt`)."""
    root = Path(root)
    steps = available_steps(root)
    if not steps:
        raise OfficialFormatError(f"{root}: expected {CHECKPOINTS}/{STEP_FILE.format('<N>')} files, found none")
    if step is None:
        step = steps[-1]
    elif step not in steps:
        raise OfficialFormatError(f"{root}: no checkpoint for step {step}; available steps: {steps}")
    return root / CHECKPOINTS / STEP_FILE.format(step), step


def _yaml():
    try:
        import yaml
    except ImportError as e:  # pragma: no cover - transformers depends on PyYAML
        raise OfficialFormatError("reading config.yaml needs PyYAML (pip install pyyaml)") from e
    return yaml


def read_config_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """config.yaml as a plain dict. OmegaConf writes plain YAML; `${a.b}` interpolations are resolved here."""
    p = Path(path)
    if not p.is_file():
        raise OfficialFormatError(f"official run directory: expected {p}, it does not exist")
    doc = _yaml().safe_load(p.read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or "framework" not in doc:
        raise OfficialFormatError(
            f"{p}: expected a training config with a 'framework' section, got "
            f"{sorted(doc) if isinstance(doc, dict) else type(doc).__name__}"
        )
    return _resolve_interpolations(doc, doc)


_INTERP = re.compile(r"\$\{([^}]+)\}")


def _lookup(root: dict[str, Any], dotted: str) -> Any:
    node: Any = root
    for part in dotted.strip().split("."):
        if not isinstance(node, dict) or part not in node:
            raise OfficialFormatError(f"config.yaml: interpolation ${{{dotted}}} names a missing key")
        node = node[part]
    return node


def _resolve_interpolations(node: Any, root: dict[str, Any], depth: int = 0) -> Any:
    if depth > 32:
        raise OfficialFormatError("config.yaml: interpolations nest too deep (a cycle?)")
    if isinstance(node, dict):
        return {k: _resolve_interpolations(v, root, depth) for k, v in node.items()}
    if isinstance(node, list):
        return [_resolve_interpolations(v, root, depth) for v in node]
    if isinstance(node, str) and "${" in node:
        full = _INTERP.fullmatch(node.strip())
        if full:  # the whole value is one reference: keep the referenced type
            return _resolve_interpolations(_lookup(root, full.group(1)), root, depth + 1)
        return _INTERP.sub(lambda m: str(_resolve_interpolations(_lookup(root, m.group(1)), root, depth + 1)), node)
    return node


def write_config_yaml(path: str | os.PathLike[str], doc: Mapping[str, Any]) -> Path:
    p = Path(path)
    text = _yaml().safe_dump(_plain(doc), sort_keys=False, allow_unicode=True, default_flow_style=False)
    p.write_text(text, encoding="utf-8")
    return p


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def read_dataset_statistics(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise OfficialFormatError(
            f"official run directory: expected {p} (the normalization statistics of the "
            "training data), it does not exist"
        )
    doc = json.loads(p.read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or not doc:
        raise OfficialFormatError(f"{p}: expected {{dataset_key: {{'action': {{...}}}}}}, got {doc!r:.200}")
    return doc


def load_step_file(
    path: str | os.PathLike[str], *, trust_pickle: bool = False
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(model state dict, metadata {step, completed_steps}) of a step file, wrapped or raw.

    Loaded with ``weights_only=True`` (tensors and plain containers only) and memory-mapped, so the optimizer state
    a training checkpoint carries is not read into memory. ``trust_pickle=True`` allows arbitrary pickled objects
    (only for files from a trusted source).
    """
    p = Path(path)
    try:
        obj = torch.load(str(p), map_location="cpu", weights_only=not trust_pickle, mmap=True)
    except RuntimeError as e:
        if "mmap" not in str(e):
            raise
        obj = torch.load(str(p), map_location="cpu", weights_only=not trust_pickle)  # legacy (non-zip) file
    except Exception as e:  # pickle.UnpicklingError and friends under weights_only
        if trust_pickle:  # e.g. a pickled starVLA class while starVLA is not installed (ModuleNotFoundError)
            raise OfficialFormatError(
                f"{p}: cannot be unpickled even with --trust-pickle: {type(e).__name__}: {e}. A pickled object "
                "needs its module importable here (install the package that defines it), or re-save the step file "
                "with tensors only"
            ) from e
        raise OfficialFormatError(
            f"{p}: cannot be read with torch.load(weights_only=True): {e}. If the file comes "
            "from a trusted source, pass --trust-pickle (trust_pickle=True)"
        ) from e
    meta: dict[str, Any] = {}
    if isinstance(obj, Mapping) and "model_state_dict" in obj:
        for k in ("step", "completed_steps"):
            if k in obj and isinstance(obj[k], int):
                meta[k] = obj[k]
        obj = obj["model_state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise OfficialFormatError(f"{p}: expected a state dict (name -> tensor) or a dict with 'model_state_dict'")
    return dict(obj), meta


@dataclass
class OfficialRun:
    """What an official run directory holds (the weights of one step)."""

    root: Path
    config: dict[str, Any]
    statistics: dict[str, Any]
    step: int
    step_file: Path
    state_dict: dict[str, torch.Tensor] = field(repr=False)
    steps: list[int] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


def read_run_dir(path: str | os.PathLike[str], step: int | None = None, *, trust_pickle: bool = False) -> OfficialRun:
    """Parse RUN_DIR (or a `RUN_DIR/checkpoints/steps_<N>_pytorch_model.pt` path, which fixes the step)."""
    root = Path(path)
    if root.is_file():
        m = _STEP_RE.match(root.name)
        if not m:
            raise OfficialFormatError(f"{root}: expected a run directory or a {STEP_FILE.format('<N>')} file")
        if step is not None and step != int(m.group(1)):
            raise OfficialFormatError(f"{root} is step {m.group(1)}, but step {step} was asked for")
        step = int(m.group(1))
        root = root.parent.parent
    if not root.is_dir():
        raise OfficialFormatError(f"official run directory {root} does not exist")
    config = read_config_yaml(root / CONFIG_YAML)
    statistics = read_dataset_statistics(root / STATS_JSON)
    step_file, step = resolve_step_file(root, step)
    logger.info("reading official checkpoint %s", step_file)
    state, meta = load_step_file(step_file, trust_pickle=trust_pickle)
    return OfficialRun(
        root=root,
        config=config,
        statistics=statistics,
        step=step,
        step_file=step_file,
        state_dict=state,
        steps=available_steps(root),
        meta=meta,
    )


def write_run_dir(
    path: str | os.PathLike[str],
    config: Mapping[str, Any],
    statistics: Mapping[str, Any],
    state_dict: Mapping[str, torch.Tensor],
    step: int,
) -> Path:
    """Write RUN_DIR with config.yaml, dataset_statistics.json and checkpoints/steps_<step>_pytorch_model.pt
    (the wrapped form `{"model_state_dict", "step", "completed_steps"}`; no optimizer state)."""
    root = Path(path)
    (root / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
    write_config_yaml(root / CONFIG_YAML, config)
    (root / STATS_JSON).write_text(json.dumps(_plain(statistics), indent=2) + "\n", encoding="utf-8")
    target = root / CHECKPOINTS / STEP_FILE.format(step)
    tmp = target.with_name(target.name + ".tmp")
    torch.save({"model_state_dict": dict(state_dict), "step": int(step), "completed_steps": int(step)}, str(tmp))
    os.replace(tmp, target)
    return root
