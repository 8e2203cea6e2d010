"""The checkpoint directory `w2vla-serve --ckpt DIR` and `w2vla-train` share.

    python -c "from w2vla_core.model import W2VLA; from w2vla_core.checkpoint import save_checkpoint; \
save_checkpoint(W2VLA.from_preset('tiny'), '/tmp/w2vla-tiny')"

`save_checkpoint(model, DIR, normalizers=..., extra=...)` writes one, `load_checkpoint(DIR).model` reads it back (this
module builds the model; the model knows nothing of checkpoints).

Layout:

    DIR/config.json          {"format": "w2vla", "version": 1, "model": W2VLAConfig, "extra": {...}}
    DIR/model.safetensors    weights (tied tensors stored once; the frozen wrist encoder is left out and
                             referenced by path when `wrist_encoder.checkpoint` points at its own file)
    DIR/vlm/config.json      the transformers Qwen3VLConfig the VLM was built with
    DIR/tokenizer/           tokenizer files + preprocessor_config.json (the Qwen-VL image processor)
    DIR/normalization.json   action/state statistics and modes (when given)

`extra` carries what the trainer knows (step, dataset, losses); the server reads everything else from the model
config (views, action dim/horizon, control rate, history length/stride, prompt template).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from w2vla_core.config import W2VLAConfig
from w2vla_core.data.normalization import Normalizer, load_stats, save_stats
from w2vla_core.loaded_checkpoint import LoadedCheckpoint

logger = logging.getLogger(__name__)

FORMAT, VERSION = "w2vla", 1
WEIGHTS = "model.safetensors"


def _skipped_prefixes(model) -> tuple[str, ...]:
    # A frozen encoder with its own weights file is referenced, not copied.
    return ("wrist_encoder.",) if model.cfg.wrist_encoder.checkpoint else ()


def _unique_state(model) -> tuple[dict[str, torch.Tensor], list[str]]:
    """State dict without the skipped prefixes and with every shared storage stored once (tied lm_head); the VLM's
    floating tensors in the dtype the config names (vlm.dtype)."""
    skip = _skipped_prefixes(model)
    vlm_dtype = getattr(torch, model.cfg.vlm.dtype)
    seen: dict[tuple[int, int, tuple[int, ...]], str] = {}
    out: dict[str, torch.Tensor] = {}
    aliases: list[str] = []
    for name, t in model.state_dict().items():
        if skip and name.startswith(skip):
            continue
        key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape))
        if key in seen:
            aliases.append(name)
            continue
        seen[key] = name
        if name.startswith("vlm.") and t.is_floating_point():
            t = t.to(vlm_dtype)  # the trainer's float32 master weights are stored as the config's vlm.dtype
        out[name] = t.detach().contiguous()
    return out, aliases


def save_checkpoint(
    model,
    path: str | os.PathLike[str],
    *,
    normalizers: dict[str, Normalizer] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    from safetensors.torch import save_file

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    state, aliases = _unique_state(model)
    tmp = root / (WEIGHTS + ".tmp")
    save_file(state, str(tmp), metadata={"format": "pt", "aliases": json.dumps(aliases)})
    os.replace(tmp, root / WEIGHTS)
    model.vlm.qwen.config.save_pretrained(str(root / "vlm"))
    model.tokenizer.save_pretrained(str(root / "tokenizer"))
    model.image_processor.save_pretrained(str(root / "tokenizer"))
    if normalizers:
        save_stats(root / "normalization.json", normalizers)
    doc = {"format": FORMAT, "version": VERSION, "model": model.cfg.to_dict(), "extra": extra or {}}
    (root / "config.json").write_text(json.dumps(doc, indent=2, sort_keys=True))
    logger.info("saved checkpoint to %s (%d tensors)", root, len(state))
    return root


def read_config(path: str | os.PathLike[str]) -> tuple[W2VLAConfig, dict[str, Any]]:
    """Model config and `extra` of a checkpoint directory, without building the model."""
    root = Path(path)
    f = root / "config.json"
    if not f.is_file():
        raise FileNotFoundError(f"checkpoint: expected {f} (a directory written by w2vla-train), it does not exist")
    doc = json.loads(f.read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"checkpoint {f}: expected format {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise ValueError(f"checkpoint {f}: expected version {VERSION}, got {doc.get('version')!r}")
    return W2VLAConfig.from_dict(doc["model"]), doc.get("extra", {})


@dataclass
class InitReport:
    """What :func:`init_weights` took from a checkpoint: tensor names per outcome."""

    loaded: list[str] = field(default_factory=list)
    # Present in both, different shapes (e.g. a wider state encoder): left at their fresh init.
    shape_mismatch: list[str] = field(default_factory=list)
    # In the model, not in the checkpoint (e.g. the state encoder of a model that had none): fresh init.
    missing: list[str] = field(default_factory=list)
    # In the checkpoint, not in the model: ignored.
    unexpected: list[str] = field(default_factory=list)


def init_weights(model, path: str | os.PathLike[str]) -> InitReport:
    """Initialise `model` from another checkpoint's weights, tensor by tensor: fine-tuning from a checkpoint.

    `path` is a checkpoint folder (its model.safetensors) or a .safetensors file.

    Every tensor whose name and shape match is copied; the rest keep their fresh init and are reported (a
    checkpoint trained without proprioception has no state encoder; a changed action dim changes the decoder's
    shape). Raises when the folder has no weights file or when not one tensor matches (the wrong model).
    """
    from safetensors import safe_open

    root = Path(path)
    weights = root if root.suffix == ".safetensors" else root / WEIGHTS
    if not weights.is_file():
        raise FileNotFoundError(
            f"init_weights: expected {weights} (a checkpoint folder written by w2vla-train), it does not exist"
        )
    own = model.state_dict()
    skip = _skipped_prefixes(model)
    rep = InitReport()
    take: dict[str, torch.Tensor] = {}
    with safe_open(str(weights), framework="pt") as f:
        meta = f.metadata() or {}
        names = list(f.keys())
        for k in names:
            if k not in own:
                rep.unexpected.append(k)
                continue
            t = f.get_tensor(k)
            if tuple(t.shape) != tuple(own[k].shape):
                rep.shape_mismatch.append(k)
                continue
            take[k] = t
    if not take:
        raise ValueError(
            f"init_weights: no tensor of {weights} matches the model by name and shape "
            f"({len(names)} in the file, {len(own)} in the model): not a checkpoint of this model"
        )
    aliases = set(json.loads(meta.get("aliases", "[]")))
    model.load_state_dict(take, strict=False)
    rep.loaded = sorted(take)
    rep.missing = sorted(
        k
        for k in own
        if k not in take and k not in aliases and k not in rep.shape_mismatch and not (skip and k.startswith(skip))
    )
    fresh = rep.shape_mismatch + rep.missing
    logger.info(
        "init_weights: %d tensors from %s; %d of another shape and %d missing keep their fresh init %s",
        len(rep.loaded),
        weights,
        len(rep.shape_mismatch),
        len(rep.missing),
        fresh[:6],
    )
    return rep


def load_checkpoint(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    *,
    step: int | None = None,
    unnorm_key: str | None = None,
    base_vlm: str | os.PathLike[str] | None = None,
    vjepa: str | os.PathLike[str] | None = None,
    trust_pickle: bool = False,
) -> LoadedCheckpoint:
    """Load our checkpoint folder, or an official W2-VLA run directory (config.yaml + checkpoints/steps_<N>_...pt).

    `step`, `unnorm_key`, `base_vlm`, `vjepa` and `trust_pickle` apply to official run directories only
    (w2vla_core.official.load_official: the step file, the dataset key of dataset_statistics.json, the local
    Qwen3-VL folder, the V-JEPA 2.1 .pt for a step file without encoder weights, pickled objects allowed); for our
    folders a `step`, `unnorm_key` or `vjepa` is an error.
    """
    from safetensors import safe_open
    from transformers import Qwen3VLConfig

    from w2vla_core.model import W2VLA
    from w2vla_core.official.rundir import is_official_run_dir
    from w2vla_core.vlm.tokenizer import load_image_processor, load_tokenizer

    root = Path(path)
    if is_official_run_dir(root):
        from w2vla_core.official.load import load_official

        return load_official(
            root,
            step=step,
            unnorm_key=unnorm_key,
            base_vlm=base_vlm,
            vjepa=vjepa,
            device=device,
            trust_pickle=trust_pickle,
        )
    if step is not None or unnorm_key is not None or vjepa is not None:
        raise ValueError(
            f"checkpoint {root}: --step / --unnorm-key / --vjepa apply to official run directories "
            "(config.yaml + checkpoints/steps_<N>_pytorch_model.pt); this is not one"
        )
    cfg, extra = read_config(root)
    tok = load_tokenizer(root / "tokenizer", cfg.vlm.num_latent_tokens)
    proc = load_image_processor(root / "tokenizer")
    qc = Qwen3VLConfig.from_pretrained(str(root / "vlm"))
    # Build without the original Qwen weights (they are in model.safetensors); the frozen encoder loads its file.
    model = W2VLA(cfg, tok, proc, qwen_config=qc, load_pretrained=False)
    if cfg.wrist_encoder.checkpoint:
        from w2vla_core.wrist.encoder import build_wrist_encoder

        model.wrist_encoder = build_wrist_encoder(cfg.wrist_encoder)
    weights = root / WEIGHTS
    with safe_open(str(weights), framework="pt") as f:
        meta = f.metadata() or {}
        state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no items()
    aliases = set(json.loads(meta.get("aliases", "[]")))
    result = model.load_state_dict(state, strict=False)
    skip = _skipped_prefixes(model)
    missing = [k for k in result.missing_keys if k not in aliases and not (skip and k.startswith(skip))]
    if missing or result.unexpected_keys:
        raise ValueError(
            f"checkpoint {weights}: missing keys {missing[:20]}, unexpected keys "
            f"{result.unexpected_keys[:20]} (the model config and the weights disagree)"
        )
    norm_file = root / "normalization.json"
    normalizers = load_stats(norm_file) if norm_file.is_file() else {}
    model.to(device)
    model.eval()
    return LoadedCheckpoint(model=model, normalizers=normalizers, extra=extra, path=root)
