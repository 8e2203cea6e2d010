"""The official training config (`config.yaml`) <-> our :class:`~w2vla_core.config.W2VLAConfig`.

Field sources (yyyyu120/W2-VLA): `starVLA/config/training/subtask_m2w_libero_w2.yaml` and
`subtask_m2w_robotwin_w2.yaml` (the fields), `starVLA/model/framework/QwenSubtaskM2W_w2.py` and
`QwenSubtaskM2W_robotwin_w2.py` (how they are read, with their defaults), `starVLA/model/framework/QwenGR00T.py`
and `starVLA/model/modules/action_model/GR00T_ActionHeader.py` (the action head). The VLM widths come from the
base_vlm folder's `config.json` (a transformers Qwen3VLConfig), its vocabulary from the checkpoint's embedding
matrix (the official code resizes it to len(tokenizer) after adding the K `<|m2w_cot_query_i|>` tokens).

The V-JEPA 2.1 widths follow from `framework.vjepa2.hub_model` (torch-hub `vjepa2_1_vit_large_384`: ViT-L);
the action head width from `framework.action_model.action_model_type` (DiT-B: 12 heads x 64). A config that needs
other widths (the tiny test models) carries them in `w2vla_arch` sub-sections of `framework.vjepa2` and
`framework.action_model`; the official code does not read these keys.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

from w2vla_core.config import (
    ActionHeadConfig,
    AdapterConfig,
    LossConfig,
    PredictorConfig,
    VLMConfig,
    W2VLAConfig,
    WristEncoderConfig,
)

logger = logging.getLogger(__name__)

FRAMEWORK_SINGLE = "QwenSubtaskM2W_w2"
FRAMEWORK_ROBOTWIN = "QwenSubtaskM2W_robotwin_w2"
DATASET_SINGLE = "subtask_m2w_datasets_w2"
DATASET_ROBOTWIN = "subtask_m2w_robotwin_w2_datasets"

# torch-hub V-JEPA 2.1 encoders (facebookresearch/vjepa2 src/hub/backbones.py ARCH_NAME_MAP and
# app/vjepa_2_1/models/vision_transformer.py vit_base / vit_large; hierarchical_layers by depth).
VJEPA_HUB: dict[str, dict[str, Any]] = {
    "vjepa2_1_vit_base_384": dict(
        embed_dim=768, depth=12, num_heads=12, hierarchical_layers=(2, 5, 8, 11), file="vjepa2_1_vitb_dist_vitG_384"
    ),
    "vjepa2_1_vit_large_384": dict(
        embed_dim=1024, depth=24, num_heads=16, hierarchical_layers=(5, 11, 17, 23), file="vjepa2_1_vitl_dist_vitG_384"
    ),
}
VJEPA_DEFAULT_HUB = "vjepa2_1_vit_large_384"
# GR00T_ActionHeader.py DiTConfig.
DIT_TYPES: dict[str, dict[str, int]] = {
    "DiT-B": {"input_embedding_dim": 768, "attention_head_dim": 64, "num_attention_heads": 12},
    "DiT-L": {"input_embedding_dim": 1536, "attention_head_dim": 48, "num_attention_heads": 32},
}
ARCH_KEY = "w2vla_arch"


class OfficialConfigError(ValueError):
    """config.yaml asks for something our model does not implement (the message names the field)."""


def _g(d: Mapping[str, Any] | None, key: str, default: Any = None) -> Any:
    if not isinstance(d, Mapping):
        return default
    v = d.get(key, default)
    return default if v is None else v


def _bool(v: Any, default: bool = False) -> bool:
    """As the official `_cfg_bool` (QwenSubtaskM2W_w2.py)."""
    if v is None:
        return default
    if isinstance(v, str):
        return v.strip().lower() in {"1", "true", "yes", "y", "on"}
    return bool(v)


def _make(cls: type, notes: list[str], **kw: Any) -> Any:
    """Build a config dataclass from the fields it has; a value for a field it lacks is reported in `notes`."""
    known = {f.name for f in dataclasses.fields(cls)}
    for k in sorted(set(kw) - known):
        notes.append(f"{cls.__name__} has no field {k!r}; the official value {kw[k]!r} is not carried")
    return cls(**{k: v for k, v in kw.items() if k in known})


def _image_side(v: Any, default: int = 224) -> int:
    if v is None:
        return default
    if isinstance(v, (list, tuple)):
        if len(set(int(x) for x in v)) != 1:
            raise OfficialConfigError(f"datasets.vla_data.image_size: expected a square size, got {v!r}")
        return int(v[0])
    return int(v)


def _rope(text: Any) -> tuple[float, tuple[int, ...]]:
    rp = getattr(text, "rope_parameters", None) or getattr(text, "rope_scaling", None) or {}
    theta = rp.get("rope_theta", getattr(text, "rope_theta", None))
    section = rp.get("mrope_section")
    if theta is None or section is None:
        raise OfficialConfigError(
            f"base_vlm config.json: expected rope_theta and mrope_section in the text config's "
            f"rope parameters, got {rp!r}"
        )
    return float(theta), tuple(int(s) for s in section)


def vlm_config_from_qwen(
    qc: Any,
    *,
    vocab_rows: int,
    num_latent_tokens: int,
    dtype: str,
    attn: str,
    image_size: int,
    min_pixels: int | None,
    pretrained_path: str | None,
    notes: list[str],
) -> VLMConfig:
    tc, vc = qc.text_config, qc.vision_config
    theta, section = _rope(tc)
    kw: dict[str, Any] = dict(
        pretrained_path=pretrained_path,
        num_layers=tc.num_hidden_layers,
        hidden_size=tc.hidden_size,
        intermediate_size=tc.intermediate_size,
        num_heads=tc.num_attention_heads,
        num_kv_heads=tc.num_key_value_heads,
        head_dim=tc.head_dim,
        vocab_size=int(vocab_rows),
        rope_theta=theta,
        mrope_section=section,
        tie_word_embeddings=bool(getattr(qc, "tie_word_embeddings", True)),
        vision_depth=vc.depth,
        vision_hidden_size=vc.hidden_size,
        vision_intermediate_size=vc.intermediate_size,
        vision_num_heads=vc.num_heads,
        vision_num_position_embeddings=vc.num_position_embeddings,
        patch_size=vc.patch_size,
        temporal_patch_size=vc.temporal_patch_size,
        spatial_merge_size=vc.spatial_merge_size,
        deepstack_visual_indexes=tuple(vc.deepstack_visual_indexes),
        image_size=image_size,
        num_latent_tokens=num_latent_tokens,
        dtype=dtype,
        attn_implementation=attn,
    )
    if min_pixels is not None:
        kw["min_pixels"] = int(min_pixels)
    return _make(VLMConfig, notes, **kw)


def _views(fw: Mapping[str, Any], data: Mapping[str, Any]) -> tuple[tuple[str, ...], tuple[str, ...], bool]:
    name = str(_g(fw, "name", FRAMEWORK_SINGLE))
    jp = _g(fw, "jepa_predictor", {})
    if name == FRAMEWORK_ROBOTWIN:
        n = int(_g(jp, "num_wrist_views", _g(data, "num_wrist_views", 2)))
        if n != 2:
            raise OfficialConfigError(
                f"framework.jepa_predictor.num_wrist_views: {FRAMEWORK_ROBOTWIN} expects 2, got {n}"
            )
        return ("main",), ("left_wrist", "right_wrist"), True
    if not (name.startswith("QwenSubtaskM2W") and "w2" in name):
        raise OfficialConfigError(
            f"framework.name: expected {FRAMEWORK_SINGLE!r} or {FRAMEWORK_ROBOTWIN!r}, got {name!r}"
        )
    return ("main",), ("wrist",), False


def config_from_official(
    doc: Mapping[str, Any],
    qc: Any,
    *,
    vocab_rows: int,
    vlm_dtype: str = "bfloat16",
    base_vlm_path: str | None = None,
    min_pixels: int | None = None,
    action_norm: tuple[str, ...] = ("min_max",),
    state_norm: tuple[str, ...] = ("min_max",),
    name: str | None = None,
) -> tuple[W2VLAConfig, list[str]]:
    """W2VLAConfig of an official config.yaml (`doc`) and the Qwen3VLConfig `qc` of its base_vlm folder.

    Returns the config and notes (official values our config does not carry, defaults taken)."""
    notes: list[str] = []
    fw = _g(doc, "framework", {})
    data = _g(_g(doc, "datasets", {}), "vla_data", {})
    trainer = _g(doc, "trainer", {})
    reasoning = _g(fw, "reasoning", {})
    vj = _g(fw, "vjepa2", {})
    jp = _g(fw, "jepa_predictor", {})
    pc = _g(fw, "policy_context", {})
    am = _g(fw, "action_model", {})
    dmc = _g(am, "diffusion_model_cfg", {})
    main_views, wrist_views, robotwin = _views(fw, data)

    mode = str(_g(reasoning, "cot_reasoning_mode", "explicit")).lower()
    if mode != "implicit_query":
        raise OfficialConfigError(
            f"framework.reasoning.cot_reasoning_mode: expected 'implicit_query' (latent query "
            f"tokens), got {mode!r}; the explicit-CoT variant is not implemented here"
        )
    view = str(_g(jp, "prediction_view", "wrist")).lower()
    if view != "wrist":
        raise OfficialConfigError(f"framework.jepa_predictor.prediction_view: expected 'wrist', got {view!r}")
    ctx_mode = str(_g(reasoning, "qwen_action_context_mode", "full")).lower()
    if ctx_mode != "exclude_cot_prompt":
        notes.append(
            f"framework.reasoning.qwen_action_context_mode={ctx_mode!r}: our action context is the "
            "exclude_cot_prompt one (visual, instruction and latent states)"
        )
    prompt = str(_g(data, "CoT_prompt", "") or "")
    if "{instruction}" not in prompt:
        raise OfficialConfigError(
            f"datasets.vla_data.CoT_prompt: expected a prompt containing '{{instruction}}', got {prompt!r}"
        )
    k = int(_g(reasoning, "latent_cot_num_queries", 16))

    # V-JEPA 2.1 wrist encoder (FrozenVJEPA2Encoder: hub_model, num_frames, image_size).
    hub_model = str(_g(vj, "hub_model", VJEPA_DEFAULT_HUB))
    arch = dict(VJEPA_HUB.get(hub_model, {}))
    arch.pop("file", None)
    arch.update({k2: v for k2, v in _g(vj, ARCH_KEY, {}).items()})
    if "embed_dim" not in arch:
        raise OfficialConfigError(
            f"framework.vjepa2.hub_model: expected one of {sorted(VJEPA_HUB)} (or widths in "
            f"framework.vjepa2.{ARCH_KEY}), got {hub_model!r}"
        )
    frames = int(_g(vj, "num_frames", 8))
    img = int(_g(vj, "image_size", 224))
    hist_frames = _g(data, "wrist_history_frames")
    if hist_frames is not None and int(hist_frames) != frames:
        notes.append(
            f"datasets.vla_data.wrist_history_frames={hist_frames} differs from framework.vjepa2.num_frames="
            f"{frames}; V-JEPA resamples the clip to num_frames, history_len={frames} is used"
        )
    we = _make(
        WristEncoderConfig,
        notes,
        kind="vjepa2.1",
        checkpoint=None,
        img_size=img,
        patch_size=int(arch.get("patch_size", 16)),
        tubelet_size=int(arch.get("tubelet_size", 2)),
        embed_dim=int(arch["embed_dim"]),
        depth=int(arch["depth"]),
        num_heads=int(arch["num_heads"]),
        mlp_ratio=float(arch.get("mlp_ratio", 4.0)),
        hierarchical_layers=tuple(int(i) for i in arch["hierarchical_layers"]),
    )

    # Predictor (VisionTransformerPredictorAC: width = V-JEPA hidden size, mlp_ratio 4). The single-view framework
    # passes `dropout=` (swallowed by **kwargs: no dropout); the RoboTwin one passes drop_rate=dropout.
    drop = float(_g(jp, "dropout", 0.0))
    pred = _make(
        PredictorConfig,
        notes,
        depth=int(_g(jp, "jepa_predictor_depth", 4)),
        width=we.embed_dim,
        num_heads=int(_g(jp, "jepa_predictor_num_heads", 8)),
        mlp_ratio=4.0,
        dropout=drop if robotwin else 0.0,
    )
    adapter = _make(
        AdapterConfig,
        notes,
        num_queries=int(_g(pc, "wrist_action_context_tokens", 32)),
        num_blocks=int(_g(pc, "wrist_action_context_layers", 1)),
        num_heads=int(_g(pc, "wrist_action_context_heads", 8)),
        mlp_ratio=float(_g(pc, "wrist_action_context_mlp_ratio", 2.0)),
        dropout=float(_g(pc, "wrist_action_context_dropout", drop)),
    )

    # Action head (FlowmatchingActionHead + DiT).
    dit_type = str(_g(am, "action_model_type", "DiT-B"))
    dit = dict(DIT_TYPES.get(dit_type, {}))
    dit.update({k2: v for k2, v in _g(am, ARCH_KEY, {}).items()})
    if "input_embedding_dim" not in dit:
        raise OfficialConfigError(
            f"framework.action_model.action_model_type: expected one of {sorted(DIT_TYPES)}, got {dit_type!r}"
        )
    heads = int(_g(dmc, "num_attention_heads", dit.get("num_attention_heads")))
    head_dim = int(_g(dmc, "attention_head_dim", dit.get("attention_head_dim")))
    width = int(dit["input_embedding_dim"])
    if heads * head_dim != width:
        raise OfficialConfigError(
            f"framework.action_model: num_attention_heads x attention_head_dim = {heads} x "
            f"{head_dim} differs from the action token width {width} ({dit_type})"
        )
    for key, want in (("interleave_self_attention", True), ("norm_type", "ada_norm"), ("positional_embeddings", None)):
        got = dmc.get(
            key,
            {"interleave_self_attention": False, "norm_type": "ada_norm", "positional_embeddings": "sinusoidal"}[key],
        )
        if got != want:
            raise OfficialConfigError(
                f"framework.action_model.diffusion_model_cfg.{key}: expected {want!r}, got {got!r}"
            )
    if not _bool(_g(am, "add_pos_embed", True), True):
        raise OfficialConfigError(
            "framework.action_model.add_pos_embed: expected true (our head always adds positions)"
        )
    if not _bool(_g(dmc, "final_dropout", True), True):
        notes.append("diffusion_model_cfg.final_dropout=false: our DiT always applies it (matters in training only)")
    horizon = int(_g(am, "action_horizon", 0) or 0) or int(_g(am, "future_action_window_size", 0)) + 1
    use_state = _bool(_g(pc, "use_state", False))
    state_dim = int(_g(am, "state_dim", 0) or 0) if use_state else 0  # _sync_state_config
    if use_state and state_dim <= 0:
        raise OfficialConfigError(
            "framework.policy_context.use_state=true requires framework.action_model.state_dim > 0"
        )
    head = _make(
        ActionHeadConfig,
        notes,
        num_layers=int(_g(dmc, "num_layers", 12)),
        width=width,
        num_heads=heads,
        dropout=float(_g(dmc, "dropout", 0.1)),
        output_dim=int(_g(dmc, "output_dim", 26)),
        hidden_size=int(_g(am, "hidden_size", 1024)),
        num_future_tokens=int(_g(am, "num_target_vision_tokens", 32)),
        max_seq_len=int(_g(am, "max_seq_len", 1024)),
        action_dim=int(am["action_dim"]),
        action_horizon=horizon,
        state_dim=state_dim,
        noise_beta_alpha=float(_g(am, "noise_beta_alpha", 1.5)),
        noise_beta_beta=float(_g(am, "noise_beta_beta", 1.0)),
        noise_s=float(_g(am, "noise_s", 0.999)),
        num_timestep_buckets=int(_g(am, "num_timestep_buckets", 1000)),
        num_inference_steps=int(_g(am, "num_inference_timesteps", 4)),
        repeated_diffusion_steps=int(_g(trainer, "repeated_diffusion_steps", 4)),
    )
    lam_w = float(_g(jp, "lambda_jepa", 0.1)) if _bool(_g(jp, "use_jepa_loss", True), True) else 0.0
    loss = _make(LossConfig, notes, lambda_cot=float(_g(reasoning, "lambda_cot", 0.1)), lambda_wrist=lam_w)

    qwen = _g(fw, "qwenvl", {})
    vlm = vlm_config_from_qwen(
        qc,
        vocab_rows=vocab_rows,
        num_latent_tokens=k,
        dtype=vlm_dtype,
        attn=str(_g(qwen, "attn_implementation", "sdpa")),
        image_size=_image_side(_g(data, "image_size")),
        min_pixels=min_pixels,
        pretrained_path=base_vlm_path,
        notes=notes,
    )
    stride = _g(data, "wrist_temporal_stride")
    if stride is None:  # model2robotwin_interface.py::get_wrist_history_config
        stride = 2 if "subtask_m2w_robotwin" in str(_g(data, "dataset_py", "")) and frames > 1 else 1
    cfg = _make(
        W2VLAConfig,
        notes,
        name=name or str(_g(doc, "run_id", "official")),
        vlm=vlm,
        wrist_encoder=we,
        predictor=pred,
        adapter=adapter,
        action_head=head,
        loss=loss,
        main_views=main_views,
        wrist_views=wrist_views,
        vlm_sees_wrist=_bool(_g(data, "vlm_include_wrist_view", False)),
        history_len=frames,
        history_stride=int(stride),
        prompt_template=prompt,
        action_norm=tuple(action_norm),
        state_norm=tuple(state_norm) if state_dim else ("min_max",),
    )
    return cfg, notes


def hub_model_for(we: WristEncoderConfig) -> tuple[str, dict[str, Any] | None]:
    """(hub_model name, w2vla_arch extension or None) for our wrist encoder widths."""
    for name, a in VJEPA_HUB.items():
        if (
            we.embed_dim,
            we.depth,
            we.num_heads,
            tuple(we.hierarchical_layers),
            we.patch_size,
            we.tubelet_size,
            we.mlp_ratio,
        ) == (a["embed_dim"], a["depth"], a["num_heads"], a["hierarchical_layers"], 16, 2, 4.0):
            return name, None
    return VJEPA_DEFAULT_HUB, dict(
        embed_dim=we.embed_dim,
        depth=we.depth,
        num_heads=we.num_heads,
        patch_size=we.patch_size,
        tubelet_size=we.tubelet_size,
        mlp_ratio=we.mlp_ratio,
        hierarchical_layers=list(we.hierarchical_layers),
    )


def official_from_config(
    cfg: W2VLAConfig,
    *,
    base_vlm: str,
    hub_repo: str = "facebookresearch/vjepa2:main",
    hub_source: str = "github",
    run_id: str | None = None,
    run_root_dir: str = "results",
    attn_implementation: str | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """An official config.yaml document for our config (what `QwenSubtaskM2W_w2` / `_robotwin_w2` read).

    Returns (doc, notes); a note says where the official code cannot build the result (non-hub widths)."""
    notes: list[str] = []
    nw = len(cfg.wrist_views)
    if nw not in (1, 2) or len(cfg.main_views) != 1:
        raise OfficialConfigError(
            f"main_views/wrist_views: the official frameworks take 1 main view and 1 or 2 wrist "
            f"views, got {cfg.main_views} / {cfg.wrist_views}"
        )
    if cfg.wrist_context != "predicted":
        raise OfficialConfigError(
            f"wrist_context: the official frameworks feed the adapter the predicted future latents "
            f"('predicted'), got the ablation {cfg.wrist_context!r}"
        )
    we, pr, ad, ah, vl = cfg.wrist_encoder, cfg.predictor, cfg.adapter, cfg.action_head, cfg.vlm
    if pr.width != we.embed_dim:
        raise OfficialConfigError(
            f"predictor.width: the official predictor works at the V-JEPA width {we.embed_dim}, got {pr.width}"
        )
    if pr.mlp_ratio != 4.0:
        raise OfficialConfigError(f"predictor.mlp_ratio: the official predictor uses 4.0, got {pr.mlp_ratio}")
    hub_model, vj_arch = hub_model_for(we)
    if vj_arch is not None:
        notes.append(
            f"wrist encoder widths {vj_arch} are no torch-hub V-JEPA 2.1 model; the official code cannot "
            f"build it (written to framework.vjepa2.{ARCH_KEY})"
        )
    dit_type, am_arch = None, None
    for t, d in DIT_TYPES.items():
        if (ah.width, ah.num_heads) == (d["input_embedding_dim"], d["num_attention_heads"]):
            dit_type = t
    if dit_type is None:
        dit_type, am_arch = "DiT-B", {"input_embedding_dim": ah.width}
        notes.append(
            f"action head width {ah.width} / {ah.num_heads} heads is neither DiT-B nor DiT-L; the official "
            f"code cannot build it (written to framework.action_model.{ARCH_KEY})"
        )
    robotwin = nw == 2
    vj: dict[str, Any] = {
        "hub_repo": hub_repo,
        "hub_model": hub_model,
        "hub_source": hub_source,
        "num_frames": cfg.history_len,
        "image_size": we.img_size,
    }
    if vj_arch is not None:
        vj[ARCH_KEY] = vj_arch
    jp: dict[str, Any] = {
        "prediction_view": "wrist",
        "dropout": float(pr.dropout),
        "use_jepa_loss": True,
        "lambda_jepa": float(cfg.loss.lambda_wrist),
        "jepa_predictor_depth": pr.depth,
        "jepa_predictor_num_heads": pr.num_heads,
        "jepa_predictor_bf16_autocast": True,
        "jepa_predictor_activation_checkpointing": False,
    }
    if robotwin:
        jp["num_wrist_views"] = 2
    dmc = {
        "cross_attention_dim": vl.hidden_size,
        "dropout": float(ah.dropout),
        "final_dropout": True,
        "interleave_self_attention": True,
        "norm_type": "ada_norm",
        "num_layers": ah.num_layers,
        "output_dim": ah.output_dim,
        "positional_embeddings": None,
    }
    if am_arch is not None:
        dmc.update(num_attention_heads=ah.num_heads, attention_head_dim=ah.width // ah.num_heads)
    am: dict[str, Any] = {
        "action_model_type": dit_type,
        "action_hidden_dim": ah.hidden_size,
        "hidden_size": ah.hidden_size,
        "add_pos_embed": True,
        "max_seq_len": ah.max_seq_len,
        "action_dim": ah.action_dim,
        "state_dim": ah.state_dim or None,
        "action_horizon": ah.action_horizon,
        "future_action_window_size": ah.action_horizon - 1,
        "past_action_window_size": 0,
        "noise_beta_alpha": ah.noise_beta_alpha,
        "noise_beta_beta": ah.noise_beta_beta,
        "noise_s": ah.noise_s,
        "num_timestep_buckets": ah.num_timestep_buckets,
        "num_inference_timesteps": ah.num_inference_steps,
        "num_target_vision_tokens": ah.num_future_tokens,
        "diffusion_model_cfg": dmc,
    }
    if am_arch is not None:
        am[ARCH_KEY] = am_arch
    data: dict[str, Any] = {
        "dataset_py": DATASET_ROBOTWIN if robotwin else DATASET_SINGLE,
        "jepa_prediction_view": "wrist",
        "vlm_include_wrist_view": bool(cfg.vlm_sees_wrist),
        "wrist_history_frames": cfg.history_len,
        "wrist_temporal_stride": cfg.history_stride,
        "image_size": [vl.image_size, vl.image_size],
        "include_state": ah.state_dim > 0,
        "CoT_prompt": cfg.prompt_template,
    }
    if robotwin:
        data["num_wrist_views"] = 2
    doc: dict[str, Any] = {
        "run_id": run_id or cfg.name,
        "run_root_dir": run_root_dir,
        "seed": 42,
        "framework": {
            "name": FRAMEWORK_ROBOTWIN if robotwin else FRAMEWORK_SINGLE,
            "qwenvl": {
                "base_vlm": base_vlm,
                "attn_implementation": attn_implementation or vl.attn_implementation,
                "vl_hidden_dim": vl.hidden_size,
            },
            "reasoning": {
                "cot_reasoning_mode": "implicit_query",
                "latent_cot_num_queries": vl.num_latent_tokens,
                "qwen_action_context_mode": "exclude_cot_prompt",
                "lambda_cot": float(cfg.loss.lambda_cot),
                "generate_cot_at_inference": False,
                "inference_cot_max_new_tokens": 96,
                "inference_cot_use_cache": True,
                "inference_empty_cache": False,
            },
            "vjepa2": vj,
            "jepa_predictor": jp,
            "policy_context": {
                "use_state": ah.state_dim > 0,
                "wrist_action_context_tokens": ad.num_queries,
                "wrist_action_context_heads": ad.num_heads,
                "wrist_action_context_layers": ad.num_blocks,
                "wrist_action_context_mlp_ratio": float(ad.mlp_ratio),
                "wrist_action_context_dropout": float(ad.dropout),
                "detach_wrist_action_context": True,
            },
            "action_model": am,
        },
        "datasets": {"vla_data": data},
        "trainer": {
            "is_resume": False,
            "pretrained_checkpoint": None,
            "reload_modules": None,
            "repeated_diffusion_steps": ah.repeated_diffusion_steps,
        },
    }
    return doc, notes
