"""W2-VLA: Qwen3-VL + latent tokens, frozen V-JEPA 2.1 wrist encoder, future-wrist predictor, Q-Former adapter and
a DiT flow-matching action head (paper §3, Appendix B).

    python -c "from w2vla_core.model import W2VLA; from w2vla_core.batch import random_batch; \
m = W2VLA.from_preset('tiny'); print(m(random_batch(m.cfg, 2)))"

One control step (training and serving share every module; only the losses differ):

    [V, P, I, Q (, R)] --Qwen3-VL--> final states --roles--> S_t = states[Q], H_act = states[V, I, Q]
    wrist history --V-JEPA (frozen)--> Z_hist ;  G_psi(Z_hist, S_t) -> Z_hat_fut
    A_omega(sg(Z_hat_fut)) -> C_w ;  C_t = [H_act | C_w] (with its padding mask)
    DiT velocity field on C_t -> L_act (training) or Euler integration -> normalized chunk (inference)

Losses: L = L_act + lambda_cot L_cot + lambda_wrist L_wrist, with L_wrist = |Z_hat_fut - sg(E(future clip))|_1.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from w2vla_core.action_head.flow_head import FlowMatchingActionHead
from w2vla_core.action_head.rtc import Guide, sample_guided
from w2vla_core.adapter.qformer import WristContextAdapter
from w2vla_core.batch import Batch
from w2vla_core.config import W2VLAConfig, get_config
from w2vla_core.vlm.backbone import QwenVLBackbone, tokens_per_image
from w2vla_core.vlm.prompt import ACTION_CONTEXT_ROLES, ROLE_LATENT, PromptBatch, PromptBuilder
from w2vla_core.vlm.tokenizer import SpecialIds, build_image_processor, build_tiny_tokenizer, load_tokenizer
from w2vla_core.wrist.encoder import build_wrist_encoder, join_wrist_views
from w2vla_core.wrist.predictor import WristPredictor

logger = logging.getLogger(__name__)

# Supplies a training batch's wrist latents: (frozen encoder, with_future) -> (history, future or None), each
# (B, T', V*N, D_w). W2VLA.forward calls it inside its own forward, so the encoder it is given is usable under DDP/FSDP.
WristLatentSource = Callable[[nn.Module, bool], tuple[torch.Tensor, torch.Tensor | None]]


@dataclass
class Encoded:
    """Everything the action head needs for one batch, plus the intermediate states tests look at."""

    prompt: PromptBatch
    hidden: torch.Tensor  # (B, L, d) VLM final-layer states, float32
    latents: torch.Tensor  # (B, K, d) S_t
    h_act: torch.Tensor  # (B, L_act, d) visual + instruction + latent states, compacted
    h_act_mask: torch.Tensor  # (B, L_act) bool, True = real position
    h_act_positions: torch.Tensor  # (B, L_act) long, sequence index of each kept state (-1 = padding)
    wrist_hist: torch.Tensor | None  # (B, T', V*N, D_w) encoded history; None with wrist_context "none"
    predicted: torch.Tensor | None  # (B, T', V*N, D_w) Z_hat_fut; None unless wrist_context is "predicted"
    wrist_context: torch.Tensor  # (B, M, d) C_w; M = 0 with wrist_context "none"
    context: torch.Tensor  # (B, L_act + M, d) C_t
    context_mask: torch.Tensor  # (B, L_act + M) bool


def select_positions(hidden: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gather the kept positions of each row, in order, right-padded: (B, L, d), (B, L) -> (B, L', d), mask, index."""
    counts = keep.sum(1)  # (B,)
    width = int(counts.max())
    # Stable sort puts kept positions first, in their original order.
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices[:, :width]  # (B, L')
    mask = torch.arange(width, device=hidden.device).unsqueeze(0) < counts.unsqueeze(1)  # (B, L')
    out = torch.gather(hidden, 1, order.unsqueeze(-1).expand(-1, -1, hidden.shape[-1]))
    out = out * mask.unsqueeze(-1).to(out.dtype)
    return out, mask, torch.where(mask, order, torch.full_like(order, -1))


class W2VLA(nn.Module):
    def __init__(
        self, cfg: W2VLAConfig, tokenizer=None, image_processor=None, *, qwen_config=None, load_pretrained: bool = True
    ) -> None:
        super().__init__()
        self.cfg = cfg
        k = cfg.vlm.num_latent_tokens
        if tokenizer is None:
            tokenizer = (
                load_tokenizer(cfg.vlm.pretrained_path, k) if cfg.vlm.pretrained_path else build_tiny_tokenizer(k)
            )
        self.tokenizer = tokenizer
        self.image_processor = image_processor or build_image_processor(cfg.vlm)
        special = SpecialIds.from_tokenizer(tokenizer, k)
        # With Qwen's own tokenizer the embedding matrix is resized to len(tokenizer) as the official code does
        # (151936 -> 151685 rows with the 16 latent tokens); the tiny tokenizer fits in the preset's rows as is.
        # A checkpoint's loader passes the Qwen config saved with its weights: its vocab_size is the saved
        # embedding's row count, whatever the tokenizer (an exported tiny model keeps its 384 rows).
        if qwen_config is not None:
            resize = None
        elif cfg.vlm.pretrained_path or len(tokenizer) > cfg.vlm.vocab_size:
            resize = len(tokenizer)
        else:
            resize = None
        self.vlm = QwenVLBackbone(
            cfg.vlm, special, qwen_config=qwen_config, load_weights=load_pretrained, vocab_size=resize
        )
        d = self.vlm.hidden_size
        self.prompts = PromptBuilder(
            tokenizer,
            special,
            num_views=len(cfg.vlm_views),
            tokens_per_image=tokens_per_image(cfg.vlm),
            prompt_template=cfg.prompt_template,
        )
        we = cfg.wrist_encoder
        if not load_pretrained and we.checkpoint:
            we = dataclasses.replace(we, checkpoint=None)  # weights come from the W2-VLA checkpoint or stay meta
        self.wrist_encoder = build_wrist_encoder(we)
        self.predictor = WristPredictor(
            cfg.predictor,
            wrist_dim=we.embed_dim,
            interface_dim=d,
            num_interface=k,
            num_steps=cfg.latent_steps,
            grid_size=we.img_size // we.patch_size,
            num_views=len(cfg.wrist_views),
        )
        self.adapter = WristContextAdapter(cfg.adapter, in_dim=we.embed_dim, out_dim=d)
        self.action_head = FlowMatchingActionHead(cfg.action_head, context_dim=d)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> W2VLA:
        return cls(dataclasses.replace(get_config(name), **overrides))

    @property
    def device(self) -> torch.device:
        return self.vlm.latent_cot_query_ids.device

    # ----------------------------------------------------------------------------------------------- encoding
    def encode_wrist(self, clips: dict[str, torch.Tensor]) -> torch.Tensor:
        """Wrist clips name -> (B, 3, h, H, W) -> frozen V-JEPA tokens (B, T', V*N, D_w), views concatenated per step."""
        return self.encode_wrist_clips(clips)[0]

    def encode_wrist_clips(self, *clip_sets: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Several sets of wrist clips (e.g. the history and the future of a training batch) in one frozen-encoder
        call: every view of every set is concatenated along the batch dim, encoded once, then split; returns one
        (B_i, T', V*N, D_w) tensor per set, each as `encode_wrist` would give it."""
        views = self.cfg.wrist_views
        sizes = [c[views[0]].shape[0] for c in clip_sets]
        x = torch.cat([c[v] for c in clip_sets for v in views], dim=0).float()  # (sum_i V*B_i, 3, h, H, W)
        z = self.wrist_encoder(x)  # (sum_i V*B_i, T', N, D_w), no grad
        out, start = [], 0
        for b in sizes:
            per_view = [z[start + j * b : start + (j + 1) * b] for j in range(len(views))]  # V x (B_i, T', N, D_w)
            out.append(join_wrist_views(per_view))
            start += len(views) * b
        return out

    def encode(self, batch: Batch, *, with_cot: bool = False, mark: Callable[[str], None] | None = None) -> Encoded:
        """The served and trained forward up to the action head's context. `mark(stage)` is called after each of the
        stages "vlm", "wrist_encoder" and "predictor_adapter" (the engine times them there)."""
        return self._encode(batch, with_cot=with_cot, mark=mark)

    def _encode(
        self,
        batch: Batch,
        *,
        with_cot: bool,
        mark: Callable[[str], None] | None = None,
        wrist_hist: torch.Tensor | None = None,
    ) -> Encoded:
        """`encode`, optionally with the wrist history latents already computed (training: one encoder call for
        history and future, or a cache)."""
        cfg = self.cfg
        prompt = self.prompts.build(batch.instructions, batch.cot if with_cot else None).to(self.device)
        images = torch.stack([batch.images[v] for v in cfg.vlm_views], dim=1)  # (B, V, 3, H, W)
        hidden = self.vlm(prompt, images.to(self.device)).float()  # (B, L, d)
        b, k = hidden.shape[0], cfg.vlm.num_latent_tokens
        latents = hidden[prompt.roles == ROLE_LATENT].view(b, k, -1)  # (B, K, d) S_t
        h_act, h_mask, h_pos = select_positions(hidden, prompt.role_mask(*ACTION_CONTEXT_ROLES))
        if mark:
            mark("vlm")
        source = cfg.wrist_context
        if wrist_hist is None and source != "none":
            wrist_hist = self.encode_wrist(batch.wrist_history)  # (B, T', V*N, D_w)
        if mark:
            mark("wrist_encoder")
        predicted = None
        if source == "predicted":
            predicted = self.predictor(wrist_hist, latents)  # (B, T', V*N, D_w)
            wrist_ctx = self.adapter(predicted)  # (B, M, d); the adapter detaches its input
        elif source == "current":  # ablation: the adapter reads the current latents, no predictor
            wrist_ctx = self.adapter(wrist_hist)
        else:  # ablation: no wrist tokens in C_t
            wrist_ctx = h_act.new_zeros(b, 0, h_act.shape[-1])
            wrist_hist = None
        context = torch.cat([h_act, wrist_ctx], dim=1)  # (B, L_act + M, d) C_t
        mask = torch.cat([h_mask, torch.ones(wrist_ctx.shape[:2], dtype=torch.bool, device=h_mask.device)], dim=1)
        if mark:
            mark("predictor_adapter")
        return Encoded(prompt, hidden, latents, h_act, h_mask, h_pos, wrist_hist, predicted, wrist_ctx, context, mask)

    # ----------------------------------------------------------------------------------------------- training
    def wrist_loss(
        self, predicted: torch.Tensor, future: dict[str, torch.Tensor], weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        """L1 between predicted latents and sg(E(future clip)), as the official `_weighted_l1_loss`: the mean over
        tokens and channels per sample, then sum(w * l) / max(sum(w), 1) with the per-sample weights w
        (`Batch.wrist_weight`; 0 for a sample whose future runs past the episode end), or the plain mean without."""
        with torch.no_grad():
            target = self.encode_wrist(future)  # (B, T', V*N, D_w)
        return self.wrist_latent_loss(predicted, target, weight)

    @staticmethod
    def wrist_latent_loss(
        predicted: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`wrist_loss` against target latents E(future clip) (B, T', V*N, D_w) already encoded (no grad)."""
        per_sample = (predicted.float() - target.detach().float()).abs().mean(dim=(1, 2, 3))  # (B,)
        if weight is None:
            return per_sample.mean()
        w = weight.to(per_sample.device, per_sample.dtype).view(-1)
        return (per_sample * w).sum() / w.sum().clamp(min=1.0)

    def wrist_latents(self, batch: Batch, with_future: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Frozen-encoder latents of the batch's wrist history and (with_future) future clips, (B, T', V*N, D_w)
        each, from one encoder call over both clips."""
        if not with_future:
            return self.encode_wrist(batch.wrist_history), None
        assert batch.wrist_future is not None  # Batch.validate(training=True) checks it when the wrist loss is on
        hist, fut = self.encode_wrist_clips(batch.wrist_history, batch.wrist_future)
        return hist, fut

    def set_gradient_checkpointing(self, enabled: bool = True) -> None:
        """Activation checkpointing in training: the Qwen3-VL backbone (transformers' own, non-reentrant), the
        future-wrist predictor's blocks and the DiT blocks of the action head (torch.utils.checkpoint,
        use_reentrant=False). Each block's activations are dropped after its forward and recomputed in the backward:
        less memory, about one more forward of those modules per step; losses and gradients are unchanged. Only
        active in train mode with gradients on, so inference is unaffected."""
        qwen = self.vlm.qwen
        # transformers renamed gradient_checkpointing_enable to activation_checkpointing_enable (the old name warns).
        if hasattr(qwen, "activation_checkpointing_enable"):
            if enabled:
                qwen.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
            else:
                qwen.activation_checkpointing_disable()
        elif enabled:
            qwen.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        else:
            qwen.gradient_checkpointing_disable()
        self.predictor.gradient_checkpointing = enabled
        self.action_head.model.gradient_checkpointing = enabled

    def forward(
        self,
        batch: Batch,
        generator: torch.Generator | None = None,
        wrist_latents: WristLatentSource | None = None,
    ) -> dict[str, torch.Tensor]:
        """Training losses {act, wrist, cot, total} for a batch with targets (normalized actions).

        The frozen wrist encoder runs once, on the history and future clips together (`wrist_latents`);
        `wrist_latents(encoder, with_future)` may supply those latents instead (the trainer's cache,
        w2vla_core.train.wrist_cache): (history, future or None), each (B, T', V*N, D_w)."""
        batch.validate(self.cfg, training=True)
        lc = self.cfg.loss
        use_cot = lc.lambda_cot > 0 and batch.cot is not None and any(batch.cot)
        use_wrist = lc.lambda_wrist > 0  # 0 unless wrist_context is "predicted" (W2VLAConfig checks it)
        if self.cfg.wrist_context == "none":
            hist, future = None, None  # no wrist latents are needed: the encoder does not run
        elif wrist_latents is None:
            hist, future = self.wrist_latents(batch, use_wrist)
        else:
            hist, future = wrist_latents(self.wrist_encoder, use_wrist)
        enc = self._encode(batch, with_cot=use_cot, wrist_hist=hist)
        act = self.action_head.loss(
            enc.context,
            enc.context_mask,
            batch.actions.to(self.device),
            state=None if batch.state is None else batch.state.to(self.device),
            action_mask=None if batch.action_mask is None else batch.action_mask.to(self.device),
            generator=generator,
        )
        zero = act.new_zeros(())
        if use_wrist:
            assert future is not None, "wrist_latents: expected future latents when lambda_wrist > 0, got None"
            wrist = self.wrist_latent_loss(enc.predicted, future, getattr(batch, "wrist_weight", None))
        else:
            wrist = zero
        cot = self.vlm.cot_loss(enc.hidden, enc.prompt) if use_cot else zero
        total = act + lc.lambda_cot * cot + lc.lambda_wrist * wrist
        return {"act": act, "wrist": wrist, "cot": cot, "total": total}

    # ----------------------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_chunk(
        self,
        batch: Batch,
        *,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        guides: Sequence[Guide | None] | None = None,
        autocast: torch.dtype | None = None,
        mark: Callable[[str], None] | None = None,
    ) -> torch.Tensor:
        """Normalized action chunk (B, H_a, A) float32: one VLM forward over [V, P, I, Q], no CoT decoding, no future
        frames, then the action head's Euler integration (compiled when `action_head.compile_sampler` was called).

        The one inference path: the server's engine and the benchmarks call it. `guides[i]` (an RTC `Guide`, or None)
        switches sample i to RTC-guided sampling over the same encoded context (`w2vla_core.action_head.rtc`).
        `autocast` (torch.bfloat16 / torch.float16) runs the forward under `torch.autocast` in that dtype, for
        weights cast to it (float32 or None: no autocast). `mark(stage)` is called after "vlm", "wrist_encoder",
        "predictor_adapter" (see `encode`) and "action_head" (a timing hook; it may synchronize the device).
        """
        batch.validate(self.cfg)
        use_autocast = autocast is not None and autocast != torch.float32
        ctx = torch.autocast(self.device.type, dtype=autocast) if use_autocast else contextlib.nullcontext()
        with ctx:
            enc = self.encode(batch, with_cot=False, mark=mark)
            state = None if batch.state is None else batch.state.to(self.device)
            if guides is None or all(g is None for g in guides):
                out = self.action_head.sample(
                    enc.context, enc.context_mask, state=state, num_steps=num_steps, noise=noise, generator=generator
                )
            else:
                out = sample_guided(
                    self.action_head,
                    enc.context,
                    enc.context_mask,
                    state,
                    guides,
                    num_steps=num_steps or self.cfg.action_head.num_inference_steps,
                    noise=noise,
                    generator=generator,
                )
        if mark:
            mark("action_head")
        return out.float()
