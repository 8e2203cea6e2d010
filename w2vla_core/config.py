"""Configuration of the W2-VLA model: one frozen dataclass per module, and named presets.

    >>> from w2vla_core.config import get_config
    >>> cfg = get_config("tiny")
    >>> cfg.action_head.action_horizon
    8

Every field has a one-line comment. Validation lives in ``__post_init__`` and raises ``ValueError``
naming the field and the value; nothing is silently rewritten. Overrides go through
``dataclasses.replace``. Where the paper is silent the defaults follow the public code it builds on: the
official implementation ``yyyyu120/W2-VLA`` (docs/official/model.md), starVLA (``starVLA/starVLA``) and
NVIDIA's Isaac-GR00T; the source is named next to the field.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
from dataclasses import dataclass, field
from typing import Any

ROLE_NAMES = ("pad", "visual", "template", "instruction", "latent", "cot")
# What the Q-Former adapter turns into the action head's wrist tokens (W2VLAConfig.wrist_context): the paper's
# predicted future latents G(E(history), S_t), the current latents E(history) (the "copy current" ablation, no
# predictor) or nothing (no wrist tokens in the action head's context; with vlm_sees_wrist false, no wrist view).
WRIST_CONTEXTS = ("predicted", "current", "none")
NORM_MODES = ("min_max", "q99", "mean_std", "binary", "identity")


def _check(cond: bool, name: str, value: Any, expected: str) -> None:
    if not cond:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


@dataclass(frozen=True)
class VLMConfig:
    """Qwen3-VL backbone (transformers `Qwen3VLForConditionalGeneration`) plus the latent tokens."""

    # Local folder of a Qwen3-VL checkpoint (config, weights, processor). None: build from the fields below.
    pretrained_path: str | None = None
    # Text model: number of decoder layers.
    num_layers: int = 36
    # Text model: hidden width d (the width of S_t, H_act and the DiT context).
    hidden_size: int = 2560
    # Text model: MLP inner width.
    intermediate_size: int = 9728
    # Text model: attention heads.
    num_heads: int = 32
    # Text model: key/value heads (grouped-query attention).
    num_kv_heads: int = 8
    # Text model: per-head width.
    head_dim: int = 128
    # Vocabulary rows of the embedding matrix (>= tokenizer size).
    vocab_size: int = 151936
    # M-RoPE base frequency.
    rope_theta: float = 5_000_000.0
    # M-RoPE split of the rotary pairs over (t, h, w); sums to head_dim // 2.
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    # Share the LM head with the input embedding (the released 4B model does).
    tie_word_embeddings: bool = True
    # Vision tower: transformer blocks.
    vision_depth: int = 24
    # Vision tower: width.
    vision_hidden_size: int = 1024
    # Vision tower: MLP inner width.
    vision_intermediate_size: int = 4096
    # Vision tower: attention heads.
    vision_num_heads: int = 16
    # Vision tower: learned position-embedding table size (a square number).
    vision_num_position_embeddings: int = 2304
    # Vision tower: patch size in pixels.
    patch_size: int = 16
    # Vision tower: frames per temporal patch (a still image is duplicated).
    temporal_patch_size: int = 2
    # Vision tower: spatial merge factor (2 -> 2x2 patches per LLM token).
    spatial_merge_size: int = 2
    # Vision tower: blocks whose features are added into the first LLM layers (DeepStack).
    deepstack_visual_indexes: tuple[int, ...] = (5, 11, 17)
    # Side of the square image fed to the VLM (paper B.3: 224).
    image_size: int = 224
    # Processor lower bound on pixels (Qwen3-VL's size.shortest_edge): 224x224 -> 256x256 -> 8x8 = 64 tokens.
    min_pixels: int = 65536
    # Number K of latent modeling tokens <|m2w_cot_query_i|>, placed after the prompt in the user turn (paper §3.1: 16).
    num_latent_tokens: int = 16
    # Parameter/compute dtype of the VLM ("bfloat16" on GPU per paper B.1; "float32" for CPU tests).
    dtype: str = "bfloat16"
    # Attention kernel for transformers ("sdpa", "eager", "flash_attention_2").
    attn_implementation: str = "sdpa"

    def __post_init__(self) -> None:
        _check(self.num_latent_tokens >= 1, "vlm.num_latent_tokens", self.num_latent_tokens, ">= 1")
        _check(
            sum(self.mrope_section) == self.head_dim // 2,
            "vlm.mrope_section",
            self.mrope_section,
            f"sum == head_dim // 2 = {self.head_dim // 2}",
        )
        _check(self.dtype in ("float32", "bfloat16", "float16"), "vlm.dtype", self.dtype, "float32|bfloat16|float16")
        _check(
            self.image_size % (self.patch_size * self.spatial_merge_size) == 0,
            "vlm.image_size",
            self.image_size,
            f"a multiple of patch_size*spatial_merge_size = {self.patch_size * self.spatial_merge_size}",
        )
        _check(
            all(i < self.vision_depth for i in self.deepstack_visual_indexes),
            "vlm.deepstack_visual_indexes",
            self.deepstack_visual_indexes,
            f"indexes < vision_depth = {self.vision_depth}",
        )


@dataclass(frozen=True)
class WristEncoderConfig:
    """Frozen V-JEPA 2.1 ViT wrist encoder E_phi (our port), or transformers' VJEPA2Model (2.0)."""

    # "vjepa2.1": our port of the 2.1 encoder; "hf-vjepa2": transformers VJEPA2Model (V-JEPA 2.0).
    kind: str = "vjepa2.1"
    # Local weights: the official 2.1 `.pt` file (key `ema_encoder`) or a transformers VJEPA2 folder. None: random.
    checkpoint: str | None = None
    # Input frame side in pixels (the official W2-VLA runs the ViT-L/384 weights on 224 px frames: vjepa2.image_size).
    img_size: int = 224
    # Spatial patch size.
    patch_size: int = 16
    # Frames per video tubelet (8 frames -> 4 latent steps).
    tubelet_size: int = 2
    # Token width (the width of the wrist latents Z).
    embed_dim: int = 1024
    # Transformer blocks.
    depth: int = 24
    # Attention heads.
    num_heads: int = 16
    # MLP inner width = mlp_ratio * embed_dim.
    mlp_ratio: float = 4.0
    # Bias on the fused qkv projection.
    qkv_bias: bool = True
    # LayerNorm epsilon.
    norm_eps: float = 1e-6
    # Blocks after which a hierarchical output norm sits; the output is the last one (norms_block[-1]).
    hierarchical_layers: tuple[int, ...] = (5, 11, 17, 23)
    # Patch grid side the RoPE was pretrained on (256 px / 16); positions are rescaled onto it.
    rope_grid_size: int = 16
    # Rescale spatial RoPE positions of any grid onto the pretraining grid (2.1 `interpolate_rope`).
    interpolate_rope: bool = True
    # ImageNet mean/std applied inside the encoder to inputs in [0, 1].
    pixel_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    # ImageNet std (see pixel_mean).
    pixel_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        _check(self.kind in ("vjepa2.1", "hf-vjepa2"), "wrist_encoder.kind", self.kind, "'vjepa2.1' or 'hf-vjepa2'")
        _check(
            self.img_size % self.patch_size == 0,
            "wrist_encoder.img_size",
            self.img_size,
            f"a multiple of patch_size = {self.patch_size}",
        )
        _check(
            self.embed_dim % self.num_heads == 0,
            "wrist_encoder.embed_dim",
            self.embed_dim,
            f"divisible by num_heads = {self.num_heads}",
        )
        _check(
            len(self.hierarchical_layers) >= 1 and self.hierarchical_layers[-1] == self.depth - 1,
            "wrist_encoder.hierarchical_layers",
            self.hierarchical_layers,
            f"ending at depth-1 = {self.depth - 1}",
        )

    @property
    def tokens_per_step(self) -> int:
        return (self.img_size // self.patch_size) ** 2


@dataclass(frozen=True)
class PredictorConfig:
    """Future-wrist predictor G_psi: the official action-conditioned V-JEPA predictor (3D RoPE, bidirectional)."""

    # Transformer blocks (paper B.1 and official jepa_predictor_depth: 4).
    depth: int = 4
    # Hidden width (official: the V-JEPA hidden size, 1024).
    width: int = 1024
    # Attention heads (official jepa_predictor_num_heads: 8; head dim 128, of which 3 x 42 rotate).
    num_heads: int = 8
    # MLP inner width = mlp_ratio * width (exact GELU).
    mlp_ratio: float = 4.0
    # Dropout inside the blocks (official: applied to attention at train and eval alike; keep 0 to serve).
    dropout: float = 0.0

    def __post_init__(self) -> None:
        _check(self.depth >= 1, "predictor.depth", self.depth, ">= 1")
        _check(
            self.width % self.num_heads == 0,
            "predictor.width",
            self.width,
            f"divisible by num_heads = {self.num_heads}",
        )
        _check(
            (self.width // self.num_heads) >= 6,
            "predictor.num_heads",
            self.num_heads,
            f"at most width / 6 = {self.width // 6} (3D RoPE needs head dim >= 6)",
        )


@dataclass(frozen=True)
class AdapterConfig:
    """Q-Former future-wrist context adapter A_omega (official WristFutureContextAdapter), at the wrist-latent width."""

    # Learnable queries M (paper B.1 and official wrist_action_context_tokens: 32).
    num_queries: int = 32
    # Cross-attention blocks (official wrist_action_context_layers: 1).
    num_blocks: int = 1
    # Attention heads (official wrist_action_context_heads: 8).
    num_heads: int = 8
    # MLP inner width = mlp_ratio * width (official wrist_action_context_mlp_ratio: 2.0).
    mlp_ratio: float = 2.0
    # Dropout inside the blocks.
    dropout: float = 0.0

    def __post_init__(self) -> None:
        _check(self.num_queries >= 1, "adapter.num_queries", self.num_queries, ">= 1")
        _check(self.num_blocks >= 1, "adapter.num_blocks", self.num_blocks, ">= 1")


# torch.compile modes of the action head's Euler loop (FlowMatchingActionHead.compile_sampler, w2vla-serve
# --compile-mode); the CUDA-graph ones record CUDA graphs (inductor on CUDA only). Torch-free, so the server's
# config can validate them without importing torch.
COMPILE_MODES = ("default", "max-autotune-no-cudagraphs", "reduce-overhead", "max-autotune")
CUDA_GRAPH_MODES = ("reduce-overhead", "max-autotune")


@dataclass(frozen=True)
class ActionHeadConfig:
    """DiT flow-matching action head Pi_eta (GR00T / starVLA DiT-B)."""

    # Transformer blocks (even: cross-attention to C_t, odd: self-attention).
    num_layers: int = 16
    # Token width inside the DiT.
    width: int = 768
    # Attention heads (head dim = width / heads = 64).
    num_heads: int = 12
    # Dropout on attention outputs and the FF (paper B.1: 0.2).
    dropout: float = 0.2
    # DiT output width, fed to the action decoder MLP.
    output_dim: int = 1024
    # Hidden width of the state encoder and action decoder MLPs.
    hidden_size: int = 1024
    # Learned future/query tokens placed before the action tokens (paper B.1: 32).
    num_future_tokens: int = 32
    # Size of the learned position table for action tokens.
    max_seq_len: int = 1024
    # Action dimension A (7 single-arm delta EE; 14 bimanual joints).
    action_dim: int = 7
    # Chunk length H_a (8 single-arm; 16 bimanual).
    action_horizon: int = 8
    # Proprioceptive state dim; 0 = no state token (starVLA's LIBERO recipe: datasets.vla_data.include_state false).
    state_dim: int = 0
    # tau = (s - u) / s with u ~ Beta(alpha, beta).
    noise_beta_alpha: float = 1.5
    # See noise_beta_alpha.
    noise_beta_beta: float = 1.0
    # s in tau = (s - u) / s.
    noise_s: float = 0.999
    # tau -> integer bucket for the timestep embeddings.
    num_timestep_buckets: int = 1000
    # Euler steps at inference (default 4).
    num_inference_steps: int = 4
    # Scale of the chunk the Euler integration starts from at inference: a_0 = s * N(0, I). 1 = the paper's and
    # starVLA's sampling; 0 = the same chunk for the same observation (the flow from the zero chunk). Training is
    # unaffected. Serving can override it (`ServerConfig.noise_scale`, `w2vla-serve --noise-scale`).
    inference_noise_scale: float = 1.0
    # Copies of each sample with fresh noise/tau in the action loss (official and starVLA: 8; docs/official/model.md).
    repeated_diffusion_steps: int = 8
    # Training-time action conditioning: each training chunk starts with d ~ U{0..prefix_max_delay} clean
    # ground-truth actions (inputs with their own timestep, no loss), so at inference the head continues the actions
    # a robot commits to during the round trip (RTC mode "prefix"). 0 = off: the paper's and starVLA's training.
    prefix_max_delay: int = 0
    # With prefix_max_delay > 0: the probability that a training chunk gets no prefix at all (d = 0) before d is
    # drawn, so a chunk's first positions keep more of their loss (they are the ones played at a short delay).
    prefix_zero_prob: float = 0.0
    # With prefix_max_delay > 0: std of Gaussian noise (normalized action units) added to the clean prefix in
    # training, so the head does not take the prefix for exact (at inference it is the head's own earlier plan).
    prefix_noise_std: float = 0.0

    def __post_init__(self) -> None:
        _check(
            self.width % self.num_heads == 0,
            "action_head.width",
            self.width,
            f"divisible by num_heads = {self.num_heads}",
        )
        _check(self.action_dim >= 1, "action_head.action_dim", self.action_dim, ">= 1")
        _check(
            1 <= self.action_horizon <= self.max_seq_len,
            "action_head.action_horizon",
            self.action_horizon,
            f"in [1, {self.max_seq_len}]",
        )
        _check(self.num_inference_steps >= 1, "action_head.num_inference_steps", self.num_inference_steps, ">= 1")
        _check(
            0 <= self.prefix_max_delay < self.action_horizon,
            "action_head.prefix_max_delay",
            self.prefix_max_delay,
            f"in [0, action_horizon - 1 = {self.action_horizon - 1}]",
        )
        on = self.prefix_max_delay > 0
        _check(
            0.0 <= self.prefix_zero_prob <= 1.0 and (on or self.prefix_zero_prob == 0.0),
            "action_head.prefix_zero_prob",
            self.prefix_zero_prob,
            "in [0, 1]" if on else "0 while prefix_max_delay is 0",
        )
        _check(
            self.prefix_noise_std >= 0.0 and (on or self.prefix_noise_std == 0.0),
            "action_head.prefix_noise_std",
            self.prefix_noise_std,
            ">= 0" if on else "0 while prefix_max_delay is 0",
        )
        _check(0.0 < self.noise_s <= 1.0, "action_head.noise_s", self.noise_s, "in (0, 1]")
        _check(
            math.isfinite(self.inference_noise_scale) and self.inference_noise_scale >= 0.0,
            "action_head.inference_noise_scale",
            self.inference_noise_scale,
            "a finite number >= 0",
        )
        _check(
            self.repeated_diffusion_steps >= 1,
            "action_head.repeated_diffusion_steps",
            self.repeated_diffusion_steps,
            ">= 1",
        )


@dataclass(frozen=True)
class LossConfig:
    """Weights of L = L_act + lambda_cot L_cot + lambda_wrist L_wrist (paper B.3)."""

    # Weight of the CoT next-token loss (0 when no annotations exist).
    lambda_cot: float = 0.1
    # Weight of the future-wrist L1 loss (official lambda_jepa: 0.2). Per-sample weights come with the batch
    # (`Batch.wrist_weight`: 0 where the future clip runs past the episode end, as the official dataset does).
    lambda_wrist: float = 0.2

    def __post_init__(self) -> None:
        _check(self.lambda_cot >= 0, "loss.lambda_cot", self.lambda_cot, ">= 0")
        _check(self.lambda_wrist >= 0, "loss.lambda_wrist", self.lambda_wrist, ">= 0")


# The official LIBERO CoT prompt (W2-VLA starVLA/config/training/subtask_m2w_libero_w2.yaml, datasets.vla_data.CoT_prompt).
DEFAULT_PROMPT_TEMPLATE = (
    "Your task is: {instruction}\n"
    "Using the current main-view and wrist-view images, identify the robot's current manipulation step.\n"
    "Output exactly:\nSubtask: ...\nReasoning: ...\nWrist: ...\nDo not add extra text."
)
# A short template for the tiny preset (the byte-level tiny tokenizer spends one token per character).
SHORT_PROMPT_TEMPLATE = "What action should the robot take to {instruction}?"


@dataclass(frozen=True)
class W2VLAConfig:
    """The whole model: modules, views, history, normalization and prompt."""

    # Preset name this config came from (informational).
    name: str = "w2vla-4b"
    # VLM backbone and latent tokens.
    vlm: VLMConfig = field(default_factory=VLMConfig)
    # Frozen wrist encoder.
    wrist_encoder: WristEncoderConfig = field(default_factory=WristEncoderConfig)
    # Future-wrist predictor.
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    # Q-Former adapter.
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    # DiT flow-matching action head.
    action_head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    # Loss weights.
    loss: LossConfig = field(default_factory=LossConfig)
    # World (main) camera views, in the order the VLM sees them.
    main_views: tuple[str, ...] = ("main",)
    # Wrist camera views (each gets its own history ring; encoded by V-JEPA).
    wrist_views: tuple[str, ...] = ("wrist",)
    # Show the current wrist frame(s) to the VLM too (official vlm_include_wrist_view: true; docs/official/model.md).
    vlm_sees_wrist: bool = True
    # Source of the action head's wrist tokens, one of WRIST_CONTEXTS ("predicted" is the paper's model; the others
    # are its ablations and train without the future-wrist loss, so they need loss.lambda_wrist 0).
    wrist_context: str = "predicted"
    # Wrist frames per history clip h (and per future target clip).
    history_len: int = 8
    # Stride between history frames in control steps (RoboTwin: 2).
    history_stride: int = 1
    # Control rate of the dataset / robot in Hz (metadata for clients).
    control_hz: float = 10.0
    # Instruction prompt; `{instruction}` is replaced. Its other words are template (role P) tokens.
    prompt_template: str = DEFAULT_PROMPT_TEMPLATE
    # Normalization mode per action dimension (one entry, or one per dimension).
    action_norm: tuple[str, ...] = ("min_max",)
    # Normalization mode per state dimension (one entry, or one per dimension).
    state_norm: tuple[str, ...] = ("min_max",)

    def __post_init__(self) -> None:
        _check(len(self.main_views) + len(self.wrist_views) >= 1, "main_views", self.main_views, "at least one view")
        _check(len(self.wrist_views) >= 1, "wrist_views", self.wrist_views, "at least one wrist view")
        _check(
            len(set(self.main_views + self.wrist_views)) == len(self.main_views + self.wrist_views),
            "wrist_views",
            self.wrist_views,
            "names distinct from main_views",
        )
        _check(
            self.history_len >= self.wrist_encoder.tubelet_size
            and self.history_len % self.wrist_encoder.tubelet_size == 0,
            "history_len",
            self.history_len,
            f"a positive multiple of tubelet_size = {self.wrist_encoder.tubelet_size}",
        )
        _check(self.history_stride >= 1, "history_stride", self.history_stride, ">= 1")
        _check(self.wrist_context in WRIST_CONTEXTS, "wrist_context", self.wrist_context, f"one of {WRIST_CONTEXTS}")
        _check(
            self.wrist_context == "predicted" or self.loss.lambda_wrist == 0,
            "loss.lambda_wrist",
            self.loss.lambda_wrist,
            f"0 with wrist_context={self.wrist_context!r} (no predictor output to supervise)",
        )
        _check(
            self.wrist_encoder.embed_dim % self.adapter.num_heads == 0,
            "adapter.num_heads",
            self.adapter.num_heads,
            f"a divisor of the wrist latent width wrist_encoder.embed_dim = {self.wrist_encoder.embed_dim}",
        )
        _check(
            "{instruction}" in self.prompt_template,
            "prompt_template",
            self.prompt_template,
            "a string containing '{instruction}'",
        )
        for name, modes, dim in (
            ("action_norm", self.action_norm, self.action_head.action_dim),
            ("state_norm", self.state_norm, self.action_head.state_dim),
        ):
            _check(all(m in NORM_MODES for m in modes), name, modes, f"modes from {NORM_MODES}")
            _check(len(modes) == 1 or len(modes) == dim, name, modes, f"1 or {dim} entries")

    @property
    def vlm_views(self) -> tuple[str, ...]:
        """Views shown to the VLM at the current step, in order."""
        return self.main_views + (self.wrist_views if self.vlm_sees_wrist else ())

    @property
    def latent_steps(self) -> int:
        """V-JEPA latent time steps per clip (history_len / tubelet)."""
        return self.history_len // self.wrist_encoder.tubelet_size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> W2VLAConfig:
        subs = {
            "vlm": VLMConfig,
            "wrist_encoder": WristEncoderConfig,
            "predictor": PredictorConfig,
            "adapter": AdapterConfig,
            "action_head": ActionHeadConfig,
            "loss": LossConfig,
        }
        kwargs: dict[str, Any] = {}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown fields {sorted(unknown)}; expected a subset of {sorted(known)}")
        for k, v in d.items():
            if k in subs:
                kwargs[k] = _build(subs[k], v, k)
            elif isinstance(v, list):
                kwargs[k] = tuple(v)
            else:
                kwargs[k] = v
        return cls(**kwargs)


def _build(kind: type, d: dict[str, Any], prefix: str) -> Any:
    known = {f.name for f in dataclasses.fields(kind)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"{prefix}: unknown fields {sorted(unknown)}; expected a subset of {sorted(known)}")
    return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _tiny() -> W2VLAConfig:
    return W2VLAConfig(
        name="tiny",
        vlm=VLMConfig(
            num_layers=2,
            hidden_size=128,
            intermediate_size=256,
            num_heads=4,
            num_kv_heads=2,
            head_dim=32,
            vocab_size=384,
            rope_theta=10000.0,
            mrope_section=(8, 4, 4),
            vision_depth=2,
            vision_hidden_size=64,
            vision_intermediate_size=128,
            vision_num_heads=4,
            vision_num_position_embeddings=64,
            patch_size=8,
            deepstack_visual_indexes=(0,),
            image_size=64,
            min_pixels=64 * 64,
            dtype="float32",
        ),
        wrist_encoder=WristEncoderConfig(
            img_size=32, patch_size=8, embed_dim=64, depth=2, num_heads=4, hierarchical_layers=(0, 1)
        ),
        predictor=PredictorConfig(depth=2, width=64, num_heads=4),
        adapter=AdapterConfig(num_queries=8, num_heads=4),
        action_head=ActionHeadConfig(
            num_layers=4,
            width=64,
            num_heads=4,
            dropout=0.0,
            output_dim=64,
            hidden_size=64,
            num_future_tokens=4,
            max_seq_len=64,
            action_dim=4,
            action_horizon=8,
            state_dim=4,
            repeated_diffusion_steps=2,
        ),
        history_len=8,
        control_hz=12.5,
        prompt_template=SHORT_PROMPT_TEMPLATE,
    )


PRESETS: dict[str, Any] = {"tiny": _tiny, "w2vla-4b": W2VLAConfig}


def get_config(name: str) -> W2VLAConfig:
    """Return the named preset; unknown names raise with a "did you mean" hint."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}{hint}")
    return PRESETS[name]()
