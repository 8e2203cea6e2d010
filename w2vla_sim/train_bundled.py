"""``python -m w2vla_sim.train_bundled``: ``w2vla-train`` plus random-shift image augmentation (the bundled recipe).

    MUJOCO_GL=egl w2vla-sim record --env metaworld/pick-place-v3 --episodes 50 --size 64 --seed 0 --out /tmp/mw50
    python -m w2vla_sim.train_bundled --shift 4 -- --preset tiny --dataset /tmp/mw50 --out /tmp/mw50-run \\
        --steps 2500 --batch-size 16 --lr-scale 10 --warmup 150 --seed 0      # the bundled checkpoint (docs/demo.md)
    python -m w2vla_sim.train_bundled --install /tmp/mw50-run          # copy the servable files to assets/tiny/

Everything after ``--`` is passed to ``w2vla-train`` unchanged (same parser, same trainer, same output folder),
plus ``--augment-shift-px`` from ``--shift``: `w2vla_core.data.augment.ShiftAugmentedDataset`, a random shift of
every view (the bundled checkpoint's augmentation). The checkpoint it writes is an ordinary one (the augmentation
is training-only; ``extra.augmentation`` records it). ``w2vla-train --recipe metaworld-pick-place`` runs a whole
recipe in one command (w2vla_core.train.recipe).

``--install RUN`` copies only the servable files of a run (``config.json``, ``model.safetensors``, ``vlm/``,
``tokenizer/``, ``normalization.json``; never ``trainer_state/`` or ``checkpoints/``) into
``w2vla_sim/assets/tiny/``, where ``w2vla-serve`` (no ``--ckpt``) and ``w2vla-demo`` find it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from w2vla_core.data.augment import ShiftAugmentedDataset, shift_images
from w2vla_core.train.recipe import SERVABLE, copy_servable

__all__ = ["SERVABLE", "ShiftAugmentedDataset", "install", "main", "shift_images"]

ASSETS = Path(__file__).resolve().parent / "assets"


def _tag_checkpoint(out: Path, shift: int) -> None:
    """Record the augmentation in the checkpoint's config.json ``extra`` (informational)."""
    f = out / "config.json"
    if f.is_file():
        doc = json.loads(f.read_text())
        doc.setdefault("extra", {})["augmentation"] = {
            "kind": "random_shift",
            "pad_px": shift,
            "trainer": "python -m w2vla_sim.train_bundled",
        }
        f.write_text(json.dumps(doc, indent=2, sort_keys=True))


def install(run: str | Path, preset: str = "tiny") -> Path:
    """Copy the servable files of a training run into ``w2vla_sim/assets/<preset>/`` (replacing what is there)."""
    dst = ASSETS / preset
    new = dst.with_name(dst.name + ".new")  # the old files stay until the new ones are complete
    shutil.rmtree(new, ignore_errors=True)
    try:
        copy_servable(run, new)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"install: {e}") from None
    if dst.exists():
        shutil.rmtree(dst)
    new.rename(dst)
    return dst


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, rest = argv[:k], argv[k + 1 :]
    p = argparse.ArgumentParser(
        prog="python -m w2vla_sim.train_bundled",
        description="w2vla-train with random-shift augmentation; arguments after -- go to w2vla-train.",
    )
    p.add_argument("--shift", type=int, default=4, help="max shift in px at the VLM image size (default 4; 0 = off)")
    p.add_argument("--install", metavar="RUN", help="copy RUN's servable files to w2vla_sim/assets/tiny/ and exit")
    a = p.parse_args(argv)
    if a.install:
        print(install(a.install))
        return 0
    if not rest:
        p.error("expected w2vla-train arguments after --")
    from w2vla_core.train import cli

    rc = cli.main([*rest, "--augment-shift-px", str(int(a.shift))])  # the training dataset only
    out = None
    for i, x in enumerate(rest):
        if x == "--out" and i + 1 < len(rest):
            out = Path(rest[i + 1])
        elif x.startswith("--out="):
            out = Path(x.split("=", 1)[1])
    if rc == 0 and out is not None:
        _tag_checkpoint(out, int(a.shift))
    return rc


if __name__ == "__main__":
    sys.exit(main())
