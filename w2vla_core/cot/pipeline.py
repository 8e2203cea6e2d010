"""The W2-CoT pipeline for one episode: segment → evidence → propose → verify → merge → render.

    >>> from w2vla_core.cot import annotators, pipeline, synthetic
    >>> ep = synthetic.pick_place(seed=0)
    >>> result = pipeline.annotate_arrays(ep.state, ep.action, ep.instruction, annotator=annotators.RulesAnnotator())
    >>> for text in result.cots[:2]:
    ...     print(text.split(" Reasoning:")[0])
    Subtask: Approach the puck (step 1 of 6).
    Subtask: Grasp the puck (step 2 of 6).
    >>> len(result.frame_cots) == len(ep.state), dict(result.repairs)
    (True, {})

:class:`PipelineConfig` bundles the stage configs; :func:`annotate_episode` runs one episode of a
:class:`~w2vla_core.cot.lerobot_io.LeRobotDataset` (with lazy keyframe images).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from w2vla_core.cot.annotators import Annotator, RulesAnnotator
from w2vla_core.cot.evidence import EvidenceConfig, ImageGetter, assign_roles, build_evidence
from w2vla_core.cot.language import normalize_phase, parse_instruction
from w2vla_core.cot.lerobot_io import EpisodeData, LeRobotDataset
from w2vla_core.cot.render import RenderConfig, render_cot
from w2vla_core.cot.segment import Segmentation, SegmentConfig, segment_episode
from w2vla_core.cot.verify import Annotation, VerifyConfig, expand_to_frames, merge_annotations, verify_proposal

__all__ = [
    "EpisodeResult",
    "PipelineConfig",
    "annotate_arrays",
    "annotate_episode",
    "expert_sequence",
    "stage_sequence",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineConfig:
    """All stage configs."""

    # segmentation thresholds and the arm layout
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    # evidence package contents
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    # verification and normalization options
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    # rendering options
    render: RenderConfig = field(default_factory=RenderConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serializable form (for the report and the resume fingerprint)."""
        return asdict(self)


@dataclass(frozen=True)
class EpisodeResult:
    """Everything one episode produced."""

    # episode index
    episode_index: int
    # the instruction
    instruction: str
    # accepted, merged annotations in time order
    annotations: tuple[Annotation, ...]
    # the rendered string of each annotation
    cots: tuple[str, ...]
    # (T,) index into annotations for every frame position
    frame_owner: npt.NDArray[np.int64]
    # (T,) frame_index values
    frame_index: npt.NDArray[np.int64]
    # repairs by rule name
    repairs: Counter[str]
    # fallbacks to rules by reason
    fallbacks: Counter[str]
    # number of candidate segments before merging
    candidate_segments: int
    # the segmentation (not persisted)
    segmentation: Segmentation | None = field(default=None, repr=False, compare=False)

    @property
    def frame_cots(self) -> list[str]:
        """The rendered string of every frame."""
        return [self.cots[k] for k in self.frame_owner]


def stage_sequence(annotations: Sequence[Annotation]) -> list[str]:
    """The sequence of stages (per arm joined as ``left=..;right=..`` for several arms), without repeats."""
    out: list[str] = []
    for ann in annotations:
        key = (
            next(iter(ann.phases.values()))
            if len(ann.phases) == 1
            else ";".join(f"{a}={p}" for a, p in ann.phases.items())
        )
        if not out or out[-1] != key:
            out.append(key)
    return out


def expert_sequence(labels: Sequence[Any]) -> list[str] | None:
    """The stage sequence of per-frame expert phase labels, comparable with :func:`stage_sequence`.

    Labels are phase names or synonyms, or ``left=...;right=...`` per arm; None when a label is
    no known phase.
    """
    out: list[str] = []
    for raw in labels:
        text = "" if raw is None else str(raw)
        if "=" in text:
            parts = []
            for item in text.split(";"):
                arm, _, value = item.partition("=")
                phase = normalize_phase(value)
                if phase is None:
                    return None
                parts.append(f"{arm.strip()}={phase}")
            key = ";".join(parts)
        else:
            phase = normalize_phase(text)
            if phase is None:
                return None
            key = phase
        if not out or out[-1] != key:
            out.append(key)
    return out


def annotate_arrays(
    state: npt.ArrayLike | None,
    action: npt.ArrayLike | None,
    instruction: str,
    *,
    annotator: Annotator | None = None,
    config: PipelineConfig | None = None,
    episode_index: int = 0,
    frame_index: npt.ArrayLike | None = None,
    views: Sequence[str] = (),
    image_getter: ImageGetter | None = None,
) -> EpisodeResult:
    """Annotate one episode given as arrays.

    Args:
        state: (T, S) states or None.
        action: (T, A) actions or None.
        instruction: the task instruction.
        annotator: proposal source (default: rules).
        config: stage configs.
        episode_index: metadata.
        frame_index: (T,) frame_index values (default 0..T-1).
        views: camera names for keyframes.
        image_getter: ``(view, position) -> encoded image`` for annotators that look at pixels.
    """
    cfg = config or PipelineConfig()
    annotator = annotator or RulesAnnotator()
    seg = segment_episode(state, action, cfg.segment)
    n = seg.num_frames
    fi = np.arange(n, dtype=np.int64) if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    task = parse_instruction(instruction)
    roles = assign_roles(seg, task)
    accepted: list[Annotation] = []
    fallbacks: Counter[str] = Counter()
    for segment in seg.segments:
        ev = build_evidence(
            seg,
            segment.segment_id,
            task=task,
            roles=roles,
            episode_index=episode_index,
            frame_index=fi,
            views=views,
            image_getter=image_getter,
            previous=[a.summary() for a in accepted],
            config=cfg.evidence,
        )
        proposal = annotator.propose(ev)
        if proposal.fallback_reason:
            fallbacks[proposal.fallback_reason] += 1
        accepted.append(verify_proposal(proposal, ev, accepted, cfg.verify))
    repairs = Counter(r for a in accepted for r in a.repairs)
    final = merge_annotations(accepted)
    total = len(final)
    cots = tuple(
        render_cot(
            a.subtask, a.reasoning, a.wrist, cfg.segment.arm_names, step=(k + 1, total) if cfg.render.progress else None
        )
        for k, a in enumerate(final)
    )
    owner = expand_to_frames(final, n)
    return EpisodeResult(
        episode_index=episode_index,
        instruction=instruction,
        annotations=tuple(final),
        cots=cots,
        frame_owner=owner,
        frame_index=fi,
        repairs=repairs,
        fallbacks=fallbacks,
        candidate_segments=len(seg.segments),
        segmentation=seg,
    )


def annotate_episode(
    dataset: LeRobotDataset,
    episode: EpisodeData,
    *,
    annotator: Annotator | None = None,
    config: PipelineConfig | None = None,
) -> EpisodeResult:
    """Annotate one episode of a LeRobot dataset (keyframe images are loaded only if the annotator asks)."""
    source = dataset.image_source(episode)
    return annotate_arrays(
        episode.state,
        episode.action,
        episode.instruction,
        annotator=annotator,
        config=config,
        episode_index=episode.episode_index,
        frame_index=episode.frame_index,
        views=source.views,
        image_getter=source.get,
    )
