"""Stage 4 of W2-CoT: deterministic verification, repair, normalization and frame expansion.

:func:`verify_proposal` checks a proposal against the segment's state/action evidence and the
previously accepted segments, repairs what breaks a rule (each repair is recorded under the
rule's name), and rebuilds the normalized wording. The rules (paper §3.3 and Appendix A):

==========================  =====================================================================
rule                        check
==========================  =====================================================================
unknown_phase               the phase is none of :data:`~w2vla_core.cot.language.PHASES` (or a synonym)
open_gripper_cannot_hold    an open gripper cannot grasp, hold, lift or carry (phase or wrist text)
release_needs_hold          a release needs a preceding accepted holding stage of that arm
release_needs_opening       a release needs the gripper to open
carry_needs_grasp           carry / hold / place need grasp evidence (an accepted grasp or a closure)
no_phase_regression         no earlier phase after a later one within a pick cycle
still_while_holding         a closed gripper that holds an object is holding, not idle
handover_order              the giver keeps holding while the receiver closes; the stated order is right
active_arm_mismatch         the active arm is one that acts (dominant motion decides between two)
wrist_locality              a bimanual wrist text names only its own arm
contact_before_closure      before closure the contact is not_in_contact or touching
target_is_destination       the manipulated object differs from the destination
frame_range_mismatch        the proposal's frame range is the segment's
==========================  =====================================================================

    >>> from w2vla_core.cot import annotators, evidence, language, segment, synthetic, verify
    >>> ep = synthetic.pick_place(seed=0)
    >>> seg = segment.segment_episode(ep.state, ep.action)
    >>> task = language.parse_instruction(ep.instruction)
    >>> roles = evidence.assign_roles(seg, task)
    >>> ev = evidence.build_evidence(seg, 0, task=task, roles=roles)        # the approach
    >>> bad = annotators.RulesAnnotator().propose(ev)
    >>> bad = annotators.Proposal(**{**bad.__dict__, "phases": {"arm": "carry"}})
    >>> ann = verify.verify_proposal(bad, ev, [])
    >>> ann.phases, ann.repairs
    ({'arm': 'approach'}, ('open_gripper_cannot_hold',))
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from w2vla_core.cot.annotators import Proposal, contact_for
from w2vla_core.cot.evidence import ArmEvidence, Evidence
from w2vla_core.cot.language import (
    CONTACTS,
    HOLDING_PHASES,
    PHASE_RANK,
    compose_text,
    mentions_other_arm,
    normalize_phase,
    normalize_wording,
    wrist_claims_holding,
)

__all__ = [
    "REPAIR_RULES",
    "Annotation",
    "VerifyConfig",
    "expand_to_frames",
    "merge_annotations",
    "verify_proposal",
]

logger = logging.getLogger(__name__)

#: Every repair rule name, in the order the checks run.
REPAIR_RULES: tuple[str, ...] = (
    "frame_range_mismatch",
    "unknown_phase",
    "open_gripper_cannot_hold",
    "release_needs_hold",
    "release_needs_opening",
    "carry_needs_grasp",
    "no_phase_regression",
    "still_while_holding",
    "handover_order",
    "active_arm_mismatch",
    "wrist_locality",
    "contact_before_closure",
    "target_is_destination",
)


@dataclass(frozen=True)
class VerifyConfig:
    """Verification and normalization options."""

    # keep a proposal's wrist text when it passes every check (False: always the template wording)
    keep_proposal_wrist: bool = True
    # longest proposal wrist text kept (characters)
    max_wrist_chars: int = 160
    # keep a proposal's object/destination names when they are short noun phrases (False: the instruction's)
    keep_proposal_names: bool = True
    # longest object/destination name kept from a proposal (words)
    max_name_words: int = 5
    # confidence lost per repair
    repair_penalty: float = 0.1

    def __post_init__(self) -> None:
        if self.max_wrist_chars < 1 or self.max_name_words < 1:
            raise ValueError(
                f"VerifyConfig.max_wrist_chars and max_name_words must be >= 1, got "
                f"{self.max_wrist_chars}, {self.max_name_words}"
            )


@dataclass(frozen=True)
class Annotation:
    """An accepted, normalized segment label (the three fields plus metadata)."""

    # segment index (after merging: the first merged segment's)
    segment_id: int
    # first frame position (inclusive)
    start: int
    # last frame position (exclusive)
    end: int
    # frame_index of the first and the last frame
    frame_range: tuple[int, int]
    # verified phase per arm
    phases: Mapping[str, str]
    # active arm (arm name, "both" or "none")
    active_arm: str
    # the Subtask field (no progress suffix)
    subtask: str
    # the Reasoning field
    reasoning: str
    # wrist text per arm
    wrist: Mapping[str, str]
    # manipulated object per arm
    targets: Mapping[str, str | None]
    # destination of the active arm's object ("" when none)
    destination: str
    # contact state per arm
    contact: Mapping[str, str]
    # confidence in [0, 1]
    confidence: float
    # "rules", "openai" or "rules_fallback"
    source: str
    # repair rule names applied to this segment
    repairs: tuple[str, ...] = ()
    # (giver, receiver) for a handover
    handover: tuple[str, str] | None = None
    # "grasp" or "release" inside a handover
    handover_stage: str | None = None
    # proposal metadata kept for the report (e.g. a VLM's evidence string)
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)

    @property
    def main_phase(self) -> str:
        """Phase of the active arm (single arm: its phase; nobody active: "still" or "hold")."""
        if self.active_arm in self.phases:
            return self.phases[self.active_arm]
        values = list(self.phases.values())
        if self.active_arm == "both":
            return values[0]
        return "hold" if "hold" in values else "still"

    def summary(self) -> dict[str, Any]:
        """The short form given to later segments as "previous accepted segments"."""
        return {
            "segment_id": self.segment_id,
            "frame_range": list(self.frame_range),
            "phases": dict(self.phases),
            "active_arm": self.active_arm,
            "subtask": self.subtask,
        }


# ----------------------------------------------------------------------------------------------
# history helpers
# ----------------------------------------------------------------------------------------------


def _last_phase(accepted: Sequence[Annotation], arm: str) -> str | None:
    for ann in reversed(accepted):
        phase = ann.phases.get(arm)
        if phase and phase != "still":
            return phase
    return None


def _holding(accepted: Sequence[Annotation], arm: str) -> bool:
    """The arm's accepted history ends in a holding stage (no release since)."""
    for ann in reversed(accepted):
        phase = ann.phases.get(arm)
        if phase in HOLDING_PHASES:
            return True
        if phase in ("release", "withdraw", "approach"):
            return False
    return False


def _violation(phase: str, ev: ArmEvidence, accepted: Sequence[Annotation], arm: str) -> str | None:
    """The first physical or temporal rule ``phase`` breaks for ``arm``, or None."""
    holding = _holding(accepted, arm)
    if phase in HOLDING_PHASES and ev.open_throughout:
        return "open_gripper_cannot_hold"
    if phase == "release":
        if not holding:
            return "release_needs_hold"
        if ev.gripper_trend != "opening" and ev.closed_throughout:
            return "release_needs_opening"
    if phase in ("carry", "hold", "place") and not holding and not ev.holding_at_start:
        return "carry_needs_grasp"
    last = _last_phase(accepted, arm)
    if last is not None and phase != "still":
        new_cycle = last in ("release", "withdraw") and phase in ("approach", "grasp")
        if PHASE_RANK[phase] < PHASE_RANK[last] and not new_cycle:
            return "no_phase_regression"
    if phase == "still" and holding and ev.closed_throughout:
        return "still_while_holding"
    return None


def _candidates(ev: ArmEvidence, accepted: Sequence[Annotation], arm: str) -> list[str]:
    """Replacement phases in order of preference: the rule phase, then what the gripper state implies."""
    holding = _holding(accepted, arm)
    moving = ev.moving_fraction >= 0.3
    out = [ev.rule_phase]
    if ev.gripper_trend == "closing":
        out.append("grasp")
    if holding and ev.gripper_trend == "opening":
        out.append("release")
    if holding and not ev.open_throughout:
        out += ["carry", "hold"] if moving else ["hold", "carry"]
    if not holding and ev.held_before:
        out += ["withdraw", "still"] if moving else ["still", "withdraw"]
    out += ["approach", "still"] if moving else ["still", "approach"]
    last = _last_phase(accepted, arm)
    if last is not None:
        out.append(last)
    return list(dict.fromkeys(out))


# ----------------------------------------------------------------------------------------------
# text checks
# ----------------------------------------------------------------------------------------------

_NAME_RE = re.compile(r"^[a-z][a-z0-9 \-']*$")
_ORDER_RE = re.compile(
    r"\bfrom\s+the\s+(\w+)\s+(?:arm|gripper|hand)\b.*?\bto\s+the\s+(\w+)\s+(?:arm|gripper|hand)\b", re.IGNORECASE
)


def _clean_name(name: str | None, max_words: int) -> str | None:
    if not name:
        return None
    text = re.sub(r"^(?:the|a|an)\s+", "", name.strip().lower()).strip(" .,")
    if not text or not _NAME_RE.match(text) or len(text.split()) > max_words:
        return None
    return text


def _clean_wrist(text: str) -> str:
    text = normalize_wording(text.replace(";", ",").replace("=", " ").replace("\n", " "))
    text = text.strip().rstrip(".").strip()
    return text[:1].lower() + text[1:] if text else text


def _stated_order(proposal: Proposal, arms: Sequence[str]) -> tuple[str, str] | None:
    for text in (proposal.subtask, proposal.reasoning):
        m = _ORDER_RE.search(text or "")
        if m and m.group(1).lower() in arms and m.group(2).lower() in arms:
            return m.group(1).lower(), m.group(2).lower()
    return None


# ----------------------------------------------------------------------------------------------
# verification
# ----------------------------------------------------------------------------------------------


def verify_proposal(
    proposal: Proposal,
    evidence: Evidence,
    accepted: Sequence[Annotation],
    config: VerifyConfig | None = None,
) -> Annotation:
    """Verify, repair and normalize one proposal.

    Args:
        proposal: the annotator's proposal for ``evidence``'s segment.
        evidence: the segment's evidence package.
        accepted: the episode's previously accepted annotations (oldest first).
        config: verification options.

    Returns:
        The accepted annotation; ``repairs`` lists the rules that changed something.
    """
    cfg = config or VerifyConfig()
    arms = evidence.arm_names
    repairs: list[str] = []

    if proposal.frame_range is not None and tuple(proposal.frame_range) != tuple(evidence.frame_range):
        repairs.append("frame_range_mismatch")

    phases: dict[str, str] = {}
    for arm in arms:
        ev = evidence.arms[arm]
        phase = normalize_phase(proposal.phases.get(arm))
        if phase is None:
            repairs.append("unknown_phase")
            phase = ev.rule_phase
        rule = _violation(phase, ev, accepted, arm)
        if rule is not None:
            repairs.append(rule)
            phase = next(
                (c for c in _candidates(ev, accepted, arm) if _violation(c, ev, accepted, arm) is None), ev.rule_phase
            )
        phases[arm] = phase

    # handover order: while the receiver closes on the object, the giver keeps holding it
    roles = evidence.roles
    handover = roles.handover
    if len(arms) > 1:
        for giver in arms:
            for receiver in arms:
                if giver == receiver or phases[giver] != "release" or phases[receiver] != "grasp":
                    continue
                if evidence.arms[receiver].gripper_trend == "closing" and _holding(accepted, giver):
                    phases[giver] = "hold"
                    repairs.append("handover_order")
                    handover = handover or (giver, receiver)
    stage: str | None = None
    if handover is not None:
        giver, receiver = handover
        if phases.get(receiver) == "grasp" and phases.get(giver) in ("hold", "carry"):
            stage = "grasp"
        elif phases.get(giver) == "release" and phases.get(receiver) in HOLDING_PHASES:
            stage = "release"
        stated = _stated_order(proposal, arms)
        if stage is not None and stated is not None and stated != (giver, receiver):
            repairs.append("handover_order")

    # active arm: one that acts; between two acting arms the dominant motion (the rule decision) wins
    acting = [a for a in arms if phases[a] not in ("still", "hold")]
    if len(arms) == 1:
        expected_ok = {arms[0]} if phases[arms[0]] != "still" else {"none"}
        fallback_active = next(iter(expected_ok))
    elif not acting:
        holders = [a for a in arms if phases[a] == "hold"]
        expected_ok = {holders[0]} if len(holders) == 1 else {"none"}
        fallback_active = next(iter(expected_ok))
    elif len(acting) == 1:
        expected_ok = {acting[0]}
        fallback_active = acting[0]
    elif evidence.active_arm in acting:  # one arm's motion dominates: it, or both
        expected_ok = {evidence.active_arm, "both"}
        fallback_active = evidence.active_arm
    else:
        expected_ok = {*acting, "both"}
        fallback_active = "both"
    active = proposal.active_arm
    if active not in expected_ok:
        repairs.append("active_arm_mismatch")
        active = fallback_active

    # names: the object and destination (a VLM may name them more precisely than the instruction)
    targets = dict(roles.targets)
    destinations = dict(roles.destinations)
    focus = active if active in arms else next((a for a in arms if phases[a] != "still"), arms[0])
    if cfg.keep_proposal_names:
        name = _clean_name(proposal.target, cfg.max_name_words)
        dest = _clean_name(proposal.destination, cfg.max_name_words)
        if name is not None and dest is not None and name == dest:
            repairs.append("target_is_destination")
            dest = None
            name = None
        if (
            name is not None
            and targets.get(focus) is not None
            and not (handover is not None and name != targets.get(focus))
        ):
            targets[focus] = name
        if (
            dest is not None
            and destinations.get(focus)
            and phases[focus] in ("carry", "place", "release")
            and dest != targets.get(focus)
        ):
            destinations[focus] = dest
    text = compose_text(
        phases,
        arms,
        targets=targets,
        destination=evidence.task.destination,
        preposition=evidence.task.preposition,
        destinations=destinations,
        handover=handover,
        handover_stage=stage,
    )

    # wrist: keep a proposal's text for an unrepaired arm when it is local and physically consistent
    wrist: dict[str, str] = {}
    for arm in arms:
        template = text.wrist[arm]
        proposed = _clean_wrist(str(proposal.wrist.get(arm, "")))
        same_phase = normalize_phase(proposal.phases.get(arm)) == phases[arm]
        if len(arms) > 1 and proposed and mentions_other_arm(proposed, arm, arms):
            repairs.append("wrist_locality")
            wrist[arm] = template
            continue
        if proposed and evidence.arms[arm].open_throughout and wrist_claims_holding(proposed):
            if "open_gripper_cannot_hold" not in repairs:
                repairs.append("open_gripper_cannot_hold")
            wrist[arm] = template
            continue
        keep = (
            cfg.keep_proposal_wrist
            and proposed
            and same_phase
            and phases[arm] != "still"
            and len(proposed) <= cfg.max_wrist_chars
        )
        wrist[arm] = proposed if keep else template

    # contact: before closure no grasp contact
    contact: dict[str, str] = {}
    for arm in arms:
        value = str(proposal.contact.get(arm, "")).strip().lower()
        implied = contact_for(phases[arm], evidence.arms[arm].held_before)
        if (
            phases[arm] in ("approach", "still")
            and not evidence.arms[arm].held_before
            and value
            not in (
                "not_in_contact",
                "touching",
            )
        ):
            if value:
                repairs.append("contact_before_closure")
            value = implied
        if value not in CONTACTS:
            value = implied
        contact[arm] = value

    confidence = float(np.clip(proposal.confidence, 0.0, 1.0)) - cfg.repair_penalty * len(repairs)
    meta: dict[str, Any] = {"next_trend": proposal.next_trend}
    if proposal.fallback_reason:
        meta["fallback_reason"] = proposal.fallback_reason
    if repairs:
        logger.debug(
            "episode %d segment %d repaired: %s", evidence.episode_index, evidence.segment_id, ", ".join(repairs)
        )
    return Annotation(
        segment_id=evidence.segment_id,
        start=evidence.start,
        end=evidence.end,
        frame_range=evidence.frame_range,
        phases=phases,
        active_arm=active,
        subtask=text.subtask,
        reasoning=text.reasoning,
        wrist=wrist,
        targets=targets,
        destination=destinations.get(focus) or "",
        contact=contact,
        confidence=round(max(0.05, confidence), 3),
        source=proposal.source,
        repairs=tuple(repairs),
        handover=handover,
        handover_stage=stage,
        meta=meta,
    )


def merge_annotations(annotations: Sequence[Annotation]) -> list[Annotation]:
    """Temporal smoothing: merge neighbours with the same phases, active arm, targets and text."""
    out: list[Annotation] = []
    for ann in annotations:
        if out:
            prev = out[-1]
            same = (
                prev.phases == ann.phases
                and prev.active_arm == ann.active_arm
                and prev.targets == ann.targets
                and prev.subtask == ann.subtask
                and prev.handover_stage == ann.handover_stage
                and prev.end == ann.start
            )
            if same:
                out[-1] = Annotation(
                    **{
                        **prev.__dict__,
                        "end": ann.end,
                        "frame_range": (prev.frame_range[0], ann.frame_range[1]),
                        "confidence": min(prev.confidence, ann.confidence),
                        "repairs": prev.repairs + ann.repairs,
                    }
                )
                continue
        out.append(ann)
    return out


def expand_to_frames(annotations: Sequence[Annotation], num_frames: int) -> npt.NDArray[np.int64]:
    """Frame expansion: the index of the annotation covering each frame position, (num_frames,).

    Raises:
        ValueError: when the annotations leave a frame uncovered or overlap.
    """
    owner = np.full(num_frames, -1, dtype=np.int64)
    for k, ann in enumerate(annotations):
        if np.any(owner[ann.start : ann.end] >= 0):
            raise ValueError(f"annotations overlap at frames {ann.start}..{ann.end - 1}")
        owner[ann.start : ann.end] = k
    if num_frames and np.any(owner < 0):
        missing = int(np.nonzero(owner < 0)[0][0])
        raise ValueError(f"frame position {missing} has no annotation")
    return owner


def count_repairs(annotations: Sequence[Annotation]) -> Counter[str]:
    """Repairs by rule name over ``annotations``."""
    return Counter(r for ann in annotations for r in ann.repairs)
