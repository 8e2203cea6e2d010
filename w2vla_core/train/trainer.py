"""The W2-VLA training loop on Hugging Face Accelerate (one process, DDP or FSDP), with resumable checkpoints.

    python -c "from w2vla_core.train.trainer import TrainConfig, train; \
print(train(TrainConfig(dataset='/tmp/w2vla-demo-ds', out='/tmp/w2vla-run', steps=20, warmup_steps=5)).losses)"

(the command line is ``w2vla-train``, see :mod:`w2vla_core.train.cli`; several processes: ``accelerate launch -m
w2vla_core.train.cli ...`` or ``torchrun --nproc_per_node N -m w2vla_core.train.cli ...``.)

One optimizer step = ``grad_accum`` micro-batches of ``batch_size`` samples on every process. Each process reads its
own batches (:class:`~w2vla_core.train.sampler.ShardedBatchSampler`); gradients are averaged by DDP; the flow-matching
noise of step s on rank r comes from a generator seeded with (seed, r, s, micro-batch), so a resumed run draws
exactly what the uninterrupted one would have.

Output folder ``OUT``:

    OUT/config.json, model.safetensors, vlm/, tokenizer/, normalization.json   the final checkpoint (w2vla-serve --ckpt OUT)
    OUT/checkpoints/step-0001000/                  periodic checkpoints (same layout; the last `keep_checkpoints`)
    OUT/trainer_state/                             Accelerate state (model, optimizer, scheduler, RNG per rank) +
                                                   progress.json (step; wall and CPU seconds of every run that
                                                   led to this state); `resume` continues from here
    OUT/metrics.jsonl                              one JSON object per logged step
    OUT/eval_wrist.json                            wrist predictor vs copy-the-current-latent (with eval_wrist)
    OUT/tb/                                        TensorBoard events (when tensorboard is installed)

Only the main process writes checkpoints, metrics and TensorBoard; every rank writes its own RNG file into
trainer_state/ (Accelerate's layout). Without W2-CoT annotations lambda_cot is set to 0 (and logged).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from w2vla_core.checkpoint import init_weights, save_checkpoint
from w2vla_core.config import W2VLAConfig, get_config
from w2vla_core.data.dataset import W2VLADataset, collate
from w2vla_core.data.lerobot import LeRobotReader
from w2vla_core.train.optim import OptimConfig, WarmupCosine, build_optimizer
from w2vla_core.train.sampler import ShardedBatchSampler

logger = logging.getLogger(__name__)

__all__ = [
    "PROGRESS_FILE",
    "STATE_DIR",
    "TrainConfig",
    "TrainResult",
    "base_model_config",
    "build_model_config",
    "check_weights_source",
    "fp32_master_weights",
    "process_cpu_s",
    "resolve_mixed_precision",
    "saved_state",
    "train",
]

LOSS_KEYS = ("act", "wrist", "cot", "total")
STATE_DIR = "trainer_state"
PROGRESS_FILE = "progress.json"


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs; JSON-able (``--config FILE``)."""

    # LeRobot v3 dataset folder.
    dataset: str = ""
    # Output folder: final checkpoint, trainer_state/, checkpoints/, metrics.jsonl.
    out: str = "runs/w2vla"
    # Model preset (w2vla_core.config.PRESETS) the model config starts from.
    preset: str = "tiny"
    # A W2VLAConfig JSON file (or a checkpoint folder / its config.json) to start from instead of the preset.
    model_config: str | None = None
    # A checkpoint folder whose weights initialise the model (fine-tuning): tensors matching by name and shape are
    # copied, the rest (e.g. a state encoder the checkpoint lacks) keep their fresh init. A resume overrides it.
    init_weights: str | None = None
    # Nested overrides of the model config, e.g. {"action_head": {"state_dim": 0}, "history_stride": 2}.
    model: Mapping[str, Any] = field(default_factory=dict)
    # Local Qwen3-VL folder (sets vlm.pretrained_path): its weights, config and tokenizer.
    vlm_path: str | None = None
    # Local V-JEPA 2.1 encoder .pt (key ema_encoder) or transformers VJEPA2 folder (sets wrist_encoder.checkpoint).
    wrist_checkpoint: str | None = None
    # A V-JEPA 2.1 encoder .pt (key ema_encoder) that initialises the frozen wrist encoder, whose weights the
    # checkpoints then store (wrist_checkpoint instead references its file by path and leaves them out): for a small
    # encoder every run should share, e.g. the tiny preset's random stand-in that the built-in recipes name.
    wrist_init: str | None = None
    # Train a model other than the tiny preset without vlm_path / wrist_checkpoint (random weights, byte-level
    # tokenizer); without it such a run is refused before any work (w2vla_core.pretrained.check_pretrained_paths).
    allow_random_init: bool = False
    # Optimizer steps to train for (the total; a resumed run continues up to it).
    steps: int = 1000
    # Samples per micro-batch per process.
    batch_size: int = 8
    # Micro-batches per optimizer step.
    grad_accum: int = 1
    # Seed of model init, data order and flow-matching noise.
    seed: int = 0
    # DataLoader worker processes per training process (0 = load in the main process).
    num_workers: int = 0
    # Save a periodic checkpoint + trainer state every N steps (0 = only at the end).
    save_every: int = 0
    # Periodic checkpoints to keep (older ones are deleted; trainer_state/ always holds the latest).
    keep_checkpoints: int = 2
    # Log metrics every N steps.
    log_every: int = 10
    # Resume: None = fresh run, "auto" = OUT/trainer_state if it exists, or a trainer_state folder.
    resume: str | None = None
    # View name -> camera key ({"main": "observation.images.corner", "wrist": ...}); None = inferred.
    camera_map: Mapping[str, str] | None = None
    # Random-shift augmentation of every view, in pixels at the VLM's image size (0 = off;
    # w2vla_core.data.augment.ShiftAugmentedDataset).
    augment_shift_px: int = 0
    # Override the CoT loss weight (forced to 0 without annotations).
    lambda_cot: float | None = None
    # Override the wrist loss weight.
    lambda_wrist: float | None = None
    # Override the model's state_dim (0 = no state token); the dataset state is cut or zero-padded to it.
    state_dim: int | None = None
    # Episode indices to train on (None = all but the held-out ones).
    episodes: Sequence[int] | None = None
    # Hold out the last N episodes (not trained on; used by the wrist evaluation).
    val_episodes: int = 0
    # After training, evaluate the wrist predictor vs copy-the-current-latent on the held-out episodes.
    eval_wrist: bool = False
    # Most samples the wrist evaluation uses.
    eval_max_samples: int = 512
    # Normalization statistics: "auto" (meta/stats.json, else computed), "meta", "compute" (training rows only).
    stats_source: str = "auto"
    # Official W2-VLA-CoT labels (DIR/<dataset folder name>/episode_XXXXXX.npz, or DIR/episode_XXXXXX.npz) instead
    # of DATASET/annotations/w2cot.parquet; every training episode needs its file (num_frames = its length).
    cot_labels: str | None = None
    # "auto" (cuda when available), "cpu" or "cuda".
    device: str = "auto"
    # Autocast precision: "auto" (bf16 on a GPU that supports it, or wherever the model config stores the VLM in
    # bfloat16; else no), "no", "bf16", "fp16". Trainable weights are always kept and updated in float32 (master
    # weights); checkpoints store the VLM in the config's vlm.dtype.
    mixed_precision: str = "auto"
    # Activation checkpointing of the Qwen3-VL backbone, the future-wrist predictor and the DiT blocks: less
    # activation memory, about one more forward of those modules per step; same losses and gradients.
    gradient_checkpointing: bool = False
    # A folder caching the frozen wrist encoder's latents per clip (w2vla_core.train.wrist_cache): computed the first
    # time a clip is needed, read afterwards (later epochs and runs); keyed by the encoder weights and the dataset
    # files. None = encode every step.
    cache_wrist_latents: str | None = None
    # DDP find_unused_parameters: "auto" (on when a loss weight of 0 leaves parameters without gradient), "on", "off".
    ddp_find_unused: str = "auto"
    # Show a tqdm progress bar (main process).
    progress: bool = True
    # Write TensorBoard events when tensorboard is installed.
    tensorboard: bool = True
    # Peak LR multiplier for every group.
    lr_scale: float = 1.0
    # Linear warmup steps.
    warmup_steps: int = 5000
    # Cosine length in steps (None = steps).
    schedule_steps: int | None = None
    # LR floor.
    min_lr: float = 1e-6
    # "absolute" (every group ends at min_lr, the paper's B.3) or "ratio" (starVLA: floor = peak * min_lr / 2.5e-5).
    min_lr_mode: str = "absolute"
    # Max gradient norm (0 = no clipping).
    grad_clip: float = 1.0
    # Other optimizer fields (w2vla_core.train.optim.OptimConfig), e.g. {"lr_vlm": 2e-5}.
    optim: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def check(cond: bool, name: str, expected: str) -> None:
            if not cond:
                raise ValueError(f"train.{name}: expected {expected}, got {getattr(self, name)!r}")

        check(self.steps >= 0, "steps", ">= 0")
        check(self.batch_size >= 1, "batch_size", ">= 1")
        check(self.grad_accum >= 1, "grad_accum", ">= 1")
        check(self.num_workers >= 0, "num_workers", ">= 0")
        check(self.save_every >= 0, "save_every", ">= 0")
        check(self.keep_checkpoints >= 1, "keep_checkpoints", ">= 1")
        check(self.log_every >= 1, "log_every", ">= 1")
        check(self.val_episodes >= 0, "val_episodes", ">= 0")
        check(self.device in ("auto", "cpu", "cuda"), "device", "'auto', 'cpu' or 'cuda'")
        check(self.mixed_precision in ("auto", "no", "bf16", "fp16"), "mixed_precision", "'auto', 'no', 'bf16', 'fp16'")
        check(self.ddp_find_unused in ("auto", "on", "off"), "ddp_find_unused", "'auto', 'on' or 'off'")
        check(self.stats_source in ("auto", "meta", "compute"), "stats_source", "'auto', 'meta' or 'compute'")
        check(
            not (self.wrist_init and self.wrist_checkpoint),
            "wrist_init",
            f"no wrist_init beside wrist_checkpoint={self.wrist_checkpoint!r} (one source for the wrist encoder)",
        )
        known = {f.name for f in dataclasses.fields(OptimConfig)}
        bad = set(self.optim) - known
        if bad:
            raise ValueError(f"train.optim: unknown fields {sorted(bad)}; expected a subset of {sorted(known)}")

    def optim_config(self) -> OptimConfig:
        kw = dict(self.optim)
        kw.update(
            lr_scale=self.lr_scale,
            warmup_steps=self.warmup_steps,
            min_lr=self.min_lr,
            min_lr_mode=self.min_lr_mode,
            grad_clip=self.grad_clip,
            total_steps=max(1, self.schedule_steps if self.schedule_steps is not None else self.steps),
        )
        if "betas" in kw:
            kw["betas"] = tuple(kw["betas"])
        return OptimConfig(**kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["model"] = dict(self.model)
        d["optim"] = dict(self.optim)
        d["camera_map"] = None if self.camera_map is None else dict(self.camera_map)
        d["episodes"] = None if self.episodes is None else [int(e) for e in self.episodes]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        bad = set(d) - known
        if bad:
            raise ValueError(f"train config: unknown fields {sorted(bad)}; expected a subset of {sorted(known)}")
        return cls(**dict(d))


@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank)."""

    # Final losses: mean over the last logging window, averaged over ranks.
    losses: dict[str, float | None]
    # Losses of the first logging window, averaged over ranks.
    first_losses: dict[str, float | None]
    # The final checkpoint folder.
    checkpoint: Path
    # Steps trained in total (including resumed ones).
    steps: int
    # Per-step local losses of this rank, for the steps this call ran: [{"step", "act", ..., "lr"}].
    history: list[dict[str, float]]
    # Sample indices this rank used per step (first 16 steps of this call).
    sample_indices: list[list[int]]
    # Wrist evaluation (when eval_wrist), else None.
    eval_wrist: dict[str, Any] | None
    # The trained model (unwrapped, this rank's copy).
    model: Any
    # The model config used (control_hz = dataset fps, dataset action dim, lambda_cot as trained).
    model_config: W2VLAConfig
    # Seconds spent in the training loop of this call.
    wall_s: float = 0.0
    # Wall and CPU seconds (this process and its reaped children, setup included) of every run that led to this
    # checkpoint: the runs before a resume, as their saved state records, plus this call.
    total_wall_s: float = 0.0
    total_cpu_s: float = 0.0
    # False when a resumed state predates time records, so the totals count from that resume only.
    totals_complete: bool = True


# ----------------------------------------------------------------------------------------------------- config
def _merge(base: dict[str, Any], over: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if k not in base:
            raise ValueError(f"model override {prefix}{k}: unknown field; expected one of {sorted(base)}")
        if isinstance(v, Mapping) and isinstance(base[k], dict):
            out[k] = _merge(base[k], v, f"{prefix}{k}.")
        else:
            out[k] = v
    return out


def _load_model_config(path: str) -> W2VLAConfig:
    p = Path(path)
    if p.is_dir():
        p = p / "config.json"
    if not p.is_file():
        raise FileNotFoundError(
            f"model_config: expected a W2VLAConfig JSON file or checkpoint folder, {p} does not exist"
        )
    doc = json.loads(p.read_text())
    if isinstance(doc, dict) and doc.get("format") == "w2vla":
        doc = doc["model"]
    return W2VLAConfig.from_dict(doc)


def base_model_config(tc: TrainConfig) -> W2VLAConfig:
    """Preset/file + overrides + the pretrained paths (vlm_path, wrist_checkpoint); no dataset needed."""
    cfg = _load_model_config(tc.model_config) if tc.model_config else get_config(tc.preset)
    if tc.model:
        cfg = W2VLAConfig.from_dict(_merge(cfg.to_dict(), tc.model))
    if tc.vlm_path:
        cfg = dataclasses.replace(cfg, vlm=dataclasses.replace(cfg.vlm, pretrained_path=tc.vlm_path))
    if tc.wrist_checkpoint:
        we = dataclasses.replace(cfg.wrist_encoder, checkpoint=tc.wrist_checkpoint)
        cfg = dataclasses.replace(cfg, wrist_encoder=we)
    return cfg


def check_weights_source(tc: TrainConfig) -> W2VLAConfig:
    """Refuse (RandomInitError, one line) a run whose model would start from random paper-size weights: a config
    other than the tiny preset without vlm_path / wrist_checkpoint, unless allow_random_init, --init-weights or a
    resume gives the weights. Cheap: reads config files only. Returns the base model config."""
    from w2vla_core.pretrained import check_pretrained_paths

    cfg = base_model_config(tc)
    checked = cfg
    if tc.wrist_init:
        if not os.path.isfile(tc.wrist_init):
            raise FileNotFoundError(
                f"train.wrist_init: expected a V-JEPA 2.1 encoder .pt file (key ema_encoder), got {tc.wrist_init!r}, "
                "which does not exist"
            )
        if cfg.wrist_encoder.checkpoint:
            raise ValueError(
                f"train.wrist_init: expected no wrist_encoder.checkpoint in the model config beside it (one source "
                f"for the wrist encoder), got {cfg.wrist_encoder.checkpoint!r}"
            )
        if cfg.wrist_encoder.kind != "vjepa2.1":
            raise ValueError(
                f"train.wrist_init: expected wrist_encoder.kind 'vjepa2.1' (an official .pt), got "
                f"{cfg.wrist_encoder.kind!r}"
            )
        # the file gives the wrist weights, as wrist_checkpoint would
        checked = dataclasses.replace(
            cfg, wrist_encoder=dataclasses.replace(cfg.wrist_encoder, checkpoint=tc.wrist_init)
        )
    weights_elsewhere = bool(tc.init_weights) or _resolve_resume(tc) is not None
    check_pretrained_paths(checked, allow_random_init=tc.allow_random_init or weights_elsewhere)
    return cfg


def build_model_config(tc: TrainConfig, reader: LeRobotReader, *, has_cot: bool) -> W2VLAConfig:
    """The model config of a run: preset/file + overrides, then the dataset's action dim and fps, the loss
    overrides, and lambda_cot = 0 when there is no CoT."""
    cfg = base_model_config(tc)
    ah = cfg.action_head
    if "action" not in reader.features:
        raise KeyError(f"LeRobot dataset {reader.root}: no 'action' feature; it has {sorted(reader.features)}")
    a_dim = int(np.prod(reader.features["action"]["shape"]))
    if a_dim != ah.action_dim:
        logger.info("action_dim: %d from the dataset (the config said %d)", a_dim, ah.action_dim)
        ah = dataclasses.replace(ah, action_dim=a_dim)
        if len(cfg.action_norm) not in (1, a_dim):
            raise ValueError(
                f"action_norm: the config has {len(cfg.action_norm)} modes for a {a_dim}-dim action; "
                "give one mode or one per dimension"
            )
    if tc.state_dim is not None:
        ah = dataclasses.replace(ah, state_dim=int(tc.state_dim))
        if len(cfg.state_norm) not in (1, tc.state_dim):
            logger.info(
                "state_norm: %d modes for state_dim %d; using the first mode %r for every dimension",
                len(cfg.state_norm),
                tc.state_dim,
                cfg.state_norm[0],
            )
            cfg = dataclasses.replace(cfg, state_norm=cfg.state_norm[:1])
    loss = cfg.loss
    if tc.lambda_cot is not None:
        loss = dataclasses.replace(loss, lambda_cot=float(tc.lambda_cot))
    if tc.lambda_wrist is not None:
        loss = dataclasses.replace(loss, lambda_wrist=float(tc.lambda_wrist))
    if not has_cot and loss.lambda_cot > 0:
        logger.warning(
            "no W2-CoT annotations for the training episodes (%s); training without CoT: lambda_cot = 0",
            Path(reader.root) / "annotations" / "w2cot.parquet",
        )
        loss = dataclasses.replace(loss, lambda_cot=0.0)
    return dataclasses.replace(cfg, action_head=ah, loss=loss, control_hz=float(reader.fps))


def _split_episodes(tc: TrainConfig, reader: LeRobotReader) -> tuple[list[int], list[int]]:
    """(training episodes, held-out episodes): the last ``val_episodes`` are held out, or those not in ``episodes``."""
    all_eps = [e.index for e in reader.episodes]
    k = tc.val_episodes
    if tc.eval_wrist and k == 0:
        k = max(1, round(0.1 * len(all_eps)))
        logger.info("eval_wrist without val_episodes: holding out %d episodes", k)
    if tc.episodes is not None:
        train_eps = [int(e) for e in tc.episodes]
        unknown = sorted(set(train_eps) - set(all_eps))
        if unknown:
            raise ValueError(f"train.episodes: {unknown} are not in the dataset (episodes {all_eps[0]}..{all_eps[-1]})")
        rest = [e for e in all_eps if e not in set(train_eps)]
        val = rest[-k:] if k else []
    else:
        if k >= len(all_eps):
            raise ValueError(f"train.val_episodes: expected fewer than the {len(all_eps)} episodes, got {k}")
        train_eps, val = all_eps[: len(all_eps) - k], all_eps[len(all_eps) - k :]
    if not train_eps:
        raise ValueError("episodes: expected at least one training episode, got none")
    return train_eps, val


# ----------------------------------------------------------------------------------------------------- precision
def resolve_mixed_precision(requested: str, cfg: W2VLAConfig, use_cuda: bool) -> str:
    """The autocast precision of a run: ``requested`` unless "auto", which is bf16 on a GPU that supports it, or
    wherever the model config stores the VLM in bfloat16 (its compute stays bf16, its weights are fp32 masters)."""
    if requested != "auto":
        return requested
    if use_cuda and torch.cuda.is_bf16_supported():
        return "bf16"
    return "bf16" if cfg.vlm.dtype == "bfloat16" else "no"


def fp32_master_weights(model: torch.nn.Module) -> int:
    """Cast every trainable low-precision (bf16/fp16) parameter to float32 in place; returns how many elements.

    AdamW on bf16 weights rounds most updates away (a bf16 weight near 0.02 moves in steps of 1.2e-4, an update at
    lr 1e-5 is ~1e-5), so the trainer keeps float32 master weights, float32 optimizer state and applies every
    update exactly; autocast gives the low-precision compute. Tied parameters are one object and cast once.
    Frozen parameters (the V-JEPA encoder) keep their dtype."""
    n = 0
    for p in model.parameters():
        if p.requires_grad and p.is_floating_point() and p.dtype in (torch.bfloat16, torch.float16):
            p.data = p.data.float()
            n += p.numel()
    return n


# ----------------------------------------------------------------------------------------------------- helpers
def _mean_dict(rows: list[dict[str, float]]) -> dict[str, float | None]:
    if not rows:
        return {k: None for k in LOSS_KEYS}
    return {k: float(np.mean([r[k] for r in rows])) for k in LOSS_KEYS}


def _step_seed(seed: int, rank: int, step: int, micro: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, micro]).generate_state(1, dtype=np.uint64)[0] >> 1)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def _collate_indexed(samples):
    return collate(samples), [int(s["index"]) for s in samples]


def saved_state(run: str | Path) -> Path | None:
    """`run`/trainer_state when it holds a resumable state (its progress.json), else None: what `resume="auto"`
    resumes."""
    p = Path(run) / STATE_DIR
    return p if (p / PROGRESS_FILE).is_file() else None


def _resolve_resume(tc: TrainConfig) -> Path | None:
    if tc.resume is None:
        return None
    if tc.resume == "auto":
        return saved_state(tc.out)
    p = Path(tc.resume)
    p = saved_state(p) or p
    if not (p / PROGRESS_FILE).is_file():
        raise FileNotFoundError(
            f"resume: expected a trainer_state folder with {PROGRESS_FILE} (or a run folder "
            f"holding {STATE_DIR}/), {p} has none"
        )
    return p


class _Metrics:
    """metrics.jsonl (+ TensorBoard) on the main process."""

    def __init__(self, out: Path, enabled: bool, tensorboard: bool, append: bool) -> None:
        self.enabled = enabled
        self.file = None
        self.tb = None
        if not enabled:
            return
        # A resumed run continues the file; a fresh one starts it over.
        self.file = open(out / "metrics.jsonl", "a" if append else "w", encoding="utf-8")  # noqa: SIM115
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError as exc:  # tensorboard not installed
                logger.info("TensorBoard off (%s); metrics go to metrics.jsonl", exc)

    def log(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        assert self.file is not None
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and v is not None:
                    self.tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        if self.tb is not None:
            self.tb.close()


# ----------------------------------------------------------------------------------------------------- train
def _release_accelerator_state(mixed_precision: str) -> None:
    """Let a second `train()` in the same process (a notebook, the tests) pick another mixed precision.

    Accelerate keeps one process-wide `AcceleratorState` and refuses a new `Accelerator` whose mixed precision differs
    from the first one's. In a single process nothing else holds that state once a run has returned, so it is cleared;
    a distributed launch (several processes) is left alone: its state is set once per process."""
    from accelerate.state import AcceleratorState, PartialState

    shared = AcceleratorState._shared_state
    if not shared or shared.get("_mixed_precision") == mixed_precision:
        return
    if PartialState._shared_state.get("num_processes", 1) > 1:
        return
    AcceleratorState._reset_state()


def train(tc: TrainConfig) -> TrainResult:
    """Train (or resume) a W2-VLA on a LeRobot dataset; writes the checkpoint folder ``tc.out``."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, DistributedType, set_seed

    from w2vla_core.model import W2VLA

    if not tc.dataset:
        raise ValueError("train.dataset: expected a LeRobot v3 dataset folder, got ''")
    clock = _RunClock()
    check_weights_source(tc)
    if tc.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("train.device: 'cuda' requested but torch sees no CUDA device")
    use_cuda = tc.device == "cuda" or (tc.device == "auto" and torch.cuda.is_available())

    reader = LeRobotReader(tc.dataset)
    train_eps, val_eps = _split_episodes(tc, reader)
    cfg = build_model_config(tc, reader, has_cot=True)  # CoT presence is known once the dataset is open
    mp = resolve_mixed_precision(tc.mixed_precision, cfg, use_cuda)
    dataset_cls: Any = W2VLADataset
    augment: dict[str, Any] = {}
    if tc.augment_shift_px:
        from w2vla_core.data.augment import ShiftAugmentedDataset

        dataset_cls, augment = ShiftAugmentedDataset, {"shift_px": int(tc.augment_shift_px)}
    dataset = dataset_cls(
        tc.dataset,
        cfg,
        tc.camera_map,
        episodes=train_eps,
        reader=reader,
        stats_source=tc.stats_source,
        cot_labels=tc.cot_labels,
        **augment,
    )
    if not dataset.has_cot and cfg.loss.lambda_cot > 0:
        logger.warning(
            "no W2-CoT annotations for the training episodes (%s); training without CoT: lambda_cot = 0",
            tc.cot_labels or Path(tc.dataset) / "annotations" / "w2cot.parquet",
        )
        cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lambda_cot=0.0))
        dataset.cfg = cfg

    find_unused = {"on": True, "off": False}.get(tc.ddp_find_unused)
    if find_unused is None:
        find_unused = cfg.loss.lambda_wrist == 0 or (cfg.loss.lambda_cot == 0 and not cfg.vlm.tie_word_embeddings)
    _release_accelerator_state(mp)
    accelerator = Accelerator(
        cpu=not use_cuda,
        mixed_precision=mp,
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=find_unused)],
    )
    rank, world, main = accelerator.process_index, accelerator.num_processes, accelerator.is_main_process
    out = Path(tc.out)
    if main:
        out.mkdir(parents=True, exist_ok=True)
    accelerator.wait_for_everyone()

    set_seed(tc.seed)
    model = W2VLA(cfg)
    if tc.init_weights:
        init_weights(model, tc.init_weights)
    if tc.wrist_init:
        model.wrist_encoder.encoder.load_official_checkpoint(tc.wrist_init)
    upcast = fp32_master_weights(model)
    if upcast:
        logger.info(
            "master weights: %d trainable parameter elements stored in %s are trained in float32 (autocast: %s); "
            "checkpoints store them as %s",
            upcast,
            cfg.vlm.dtype,
            mp,
            cfg.vlm.dtype,
        )
    model.to(accelerator.device)
    if tc.gradient_checkpointing:
        model.set_gradient_checkpointing(True)
        logger.info("gradient checkpointing: on (Qwen3-VL layers, predictor blocks, DiT blocks)")
    wrist_cache = None
    if tc.cache_wrist_latents:
        from w2vla_core.train.wrist_cache import WristLatentCache

        # Keyed by the weights the run trains with (after --init-weights), before FSDP shards them.
        wrist_cache = WristLatentCache(
            tc.cache_wrist_latents,
            encoder=model.wrist_encoder,
            dataset=dataset,
            precision=mp,
            device_type=accelerator.device.type,
        )
    ocfg = tc.optim_config()
    if ocfg.warmup_steps >= tc.steps > 0:
        logger.warning(
            "warmup_steps=%d >= steps=%d: the LR never reaches its peak (pass --warmup)", ocfg.warmup_steps, tc.steps
        )
    optimizer, scheduler = build_optimizer(model, ocfg)
    model, optimizer = accelerator.prepare(model, optimizer)
    accelerator.register_for_checkpointing(scheduler)

    start = 0
    resume_dir = _resolve_resume(tc)
    if resume_dir is not None:
        progress = json.loads((resume_dir / PROGRESS_FILE).read_text())
        if int(progress.get("world_size", world)) != world:
            logger.warning(
                "resume: the state was saved with %s processes, now %d; the data order changes",
                progress.get("world_size"),
                world,
            )
        accelerator.load_state(str(resume_dir))
        start = int(progress["step"])
        clock.resume_from(progress)
        _reset_schedule(scheduler, ocfg)
        logger.info("resumed from %s at step %d", resume_dir, start)
    else:
        if tc.resume is None and saved_state(out) is not None:
            logger.warning(
                "%s holds a previous run's trainer state; starting a fresh run over it (pass --resume "
                "to continue that one)",
                out,
            )
        elif tc.resume == "auto":
            logger.info("resume: no %s yet; starting a fresh run", out / STATE_DIR)
        set_seed(tc.seed + rank)  # per-rank dropout streams; a resume restores them from the state instead

    sampler = ShardedBatchSampler(
        len(dataset),
        tc.batch_size,
        rank=rank,
        world_size=world,
        seed=tc.seed,
        start_batch=start * tc.grad_accum,
        num_batches=max(0, tc.steps - start) * tc.grad_accum,
    )
    loader = DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=tc.num_workers,
        collate_fn=_collate_indexed,
        pin_memory=use_cuda,
        persistent_workers=False,
        worker_init_fn=_worker_init,
        generator=torch.Generator().manual_seed(tc.seed),
    )
    metrics = _Metrics(out, main, tc.tensorboard, append=resume_dir is not None)
    unwrapped = accelerator.unwrap_model(model)
    params = [p for p in model.parameters() if p.requires_grad]
    extra_base = {
        "trainer": "w2vla-train",
        "dataset": str(Path(tc.dataset).resolve()),
        "fps": reader.fps,
        "camera_map": dataset.camera_map,
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "seed": tc.seed,
        "world_size": world,
        "batch_size": tc.batch_size,
        "grad_accum": tc.grad_accum,
        "cot": dataset.has_cot,
        "lambda_cot": cfg.loss.lambda_cot,
        "mixed_precision": mp,
        "train_config": tc.to_dict(),
    }
    logger.info(
        "training %s on %s: %d samples, %d processes x %d x %d, steps %d..%d, device %s, precision %s",
        cfg.name,
        tc.dataset,
        len(dataset),
        world,
        tc.batch_size,
        tc.grad_accum,
        start,
        tc.steps,
        accelerator.device,
        mp,
    )

    history: list[dict[str, float]] = []
    seen: list[list[int]] = []
    window: list[dict[str, float]] = []
    first: dict[str, float | None] | None = None
    last: dict[str, float | None] = {k: None for k in LOSS_KEYS}

    def reduced(rows: list[dict[str, float]]) -> dict[str, float | None]:
        local = _mean_dict(rows)
        if local["total"] is None:
            return local
        t = torch.tensor([local[k] for k in LOSS_KEYS], device=accelerator.device, dtype=torch.float64)
        t = accelerator.reduce(t, reduction="mean")
        return {k: float(v) for k, v in zip(LOSS_KEYS, t.tolist(), strict=True)}

    def save(step: int, final: bool, losses: dict[str, float | None]) -> None:
        _save_trainer_state(accelerator, out, step, tc, clock.totals())
        state_dict = accelerator.get_state_dict(model) if accelerator.distributed_type == DistributedType.FSDP else None
        if main:
            target = out if final else out / "checkpoints" / f"step-{step:07d}"
            extra = {**extra_base, "step": step, "losses": losses}
            _save_servable(unwrapped, target, dataset.normalizers, extra, state_dict)
            if not final:
                _prune(out / "checkpoints", tc.keep_checkpoints)
        accelerator.wait_for_everyone()

    from tqdm.auto import tqdm

    bar = tqdm(
        total=tc.steps, initial=start, disable=not (main and tc.progress), desc="w2vla-train", dynamic_ncols=True
    )
    model.train()
    t_loop = time.perf_counter()
    it = iter(loader)
    for step in range(start, tc.steps):
        t0 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        acc = {k: 0.0 for k in LOSS_KEYS}
        idx_step: list[int] = []
        for micro in range(tc.grad_accum):
            batch, idx = next(it)
            idx_step += idx
            batch = batch.to(accelerator.device)
            gen = torch.Generator(device=accelerator.device).manual_seed(_step_seed(tc.seed, rank, step, micro))
            ctx = accelerator.no_sync(model) if micro < tc.grad_accum - 1 else contextlib.nullcontext()
            with ctx:
                with accelerator.autocast():
                    src = wrist_cache.source(idx, batch) if wrist_cache is not None else None
                    outs = model(batch, generator=gen, wrist_latents=src)
                accelerator.backward(outs["total"] / tc.grad_accum)
            for k in LOSS_KEYS:
                acc[k] += float(outs[k].detach()) / tc.grad_accum
        grad_norm = accelerator.clip_grad_norm_(params, ocfg.grad_clip) if ocfg.grad_clip > 0 else None
        optimizer.step()
        scheduler.step()
        dt = time.perf_counter() - t0
        if not all(math.isfinite(v) for v in acc.values()):
            raise FloatingPointError(f"step {step}: non-finite loss {acc}")
        row = {"step": step + 1, **acc}
        history.append(row)
        window.append(row)
        if len(seen) < 16:
            seen.append(idx_step)
        done = step + 1
        if done % tc.log_every == 0 or done == tc.steps:
            red = reduced(window)
            if first is None:
                first = red
            last = red
            sps = tc.batch_size * tc.grad_accum * world / dt
            lrs = {f"lr/{g['name']}": g["lr"] for g in optimizer.param_groups}
            gn = float(grad_norm) if grad_norm is not None else None
            metrics.log(
                {
                    "step": done,
                    **{k: red[k] for k in LOSS_KEYS},
                    "grad_norm": gn,
                    "step_time_s": dt,
                    "samples_per_s": sps,
                    **lrs,
                }
            )
            bar.set_postfix(
                {k: f"{red[k]:.4f}" for k in LOSS_KEYS} | {"s/step": f"{dt:.3f}", "samples/s": f"{sps:.1f}"}
            )
            window = []
        bar.update(1)
        if tc.save_every and done % tc.save_every == 0 and done != tc.steps:
            save(done, final=False, losses=last)
    bar.close()
    wall = time.perf_counter() - t_loop
    if wrist_cache is not None:
        logger.info(wrist_cache.summary())
    if window:
        last = reduced(window)
    if first is None:
        first = last
    save(tc.steps, final=True, losses=last)
    metrics.close()

    ev = None
    if tc.eval_wrist:
        if not val_eps:
            raise ValueError("eval_wrist: expected held-out episodes (val_episodes > 0), got none")
        if main:
            from w2vla_core.train.eval import evaluate_wrist

            val = W2VLADataset(
                tc.dataset,
                cfg,
                dataset.camera_map,
                normalizers=dataset.normalizers,
                cot=False,
                episodes=val_eps,
                reader=reader,
            )
            ev = evaluate_wrist(unwrapped, val, batch_size=tc.batch_size, max_samples=tc.eval_max_samples)
            ev["episodes"] = val_eps
            (out / "eval_wrist.json").write_text(json.dumps(ev, indent=2))
        accelerator.wait_for_everyone()
    logger.info("done: %d steps in %.1fs, final losses %s, checkpoint %s", tc.steps, wall, last, out)
    accelerator.end_training()
    return TrainResult(
        losses=last,
        first_losses=first,
        checkpoint=out,
        steps=tc.steps,
        history=history,
        sample_indices=seen,
        eval_wrist=ev,
        model=unwrapped,
        model_config=cfg,
        wall_s=wall,
        **clock.result_fields(),
    )


def _reset_schedule(scheduler, ocfg: OptimConfig) -> None:
    """After a resume: warmup/length/floor from the current config (so --steps can grow), peak LRs as saved."""
    peaks = ocfg.peak_lrs()
    for group, base, lam in zip(
        scheduler.optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas, strict=True
    ):
        if not math.isclose(base, peaks.get(group.get("name", "other"), base), rel_tol=1e-9):
            logger.warning(
                "resume: group %s keeps its saved peak LR %g (the config now says %g)",
                group.get("name"),
                base,
                peaks[group["name"]],
            )
        new = WarmupCosine(ocfg.warmup_steps, ocfg.total_steps, ocfg.floor_ratio(base))
        if vars(new) != vars(lam):
            logger.info("resume: schedule of group %s now %s (was %s)", group.get("name"), vars(new), vars(lam))
        lam.__dict__.update(vars(new))
        group["lr"] = base * lam(scheduler.last_epoch)


# ----------------------------------------------------------------------------------------------------- saving
def process_cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its children that have been waited for."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class _RunClock:
    """Wall and CPU seconds of one output folder's training, summed over its runs: a resume adds the seconds that
    the saved state records (``wall_s``, ``cpu_s`` in progress.json) to this call's. The work of an interrupted run
    after its last save is redone, not counted."""

    def __init__(self) -> None:
        self._wall0, self._cpu0 = time.monotonic(), process_cpu_s()
        self._prior_wall = self._prior_cpu = 0.0
        self.complete = True

    def resume_from(self, progress: Mapping[str, Any]) -> None:
        if "wall_s" in progress and "cpu_s" in progress:
            self._prior_wall, self._prior_cpu = float(progress["wall_s"]), float(progress["cpu_s"])
        else:
            self.complete = False
            logger.warning("resume: the saved state records no wall/CPU seconds; the run's totals count from here")

    def totals(self) -> dict[str, float]:
        return {
            "wall_s": round(self._prior_wall + time.monotonic() - self._wall0, 1),
            "cpu_s": round(self._prior_cpu + process_cpu_s() - self._cpu0, 1),
        }

    def result_fields(self) -> dict[str, Any]:
        t = self.totals()
        return {"total_wall_s": t["wall_s"], "total_cpu_s": t["cpu_s"], "totals_complete": self.complete}


def _save_trainer_state(
    accelerator, out: Path, step: int, tc: TrainConfig, totals: Mapping[str, float] | None = None
) -> None:
    """Accelerate state into OUT/trainer_state (written to a temporary folder, then swapped in); progress.json
    records the step and the run's wall/CPU totals so far (`totals`)."""
    final_dir = out / STATE_DIR
    tmp = out / (STATE_DIR + ".tmp")
    if accelerator.is_main_process and tmp.exists():
        shutil.rmtree(tmp)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        (tmp / PROGRESS_FILE).write_text(
            json.dumps(
                {
                    "step": step,
                    "world_size": accelerator.num_processes,
                    "seed": tc.seed,
                    "time": time.time(),
                    **(totals or {}),
                },
                indent=2,
            )
        )
        old = out / (STATE_DIR + ".old")
        if final_dir.exists():
            os.replace(final_dir, old)
        os.replace(tmp, final_dir)
        if old.exists():
            shutil.rmtree(old)
    accelerator.wait_for_everyone()


def _save_servable(
    model,
    target: Path,
    normalizers: Mapping[str, Any],
    extra: dict[str, Any],
    full_state: dict[str, torch.Tensor] | None,
) -> None:
    """The checkpoint folder w2vla-serve loads; under FSDP the gathered full state goes into a CPU copy first."""
    if full_state is not None:
        from w2vla_core.model import W2VLA

        cpu = W2VLA(model.cfg, model.tokenizer, model.image_processor, load_pretrained=False)
        cpu.load_state_dict(full_state, strict=False)
        model = cpu
    save_checkpoint(model, target, normalizers=dict(normalizers), extra=extra)


def _prune(folder: Path, keep: int) -> None:
    ckpts = sorted(p for p in folder.glob("step-*") if p.is_dir())
    for p in ckpts[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
