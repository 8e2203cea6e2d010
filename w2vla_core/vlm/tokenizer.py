"""Tokenizer and image processor for the VLM, built in code for the `tiny` preset or loaded from a local folder.

    python -c "from w2vla_core.vlm.tokenizer import build_tiny_tokenizer; t = build_tiny_tokenizer(); print(len(t))"

The `tiny` preset cannot fetch Qwen's tokenizer, so it gets a byte-level BPE (256 byte tokens, no merges) with the
special tokens the Qwen3-VL prompt needs. Both the tokenizer and the image processor are saved into every checkpoint
so that training and serving use the same ones. Real checkpoints load them from the Qwen3-VL folder (local only).

The K latent modeling tokens are K new special tokens `<|m2w_cot_query_0|>` ... `<|m2w_cot_query_{K-1}|>`, added
after the tokenizer's own vocabulary, exactly as the official W2-VLA code registers them (its
`_initialize_latent_cot_tokens`); the VLM's embedding matrix is then resized to `len(tokenizer)` so their embeddings
are ordinary, trainable rows (see `QwenVLBackbone`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from transformers import PreTrainedTokenizerFast
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from w2vla_core.config import VLMConfig

logger = logging.getLogger(__name__)

IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
PAD = "<|endoftext|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
IMAGE_PAD = "<|image_pad|>"
VIDEO_PAD = "<|video_pad|>"
SPECIAL_TOKENS = (PAD, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD)
# The i-th latent modeling token (official name, W2-VLA `QwenSubtaskM2W_w2._initialize_latent_cot_tokens`).
LATENT_TOKEN = "<|m2w_cot_query_{}|>"


def latent_token_names(k: int) -> list[str]:
    """The K latent-token strings, in order."""
    return [LATENT_TOKEN.format(i) for i in range(k)]


# Qwen's public processor statistics (image_mean = image_std = 0.5 in Qwen3-VL's preprocessor_config.json).
QWEN_IMAGE_MEAN = (0.5, 0.5, 0.5)
QWEN_IMAGE_STD = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class SpecialIds:
    """Token ids the prompt builder and the model need."""

    pad: int
    im_start: int
    im_end: int
    vision_start: int
    vision_end: int
    image_pad: int
    video_pad: int
    latent: tuple[int, ...]  # ids of <|m2w_cot_query_0..K-1|>, in order

    @classmethod
    def from_tokenizer(cls, tok: PreTrainedTokenizerFast, num_latent_tokens: int) -> SpecialIds:
        def tid(text: str) -> int:
            i = tok.convert_tokens_to_ids(text)
            # (transformers' Qwen2Tokenizer defaults unk_token to <|endoftext|>, which is also Qwen's pad token)
            if i is None or (i == tok.unk_token_id and text != tok.unk_token):
                raise ValueError(f"tokenizer: expected special token {text!r} in the vocabulary, it is missing")
            return int(i)

        names = [f for f in cls.__dataclass_fields__ if f != "latent"]
        ids = {name: tid(text) for name, text in zip(names, SPECIAL_TOKENS, strict=True)}
        return cls(**ids, latent=tuple(tid(t) for t in latent_token_names(num_latent_tokens)))

    def all_ids(self) -> set[int]:
        """Every special id (control tokens and latent tokens)."""
        return {v for k, v in self.__dict__.items() if k != "latent"} | set(self.latent)


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's reversible byte -> printable-character map used by byte-level BPE."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs), strict=True))


def add_latent_tokens(tok: PreTrainedTokenizerFast, k: int) -> PreTrainedTokenizerFast:
    """Register the K latent tokens as special tokens (after the vocabulary) unless the tokenizer already has them."""
    missing = [t for t in latent_token_names(k) if t not in tok.get_vocab()]
    if missing:
        tok.add_special_tokens({"additional_special_tokens": missing}, replace_extra_special_tokens=False)
    return tok


def build_tiny_tokenizer(num_latent_tokens: int = 16) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer with no merges (every UTF-8 byte is a token), Qwen's special tokens and the latents."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers

    vocab = {ch: i for i, ch in enumerate(_bytes_to_unicode().values())}
    core = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=None))
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    core.decoder = decoders.ByteLevel()
    tok = PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token=PAD,
        eos_token=IM_END,
        additional_special_tokens=[t for t in SPECIAL_TOKENS if t not in (PAD, IM_END)],
    )
    tok.padding_side = "right"
    return add_latent_tokens(tok, num_latent_tokens)


def build_image_processor(cfg: VLMConfig) -> Qwen2VLImageProcessorPil:
    """The Qwen-VL image processor configured explicitly from the VLM config (no hub lookup)."""
    return Qwen2VLImageProcessorPil(
        patch_size=cfg.patch_size,
        temporal_patch_size=cfg.temporal_patch_size,
        merge_size=cfg.spatial_merge_size,
        size={"shortest_edge": cfg.min_pixels, "longest_edge": 16384 * 1024},
        image_mean=list(QWEN_IMAGE_MEAN),
        image_std=list(QWEN_IMAGE_STD),
        do_convert_rgb=True,
    )


def load_tokenizer(path: str | Path, num_latent_tokens: int = 16) -> PreTrainedTokenizerFast:
    """Load a tokenizer from a local folder and make sure it knows the K latent tokens (added after its vocabulary)."""
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    n = len(tok)
    add_latent_tokens(tok, num_latent_tokens)
    if len(tok) != n:
        logger.info("added %d latent tokens to the tokenizer from %s (ids %d..%d)", len(tok) - n, path, n, len(tok) - 1)
    tok.padding_side = "right"
    return tok


def load_image_processor(path: str | Path) -> Qwen2VLImageProcessorPil:
    """Load the image processor config saved beside a checkpoint (PIL backend; torchvision is not required)."""
    return Qwen2VLImageProcessorPil.from_pretrained(str(path), local_files_only=True)
