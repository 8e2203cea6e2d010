"""Stage 2 of W2-CoT: the evidence package of one segment.

An :class:`Evidence` holds what an annotator may look at for one candidate segment: the
instruction and its parsed objects, the frame range, keyframe indices per view around the
segment boundaries (images decoded only on request, through an image source), per-arm gripper
facts (start/end closedness, trend, closed fraction, whether the arm already held something)
and motion facts (path length, displacement, moving fraction, share of the total motion), the
rule-derived phase, target and handover roles, the episode draft (all rule segments) and the
previous accepted segments.

    >>> from w2vla_core.cot import evidence, language, segment, synthetic
    >>> ep = synthetic.pick_place(seed=0)
    >>> seg = segment.segment_episode(ep.state, ep.action)
    >>> task = language.parse_instruction(ep.instruction)
    >>> roles = evidence.assign_roles(seg, task)
    >>> ev = evidence.build_evidence(seg, 1, task=task, roles=roles, episode_index=0)
    >>> ev.arms["arm"].rule_phase, ev.arms["arm"].gripper_trend, ev.roles.targets["arm"]
    ('grasp', 'closing', 'puck')
    >>> sorted(ev.to_prompt_dict())[:3]
    ['active_arm', 'arms', 'draft']
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from w2vla_core.cot.language import TaskSpec
from w2vla_core.cot.segment import Segmentation

__all__ = [
    "ArmEvidence",
    "Evidence",
    "EvidenceConfig",
    "Keyframe",
    "SegmentRoles",
    "assign_roles",
    "build_evidence",
]

logger = logging.getLogger(__name__)

#: (view, position) -> encoded image bytes or None
ImageGetter = Callable[[str, int], "bytes | None"]


@dataclass(frozen=True)
class EvidenceConfig:
    """What goes into an evidence package."""

    # keyframes per view inside a segment (start, evenly spaced, end)
    keyframes_per_segment: int = 3
    # frames just outside the segment added on each side as boundary context (0: none)
    boundary_context: int = 1
    # previous accepted segments included
    max_previous: int = 4
    # change of closedness over a segment that counts as a closing or opening trend
    trend_threshold: float = 0.15
    # the gripper start value is read this many frames before the segment (the trend includes its entry)
    entry_frames: int = 1

    def __post_init__(self) -> None:
        if self.keyframes_per_segment < 1:
            raise ValueError(f"EvidenceConfig.keyframes_per_segment must be >= 1, got {self.keyframes_per_segment}")
        if self.boundary_context < 0 or self.max_previous < 0:
            raise ValueError(
                f"EvidenceConfig.boundary_context and max_previous must be >= 0, got "
                f"{self.boundary_context}, {self.max_previous}"
            )


@dataclass(frozen=True)
class ArmEvidence:
    """State/action facts of one arm over one segment (closedness: 0 open, 1 closed)."""

    # arm name
    arm: str
    # phase from the rule segmentation
    rule_phase: str
    # closedness at the segment start (read ``entry_frames`` before it)
    gripper_start: float
    # closedness at the segment end
    gripper_end: float
    # "closing", "opening" or "steady"
    gripper_trend: str
    # fraction of frames the gripper is closed (hysteresis, jitter included)
    closed_fraction: float
    # the arm holds an object at the segment start (cleaned hold mask)
    holding_at_start: bool
    # the arm held an object at some point before this segment
    held_before: bool
    # fraction of frames the arm moves
    moving_fraction: float
    # mean speed (motion units per frame)
    mean_speed: float
    # path length over the segment (motion units)
    path_length: float
    # net displacement from start to end (motion units per dimension)
    displacement: tuple[float, ...]
    # this arm's share of the summed path length of all arms (1.0 for one arm)
    motion_share: float
    # change of the arm's action entering the segment (a command switch marks a boundary)
    action_change_at_start: float = 0.0
    # largest frame-to-frame action change inside the segment
    action_change_max: float = 0.0

    @property
    def open_throughout(self) -> bool:
        """The gripper is open over (almost) the whole segment and does not close."""
        return self.closed_fraction < 0.2 and self.gripper_trend != "closing"

    @property
    def closed_throughout(self) -> bool:
        """The gripper is closed over (almost) the whole segment and does not open."""
        return self.closed_fraction > 0.8 and self.gripper_trend != "opening"


@dataclass(frozen=True)
class SegmentRoles:
    """Rule-derived objects and handover roles of one segment."""

    # manipulated object per arm (None: nothing, e.g. an idle arm)
    targets: Mapping[str, str | None]
    # destination per arm (None: none)
    destinations: Mapping[str, str | None]
    # (giver, receiver) when the segment is part of a handover
    handover: tuple[str, str] | None = None
    # "grasp" (the receiver closes on the held object) or "release" (the giver lets go), else None
    handover_stage: str | None = None


@dataclass(frozen=True)
class Keyframe:
    """One keyframe: a view at a frame."""

    # camera name
    view: str
    # frame_index value
    frame_index: int
    # position in the episode arrays
    position: int


@dataclass(frozen=True)
class Evidence:
    """The evidence package of one segment."""

    # episode index
    episode_index: int
    # segment index within the episode
    segment_id: int
    # the instruction
    instruction: str
    # parsed objects and destination
    task: TaskSpec
    # first frame position (inclusive)
    start: int
    # last frame position (exclusive)
    end: int
    # frame_index of the first and the last frame (inclusive)
    frame_range: tuple[int, int]
    # frames in the episode
    num_frames: int
    # arm names in render order
    arm_names: tuple[str, ...]
    # per-arm facts
    arms: Mapping[str, ArmEvidence]
    # active arm from the dominant motion ("both", "none" or an arm name)
    active_arm: str
    # rule-derived objects and handover roles
    roles: SegmentRoles
    # keyframes around the boundaries (all views at the same frames)
    keyframes: tuple[Keyframe, ...]
    # the rule segmentation of the whole episode: segment_id, frame range, phases
    draft: tuple[Mapping[str, Any], ...]
    # the previous accepted segments (oldest first): segment_id, frame range, phases, subtask
    previous: tuple[Mapping[str, Any], ...]
    # loads encoded keyframe images lazily (None: no images)
    image_getter: ImageGetter | None = field(default=None, repr=False, compare=False)

    @property
    def rule_phases(self) -> dict[str, str]:
        """Phase per arm from the rule segmentation."""
        return {a: self.arms[a].rule_phase for a in self.arm_names}

    def images(self) -> list[tuple[Keyframe, bytes]]:
        """Decode the keyframes (only those available), in keyframe order."""
        if self.image_getter is None:
            return []
        out = []
        for kf in self.keyframes:
            data = self.image_getter(kf.view, kf.position)
            if data:
                out.append((kf, data))
        return out

    def to_prompt_dict(self) -> dict[str, Any]:
        """The package as JSON-serializable data for a VLM prompt (images excluded)."""
        return {
            "episode_index": self.episode_index,
            "segment_id": self.segment_id,
            "instruction": self.instruction,
            "parsed_task": {
                "objects": list(self.task.objects),
                "destination": self.task.destination,
                "preposition": self.task.preposition,
            },
            "frame_range": list(self.frame_range),
            "episode_frames": self.num_frames,
            "arms": {
                a: {
                    "rule_phase": ev.rule_phase,
                    "gripper_start": round(ev.gripper_start, 3),
                    "gripper_end": round(ev.gripper_end, 3),
                    "gripper_trend": ev.gripper_trend,
                    "closed_fraction": round(ev.closed_fraction, 3),
                    "holding_at_start": ev.holding_at_start,
                    "held_before": ev.held_before,
                    "moving_fraction": round(ev.moving_fraction, 3),
                    "path_length": round(ev.path_length, 4),
                    "displacement": [round(v, 4) for v in ev.displacement],
                    "motion_share": round(ev.motion_share, 3),
                    "action_change_at_start": round(ev.action_change_at_start, 4),
                    "action_change_max": round(ev.action_change_max, 4),
                    "rule_target": self.roles.targets.get(a),
                    "rule_destination": self.roles.destinations.get(a),
                }
                for a, ev in self.arms.items()
            },
            "active_arm": self.active_arm,
            "handover": (
                {
                    "giver": self.roles.handover[0],
                    "receiver": self.roles.handover[1],
                    "stage": self.roles.handover_stage,
                }
                if self.roles.handover
                else None
            ),
            "keyframes": [{"view": k.view, "frame_index": k.frame_index} for k in self.keyframes],
            "draft": [dict(d) for d in self.draft],
            "previous": [dict(p) for p in self.previous],
        }


# ----------------------------------------------------------------------------------------------
# roles: which object each arm handles, handovers
# ----------------------------------------------------------------------------------------------


def assign_roles(seg: Segmentation, task: TaskSpec) -> tuple[SegmentRoles, ...]:
    """Objects per arm and handover roles for every segment of ``seg``.

    Holds are visited in time order. A hold that starts while another arm holds, and outlives
    that arm's hold, is a handover of the same object (giver: the other arm). Otherwise the hold
    takes the next object of the instruction; a second arm closing while the first still holds
    (not a handover) takes the destination object when the instruction names one ("insert the
    peg into the socket"), and carries nothing to a destination.
    """
    names = tuple(seg.tracks)
    holds = sorted((h[0], h[1], arm) for arm in names for h in seg.tracks[arm].holds)
    obj_of: dict[tuple[str, int], str] = {}
    handovers: dict[tuple[str, int], tuple[str, int]] = {}  # receiver hold -> giver hold
    used_destination = False
    k = 0
    for s, e, arm in holds:
        concurrent = [(s2, e2, a2) for s2, e2, a2 in holds if a2 != arm and s2 < s < e2]
        giver = next(((s2, e2, a2) for s2, e2, a2 in concurrent if e2 < e), None)
        if giver is not None:
            obj_of[(arm, s)] = obj_of.get((giver[2], giver[0]), task.object_at(k))
            handovers[(arm, s)] = (giver[2], giver[0])
            continue
        if concurrent and task.destination and not used_destination:
            obj_of[(arm, s)] = task.destination
            used_destination = True
            continue
        obj_of[(arm, s)] = task.object_at(k)
        k += 1
    givers = {v: key for key, v in handovers.items()}  # giver hold -> receiver hold

    out = []
    for segment in seg.segments:
        targets: dict[str, str | None] = {}
        dests: dict[str, str | None] = {}
        handover: tuple[str, str] | None = None
        stage: str | None = None
        for arm in names:
            phase = segment.phases[arm]
            arm_holds = seg.tracks[arm].holds
            current = next((h for h in arm_holds if h[0] <= segment.start < h[1]), None)
            upcoming = next((h for h in arm_holds if h[0] >= segment.start), None)
            past = next((h for h in reversed(arm_holds) if h[1] <= segment.start), None)
            if phase in ("approach", "grasp") and upcoming is not None and (current is None or phase == "approach"):
                hold = upcoming
            elif current is not None:
                hold = current
            elif phase in ("release", "withdraw", "still") and past is not None:
                hold = past
            else:
                hold = upcoming or past
            if phase == "still" and hold is None:
                targets[arm] = None
            elif hold is None:
                targets[arm] = task.object_at(0)
            else:
                targets[arm] = obj_of.get((arm, hold[0]), task.object_at(0))
            dest = task.destination
            if targets[arm] is not None and targets[arm] == task.destination:
                dest = None
            if hold is not None and (arm, hold[0]) in givers:
                receiver = givers[(arm, hold[0])][0]
                dest = f"{receiver} gripper"
                handover = (arm, receiver)
                if phase == "release":
                    stage = "release"
            if hold is not None and (arm, hold[0]) in handovers:
                giver_arm = handovers[(arm, hold[0])][0]
                handover = (giver_arm, arm)
                if phase == "grasp":
                    stage = "grasp"
            dests[arm] = dest
        out.append(SegmentRoles(targets=targets, destinations=dests, handover=handover, handover_stage=stage))
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# the package
# ----------------------------------------------------------------------------------------------


def _keyframe_positions(start: int, end: int, n: int, cfg: EvidenceConfig) -> list[int]:
    k = cfg.keyframes_per_segment
    inside = [start] if k == 1 or end - start <= 1 else list(np.linspace(start, end - 1, k).round().astype(int))
    ctx = []
    if cfg.boundary_context:
        if start - cfg.boundary_context >= 0:
            ctx.append(start - cfg.boundary_context)
        if end - 1 + cfg.boundary_context < n:
            ctx.append(end - 1 + cfg.boundary_context)
    return sorted({int(p) for p in inside + ctx})


def build_evidence(
    seg: Segmentation,
    segment_id: int,
    *,
    task: TaskSpec,
    roles: Sequence[SegmentRoles],
    episode_index: int = 0,
    frame_index: npt.ArrayLike | None = None,
    views: Sequence[str] = (),
    image_getter: ImageGetter | None = None,
    previous: Sequence[Mapping[str, Any]] = (),
    config: EvidenceConfig | None = None,
) -> Evidence:
    """Build the evidence package of segment ``segment_id``.

    Args:
        seg: the episode's segmentation.
        segment_id: which segment.
        task: the parsed instruction.
        roles: the output of :func:`assign_roles` for ``seg``.
        episode_index: the episode index (metadata).
        frame_index: (T,) frame_index values (default 0..T-1).
        views: camera names for the keyframes.
        image_getter: ``(view, position) -> encoded bytes``; None sends no images.
        previous: summaries of the previous accepted segments (oldest first).
        config: the evidence config.
    """
    cfg = config or EvidenceConfig()
    segment = seg.segments[segment_id]
    s, e, n = segment.start, segment.end, seg.num_frames
    fi = np.arange(n) if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    total_path = sum(float(t.speed[s:e].sum()) for t in seg.tracks.values())
    arms: dict[str, ArmEvidence] = {}
    for name, track in seg.tracks.items():
        c = track.closedness
        g0, g1 = float(c[max(0, s - cfg.entry_frames)]), float(c[e - 1])
        trend = "closing" if g1 - g0 > cfg.trend_threshold else "opening" if g0 - g1 > cfg.trend_threshold else "steady"
        path = float(track.speed[s:e].sum())
        arms[name] = ArmEvidence(
            arm=name,
            rule_phase=segment.phases[name],
            gripper_start=g0,
            gripper_end=g1,
            gripper_trend=trend,
            closed_fraction=float(np.mean(track.closed[s:e])),
            holding_at_start=bool(track.holding[s]),
            held_before=any(h[0] < s for h in track.holds),
            moving_fraction=float(np.mean(track.moving[s:e])),
            mean_speed=float(np.mean(track.speed[s:e])),
            path_length=path,
            displacement=tuple(float(v) for v in (track.position[e - 1] - track.position[s])),
            motion_share=path / total_path if total_path > 0 else (1.0 if len(seg.tracks) == 1 else 0.0),
            action_change_at_start=float(track.action_change[s]),
            action_change_max=float(track.action_change[s + 1 : e].max()) if e - s > 1 else 0.0,
        )
    keyframes = tuple(
        Keyframe(view=v, frame_index=int(fi[p]), position=p) for p in _keyframe_positions(s, e, n, cfg) for v in views
    )
    draft = tuple(
        {
            "segment_id": d.segment_id,
            "frame_range": [int(fi[d.start]), int(fi[d.end - 1])],
            "phases": dict(d.phases),
            "active_arm": d.active_arm,
        }
        for d in seg.segments
    )
    prev = tuple(previous[-cfg.max_previous :]) if cfg.max_previous else ()
    return Evidence(
        episode_index=episode_index,
        segment_id=segment_id,
        instruction=task.instruction,
        task=task,
        start=s,
        end=e,
        frame_range=(int(fi[s]), int(fi[e - 1])),
        num_frames=n,
        arm_names=tuple(seg.tracks),
        arms=arms,
        active_arm=segment.active_arm,
        roles=roles[segment_id],
        keyframes=keyframes,
        draft=draft,
        previous=prev,
        image_getter=image_getter,
    )
