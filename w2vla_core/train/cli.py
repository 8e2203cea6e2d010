"""``w2vla-train``: train W2-VLA on a LeRobot v3 dataset; the output folder is what ``w2vla-serve --ckpt`` loads.

    w2vla-sim record --episodes 30 --out /tmp/mw30 --size 64          # Meta-World pick-place expert demos
    w2vla-train --preset tiny --dataset /tmp/mw30 --out runs/tiny --steps 1200 --batch-size 8 --lr-scale 10 \\
        --warmup 100 --val-episodes 3 --eval-wrist --camera-map main=observation.images.main,wrist=observation.images.wrist

    w2vla-train --config train.json                   # a JSON object of TrainConfig fields; flags override it
    w2vla-train --config train.json --resume          # continue OUT/trainer_state up to --steps
    w2vla-train --config train.json --init-weights runs/tiny --state-dim 4   # fine-tune from a checkpoint
    accelerate launch --num_processes 8 -m w2vla_core.train.cli --preset w2vla-4b --dataset D --out O --steps 80000
    torchrun --nproc_per_node 8 -m w2vla_core.train.cli --config train.json
    w2vla-train --eval-wrist --ckpt runs/tiny --dataset /tmp/mw30 --eval-episodes 27-29
    w2vla-train --preset w2vla-4b --vlm-path QWEN3_VL_DIR --wrist-checkpoint VJEPA_PT \\
        --dataset W2-VLA-Training-Data/libero/libero_10_no_noops_1.0.0_lerobot \\
        --cot-labels W2-VLA-CoT/libero --out runs/libero10      # official CoT labels beside the LeRobot data

``--config FILE`` is JSON (no YAML): the fields of :class:`~w2vla_core.train.trainer.TrainConfig`, with nested
``"model"`` (W2VLAConfig overrides, e.g. ``{"action_head": {"state_dim": 0}}``) and ``"optim"`` (OptimConfig
fields, e.g. ``{"lr_vlm": 2e-5}``). ``--print-config`` prints the merged config and exits.

The last line on stdout is one JSON object: ``{"act", "wrist", "cot", "total", "checkpoint", "steps", ...}``
(training: final losses, the mean over the last logging window; ``--eval-wrist --ckpt``: the wrist metrics).
Logs and the progress bar go to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from w2vla_core.train.trainer import TrainConfig

__all__ = ["build_parser", "main", "merged_config"]

logger = logging.getLogger(__name__)

_D = TrainConfig()


def _episodes(text: str) -> list[int]:
    """ "0-39,45,47" -> [0, ..., 39, 45, 47]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def _override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set: expected KEY=VALUE (e.g. action_head.state_dim=0), got {text!r}")
    key, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip().split("."), parsed


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="w2vla-train",
        description="Train W2-VLA on a LeRobot v3 dataset (Accelerate: one process, DDP, FSDP).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        argument_default=argparse.SUPPRESS,
        epilog="Multi-GPU: accelerate launch [--num_processes N] -m w2vla_core.train.cli ... or torchrun "
        "--nproc_per_node N -m w2vla_core.train.cli ...  The last stdout line is one JSON object.",
    )
    g = p.add_argument_group("run")
    a = g.add_argument
    a(
        "--recipe",
        metavar="NAME|FILE",
        help="run a training recipe: its stages in order on --dataset into --out (w2vla_core.train.recipe; "
        "--list-recipes names the built-in ones); other training flags override every stage (--set, --config, "
        "--ckpt, --eval-episodes, --print-config are refused: edit a copy of the recipe instead), except "
        "--init-weights, which replaces the recipe's 'init' for the first stage only, and --episodes, which a "
        "stage's first_episodes replaces",
    )
    a("--list-recipes", action="store_true", help="print the built-in recipes and exit")
    a(
        "--config",
        metavar="FILE",
        help="JSON file of TrainConfig fields (nested 'model' and 'optim'); flags override it",
    )
    a("--dataset", metavar="PATH", help="LeRobot v3 dataset folder (meta/info.json, data/, videos/)")
    a("--out", metavar="DIR", help=f"output folder: final checkpoint, trainer_state/, metrics.jsonl (default {_D.out})")
    a("--preset", metavar="NAME", help=f"model preset: tiny or w2vla-4b (default {_D.preset})")
    a(
        "--model-config",
        metavar="FILE",
        help="start from this W2VLAConfig JSON or checkpoint folder instead of a preset",
    )
    a(
        "--init-weights",
        metavar="DIR",
        help="fine-tune: initialise from this checkpoint's weights (tensors matching by name and shape; the rest, "
        "e.g. a state encoder it lacks, keep their fresh init); with --recipe, the first stage's start, replacing "
        "the recipe's 'init'",
    )
    a(
        "--vlm-path",
        metavar="DIR",
        help="local Qwen3-VL folder (weights, config, tokenizer); sets vlm.pretrained_path. Required for every "
        "model but the tiny preset unless --allow-random-init",
    )
    a(
        "--wrist-checkpoint",
        metavar="PATH",
        help="local V-JEPA 2.1 encoder .pt (key ema_encoder) or transformers VJEPA2 folder; sets "
        "wrist_encoder.checkpoint. Required like --vlm-path",
    )
    a(
        "--wrist-init",
        metavar="PT",
        help="initialise the frozen wrist encoder from this V-JEPA 2.1 .pt (key ema_encoder) and store its weights in "
        "the checkpoints (--wrist-checkpoint references the file instead); not with --wrist-checkpoint",
    )
    a(
        "--allow-random-init",
        action="store_true",
        help="train a model other than the tiny preset from random weights (a random Qwen3-VL with a byte-level "
        "tokenizer, a random frozen V-JEPA) instead of refusing",
    )
    a(
        "--set",
        dest="model_set",
        metavar="KEY=VALUE",
        action="append",
        type=_override,
        help="override a model config field, dotted, JSON value (repeatable), e.g. --set action_head.state_dim=0",
    )
    a("--steps", type=int, metavar="N", help=f"optimizer steps in total (default {_D.steps})")
    a("--batch-size", type=int, metavar="B", help=f"samples per micro-batch per process (default {_D.batch_size})")
    a("--grad-accum", type=int, metavar="K", help=f"micro-batches per optimizer step (default {_D.grad_accum})")
    a("--seed", type=int, help=f"seed of init, data order and noise (default {_D.seed})")
    a(
        "--augment-shift-px",
        type=int,
        metavar="N",
        help="random-shift augmentation of every view by up to N px at the VLM's image size (default 0 = off)",
    )
    a(
        "--workers",
        dest="num_workers",
        type=int,
        metavar="N",
        help=f"DataLoader worker processes per training process (default {_D.num_workers})",
    )
    a("--save-every", type=int, metavar="N", help="periodic checkpoint + trainer state every N steps (0 = end only)")
    a("--keep-checkpoints", type=int, metavar="K", help=f"periodic checkpoints kept (default {_D.keep_checkpoints})")
    a("--log-every", type=int, metavar="N", help=f"metrics every N steps (default {_D.log_every})")
    a(
        "--resume",
        nargs="?",
        const="auto",
        metavar="DIR",
        help="resume from DIR (a trainer_state folder or a run folder); alone: OUT/trainer_state if it exists",
    )
    g = p.add_argument_group("data")
    a = g.add_argument
    a(
        "--camera-map",
        metavar="VIEW=KEY,...",
        help="view -> camera key, e.g. main=observation.images.corner,wrist=observation.images.gripperPOV "
        "(default: inferred from the camera names)",
    )
    a("--episodes", type=_episodes, metavar="LIST", help="training episodes, e.g. 0-39,45 (default: all but held-out)")
    a("--val-episodes", type=int, metavar="K", help="hold out the last K episodes for evaluation (default 0)")
    a("--state-dim", type=int, metavar="S", help="model state_dim (0 = no state); dataset state cut or zero-padded")
    a(
        "--cot-labels",
        metavar="DIR",
        help="official W2-VLA-CoT labels: DIR/<dataset folder name>/episode_XXXXXX.npz (or DIR/episode_XXXXXX.npz), "
        "one per episode, num_frames = its length (default: DATASET/annotations/w2cot.parquet when present)",
    )
    a(
        "--stats-source",
        choices=("auto", "meta", "compute"),
        help="normalization stats: meta/stats.json, computed from the training rows, or auto (meta when present)",
    )
    g = p.add_argument_group("losses and optimizer")
    a = g.add_argument
    a(
        "--lambda-cot",
        type=float,
        metavar="W",
        help="CoT loss weight (default: model config, 0.1; 0 without annotations)",
    )
    a("--lambda-wrist", type=float, metavar="W", help="wrist loss weight (default: model config, 0.2)")
    a(
        "--lr-scale",
        type=float,
        metavar="X",
        help="multiply every group's peak LR (default 1: VLM 1e-5, predictor 5e-5, adapter 5e-5, head 1e-4)",
    )
    a("--warmup", dest="warmup_steps", type=int, metavar="N", help=f"linear warmup steps (default {_D.warmup_steps})")
    a("--schedule-steps", type=int, metavar="N", help="cosine length in steps (default: --steps)")
    a("--min-lr", type=float, help=f"LR floor at the end of the cosine (default {_D.min_lr})")
    a(
        "--min-lr-mode",
        choices=("ratio", "absolute"),
        help="absolute: every group ends at min_lr (the paper, default); ratio: floor = peak * min_lr / 2.5e-5 per "
        "group (starVLA's trainer: the VLM ends at 4e-7)",
    )
    a("--grad-clip", type=float, metavar="C", help=f"max gradient norm, 0 = off (default {_D.grad_clip})")
    g = p.add_argument_group("hardware")
    a = g.add_argument
    a("--device", choices=("auto", "cpu", "cuda"), help="auto = cuda when available (default auto)")
    a(
        "--mixed-precision",
        choices=("auto", "no", "bf16", "fp16"),
        help="autocast precision; auto = bf16 on a GPU that supports it, else none (default auto)",
    )
    a(
        "--gradient-checkpointing",
        action="store_true",
        help="activation checkpointing of the Qwen3-VL layers, the wrist predictor and the DiT blocks: less "
        "activation memory for about one more forward of them per step; same losses and gradients",
    )
    a(
        "--cache-wrist-latents",
        metavar="DIR",
        help="cache the frozen wrist encoder's latents per clip under DIR (computed when first needed, read in later "
        "epochs and runs; keyed by the encoder weights and the dataset files)",
    )
    a(
        "--ddp-find-unused",
        choices=("auto", "on", "off"),
        help="DDP find_unused_parameters (auto: on when a zero loss weight leaves parameters without gradient)",
    )
    g = p.add_argument_group("evaluation and output")
    a = g.add_argument
    a(
        "--eval-wrist",
        action="store_true",
        help="evaluate the wrist predictor vs copy-the-current-latent (latent MSE, cosine) on held-out episodes",
    )
    a("--ckpt", metavar="DIR", help="with --eval-wrist: evaluate this checkpoint instead of training")
    a(
        "--eval-episodes",
        type=_episodes,
        metavar="LIST",
        help="with --ckpt: episodes to evaluate on (default: the checkpoint's held-out episodes)",
    )
    a("--eval-max-samples", type=int, metavar="N", help=f"most samples evaluated (default {_D.eval_max_samples})")
    a("--no-progress", dest="progress", action="store_false", help="no tqdm progress bar")
    a("--no-tensorboard", dest="tensorboard", action="store_false", help="no TensorBoard events")
    a("--log-level", choices=("debug", "info", "warning", "error"), help="log level of the main process (default info)")
    a("--print-config", action="store_true", help="print the merged TrainConfig as JSON and exit")
    return p


_CLI_ONLY = {"config", "model_set", "ckpt", "eval_episodes", "log_level", "print_config", "recipe", "list_recipes"}


def merged_config(ns: argparse.Namespace) -> TrainConfig:
    """Dataclass defaults < --config FILE < explicit flags."""
    d: dict[str, Any] = {}
    if getattr(ns, "config", None):
        path = Path(ns.config)
        if not path.is_file():
            raise FileNotFoundError(f"--config: {path} does not exist")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"--config {path}: expected a JSON object of TrainConfig fields ({exc})") from exc
        if not isinstance(d, dict):
            raise ValueError(f"--config {path}: expected a JSON object, got {type(d).__name__}")
    for k, v in vars(ns).items():
        if k not in _CLI_ONLY:
            d[k] = v
    if isinstance(d.get("camera_map"), str):
        from w2vla_core.data.dataset import parse_camera_map

        d["camera_map"] = parse_camera_map(d["camera_map"])
    if isinstance(d.get("episodes"), str):
        d["episodes"] = _episodes(d["episodes"])
    model = dict(d.get("model") or {})
    for path_keys, value in getattr(ns, "model_set", None) or []:
        node = model
        for k in path_keys[:-1]:
            node = node.setdefault(k, {})
        node[path_keys[-1]] = value
    d["model"] = model
    return TrainConfig.from_dict(d)


def _rank() -> int:
    return int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0")))


def _eval_only(ns: argparse.Namespace, tc: TrainConfig) -> dict[str, Any]:
    import torch

    from w2vla_core.checkpoint import load_checkpoint
    from w2vla_core.data.dataset import W2VLADataset
    from w2vla_core.train.eval import evaluate_wrist

    if not tc.dataset:
        raise ValueError("--eval-wrist --ckpt: expected --dataset PATH")
    device = "cuda" if tc.device in ("auto", "cuda") and torch.cuda.is_available() else "cpu"
    ck = load_checkpoint(ns.ckpt, device=device)
    episodes = getattr(ns, "eval_episodes", None) or ck.extra.get("val_episodes") or None
    if not episodes:
        raise ValueError(f"--eval-wrist --ckpt: {ns.ckpt} records no held-out episodes; pass --eval-episodes")
    camera_map = tc.camera_map or ck.extra.get("camera_map")
    ds = W2VLADataset(
        tc.dataset, ck.model.cfg, camera_map, normalizers=ck.normalizers or None, cot=False, episodes=episodes
    )
    ev = evaluate_wrist(ck.model, ds, batch_size=tc.batch_size, max_samples=tc.eval_max_samples)
    return {**ev, "episodes": list(episodes), "checkpoint": str(ns.ckpt)}


def _run_recipe(parser: argparse.ArgumentParser, ns: argparse.Namespace) -> int:
    """`--recipe`: every stage of the recipe; the flags given (other than --dataset/--out/--seed) override them."""
    from w2vla_core.train.recipe import load_recipe, run_recipe

    if not getattr(ns, "dataset", None) or not getattr(ns, "out", None):
        parser.error("--recipe needs --dataset PATH and --out DIR")
    dropped = (
        ("--set", "model_set"),
        ("--config", "config"),
        ("--ckpt", "ckpt"),
        ("--eval-episodes", "eval_episodes"),
        ("--print-config", "print_config"),
    )
    ignored = [f for f, k in dropped if getattr(ns, k, None)]
    if ignored:  # each stage has its own model and config: these would be dropped without a word
        print(
            f"w2vla-train: error: --recipe: {', '.join(ignored)} do not apply to a recipe (each stage sets its own "
            "model and config); copy the recipe file and edit its stages, then pass --recipe FILE",
            file=sys.stderr,
        )
        return 2
    given = {k: v for k, v in vars(ns).items() if k not in _CLI_ONLY and k not in ("dataset", "out", "seed")}
    try:
        recipe = load_recipe(ns.recipe)
        overrides = merged_config(argparse.Namespace(**given)).to_dict()  # parses camera maps and episode lists
        overrides = {k: overrides[k] for k in given}
        summary = run_recipe(recipe, ns.dataset, ns.out, seed=getattr(ns, "seed", 0), overrides=overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"w2vla-train: error: {exc}", file=sys.stderr)
        return 2
    keys = ("recipe", "checkpoint", "steps", "seed", "wall_s", "cpu_s", "cpu_s_this_run", "stages")
    print(json.dumps({k: summary[k] for k in keys}))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    level = getattr(ns, "log_level", "info").upper()
    logging.basicConfig(
        level=level if _rank() == 0 else "WARNING",
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if getattr(ns, "list_recipes", False):
        from w2vla_core.train.recipe import describe

        print(describe())
        return 0
    if getattr(ns, "recipe", None):
        return _run_recipe(parser, ns)
    try:
        tc = merged_config(ns)
    except (ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
    if getattr(ns, "print_config", False):
        print(json.dumps(tc.to_dict(), indent=2))
        return 0
    if getattr(ns, "ckpt", None):
        if not tc.eval_wrist:
            parser.error("--ckpt is for evaluation: add --eval-wrist (training writes its checkpoint to --out)")
        from w2vla_core.data.lerobot import DatasetError

        try:
            doc = _eval_only(ns, tc)
        except DatasetError as exc:
            print(f"w2vla-train: error: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(doc))
        return 0
    if not tc.dataset:
        parser.error("--dataset PATH is required (or 'dataset' in --config)")

    from w2vla_core.data.lerobot import DatasetError
    from w2vla_core.pretrained import RandomInitError
    from w2vla_core.train.trainer import check_weights_source, train

    try:
        check_weights_source(tc)  # reads config files only, before the dataset or any weights: seconds
    except (RandomInitError, ValueError, FileNotFoundError) as exc:  # the model config or paths the user gave
        print(f"w2vla-train: error: {exc}", file=sys.stderr)
        return 2
    try:
        result = train(tc)
    except DatasetError as exc:  # the dataset and its options do not fit: one line, no traceback
        print(f"w2vla-train: error: {exc}", file=sys.stderr)
        return 2
    if result.model is not None and _is_main():
        doc = {
            **result.losses,
            "checkpoint": str(result.checkpoint),
            "steps": result.steps,
            "first": result.first_losses,
            "lambda_cot": result.model_config.loss.lambda_cot,
            "wall_s": round(result.wall_s, 3),
        }
        if result.eval_wrist is not None:
            doc["eval_wrist"] = result.eval_wrist
        sys.stdout.flush()
        print(json.dumps(doc))
    return 0


def _is_main() -> bool:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank() == 0
    return _rank() == 0


if __name__ == "__main__":
    sys.exit(main())
