"""Token sequences for the VLM, with a role for every position.

    python -c "from w2vla_core.vlm.prompt import demo; demo()"

Layout of one sample (paper §3.1 and Appendix B.2; roles in brackets):

    <|im_start|>user\\n                                  [template]
    per VLM view: <|vision_start|> [template] <|image_pad|> x n [visual] <|vision_end|> [template]
    template prefix [template] instruction [instruction] template suffix [template]
    <|im_end|>\\n<|im_start|>assistant\\n                  [template]
    <|latent_pad|> x K                                    [latent]     (their states are S_t)
    W2-CoT target "Subtask: ... Wrist: ..." <|im_end|>    [cot]        (training only, after the latents)
    padding on the right                                  [pad]

The latent tokens come before the CoT span, so under causal attention no CoT token can influence S_t or H_act.
At inference the sequence stops after the latent tokens: CoT is never decoded.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from w2vla_core.vlm.tokenizer import SpecialIds

ROLE_PAD, ROLE_VISUAL, ROLE_TEMPLATE, ROLE_INSTRUCTION, ROLE_LATENT, ROLE_COT = range(6)
# Roles whose final-layer states form H_act (paper Eq. 9): visual, instruction and latent positions only.
ACTION_CONTEXT_ROLES = (ROLE_VISUAL, ROLE_INSTRUCTION, ROLE_LATENT)


@dataclass
class PromptBatch:
    """Right-padded token ids with per-position roles; all tensors (B, L)."""

    input_ids: torch.Tensor  # (B, L) long
    attention_mask: torch.Tensor  # (B, L) long, 1 = real token
    roles: torch.Tensor  # (B, L) long, ROLE_*
    mm_token_type_ids: torch.Tensor  # (B, L) int, 0 text / 1 image (transformers 5.x needs it with images)

    def to(self, device: torch.device | str) -> PromptBatch:
        return PromptBatch(*(t.to(device) for t in (self.input_ids, self.attention_mask, self.roles,
                                                     self.mm_token_type_ids)))

    def role_mask(self, *roles: int) -> torch.Tensor:
        """Bool (B, L): positions whose role is one of `roles`."""
        out = torch.zeros_like(self.roles, dtype=torch.bool)
        for r in roles:
            out |= self.roles == r
        return out


class PromptBuilder:
    """Builds `PromptBatch`es for a fixed view count, tokens per image, latent count and template."""

    def __init__(self, tokenizer, special: SpecialIds, *, num_views: int, tokens_per_image: int,
                 num_latent_tokens: int, prompt_template: str, max_instruction_tokens: int = 256,
                 max_cot_tokens: int = 256) -> None:
        self.tokenizer = tokenizer
        self.special = special
        self.num_views = num_views
        self.tokens_per_image = tokens_per_image
        self.num_latent_tokens = num_latent_tokens
        self.max_instruction_tokens = max_instruction_tokens
        self.max_cot_tokens = max_cot_tokens
        prefix, suffix = prompt_template.split("{instruction}", 1)
        s = special
        head: list[tuple[int, int]] = [(s.im_start, ROLE_TEMPLATE)] + self._text("user\n", ROLE_TEMPLATE)
        for _ in range(num_views):
            head += [(s.vision_start, ROLE_TEMPLATE)] + [(s.image_pad, ROLE_VISUAL)] * tokens_per_image
            head += [(s.vision_end, ROLE_TEMPLATE)]
        head += self._text(prefix, ROLE_TEMPLATE)
        tail = self._text(suffix, ROLE_TEMPLATE) + [(s.im_end, ROLE_TEMPLATE)] + self._text("\n", ROLE_TEMPLATE)
        tail += [(s.im_start, ROLE_TEMPLATE)] + self._text("assistant\n", ROLE_TEMPLATE)
        tail += [(s.latent_pad, ROLE_LATENT)] * num_latent_tokens
        self._head, self._tail = head, tail

    def _text(self, text: str, role: int) -> list[tuple[int, int]]:
        if not text:
            return []
        return [(i, role) for i in self.tokenizer(text, add_special_tokens=False)["input_ids"]]

    @functools.lru_cache(maxsize=1024)  # noqa: B019 - the builder lives as long as the model; instructions repeat
    def _instruction(self, instruction: str) -> tuple[tuple[int, int], ...]:
        ids = self.tokenizer(instruction, add_special_tokens=False)["input_ids"]
        if len(ids) > self.max_instruction_tokens:
            raise ValueError(f"instruction: expected at most {self.max_instruction_tokens} tokens, got {len(ids)}")
        special = set(self.special.__dict__.values())
        if any(i in special for i in ids):
            raise ValueError("instruction: expected plain text, got a control token such as <|im_start|>")
        return tuple((i, ROLE_INSTRUCTION) for i in ids)

    def _cot(self, cot: str) -> list[tuple[int, int]]:
        ids = self.tokenizer(cot, add_special_tokens=False)["input_ids"]
        if len(ids) > self.max_cot_tokens:
            ids = ids[: self.max_cot_tokens]
        return [(i, ROLE_COT) for i in ids] + [(self.special.im_end, ROLE_COT)]

    def sequence(self, instruction: str, cot: str | None = None) -> list[tuple[int, int]]:
        """(token id, role) pairs of one sample."""
        if not isinstance(instruction, str):
            raise ValueError(f"instruction: expected str, got {type(instruction).__name__}")
        seq = self._head + list(self._instruction(instruction)) + self._tail
        if cot:
            seq += self._cot(cot)
        return seq

    def build(self, instructions: list[str], cots: list[str | None] | None = None) -> PromptBatch:
        if cots is not None and len(cots) != len(instructions):
            raise ValueError(f"cot: expected {len(instructions)} entries (one per sample), got {len(cots)}")
        seqs = [self.sequence(ins, None if cots is None else cots[i]) for i, ins in enumerate(instructions)]
        length = max(len(s) for s in seqs)
        b = len(seqs)
        ids = torch.full((b, length), self.special.pad, dtype=torch.long)
        roles = torch.full((b, length), ROLE_PAD, dtype=torch.long)
        for i, s in enumerate(seqs):
            ids[i, : len(s)] = torch.tensor([t for t, _ in s], dtype=torch.long)
            roles[i, : len(s)] = torch.tensor([r for _, r in s], dtype=torch.long)
        attn = (roles != ROLE_PAD).long()
        mm = (ids == self.special.image_pad).int()
        return PromptBatch(ids, attn, roles, mm)


def demo() -> None:
    from w2vla_core.vlm.tokenizer import build_tiny_tokenizer

    tok = build_tiny_tokenizer()
    pb = PromptBuilder(tok, SpecialIds.from_tokenizer(tok), num_views=2, tokens_per_image=4, num_latent_tokens=4,
                       prompt_template="Task: {instruction}.")
    batch = pb.build(["pick the cube"], ["Subtask: grasp. Reasoning: close. Wrist: contact."])
    for tid, role in zip(batch.input_ids[0].tolist(), batch.roles[0].tolist(), strict=True):
        print(f"{role} {tok.decode([tid])!r}")
