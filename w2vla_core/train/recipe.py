"""Training recipes: a named sequence of `w2vla-train` stages in one command, from recorded data to a checkpoint.

    MUJOCO_GL=egl w2vla-sim record --env metaworld/pick-place-v3 --episodes 200 --size 64 --seed 0 --out data/pp200
    w2vla-train --recipe metaworld-pick-place --dataset data/pp200 --out runs/pp --seed 0
    MUJOCO_GL=egl w2vla-sim record --env mt10 --episodes 100 --size 64 --seed 0 --workers 2 --out data/mt10-100
    w2vla-train --recipe metaworld-mt10 --dataset data/mt10-100 --out runs/mt10 --seed 0   # from the bundled one
    w2vla-train --recipe my_recipe.json --dataset D --out O          # a recipe file of your own
    w2vla-train --list-recipes

A recipe is a JSON file (the built-in ones are ``w2vla_core/train/recipes/<name>.json``)::

    {"name": "...", "description": "...", "record": "<the command that records its data>",
     "init": "<optional: a checkpoint folder the first stage starts from>",
     "base": {<TrainConfig fields every stage shares>},
     "stages": [{"name": "vision", "first_episodes": 50, "seed_offset": 0, <TrainConfig fields of this stage>},
                ...]}

Stage ``i`` trains ``base`` merged with its own fields (``model`` and ``optim`` merged key by key) on ``--dataset``
into ``OUT/stages/<i>-<name>``, starting from stage ``i - 1``'s weights (``init_weights``: tensors matching by name
and shape; a state encoder a stage adds starts fresh), with seed ``--seed + seed_offset``. The first stage starts
from the recipe's ``init`` when it names one (the built-in MT10 recipe names the bundled pick-place checkpoint),
else from random weights; ``--init-weights DIR`` replaces it. ``first_episodes: N``
trains on the dataset's first N episodes. A relative input path in a recipe (``wrist_init``, ``wrist_checkpoint``,
``vlm_path``, ``model_config``, ``cot_labels``, ``init``) is relative to the recipe file's folder: the built-in
recipes' ``wrist_init`` names ``tiny-wrist-encoder.pt`` beside it, the tiny preset's random frozen wrist encoder
(the one the recipe's seed 0 drew), so that every seed trains against the same encoder, as every run of the
paper-size model loads the same V-JEPA 2.1 weights; the checkpoints store it, so they load anywhere. A
``--wrist-checkpoint`` or ``--wrist-init`` given to the runner replaces the recipe's wrist source. When every
stage is done the last one's servable files (``config.json``,
``model.safetensors``, ``vlm/``, ``tokenizer/``, ``normalization.json``) are copied to ``OUT``, which
``w2vla-serve --ckpt OUT`` loads, and ``OUT/recipe.json`` records the stages, their configs, seeds, wall and CPU
time (each stage's over all of its runs: an interrupted stage's earlier runs count as its saved state records them).

Interrupted runs continue: a finished stage (its ``recipe_stage.json`` matches the config it would train now) is
skipped, an unfinished one resumes from its ``trainer_state``. A stage folder holding a different config is refused
(pass another ``--out``). Before each stage one line on stderr gives the stage, its steps, the steps done and left
(a resumed stage's saved steps count as done) and an ETA from the seconds per step of the work done (over all its
runs); each stage shows the trainer's own progress bar.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from w2vla_core.train.trainer import PROGRESS_FILE, TrainConfig, process_cpu_s, saved_state

__all__ = [
    "RECIPE_DIR",
    "SERVABLE",
    "Recipe",
    "Stage",
    "copy_servable",
    "list_recipes",
    "load_recipe",
    "run_recipe",
    "stage_configs",
]

logger = logging.getLogger(__name__)

RECIPE_DIR = Path(__file__).resolve().parent / "recipes"
SERVABLE = ("config.json", "model.safetensors", "vlm", "tokenizer", "normalization.json")
STAGE_MARKER = "recipe_stage.json"
# Fields a recipe may not set: the runner sets them per stage (the first stage's init_weights comes from the recipe's
# top-level `init` or --init-weights).
_RUNNER_FIELDS = ("dataset", "out", "init_weights", "resume", "seed")
# Input paths a recipe may name; a relative one is relative to the recipe file's folder (a built-in recipe's
# files, e.g. the tiny preset's frozen wrist encoder, sit beside it).
_PATH_FIELDS = ("wrist_checkpoint", "wrist_init", "vlm_path", "model_config", "cot_labels")
# An override of one source of the wrist encoder replaces the recipe's other one.
_WRIST_SOURCES = ("wrist_checkpoint", "wrist_init")


@dataclass(frozen=True)
class Stage:
    name: str
    # TrainConfig fields of this stage (over the recipe's base).
    fields: Mapping[str, Any]
    # Train on the dataset's first N episodes (None: all, or what `fields["episodes"]` says).
    first_episodes: int | None = None
    # This stage's seed is the run's seed plus this.
    seed_offset: int = 0


@dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    base: Mapping[str, Any]
    stages: tuple[Stage, ...]
    # How the recipe's data is recorded (documentation; printed by --list-recipes).
    record: str = ""
    source: str = ""
    # A checkpoint folder the first stage starts from (None: random weights).
    init: str | None = None

    @property
    def total_steps(self) -> int:
        return sum(int(_merged(self.base, s.fields).get("steps", TrainConfig().steps)) for s in self.stages)


def list_recipes() -> list[str]:
    """Names of the built-in recipes."""
    return sorted(p.stem for p in RECIPE_DIR.glob("*.json"))


def _merged(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if k in ("model", "optim") and isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep(out[k], v)
        else:
            out[k] = v
    return out


def _deep(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _resolve_paths(fields: dict[str, Any], folder: Path, keys: Sequence[str] = _PATH_FIELDS) -> dict[str, Any]:
    """`fields` with each relative input path (`keys`) made absolute against the recipe's `folder`."""
    for k in keys:
        v = fields.get(k)
        if isinstance(v, str) and v:
            path = Path(v).expanduser()
            fields[k] = str(path if path.is_absolute() else (folder / path).resolve())
    return fields


def load_recipe(name_or_path: str | Path) -> Recipe:
    """A built-in recipe by name, or a recipe JSON file; ValueError naming what is wrong (and the known names)."""
    p = Path(name_or_path)
    if not p.is_file():
        p = RECIPE_DIR / f"{name_or_path}.json"
        if not p.is_file():
            raise ValueError(
                f"recipe: expected a built-in recipe name {list_recipes()} or a recipe JSON file, got {str(name_or_path)!r}"
            )
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"recipe {p}: expected a JSON object ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), list) or not doc["stages"]:
        raise ValueError(f"recipe {p}: expected a JSON object with a non-empty 'stages' list")
    unknown = set(doc) - {"name", "description", "record", "init", "base", "stages"}
    if unknown:
        raise ValueError(f"recipe {p}: unknown keys {sorted(unknown)}")
    base = _resolve_paths(dict(doc.get("base") or {}), p.parent)
    init = doc.get("init")
    if init is not None:
        if not isinstance(init, str) or not init:
            raise ValueError(f"recipe {p}: init: expected a checkpoint folder path, got {init!r}")
        init = _resolve_paths({"init": init}, p.parent, ("init",))["init"]
    stages = []
    for i, s in enumerate(doc["stages"]):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not s["name"]:
            raise ValueError(f"recipe {p}: stages[{i}]: expected an object with a 'name'")
        own = {k: v for k, v in s.items() if k not in ("name", "first_episodes", "seed_offset")}
        fields = _resolve_paths(own, p.parent)
        first = s.get("first_episodes")
        if first is not None and (not isinstance(first, int) or isinstance(first, bool) or first < 1):
            raise ValueError(f"recipe {p}: stages[{i}].first_episodes: expected an int >= 1, got {first!r}")
        stages.append(Stage(s["name"], fields, first, int(s.get("seed_offset", i))))
    for where, d in [("base", base)] + [(f"stages[{i}]", s.fields) for i, s in enumerate(stages)]:
        taken = [k for k in _RUNNER_FIELDS if k in d]
        if taken:
            raise ValueError(
                f"recipe {p}: {where}: {taken} are set by the runner (--dataset, --out, --seed; a checkpoint to start "
                "from is the recipe's top-level 'init' or --init-weights)"
            )
        try:
            TrainConfig.from_dict(_merged(base, d) if where != "base" else d)  # unknown fields, bad values
        except (TypeError, ValueError) as e:
            raise ValueError(f"recipe {p}: {where}: {e}") from None
    return Recipe(
        name=str(doc.get("name") or p.stem),
        description=str(doc.get("description", "")),
        base=base,
        stages=tuple(stages),
        record=str(doc.get("record", "")),
        source=str(p),
        init=init,
    )


def stage_configs(
    recipe: Recipe,
    dataset: str | Path,
    out: str | Path,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
) -> list[TrainConfig]:
    """The TrainConfig of every stage: base < stage < `overrides` (e.g. {"device": "cpu", "progress": False})."""
    out = Path(out)
    cfgs: list[TrainConfig] = []
    over = dict(overrides or {})
    # a wrist source given in `overrides` clears the recipe's other one
    cleared = {o: None for k in _WRIST_SOURCES if over.get(k) for o in _WRIST_SOURCES if o != k}
    for i, s in enumerate(recipe.stages):
        d = _merged({**_merged(recipe.base, s.fields), **cleared}, over)
        if s.first_episodes is not None:
            d["episodes"] = list(range(s.first_episodes))
        d.update(
            dataset=str(dataset),
            out=str(out / "stages" / f"{i + 1}-{s.name}"),
            seed=int(seed) + s.seed_offset,
            init_weights=cfgs[-1].out if cfgs else (d.get("init_weights") or recipe.init),
        )
        cfgs.append(TrainConfig.from_dict(d))
    return cfgs


def _stage_record(tc: TrainConfig) -> dict[str, Any]:
    d = tc.to_dict()
    for k in ("progress", "tensorboard", "log_every", "num_workers", "resume"):
        d.pop(k, None)  # how a run is watched, not what it trains
    return d


def _sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _input_digests(tc: TrainConfig, run: Path) -> dict[str, str]:
    """sha256 of each input file a stage names (`_PATH_FIELDS` that are files, e.g. the shipped wrist encoder, and
    the weights file of an `init_weights` checkpoint outside the run, e.g. a recipe's `init`): a finished stage is
    matched by what its inputs hold, not where they were. A stage inside the run is matched by its own marker."""
    out = {k: _sha256(v) for k in _PATH_FIELDS if (v := getattr(tc, k, None)) and Path(v).is_file()}
    init = Path(tc.init_weights) if tc.init_weights else None
    if init is not None and not init.resolve().is_relative_to(run.resolve()):
        weights = init / "model.safetensors" if init.is_dir() else init
        if weights.is_file():
            out["init_weights"] = _sha256(weights)
    return out


def _comparable(
    config: Mapping[str, Any], digests: Mapping[str, str], run: Path, by_digest: set[str]
) -> dict[str, Any]:
    """A stage record as the finished-stage check compares it: paths inside the run's folder relative to it (a run
    folder that moved still matches), and the input files in `by_digest` by content."""
    d = dict(config)
    for k in ("out", "init_weights"):
        v = d.get(k)
        if isinstance(v, str) and Path(v).resolve().is_relative_to(run.resolve()):
            d[k] = "<out>/" + Path(v).resolve().relative_to(run.resolve()).as_posix()
    for k in by_digest:
        d[k] = "sha256:" + digests[k]
    return d


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{int(s // 3600)}h{int(s % 3600 // 60):02d}m" if s >= 3600 else f"{int(s // 60)}m{int(s % 60):02d}s"


def _sum(rows: Sequence[Mapping[str, Any]], key: str) -> float:
    """Sum of a stage-row field, a missing or null value counting 0 (rows from before stages recorded times)."""
    return sum(float(r.get(key) or 0.0) for r in rows)


def _saved_progress(state: Path) -> tuple[int, float]:
    """(steps, wall seconds) that an interrupted stage's saved state (trainer_state/) records in its progress.json;
    (0, 0.0) when it is unreadable (the trainer then reports the problem itself when it resumes)."""
    try:
        prog = json.loads((state / PROGRESS_FILE).read_text())
        return max(0, int(prog.get("step", 0))), float(prog.get("wall_s") or 0.0)
    except (OSError, ValueError, TypeError, AttributeError):
        return 0, 0.0


def copy_servable(run: str | Path, dst: str | Path) -> Path:
    """Copy the servable files of a `w2vla-train` output folder (`SERVABLE`; never trainer_state/ or checkpoints/)
    into `dst`, replacing those already there, world-readable (safetensors writes 0600: a server running as another
    user must read them). FileNotFoundError when `run` is not a training output."""
    src, dst = Path(run), Path(dst)
    missing = [n for n in SERVABLE if not (src / n).exists() and n != "normalization.json"]
    if missing:
        raise FileNotFoundError(f"{src} lacks {missing} (expected a w2vla-train output folder)")
    dst.mkdir(parents=True, exist_ok=True)
    for n in SERVABLE:
        p, q = src / n, dst / n
        if q.is_dir():
            shutil.rmtree(q)
        if p.is_dir():
            shutil.copytree(p, q, copy_function=shutil.copyfile)
        elif p.is_file():
            shutil.copyfile(p, q)
        if q.exists():
            for f in [q, *q.rglob("*")]:
                f.chmod(0o755 if f.is_dir() else 0o644)
    return dst


def run_recipe(
    recipe: Recipe,
    dataset: str | Path,
    out: str | Path,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    say: Any = None,
) -> dict[str, Any]:
    """Train every stage (skipping finished ones), install the last stage's servable files in `out`; returns the
    summary also written to ``out/recipe.json``."""
    from w2vla_core.train.trainer import train

    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    out = Path(out)
    cfgs = stage_configs(recipe, dataset, out, seed=seed, overrides=overrides)
    total = sum(tc.steps for tc in cfgs)
    cpu0 = process_cpu_s()
    rows: list[dict[str, Any]] = []
    for i, (stage, tc) in enumerate(zip(recipe.stages, cfgs, strict=True)):
        sdir = Path(tc.out)
        marker = sdir / STAGE_MARKER
        want = _stage_record(tc)
        digests = _input_digests(tc, out)
        if marker.is_file():
            have = json.loads(marker.read_text())
            h_cfg, h_dig = have.get("config") or {}, have.get("inputs") or {}
            # A marker written before inputs were digested compares them by path.
            both = set(digests) & set(h_dig)
            h_run = Path(h_cfg.get("out") or sdir).parent.parent  # <run>/stages/<i>-<name>
            h_cmp, w_cmp = _comparable(h_cfg, h_dig, h_run, both), _comparable(want, digests, out, both)
            if h_cmp != w_cmp:
                diff = sorted(k for k in set(w_cmp) | set(h_cmp) if w_cmp.get(k) != h_cmp.get(k))
                raise ValueError(
                    f"recipe: {sdir} holds a finished stage trained with another config (fields {diff} differ); "
                    "pass another --out"
                )
            say(f"[recipe {recipe.name}] stage {i + 1}/{len(cfgs)} {stage.name!r}: done, skipped")
            rows.append(have["row"])
            continue
        # Resumed by the trainer's own "auto" rule; its saved steps are done, paid for by the seconds it records.
        state = saved_state(sdir)
        resume = "auto" if state is not None else None
        saved_steps, saved_wall = _saved_progress(state) if state is not None else (0, 0.0)
        done_steps = sum(r["steps"] for r in rows) + saved_steps
        left = total - done_steps
        # Seconds per step of the work done whose time is known, over all its runs (skipped and resumed stages
        # included; a row or saved state from before times were recorded has none).
        timed = [(r["steps"], float(r.get("wall_s") or 0.0)) for r in rows] + [(saved_steps, saved_wall)]
        timed_steps = sum(n for n, w in timed if w > 0)
        spent = sum(w for _, w in timed)
        eta = f", ETA {_fmt_s(left * spent / timed_steps)}" if timed_steps and spent > 0 else ""
        say(
            f"[recipe {recipe.name}] stage {i + 1}/{len(cfgs)} {stage.name!r}: {tc.steps} steps "
            f"({done_steps} of {total} done, {left} left{eta})"
            f"{f' resuming at step {saved_steps}' if resume else ''} -> {sdir}"
        )
        result = train(dataclasses.replace(tc, resume=resume))
        row = {
            "stage": stage.name,
            "steps": tc.steps,
            "seed": tc.seed,
            "init_weights": tc.init_weights,
            # Over every run of the stage (the runs before a resume as their saved state records them).
            "wall_s": result.total_wall_s,
            "cpu_s": result.total_cpu_s,
            "times_complete": result.totals_complete,
            "losses": result.losses,
        }
        rows.append(row)
        marker.write_text(json.dumps({"config": want, "inputs": digests, "row": row}, indent=2))
    copy_servable(cfgs[-1].out, out)
    summary = {
        "recipe": recipe.name,
        "source": recipe.source,
        "dataset": str(dataset),
        "seed": int(seed),
        "checkpoint": str(out),
        "steps": total,
        "wall_s": round(_sum(rows, "wall_s"), 1),
        "cpu_s": round(_sum(rows, "cpu_s"), 1),
        # A row written before stages recorded their time over interruptions counts as unknown.
        "times_complete": all(r.get("times_complete", False) for r in rows),
        "cpu_s_this_run": round(process_cpu_s() - cpu0, 1),
        "stages": rows,
        "configs": [_stage_record(tc) for tc in cfgs],
    }
    (out / "recipe.json").write_text(json.dumps(summary, indent=2))
    say(f"[recipe {recipe.name}] done: {out} ({total} steps)")
    return summary


def describe(names: Sequence[str] | None = None) -> str:
    """One paragraph per built-in recipe (for --list-recipes)."""
    parts = []
    for n in names or list_recipes():
        r = load_recipe(n)
        stages = ", ".join(f"{s.name}" for s in r.stages)
        start = f"\n  starts from: {r.init}" if r.init else ""
        parts.append(
            f"{r.name}: {r.description}\n  stages: {stages} ({r.total_steps} steps){start}\n  data: {r.record}"
        )
    return "\n".join(parts)
