"""W2-CoT vocabulary: phases, instruction parsing and the normalized wording templates.

Every stage of the pipeline speaks this vocabulary. The segmenter labels frames with the phases
of :data:`PHASES`. The rules annotator and the verifier's normalizer build their text with
:func:`compose_text`. :func:`normalize_phase` maps a VLM's free wording ("transport", "lift",
"retract") to a phase, and :func:`normalize_wording` maps free text to the canonical verbs.

    >>> from w2vla_core.cot import language
    >>> task = language.parse_instruction("Pick up the puck and place it at the goal")
    >>> task.objects, task.destination, task.preposition
    (('puck',), 'goal', 'at')
    >>> language.normalize_phase("Transport")
    'carry'
    >>> text = language.compose_text({"arm": "carry"}, ("arm",), targets={"arm": "puck"},
    ...                              destination="goal", preposition="at")
    >>> text.subtask, text.wrist["arm"]
    ('carry the puck to the goal', 'the puck stays firmly between the closed fingers and moves with the gripper')

The wording follows paper Appendix A ("Finally, the annotations are normalized ..."): an approach
names an open gripper moving toward the target, a grasp fingertip contact and closure, a carry the
carried object and its destination, a release the opening, stability and separation, and a
withdraw an open gripper moving away from the placed object. An idle arm "keeps still".
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

__all__ = [
    "CONTACTS",
    "GRIPPER_PHASES",
    "HOLDING_PHASES",
    "OPEN_PHASES",
    "PHASES",
    "PHASE_RANK",
    "ComposedText",
    "TaskSpec",
    "compose_text",
    "mentions_other_arm",
    "normalize_phase",
    "normalize_wording",
    "parse_instruction",
    "wrist_claims_holding",
]

#: The per-arm phases, in the order of one pick cycle ("still" is an idle arm and ranks nowhere).
PHASES: tuple[str, ...] = ("approach", "grasp", "carry", "hold", "place", "release", "withdraw", "still")
#: Phases in which the gripper closes on or holds an object.
HOLDING_PHASES: frozenset[str] = frozenset({"grasp", "carry", "hold", "place"})
#: Phases that are gripper transitions (kept short, never merged away when they are real).
GRIPPER_PHASES: frozenset[str] = frozenset({"grasp", "release"})
#: Phases of an open gripper.
OPEN_PHASES: frozenset[str] = frozenset({"approach", "withdraw", "still"})
#: Order inside one pick cycle; a lower rank after a higher one is a regression ("still" is neutral).
PHASE_RANK: Mapping[str, int] = {
    "approach": 0,
    "grasp": 1,
    "carry": 2,
    "hold": 2,
    "place": 3,
    "release": 4,
    "withdraw": 5,
}
#: Contact states kept as metadata.
CONTACTS: tuple[str, ...] = ("not_in_contact", "touching", "grasped", "releasing", "released")

_PHASE_SYNONYMS: Mapping[str, str] = {
    "reach": "approach",
    "reaching": "approach",
    "approaching": "approach",
    "move_to": "approach",
    "pre_grasp": "approach",
    "pregrasp": "approach",
    "descend": "approach",
    "grip": "grasp",
    "grasping": "grasp",
    "grab": "grasp",
    "pick": "grasp",
    "pick_up": "grasp",
    "close": "grasp",
    "closing": "grasp",
    "contact": "grasp",
    "transport": "carry",
    "transporting": "carry",
    "carrying": "carry",
    "lift": "carry",
    "lifting": "carry",
    "move": "carry",
    "transfer": "carry",
    "holding": "hold",
    "stabilize": "hold",
    "secure": "hold",
    "align": "place",
    "alignment": "place",
    "align_place": "place",
    "placing": "place",
    "lower": "place",
    "put": "place",
    "insert": "place",
    "open": "release",
    "opening": "release",
    "releasing": "release",
    "drop": "release",
    "let_go": "release",
    "retract": "withdraw",
    "retreat": "withdraw",
    "move_away": "withdraw",
    "moving_away": "withdraw",
    "withdrawal": "withdraw",
    "idle": "still",
    "static": "still",
    "keep_still": "still",
    "keeps_still": "still",
    "wait": "still",
    "stay": "still",
    "rest": "still",
    "inactive": "still",
}


def normalize_phase(name: str | None) -> str | None:
    """Map a phase name or a synonym ("Transport", "move-away", "keep still") to :data:`PHASES`.

    Returns None for an unknown name.
    """
    if not name:
        return None
    key = re.sub(r"[\s\-/]+", "_", str(name).strip().lower())
    if key in PHASES:
        return key
    return _PHASE_SYNONYMS.get(key)


# ----------------------------------------------------------------------------------------------
# Instruction parsing
# ----------------------------------------------------------------------------------------------

_VERBS: tuple[str, ...] = (
    "pick up",
    "pick",
    "grasp",
    "grab",
    "lift",
    "take",
    "put",
    "place",
    "move",
    "carry",
    "transfer",
    "hand over",
    "handover",
    "pass",
    "insert",
    "stack",
    "dunk",
    "drop",
    "hang",
    "push",
    "slide",
    "bring",
    "get",
    "open",
    "close",
    "turn on",
    "turn off",
    "press",
)
_DEST_PREPS: tuple[str, ...] = (
    "on top of",
    "next to",
    "in front of",
    "onto",
    "into",
    "inside",
    "toward",
    "towards",
    "on",
    "in",
    "at",
    "to",
    "near",
    "over",
    "under",
    "above",
)
_STOPS: tuple[str, ...] = ("and", "then", "with", "from", "using", "while", "so", "until")
_DETERMINERS = re.compile(r"^(?:the|a|an|both|some|its|this|that)\s+")
_ARM_WORDS = re.compile(r"\b(?:arm|arms|gripper|grippers|hand|hands|robot)\b")
_VERB_RE = re.compile(r"\b(" + "|".join(re.escape(v) for v in _VERBS) + r")\b")
_PREP_RE = re.compile(r"\s(" + "|".join(re.escape(p) for p in _DEST_PREPS) + r")\s")
_STOP_RE = re.compile(r"(?:,|;|\s(?:" + "|".join(_STOPS) + r")\s)")


@dataclass(frozen=True)
class TaskSpec:
    """What an instruction asks for: the manipulated objects (in order) and the destination."""

    # the instruction as given
    instruction: str = ""
    # manipulated objects without articles, in the order the instruction names them
    objects: tuple[str, ...] = ()
    # destination without article ("goal", "plate"), or None
    destination: str | None = None
    # preposition before the destination ("at", "on", "into"), or None
    preposition: str | None = None

    def object_at(self, k: int) -> str:
        """The k-th manipulated object (the last one when k is past the end, "object" when none)."""
        if not self.objects:
            return "object"
        return self.objects[min(k, len(self.objects) - 1)]


def _clean_phrase(text: str) -> str:
    text = text.strip(" .,:;!?\"'")
    prev = None
    while prev != text:
        prev = text
        text = _DETERMINERS.sub("", text).strip()
    return text


def _is_object(text: str) -> bool:
    if not text or text in ("it", "them", "one", "object", "objects"):
        return False
    if _VERB_RE.match(text) or re.search(r"\bv\d+\b|^\d", text):  # "place v3" of a task id is no object
        return False
    return not _ARM_WORDS.search(text)


def _known(name: str, objects: Sequence[str]) -> str | None:
    """The already named object ``name`` refers to ("peg" refers to "red peg"), or None."""
    for obj in objects:
        if obj == name or obj.endswith(" " + name):
            return obj
    return None


def parse_instruction(instruction: str) -> TaskSpec:
    """Parse the manipulated object(s) and the destination out of a task instruction.

    Handles "pick up the X and place it at the Y", "put the X on the Y", "put both the X and the Y
    in the Z", "insert the X into the Y", "pick up the X with the right arm and hand it over to the
    left arm" (arm references are never objects or destinations). Unparsed parts stay None/empty
    and the templates fall back to "the object".
    """
    text = " " + re.sub(r"\s+", " ", instruction.strip().lower()).replace("-", " ") + " "
    objects: list[str] = []
    destination: str | None = None
    preposition: str | None = None
    for verb in _VERB_RE.finditer(text):
        rest = text[verb.end() :]
        stop = _STOP_RE.search(rest)
        prep = _PREP_RE.search(rest)
        both = re.match(r"\s*both\s", rest) is not None
        # "both the X and the Y in the Z" or "the X and the Y and ...": an "and" before an article joins objects
        joined = both or re.match(r"\s*(?:the|a|an)\s[^,;]*?\sand\s(?:the|a|an)\s", rest) is not None
        if joined:
            stop = re.search(r"(?:,|;|\s(?:then|with|while)\s|\sand\s(?!(?:the|a|an)\s))", rest)
        end = len(rest)
        if stop is not None:
            end = min(end, stop.start())
        if prep is not None and prep.start() < end:
            end = prep.start()
        phrase = rest[:end]
        parts = re.split(r",|\sand\s", phrase) if joined else [phrase]
        for part in parts:
            obj = _clean_phrase(part)
            if _is_object(obj) and _known(obj, objects) is None:
                objects.append(obj)
        if prep is not None and prep.start() <= end and destination is None:
            tail = rest[prep.end() :]
            tstop = _STOP_RE.search(tail)
            dest = _clean_phrase(tail[: tstop.start()] if tstop else tail)
            if _is_object(dest):
                # "insert the peg into the socket" after "pick up the red peg and the blue socket"
                named = _known(dest, objects)
                if named is not None and named != objects[0]:
                    objects.remove(named)
                    destination, preposition = named, prep.group(1)
                elif named is None:
                    destination, preposition = dest, prep.group(1)
    return TaskSpec(
        instruction=instruction,
        objects=tuple(objects),
        destination=destination,
        preposition=preposition,
    )


# ----------------------------------------------------------------------------------------------
# Wording templates
# ----------------------------------------------------------------------------------------------

# phase -> (imperative subtask, third-person subtask); {o} object, {to_d} " to the goal", {at_d} " at the goal"
_SUBTASK: Mapping[str, tuple[str, str]] = {
    "approach": ("approach the {o}", "approaches the {o}"),
    "grasp": ("grasp the {o}", "grasps the {o}"),
    "carry": ("carry the {o}{to_d}", "carries the {o}{to_d}"),
    "hold": ("hold the {o}", "holds the {o}"),
    "place": ("place the {o}{at_d}", "places the {o}{at_d}"),
    "release": ("release the {o}{at_d}", "releases the {o}{at_d}"),
    "withdraw": ("move away from the {o}", "moves away from the {o}"),
    "still": ("keep still", "keeps still"),
}
# phase -> reasoning clause; {G} "The gripper" / "The right gripper", {o} object
_REASONING: Mapping[str, str] = {
    "approach": "{G} is open and moves toward the {o} to prepare for grasping",
    "grasp": "{G} closes on the {o} to establish stable fingertip contact before transport",
    "carry": "{G} stays closed on the {o} and transports it{toward_d}",
    "hold": "{G} keeps a stable grasp on the {o} while the arm stays steady",
    "place": "{G} slows down to align the held {o}{with_d} before letting go",
    "release": "{G} opens to release the {o}, leaving it stable{at_d}",
    "withdraw": "{G} is open and moves away from the placed {o}",
    "still": "{A} keeps still",
}
# phase -> wrist-local evidence (never names an arm)
_WRIST: Mapping[str, str] = {
    "approach": "the open fingers move closer to the {o} without contact",
    "grasp": "the fingertips contact the {o} as the gripper closes",
    "carry": "the {o} stays firmly between the closed fingers and moves with the gripper",
    "hold": "the {o} stays firmly between the closed fingers",
    "place": "the held {o} is aligned{with_d} and lowered into place",
    "release": "the fingers open and separate from the {o}, which rests stably",
    "withdraw": "the open gripper moves away from the placed {o}",
    "still": "keeps still",
}
# the same clauses with a plural subject ("Both grippers ...")
_REASONING_PLURAL: Mapping[str, str] = {
    "approach": "{G} are open and move toward the {o} to prepare for grasping",
    "grasp": "{G} close on the {o} to establish stable fingertip contact before transport",
    "carry": "{G} stay closed on the {o} and transport it{toward_d}",
    "hold": "{G} keep a stable grasp on the {o} while the arms stay steady",
    "place": "{G} slow down to align the held {o}{with_d} before letting go",
    "release": "{G} open to release the {o}, leaving it stable{at_d}",
    "withdraw": "{G} are open and move away from the placed {o}",
}
_HANDOVER_WRIST_GRASP = "the fingertips close on the {o} offered by the other gripper"
_HANDOVER_WRIST_RELEASE = "the fingers open and separate from the {o}, which the other gripper has taken"
_GIVER_WITHDRAW_WRIST = "the open gripper moves away from the handed-over {o}"
_GIVER_WITHDRAW_REASONING = "{G} is open and moves away from the handed-over {o}"


@dataclass(frozen=True)
class ComposedText:
    """The three normalized fields of one segment (wrist text per arm)."""

    # the Subtask field without progress suffix
    subtask: str
    # the Reasoning field
    reasoning: str
    # wrist text per arm name
    wrist: Mapping[str, str] = field(default_factory=dict)


def _fill(template: str, obj: str, destination: str | None, preposition: str | None, **extra: str) -> str:
    d = destination
    values = {
        "o": obj,
        "to_d": f" to the {d}" if d else "",
        "toward_d": f" toward the {d}" if d else "",
        "at_d": f" {preposition or 'at'} the {d}" if d else "",
        "with_d": f" with the {d}" if d else "",
    }
    values.update(extra)
    return template.format(**values)


def compose_text(
    phases: Mapping[str, str],
    arms: Sequence[str],
    *,
    targets: Mapping[str, str | None] | None = None,
    destination: str | None = None,
    preposition: str | None = None,
    destinations: Mapping[str, str | None] | None = None,
    handover: tuple[str, str] | None = None,
    handover_stage: str | None = None,
) -> ComposedText:
    """Build the normalized Subtask, Reasoning and per-arm Wrist text for one segment.

    Args:
        phases: phase per arm name (values from :data:`PHASES`).
        arms: arm names in render order (one name: single-arm wording; two: bimanual wording).
        targets: manipulated object per arm (None or missing: "object").
        destination: the task destination (used for carry/place/release).
        preposition: the preposition before the destination.
        destinations: destination per arm overriding ``destination`` (e.g. the receiving gripper).
        handover: (giver, receiver) arm names when this segment is part of a handover.
        handover_stage: "grasp" (the receiver closes) or "release" (the giver opens).

    Returns:
        The composed text; the wrist text of an idle arm is exactly "keeps still".
    """
    targets = targets or {}
    destinations = destinations or {}
    bimanual = len(arms) > 1

    def obj_of(arm: str) -> str:
        return targets.get(arm) or "object"

    def dest_of(arm: str) -> str | None:
        return destinations.get(arm, destination)

    wrist: dict[str, str] = {}
    for arm in arms:
        phase = phases.get(arm, "still")
        template = _WRIST[phase]
        if handover is not None and handover_stage == "grasp" and arm == handover[1] and phase == "grasp":
            template = _HANDOVER_WRIST_GRASP
        if handover is not None and handover_stage == "release" and arm == handover[0] and phase == "release":
            template = _HANDOVER_WRIST_RELEASE
        if handover is not None and arm == handover[0] and phase == "withdraw":
            template = _GIVER_WITHDRAW_WRIST
        wrist[arm] = _fill(template, obj_of(arm), dest_of(arm), preposition)

    if not bimanual:
        arm = arms[0]
        phase = phases.get(arm, "still")
        subtask = _fill(_SUBTASK[phase][0], obj_of(arm), dest_of(arm), preposition)
        reasoning = _fill(_REASONING[phase], obj_of(arm), dest_of(arm), preposition, G="The gripper", A="The arm")
        if phase == "still":
            reasoning += "; no manipulation happens in this stage"
        return ComposedText(subtask=subtask, reasoning=reasoning, wrist=wrist)

    if handover is not None and handover_stage in ("grasp", "release"):
        giver, receiver = handover
        obj = obj_of(receiver if handover_stage == "grasp" else giver)
        if handover_stage == "grasp":
            subtask = f"hand over the {obj} from the {giver} arm to the {receiver} arm"
            reasoning = f"The {receiver} gripper closes on the {obj} held by the {giver} gripper to take it over"
        else:
            subtask = f"the {giver} arm releases the {obj} to the {receiver} arm"
            reasoning = (
                f"The {giver} gripper opens after the {receiver} gripper has secured the {obj}, completing the handover"
            )
        return ComposedText(subtask=subtask, reasoning=reasoning, wrist=wrist)

    acting = [a for a in arms if phases.get(a, "still") not in ("still", "hold")]
    holding = [a for a in arms if phases.get(a) == "hold"]
    idle = [a for a in arms if phases.get(a, "still") == "still"]
    shown = acting or holding
    if not shown:
        return ComposedText(
            subtask="both arms keep still" if len(arms) == 2 else "all arms keep still",
            reasoning="Both arms keep still; no manipulation happens in this stage"
            if len(arms) == 2
            else "All arms keep still; no manipulation happens in this stage",
            wrist=wrist,
        )
    clauses = []
    reasons = []
    first = shown[0]
    together = len(shown) > 1 and all(
        phases[a] == phases[first]
        and obj_of(a) == obj_of(first)
        and (phases[a] not in ("carry", "place", "release") or dest_of(a) == dest_of(first))
        for a in shown
    )
    if together:
        phase = phases[first]
        who = "both" if len(shown) == 2 else "all"
        clauses.append(f"{who} arms " + _fill(_SUBTASK[phase][0], obj_of(first), dest_of(first), preposition))
        reasons.append(_fill(_REASONING_PLURAL[phase], obj_of(first), dest_of(first), preposition, G=f"{who} grippers"))
    for arm in [] if together else shown:
        phase = phases[arm]
        clauses.append(f"the {arm} arm " + _fill(_SUBTASK[phase][1], obj_of(arm), dest_of(arm), preposition))
        template = _REASONING[phase]
        if handover is not None and arm == handover[0] and phase == "withdraw":
            template = _GIVER_WITHDRAW_REASONING
        reasons.append(
            _fill(template, obj_of(arm), dest_of(arm), preposition, G=f"the {arm} gripper", A=f"the {arm} arm")
        )
    subtask = " and ".join(clauses)
    reasoning = " and ".join(reasons)
    reasoning = reasoning[0].upper() + reasoning[1:]
    if acting and holding:
        reasoning += (
            ", while the " + " and ".join(holding) + (" arm holds steady" if len(holding) == 1 else " arms hold steady")
        )
    if idle:
        reasoning += (
            ", while the " + " and ".join(idle) + (" arm keeps still" if len(idle) == 1 else " arms keep still")
        )
    return ComposedText(subtask=subtask, reasoning=reasoning, wrist=wrist)


# ----------------------------------------------------------------------------------------------
# Free-text normalization and checks
# ----------------------------------------------------------------------------------------------

_WORDING: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(p, re.IGNORECASE), r)
    for p, r in (
        (r"\b(?:stays|remains|is) (?:still|stationary|static|idle|motionless)\b", "keeps still"),
        (r"\b(?:does not|doesn't) move\b", "keeps still"),
        (r"\bgrabs\b|\bgrips\b|\bclutches\b|\bseizes\b", "grasps"),
        (r"\bgrabbing\b|\bgripping\b|\bclutching\b", "grasping"),
        (r"\bgrab\b", "grasp"),
        (r"\btransports\b", "carries"),
        (r"\btransporting\b", "carrying"),
        (r"\blets go of\b", "releases"),
        (r"\blet go of\b", "release"),
        (r"\b(?:retracts|retreats|pulls back|backs away|moves back)\b", "moves away"),
        (r"\b(?:retracting|retreating|pulling back|backing away|moving back)\b", "moving away"),
        (r"\b(?:reaches toward|reaches for|moves towards|heads toward|heads to|goes toward)\b", "moves toward"),
        (r"\breaching\b", "approaching"),
    )
)
_HOLD_WORDS = re.compile(
    r"\b(?:grasp(?:s|ed|ing)?|hold(?:s|ing)?|held|lift(?:s|ed|ing)?|carr(?:y|ies|ied|ying)|"
    r"transport(?:s|ed|ing)?|grip(?:s|ped|ping)?|secure[sd]?|closed)\b",
    re.IGNORECASE,
)
_NEGATED = re.compile(r"\b(?:no|not|without|before|yet to|about to|prepar\w*)\b[^,.;]*$", re.IGNORECASE)


def normalize_wording(text: str) -> str:
    """Map free wording to the canonical verbs (grasp, carry, release, move away, keeps still)."""
    out = re.sub(r"\s+", " ", text).strip()
    for pattern, repl in _WORDING:
        out = pattern.sub(repl, out)
    return out


def wrist_claims_holding(text: str) -> bool:
    """True when wrist text claims the gripper grasps, holds, lifts or carries (not negated)."""
    for m in _HOLD_WORDS.finditer(text):
        before = text[max(0, m.start() - 40) : m.start()]
        if _NEGATED.search(before):
            continue
        if m.group(0).lower() == "closed" and re.search(r"\bnot\b\s*$", before):
            continue
        return True
    return False


def mentions_other_arm(text: str, arm: str, arms: Sequence[str]) -> bool:
    """True when wrist text of ``arm`` names another arm of ``arms`` ("left", "right", ...)."""
    others = [a for a in arms if a != arm]
    return any(re.search(rf"\b{re.escape(o)}\b", text, re.IGNORECASE) for o in others)
