"""Stage 5 of W2-CoT: the training string.

Exactly ``Subtask: ... Reasoning: ... Wrist: ...``; for two arms the wrist field is
``Wrist: left=...; right=...`` in arm order (left first), an idle arm written ``keeps still``.
Phase, target, contact, confidence and evidence stay metadata and never enter the string.

    >>> from w2vla_core.cot import render
    >>> print(render.render_cot("approach the puck", "The gripper moves toward it", {"arm": "no contact yet"},
    ...                         ("arm",), step=(1, 3)))
    Subtask: Approach the puck (step 1 of 3). Reasoning: The gripper moves toward it. Wrist: no contact yet.
    >>> print(render.render_cot("the right arm grasps it", "The right gripper closes",
    ...                         {"left": "keeps still", "right": "touching"}, ("left", "right")))
    Subtask: The right arm grasps it. Reasoning: The right gripper closes. Wrist: left=keeps still; right=touching.
    >>> render.parse_cot(render.render_cot("keep still", "The arm keeps still", {"arm": "keeps still"}, ("arm",)))
    ('Keep still', 'The arm keeps still', 'keeps still')
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

__all__ = ["RenderConfig", "parse_cot", "parse_wrist", "render_cot"]

_FIELD_WORDS = re.compile(r"\b(?:Subtask|Reasoning|Wrist)\s*:", re.IGNORECASE)
_COT_RE = re.compile(r"^Subtask: (?P<s>.+?)\. Reasoning: (?P<r>.+?)\. Wrist: (?P<w>.+?)\.$", re.DOTALL)


@dataclass(frozen=True)
class RenderConfig:
    """Rendering options."""

    # append "(step k of N)" to the Subtask field (manipulation progress)
    progress: bool = True


def _sentence(text: str) -> str:
    text = _FIELD_WORDS.sub("", text)
    return re.sub(r"\s+", " ", text).strip().rstrip(".;,:").strip()


def _side(text: str) -> str:
    return _sentence(text.replace(";", ",").replace("=", " ")) or "keeps still"


def render_cot(
    subtask: str,
    reasoning: str,
    wrist: Mapping[str, str],
    arm_names: Sequence[str],
    *,
    step: tuple[int, int] | None = None,
) -> str:
    """Render one W2-CoT training string.

    Args:
        subtask: the Subtask text (capitalized here).
        reasoning: the Reasoning text (capitalized here).
        wrist: wrist text per arm name.
        arm_names: arm names in order; two or more give ``left=...; right=...``.
        step: (k, N) appends "(step k of N)" to the Subtask.

    Returns:
        ``Subtask: <s>. Reasoning: <r>. Wrist: <w>.`` on one line.
    """
    s = _sentence(subtask)
    r = _sentence(reasoning)
    s = s[:1].upper() + s[1:]
    r = r[:1].upper() + r[1:]
    if step is not None:
        s = f"{s} (step {step[0]} of {step[1]})"
    if len(arm_names) == 1:
        w = _side(wrist.get(arm_names[0], ""))
    else:
        w = "; ".join(f"{arm}={_side(wrist.get(arm, ''))}" for arm in arm_names)
    return f"Subtask: {s}. Reasoning: {r}. Wrist: {w}."


def parse_cot(text: str) -> tuple[str, str, str]:
    """Split a rendered string into (subtask, reasoning, wrist).

    Raises:
        ValueError: when ``text`` is not in the rendered format.
    """
    m = _COT_RE.match(text)
    if m is None:
        raise ValueError(f"not a W2-CoT string: {text[:80]!r}")
    return m.group("s"), m.group("r"), m.group("w")


def parse_wrist(wrist: str) -> dict[str, str]:
    """Split a bimanual wrist field ``left=...; right=...`` into a dict (single arm: ``{"": wrist}``)."""
    if "=" not in wrist:
        return {"": wrist}
    out = {}
    for part in wrist.split("; "):
        arm, _, text = part.partition("=")
        out[arm] = text
    return out
