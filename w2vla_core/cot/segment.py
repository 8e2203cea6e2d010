"""Stage 1 of W2-CoT: segment a trajectory into manipulation phases from state and actions.

Per arm, the gripper signal (a state or action entry, either polarity) becomes a closedness in
[0, 1]; a moving median removes spikes, a hysteresis relative to the episode's open level gives
the closed mask, and short closures (jitter), short openings between two closures (a slip) and a
hold followed by a new grasp at the same place (a failed grasp, then a re-grasp) are removed, so
none of them creates a stage. The arm's speed (end-effector or joint motion) then splits each
hold into grasp → carry/hold → place → release and each open stretch into approach, withdraw or
still. Stages shorter than the configured minimums merge into their neighbours. For two arms,
the per-arm boundaries are snapped together and each segment gets an active arm from the
dominant motion; a giver's opening that starts while the receiver is still closing is projected
to a hold (handover order).

    >>> import numpy as np
    >>> from w2vla_core.cot import segment, synthetic
    >>> ep = synthetic.pick_place(seed=0)                      # Meta-World-like state/action
    >>> seg = segment.segment_episode(ep.state, ep.action, segment.get_segment_config("metaworld"))
    >>> [s.phases["arm"] for s in seg.segments]
    ['approach', 'grasp', 'carry', 'place', 'release', 'withdraw']

Presets: ``metaworld`` (state ``[x, y, z, gripper_opening]``, opening 1 = open; action
``[dx, dy, dz, grip]``) and ``aloha`` (14-D ``[left 6 joints, left gripper, right 6 joints, right
gripper]``, gripper 1 = open). Build other layouts with :class:`ArmSpec`.
"""

from __future__ import annotations

import difflib
import itertools
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from w2vla_core.cot.language import GRIPPER_PHASES, PHASES

__all__ = [
    "SEGMENT_PRESETS",
    "ArmSpec",
    "ArmTrack",
    "Segment",
    "SegmentConfig",
    "Segmentation",
    "get_segment_config",
    "segment_episode",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ArmSpec:
    """Where one arm's gripper and motion live in the state/action vectors."""

    # arm name used in metadata and bimanual text ("arm" for one arm, "left"/"right" for two)
    name: str = "arm"
    # vector the gripper signal is read from: "state" or "action"
    gripper_source: str = "state"
    # index of the gripper signal in that vector
    gripper_index: int = 3
    # raw gripper value of a fully open gripper (with gripper_closed_value it sets the polarity)
    gripper_open_value: float = 1.0
    # raw gripper value of a fully closed gripper
    gripper_closed_value: float = 0.0
    # vector the arm's position is read from: "state" or "action"
    motion_source: str = "state"
    # indices of the position (end-effector xyz or joint angles) in that vector
    motion_indices: tuple[int, ...] = (0, 1, 2)
    # True when those entries are per-step deltas (speed = their norm, not the norm of their difference)
    motion_is_delta: bool = False
    # factor applied to the speed (brings joints in rad and xyz in m to comparable units)
    motion_scale: float = 1.0
    # this arm's entries of the action vector whose changes are reported as evidence (empty: none)
    action_indices: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        for name in ("gripper_source", "motion_source"):
            if getattr(self, name) not in ("state", "action"):
                raise ValueError(f"ArmSpec.{name} must be 'state' or 'action', got {getattr(self, name)!r}")
        if self.gripper_open_value == self.gripper_closed_value:
            raise ValueError(
                f"ArmSpec.gripper_open_value and gripper_closed_value must differ, both are {self.gripper_open_value}"
            )
        if not self.motion_indices:
            raise ValueError("ArmSpec.motion_indices must name at least one index")
        if self.gripper_index < 0 or min(self.motion_indices) < 0:
            raise ValueError(f"ArmSpec indices must be >= 0, got {self.gripper_index}, {self.motion_indices}")


@dataclass(frozen=True)
class SegmentConfig:
    """Thresholds of the segmenter (frames are dataset frames; closedness is in [0, 1])."""

    # the arms, left before right for bimanual data
    arms: tuple[ArmSpec, ...] = (ArmSpec(),)
    # moving-median window (frames, odd) applied to gripper closedness and speed
    smooth_window: int = 5
    # rise of closedness above the open reference that closes the hysteresis
    close_delta: float = 0.25
    # rise of closedness above the open reference below which a closed gripper is open again
    open_delta: float = 0.12
    # quantile of the episode's closedness taken as the open reference
    open_reference_quantile: float = 0.02
    # the open reference never exceeds this closedness (an always-closed gripper still reads closed)
    open_reference_max: float = 0.5
    # closed runs shorter than this are jitter, not a grasp
    min_hold_frames: int = 4
    # open gaps shorter than this between two closed runs are a slip and a re-grasp: one hold
    retry_gap_frames: int = 10
    # a hold followed by a grasp starting within this distance (motion units) of its own start is a failed grasp
    retry_radius: float = 0.03
    # stages shorter than this merge into a neighbour
    min_stage_frames: int = 4
    # minimum length of a grasp or release stage
    min_transition_frames: int = 3
    # after the gripper settles the grasp stage goes on for at most this many frames while the arm is slow
    max_grasp_extend_frames: int = 8
    # frames of the neighbouring open stretch used to measure the open level around a transition
    level_window: int = 10
    # closedness tolerance at the start and end of a gripper transition
    transition_eps: float = 0.05
    # slow stretches (hold, still) shorter than this merge into the motion around them
    min_still_frames: int = 10
    # post-release motion shorter than this is not a withdraw stage
    min_withdraw_frames: int = 5
    # an arm moves when its speed exceeds this fraction of the episode's 95th-percentile speed (all arms)
    move_fraction: float = 0.2
    # speed floor (motion units per frame) below which an arm never counts as moving
    min_move_speed: float = 1e-4
    # the end of a carry slower than this fraction of its peak speed, before a release, is the place stage
    place_fraction: float = 0.5
    # an arm dominates a segment when its motion exceeds the other's by this factor (else both are active)
    dominance_ratio: float = 2.0
    # a gripper closed at the first frame holds an object (False: that closure is ignored until it opens)
    initial_closed_is_hold: bool = False

    def __post_init__(self) -> None:
        if not self.arms:
            raise ValueError("SegmentConfig.arms must hold at least one ArmSpec")
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError(f"SegmentConfig.arms names must be unique, got {names}")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError(f"SegmentConfig.smooth_window must be odd and >= 1, got {self.smooth_window}")
        if not 0.0 < self.open_delta < self.close_delta:
            raise ValueError(
                f"SegmentConfig needs 0 < open_delta < close_delta, got {self.open_delta}, {self.close_delta}"
            )
        for name in ("min_hold_frames", "min_stage_frames", "min_transition_frames", "min_still_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"SegmentConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.dominance_ratio < 1.0:
            raise ValueError(f"SegmentConfig.dominance_ratio must be >= 1, got {self.dominance_ratio}")

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm names in render order."""
        return tuple(a.name for a in self.arms)


_ALOHA_ARMS = (
    ArmSpec(name="left", gripper_index=6, motion_indices=(0, 1, 2, 3, 4, 5), action_indices=(0, 1, 2, 3, 4, 5)),
    ArmSpec(name="right", gripper_index=13, motion_indices=(7, 8, 9, 10, 11, 12), action_indices=(7, 8, 9, 10, 11, 12)),
)

#: Named segmenter settings ("metaworld": one arm, state [x, y, z, opening]; "aloha": 14-D bimanual joints).
SEGMENT_PRESETS: Mapping[str, SegmentConfig] = {
    "metaworld": SegmentConfig(),
    "metaworld-action-gripper": SegmentConfig(
        arms=(ArmSpec(gripper_source="action", gripper_index=3, gripper_open_value=-1.0, gripper_closed_value=1.0),)
    ),
    "aloha": SegmentConfig(
        arms=_ALOHA_ARMS,
        retry_gap_frames=25,
        retry_radius=0.1,
        min_hold_frames=8,
        min_stage_frames=8,
        min_transition_frames=5,
        max_grasp_extend_frames=15,
        level_window=20,
        min_still_frames=20,
        min_withdraw_frames=10,
    ),
}


def get_segment_config(name: str) -> SegmentConfig:
    """Look up a preset of :data:`SEGMENT_PRESETS`; raises ValueError with the closest name."""
    if name in SEGMENT_PRESETS:
        return SEGMENT_PRESETS[name]
    close = difflib.get_close_matches(name, list(SEGMENT_PRESETS), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown segment preset {name!r} (known: {sorted(SEGMENT_PRESETS)}){hint}")


@dataclass(frozen=True)
class ArmTrack:
    """Per-arm signals and per-frame phase labels of one episode (arrays of length T)."""

    # arm name
    name: str
    # smoothed closedness in nominal [0, 1] (0 open, 1 closed), (T,)
    closedness: npt.NDArray[np.float64]
    # gripper closed by the hysteresis alone (the physical state, jitter included), (T,)
    closed: npt.NDArray[np.bool_]
    # closed while holding an object after jitter/retry cleaning and initial-closure handling, (T,)
    holding: npt.NDArray[np.bool_]
    # smoothed speed (motion units per frame), (T,)
    speed: npt.NDArray[np.float64]
    # norm of the change of this arm's action entries from the previous frame (0 without actions), (T,)
    action_change: npt.NDArray[np.float64]
    # arm position (end-effector or joints; cumulative sum for delta motion), (T, D)
    position: npt.NDArray[np.float64]
    # moving mask (speed above the episode's threshold), (T,)
    moving: npt.NDArray[np.bool_]
    # per-frame phase label, (T,)
    labels: tuple[str, ...]
    # hold intervals [start, end) after cleaning
    holds: tuple[tuple[int, int], ...]
    # closedness of the open gripper in this episode
    open_reference: float


@dataclass(frozen=True)
class Segment:
    """One candidate stage: a frame range [start, end) (positions in the episode) and a phase per arm."""

    # 0-based index within the episode
    segment_id: int
    # first frame position (inclusive)
    start: int
    # last frame position (exclusive)
    end: int
    # phase per arm name
    phases: Mapping[str, str]
    # arm with the dominant activity: an arm name, "both", or "none"
    active_arm: str

    @property
    def length(self) -> int:
        """Number of frames."""
        return self.end - self.start


@dataclass(frozen=True)
class Segmentation:
    """The result of :func:`segment_episode`."""

    # number of frames
    num_frames: int
    # per-arm signals and labels, in arm order
    tracks: Mapping[str, ArmTrack]
    # the segments covering [0, num_frames) without gaps
    segments: tuple[Segment, ...]
    # speed threshold used for "moving"
    move_threshold: float
    # the config used
    config: SegmentConfig = field(repr=False)


# ----------------------------------------------------------------------------------------------
# signal helpers
# ----------------------------------------------------------------------------------------------


def _moving_median(x: npt.NDArray[np.float64], window: int) -> npt.NDArray[np.float64]:
    if window <= 1 or len(x) < 2:
        return x.astype(np.float64, copy=True)
    half = window // 2
    padded = np.pad(x.astype(np.float64), (half, half), mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, window), axis=-1)


def _runs(values: Sequence[object]) -> list[tuple[object, int, int]]:
    """Maximal runs of equal values as (value, start, end)."""
    out: list[tuple[object, int, int]] = []
    start = 0
    for t in range(1, len(values) + 1):
        if t == len(values) or values[t] != values[start]:
            out.append((values[start], start, t))
            start = t
    return out


def _hysteresis(c: npt.NDArray[np.float64], high: float, low: float) -> npt.NDArray[np.bool_]:
    closed = np.zeros(len(c), dtype=bool)
    state = bool(len(c) and c[0] >= high)
    for t, v in enumerate(c):
        if state and v < low:
            state = False
        elif not state and v >= high:
            state = True
        closed[t] = state
    return closed


def _column(vectors: npt.NDArray[np.float64] | None, index: int, what: str, arm: str) -> npt.NDArray[np.float64]:
    if vectors is None:
        raise ValueError(f"arm {arm!r} reads its {what} from a vector the episode does not have")
    if vectors.ndim != 2 or index >= vectors.shape[1]:
        raise ValueError(f"arm {arm!r}: {what} index {index} is out of range for a vector of shape {vectors.shape}")
    return vectors[:, index].astype(np.float64)


def _arm_signals(
    arm: ArmSpec,
    state: npt.NDArray[np.float64] | None,
    action: npt.NDArray[np.float64] | None,
    cfg: SegmentConfig,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Closedness (smoothed), speed (smoothed) and position of one arm."""
    src = state if arm.gripper_source == "state" else action
    raw = _column(src, arm.gripper_index, "gripper", arm.name)
    closedness = (raw - arm.gripper_open_value) / (arm.gripper_closed_value - arm.gripper_open_value)
    closedness = _moving_median(np.clip(closedness, -0.5, 1.5), cfg.smooth_window)
    msrc = state if arm.motion_source == "state" else action
    cols = np.stack([_column(msrc, i, "motion", arm.name) for i in arm.motion_indices], axis=1)  # (T, D)
    if arm.motion_is_delta:
        speed = np.linalg.norm(cols, axis=1)
        position = np.cumsum(cols, axis=0)
    else:
        position = cols
        diff = np.linalg.norm(np.diff(cols, axis=0), axis=1)
        speed = np.concatenate([diff[:1], diff]) if len(diff) else np.zeros(len(cols))
    speed = _moving_median(speed * arm.motion_scale, cfg.smooth_window)
    return closedness, speed, position * arm.motion_scale


# ----------------------------------------------------------------------------------------------
# holds: jitter, slips and failed grasps
# ----------------------------------------------------------------------------------------------


def _clean_holds(
    closed: npt.NDArray[np.bool_], position: npt.NDArray[np.float64], cfg: SegmentConfig
) -> tuple[npt.NDArray[np.bool_], list[tuple[int, int]], list[int]]:
    """Remove jitter, slips and failed grasps from the closed mask.

    Returns the holding mask, its holds [start, end), and the frames where a retried grasp closed
    again (the grasp stage of that hold lasts until the last re-grasp has settled).
    """
    mask = closed.copy()
    n = len(mask)
    regrasps: list[int] = []

    def holds_of(m: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
        return [(s, e) for v, s, e in _runs(list(m)) if v]

    def drop_short(m: npt.NDArray[np.bool_]) -> None:
        for s, e in holds_of(m):
            if e - s < cfg.min_hold_frames and not (s == 0 and cfg.initial_closed_is_hold and e == n):
                m[s:e] = False

    def near(a: int, b: int) -> bool:
        return float(np.linalg.norm(position[a] - position[b])) < cfg.retry_radius

    drop_short(mask)  # jitter first, so that spikes close together never bridge into a hold
    changed = True
    while changed:  # a failed grasp: the gripper opens, re-approaches and grasps again where it started
        changed = False
        holds = holds_of(mask)
        for (s1, e1), (s2, _) in itertools.pairwise(holds):
            initial = s1 == 0 and not cfg.initial_closed_is_hold
            if not initial and s2 - e1 >= cfg.retry_gap_frames and near(s1, s2):
                mask[s1:e1] = False
                changed = True
                break
    holds = holds_of(mask)
    for (s1, e1), (s2, _) in itertools.pairwise(holds):
        if s2 - e1 < cfg.retry_gap_frames:  # a slip or a signal dropout: one hold
            mask[e1:s2] = True
            if near(s1, e1 - 1):  # nothing was carried yet: a retried grasp
                regrasps.append(s2)
    drop_short(mask)
    holds = holds_of(mask)
    if holds and holds[0][0] == 0 and not cfg.initial_closed_is_hold:
        mask[: holds[0][1]] = False  # a gripper closed at the start holds nothing until it first opens
        holds = holds[1:]
    return mask, holds, regrasps


# ----------------------------------------------------------------------------------------------
# per-arm labels
# ----------------------------------------------------------------------------------------------


def _label_arm(
    c: npt.NDArray[np.float64],
    speed: npt.NDArray[np.float64],
    moving: npt.NDArray[np.bool_],
    holds: list[tuple[int, int]],
    regrasps: list[int],
    open_ref: float,
    cfg: SegmentConfig,
) -> list[str]:
    n = len(c)
    labels = [""] * n
    eps = cfg.transition_eps
    prev_end = 0
    for i, (s, e) in enumerate(holds):
        next_start = holds[i + 1][0] if i + 1 < len(holds) else n
        before = c[max(prev_end, s - cfg.level_window) : s]
        open_before = float(np.median(before)) if len(before) else open_ref
        hold_level = float(np.median(c[s:e]))
        # grasp: from the start of the closing to the settled closure, then while the arm stays slow
        g0 = s
        while g0 > prev_end and c[g0 - 1] > open_before + eps:
            g0 -= 1
        g1 = max([s, *(r for r in regrasps if s < r < e)])
        while g1 < e and c[g1] < hold_level - eps:
            g1 += 1
        g1 = min(max(g1, g0 + cfg.min_transition_frames), e)
        extend = 0
        while g1 < e and extend < cfg.max_grasp_extend_frames and not moving[g1]:
            g1 += 1
            extend += 1
        if s == 0:  # held from the first frame (initial_closed_is_hold): no grasp stage
            g0 = g1 = 0
        released = e < n
        r0 = r1 = e
        if released:
            after = c[e : min(next_start, e + cfg.level_window)]
            open_after = float(np.median(after)) if len(after) else open_ref
            while r0 > g1 and c[r0 - 1] < hold_level - eps:
                r0 -= 1
            while r1 < next_start and c[r1] > open_after + eps:
                r1 += 1
            r1 = min(max(r1, r0 + cfg.min_transition_frames), next_start)
            if r1 - r0 < cfg.min_transition_frames:
                r0 = max(g1, r1 - cfg.min_transition_frames)
        for t in range(g0, g1):
            labels[t] = "grasp"
        for t in range(g1, r0):
            labels[t] = "carry" if moving[t] else "hold"
        if released and r0 - g1 > 0:
            inner = speed[g1:r0]
            peak = float(inner.max())
            p0 = r0
            while p0 > g1 and speed[p0 - 1] < cfg.place_fraction * peak:
                p0 -= 1
            carried = any(labels[t] == "carry" for t in range(g1, p0))
            if r0 - p0 >= cfg.min_stage_frames and p0 - g1 >= cfg.min_stage_frames and carried:
                for t in range(p0, r0):
                    labels[t] = "place"
        for t in range(r0, r1):
            labels[t] = "release"
        prev_end = r1
    # open stretches
    for value, a, b in _runs([lab == "" for lab in labels]):
        if not value:
            continue
        after_release = a > 0 and labels[a - 1] == "release"
        if after_release and b == n:
            for k in range(a, b):
                labels[k] = "withdraw" if moving[k] else "still"
            continue
        # before a grasp (or with no grasp at all): an approach, with an idle prefix at the episode
        # start and, when no grasp follows, an idle suffix; pauses in between stay part of the approach
        if b == n and not moving[a:b].any():  # an arm that never moves is idle
            for k in range(a, b):
                labels[k] = "still"
            continue
        t0, t1 = a, b
        if a == 0:
            while t0 < b and not moving[t0]:
                t0 += 1
            if t0 - a < cfg.min_still_frames:
                t0 = a
        if b == n:
            while t1 > t0 and not moving[t1 - 1]:
                t1 -= 1
            if b - t1 < cfg.min_still_frames:
                t1 = b
        for k in range(a, b):
            labels[k] = "approach" if t0 <= k < t1 else "still"
    return labels


def _min_length(label: str, cfg: SegmentConfig) -> int:
    if label in GRIPPER_PHASES:
        return cfg.min_transition_frames
    if label in ("hold", "still"):
        return cfg.min_still_frames
    if label == "withdraw":
        return max(cfg.min_withdraw_frames, cfg.min_stage_frames)
    return cfg.min_stage_frames


def _merge_short(labels: list[str], cfg: SegmentConfig) -> list[str]:
    """Merge runs shorter than their minimum into a neighbour, shortest first."""
    labels = list(labels)
    while True:
        runs = _runs(labels)
        if len(runs) <= 1:
            return labels
        short = [(e - s, k) for k, (lab, s, e) in enumerate(runs) if e - s < _min_length(str(lab), cfg)]
        if not short:
            return labels
        _, k = min(short)
        lab, s, e = runs[k]
        prev_run = runs[k - 1] if k > 0 else None
        next_run = runs[k + 1] if k + 1 < len(runs) else None
        candidates = [r for r in (prev_run, next_run) if r is not None]
        if prev_run and next_run and prev_run[0] == next_run[0]:
            target = prev_run[0]
        else:
            # prefer a motion phase over a gripper transition, then the longer neighbour
            target = max(candidates, key=lambda r: (r[0] not in GRIPPER_PHASES, r[2] - r[1]))[0]
        if lab in GRIPPER_PHASES and all(r[0] in GRIPPER_PHASES or r[0] == lab for r in candidates):
            target = candidates[0][0]
        for t in range(s, e):
            labels[t] = str(target)


def _project_handover(tracks: dict[str, list[str]], cfg: SegmentConfig) -> None:
    """Handover order: a giver whose opening overlaps the receiver's closing holds until the receiver has closed.

    The giver's release then starts when the receiver's grasp ends (lasting at least
    ``min_stage_frames``), and a "place" right before it becomes a hold (a handover places nothing).
    """
    names = list(tracks)
    for giver in names:
        for receiver in names:
            if giver == receiver:
                continue
            g_labels, r_labels = tracks[giver], tracks[receiver]
            n = len(g_labels)
            grasps = [(q0, q1) for lab, q0, q1 in _runs(r_labels) if lab == "grasp"]
            for q0, q1 in grasps:
                for lab, r0, r1 in _runs(g_labels):
                    if lab != "release" or not (q0 < r1 and q1 > r0):
                        continue
                    t = r0 - 1
                    while t >= 0 and g_labels[t] == "place":
                        g_labels[t] = "hold"
                        t -= 1
                    for t in range(r0, min(q1, n)):
                        g_labels[t] = "hold"
                    end = min(n, max(r1, q1 + cfg.min_stage_frames))
                    for t in range(q1, end):
                        if t < r1 or g_labels[t] in ("withdraw", "still"):
                            g_labels[t] = "release"
                    break


def _snap(tracks: dict[str, list[str]], n: int, min_len: int) -> list[int]:
    """Align per-arm boundaries closer than ``min_len`` frames; returns the combined boundaries.

    A snap that would erase an arm's whole grasp or release run is skipped (the short segment stays).
    """
    boundaries = sorted({t for labels in tracks.values() for t in range(1, n) if labels[t] != labels[t - 1]})
    kept = [0]

    def erases_transition(labels: list[str], a: int, b: int) -> bool:
        return any(lab in GRIPPER_PHASES and s >= a and e <= b for lab, s, e in _runs(labels))

    for b in boundaries:
        if b - kept[-1] < min_len:
            changing = [labels for labels in tracks.values() if labels[b] != labels[b - 1]]
            if any(erases_transition(labels, kept[-1], b) for labels in changing):
                kept.append(b)
                continue
            for labels in changing:
                for t in range(kept[-1], b):
                    labels[t] = labels[b]
        else:
            kept.append(b)
    if len(kept) > 1 and n - kept[-1] < min_len:
        last = kept[-1]
        if not any(erases_transition(labels, last, n) for labels in tracks.values()):
            kept.pop()
            for labels in tracks.values():
                for t in range(last, n):
                    labels[t] = labels[last - 1]
    return kept


def _active_arm(
    segment_phases: Mapping[str, str],
    tracks: Mapping[str, ArmTrack],
    s: int,
    e: int,
    threshold: float,
    cfg: SegmentConfig,
) -> str:
    names = list(segment_phases)
    if len(names) == 1:
        return "none" if segment_phases[names[0]] == "still" else names[0]
    acting = [a for a in names if segment_phases[a] not in ("still", "hold")]
    if not acting:
        holding = [a for a in names if segment_phases[a] == "hold"]
        return holding[0] if len(holding) == 1 else "none"
    if len(acting) == 1:
        return acting[0]
    # activity: mean speed in units of the moving threshold, plus a bonus for a gripper transition
    score = {
        a: float(tracks[a].speed[s:e].mean()) / max(threshold, 1e-12)
        + (2.0 if segment_phases[a] in GRIPPER_PHASES else 0.0)
        for a in acting
    }
    ranked = sorted(acting, key=lambda a: score[a], reverse=True)
    if score[ranked[0]] > cfg.dominance_ratio * max(score[ranked[1]], 1e-12):
        return ranked[0]
    return "both"


def _action_change(arm: ArmSpec, action: npt.NDArray[np.float64] | None, n: int) -> npt.NDArray[np.float64]:
    if action is None or not arm.action_indices or max(arm.action_indices) >= action.shape[1]:
        return np.zeros(n)
    cols = action[:, list(arm.action_indices)]
    change = np.linalg.norm(np.diff(cols, axis=0), axis=1)
    return np.concatenate([[0.0], change]) if len(change) else np.zeros(n)


def segment_episode(
    state: npt.ArrayLike | None,
    action: npt.ArrayLike | None,
    config: SegmentConfig | None = None,
) -> Segmentation:
    """Segment one episode.

    Args:
        state: (T, S) proprioceptive states, or None when every arm reads the actions.
        action: (T, A) actions, or None when every arm reads the states.
        config: the segmenter config (default: the ``metaworld`` preset).

    Returns:
        A :class:`Segmentation` whose segments cover every frame exactly once.

    Raises:
        ValueError: when an arm's source vector is missing or too short, or the lengths differ.
    """
    cfg = config or SegmentConfig()
    st = None if state is None else np.asarray(state, dtype=np.float64)
    ac = None if action is None else np.asarray(action, dtype=np.float64)
    if st is not None and st.ndim == 1:
        st = st[:, None]
    if ac is not None and ac.ndim == 1:
        ac = ac[:, None]
    lengths = {len(v) for v in (st, ac) if v is not None}
    if len(lengths) != 1:
        raise ValueError(f"state and action must have the same number of frames, got {sorted(lengths)}")
    n = lengths.pop()
    if n == 0:
        return Segmentation(0, {}, (), 0.0, cfg)

    signals = {arm.name: _arm_signals(arm, st, ac, cfg) for arm in cfg.arms}
    p95 = max(float(np.quantile(sp, 0.95)) for _, sp, _ in signals.values())
    threshold = max(cfg.min_move_speed, cfg.move_fraction * p95)

    labels: dict[str, list[str]] = {}
    partial: dict[str, tuple] = {}
    for arm in cfg.arms:
        c, speed, position = signals[arm.name]
        open_ref = min(float(np.quantile(c, cfg.open_reference_quantile)), cfg.open_reference_max)
        closed = _hysteresis(c, open_ref + cfg.close_delta, open_ref + cfg.open_delta)
        holding, holds, regrasps = _clean_holds(closed, position, cfg)
        moving = speed > threshold
        labels[arm.name] = _label_arm(c, speed, moving, holds, regrasps, open_ref, cfg)
        partial[arm.name] = (c, closed, holding, speed, position, moving, holds, open_ref)
    if len(cfg.arms) > 1:
        _project_handover(labels, cfg)
    for name, arm_labels in labels.items():
        labels[name] = _merge_short(arm_labels, cfg)
    boundaries = (
        _snap(labels, n, cfg.min_stage_frames)
        if len(cfg.arms) > 1
        else [0] + [t for t in range(1, n) if labels[cfg.arms[0].name][t] != labels[cfg.arms[0].name][t - 1]]
    )
    tracks: dict[str, ArmTrack] = {}
    for spec in cfg.arms:
        c, closed, holding, speed, position, moving, holds, open_ref = partial[spec.name]
        tracks[spec.name] = ArmTrack(
            name=spec.name,
            closedness=c,
            closed=closed,
            holding=holding,
            speed=speed,
            action_change=_action_change(spec, ac, n),
            position=position,
            moving=moving,
            labels=tuple(labels[spec.name]),
            holds=tuple(holds),
            open_reference=open_ref,
        )
    segments = []
    edges = [*boundaries, n]
    for k, (s, e) in enumerate(itertools.pairwise(edges)):
        phases = {name: labels[name][s] for name in cfg.arm_names}
        assert all(p in PHASES for p in phases.values()), phases
        segments.append(Segment(k, s, e, phases, _active_arm(phases, tracks, s, e, threshold, cfg)))
    logger.debug("segmented %d frames into %d segments", n, len(segments))
    return Segmentation(n, tracks, tuple(segments), threshold, cfg)
