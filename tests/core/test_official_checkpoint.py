"""Official W2-VLA run directories (yyyyu120/W2-VLA): load them, convert both ways, identical outputs.

Each fixture writes a tiny official-layout run directory in tmp: a tiny Qwen3-VL folder saved with transformers as
`framework.qwenvl.base_vlm` (its tokenizer without the latent tokens, as Qwen's own), a config.yaml with the
official fields at the `tiny` preset's widths, dataset_statistics.json, and `checkpoints/steps_<N>_pytorch_model.pt`
holding a state dict under the official names (wrapped as the official trainer saves it, or raw).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
import yaml

from w2vla_core.batch import random_batch
from w2vla_core.checkpoint import load_checkpoint
from w2vla_core.config import get_config
from w2vla_core.official import (
    AmbiguousDatasetKey,
    BackboneNotFound,
    KeyMismatchError,
    OfficialFormatError,
    config_from_official,
    load_official,
    official_state_dict,
)
from w2vla_core.official.cli import main as convert_main
from w2vla_core.official.rundir import read_run_dir

TINY = get_config("tiny")
PROMPT = "Your task is: {instruction}\nIdentify the current manipulation step."


# ----------------------------------------------------------------------------------------------- fixtures
def _base_vlm(root: Path) -> Path:
    """A tiny Qwen3-VL folder (config.json, weights, tokenizer without latent tokens, preprocessor)."""
    from transformers import Qwen3VLForConditionalGeneration

    from w2vla_core.vlm.backbone import qwen_config_from
    from w2vla_core.vlm.tokenizer import SpecialIds, build_image_processor, build_tiny_tokenizer

    folder = root / "Qwen3-VL-tiny"
    tok = build_tiny_tokenizer(0)
    qc = qwen_config_from(TINY.vlm, SpecialIds.from_tokenizer(tok, 0))
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(qc).save_pretrained(str(folder))
    tok.save_pretrained(str(folder))
    build_image_processor(TINY.vlm).save_pretrained(str(folder))
    return folder


def _official_yaml(base_vlm: Path, *, robotwin: bool) -> dict:
    """config.yaml with the official field names (subtask_m2w_{libero,robotwin}_w2.yaml) at the tiny widths."""
    t = TINY
    we, ah = t.wrist_encoder, t.action_head
    am = {
        "action_model_type": "DiT-B",
        "action_hidden_dim": ah.hidden_size,
        "hidden_size": ah.hidden_size,
        "add_pos_embed": True,
        "max_seq_len": ah.max_seq_len,
        "action_dim": ah.action_dim,
        "state_dim": ah.state_dim if robotwin else None,
        "action_horizon": ah.action_horizon,
        "past_action_window_size": 0,
        "noise_beta_alpha": 1.5,
        "noise_beta_beta": 1.0,
        "noise_s": 0.999,
        "num_timestep_buckets": 1000,
        "num_inference_timesteps": 4,
        "num_target_vision_tokens": ah.num_future_tokens,
        "w2vla_arch": {"input_embedding_dim": ah.width},
        "diffusion_model_cfg": {
            "cross_attention_dim": t.vlm.hidden_size,
            "dropout": 0.0,
            "final_dropout": True,
            "interleave_self_attention": True,
            "norm_type": "ada_norm",
            "num_layers": ah.num_layers,
            "output_dim": ah.output_dim,
            "positional_embeddings": None,
            "num_attention_heads": ah.num_heads,
            "attention_head_dim": ah.width // ah.num_heads,
        },
    }
    if robotwin:
        am["future_action_window_size"] = ah.action_horizon - 1
    jp = {
        "prediction_view": "wrist",
        "dropout": 0.0,
        "use_jepa_loss": True,
        "lambda_jepa": 0.2,
        "jepa_predictor_depth": t.predictor.depth,
        "jepa_predictor_num_heads": t.predictor.num_heads,
        "jepa_predictor_bf16_autocast": True,
        "jepa_predictor_activation_checkpointing": True,
    }
    data = {
        "dataset_py": "subtask_m2w_robotwin_w2_datasets" if robotwin else "subtask_m2w_datasets_w2",
        "data_mix": "robotwin_clean_h16" if robotwin else "libero_all",
        "vlm_include_wrist_view": True,
        "jepa_prediction_view": "wrist",
        "wrist_history_frames": t.history_len,
        "image_size": [t.vlm.image_size, t.vlm.image_size],
        "CoT_prompt": PROMPT,
    }
    if robotwin:
        jp.update(num_wrist_views=2, view_embed_init_std=0.02)
        data.update(num_wrist_views=2, include_state=False)
    return {
        "run_id": "tiny_robotwin" if robotwin else "tiny_libero",
        "run_root_dir": "results",
        "seed": 42,
        "framework": {
            "name": "QwenSubtaskM2W_robotwin_w2" if robotwin else "QwenSubtaskM2W_w2",
            "qwenvl": {"base_vlm": str(base_vlm), "attn_implementation": "sdpa", "vl_hidden_dim": t.vlm.hidden_size},
            "reasoning": {
                "cot_reasoning_mode": "implicit_query",
                "latent_cot_num_queries": t.vlm.num_latent_tokens,
                "qwen_action_context_mode": "exclude_cot_prompt",
                "lambda_cot": 0.1,
                "generate_cot_at_inference": False,
            },
            "vjepa2": {
                "hub_repo": "facebookresearch/vjepa2:main",
                "hub_model": "vjepa2_1_vit_large_384",
                "hub_source": "github",
                "num_frames": t.history_len,
                "image_size": we.img_size,
                "w2vla_arch": {
                    "embed_dim": we.embed_dim,
                    "depth": we.depth,
                    "num_heads": we.num_heads,
                    "patch_size": we.patch_size,
                    "hierarchical_layers": list(we.hierarchical_layers),
                },
            },
            "jepa_predictor": jp,
            "policy_context": {
                "use_state": robotwin,
                "wrist_action_context_tokens": t.adapter.num_queries,
                "wrist_action_context_heads": t.adapter.num_heads,
                "wrist_action_context_layers": 1,
                "detach_wrist_action_context": True,
            },
            "action_model": am,
        },
        "datasets": {"vla_data": data},
        "trainer": {
            "max_train_steps": 10,
            "is_resume": False,
            "pretrained_checkpoint": None,
            "repeated_diffusion_steps": 2,
        },
    }


def _stats(dim: int, keys=("libero_all",), state_dim: int = 0) -> dict:
    def block(d: int, lo: float) -> dict:
        return {
            "mean": [0.0] * d,
            "std": [1.0] * d,
            "min": [lo - i for i in range(d)],
            "max": [1.0 + i for i in range(d)],
            "q01": [lo] * d,
            "q99": [1.0] * d,
        }

    out = {}
    for j, k in enumerate(keys):
        entry = {
            "action": {**block(dim, -1.0 - j), "mask": [True] * (dim - 1) + [False]},
            "num_trajectories": 3,
            "num_transitions": 30,
        }
        if state_dim:
            entry["state"] = block(state_dim, -2.0)
        out[k] = entry
    return out


def _build(doc: dict, base_vlm: Path, seed: int):
    """Our tiny model for `doc`, built as load_official builds it, with random weights from `seed`."""
    from transformers import Qwen3VLConfig

    from w2vla_core.model import W2VLA
    from w2vla_core.vlm.tokenizer import load_image_processor, load_tokenizer

    tok = load_tokenizer(base_vlm, TINY.vlm.num_latent_tokens)
    qc = copy.deepcopy(Qwen3VLConfig.from_pretrained(str(base_vlm)))
    qc.text_config.vocab_size = len(tok)
    cfg, _ = config_from_official(
        doc,
        qc,
        vocab_rows=len(tok),
        vlm_dtype="float32",
        base_vlm_path=str(base_vlm),
        min_pixels=TINY.vlm.min_pixels,
        action_norm=("min_max",) * (TINY.action_head.action_dim - 1) + ("identity",),
    )
    torch.manual_seed(seed)
    model = W2VLA(cfg, tok, load_image_processor(base_vlm), qwen_config=qc, load_pretrained=False).eval()
    with torch.no_grad():  # non-trivial values everywhere (LayerNorm weights, zero-init biases included)
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return model


def _write_run(root: Path, doc: dict, stats: dict, states: dict[int, dict], wrapped=(True,)) -> Path:
    (root / "checkpoints").mkdir(parents=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    (root / "dataset_statistics.json").write_text(json.dumps(stats, indent=2))
    for i, (step, sd) in enumerate(sorted(states.items())):
        obj = sd
        if wrapped[i % len(wrapped)]:  # as SubtaskM2WTrainer._save_checkpoint writes it
            obj = {
                "model_state_dict": sd,
                "jepa_predictor_state_dict": {
                    k[len("jepa_predictor.") :]: v for k, v in sd.items() if k.startswith("jepa_predictor.")
                },
                "step": step,
                "completed_steps": step,
                "optimizer_state_dict": {"state": {}, "param_groups": []},
                "lr_scheduler_state_dict": {"last_epoch": step},
                "rng_state": {"torch": torch.get_rng_state()},
            }
        torch.save(obj, root / "checkpoints" / f"steps_{step}_pytorch_model.pt")
    return root


@pytest.fixture(scope="module")
def base_vlm(tmp_path_factory) -> Path:
    return _base_vlm(tmp_path_factory.mktemp("pretrained"))


_RUNS: dict[str, dict] = {}


def _run(kind: str, base_vlm: Path, tmp_path_factory) -> dict:
    if kind not in _RUNS:
        robotwin = kind == "robotwin"
        doc = _official_yaml(base_vlm, robotwin=robotwin)
        model = _build(doc, base_vlm, seed=1)
        state = official_state_dict(model)
        state_dim = TINY.action_head.state_dim if robotwin else 0
        root = _write_run(
            tmp_path_factory.mktemp(kind) / doc["run_id"],
            doc,
            _stats(TINY.action_head.action_dim, state_dim=state_dim),
            {200: state},
        )
        _RUNS[kind] = {"root": root, "model": model, "doc": doc, "state": state, "robotwin": robotwin}
    return _RUNS[kind]


@pytest.fixture(scope="module", params=["libero", "robotwin"])
def run(request, base_vlm, tmp_path_factory):
    """The single-wrist (LIBERO) and the two-wrist, with-state (RoboTwin) layouts."""
    return _run(request.param, base_vlm, tmp_path_factory)


@pytest.fixture(scope="module")
def single(base_vlm, tmp_path_factory):
    """The LIBERO layout only (for the error cases)."""
    return _run("libero", base_vlm, tmp_path_factory)


def _outputs(model, seed: int = 0) -> torch.Tensor:
    cfg = model.cfg
    batch = random_batch(cfg, 2, training=False, seed=seed)
    noise = torch.randn(
        (2, cfg.action_head.action_horizon, cfg.action_head.action_dim), generator=torch.Generator().manual_seed(seed)
    )
    return model.predict_chunk(batch, noise=noise)


def _same(a, b) -> None:
    ya, yb = _outputs(a), _outputs(b)
    assert ya.dtype == yb.dtype == torch.float32
    assert (ya - yb).abs().max().item() <= 1e-5


# ----------------------------------------------------------------------------------------------- key names
def _expected_official_keys(state_dim: int, robotwin: bool, qwen_keys: list[str]) -> set[str]:
    """The official state-dict names at the tiny widths, enumerated from the official module definitions."""
    t, wb = TINY, ("weight", "bias")
    keys = {f"qwen_vl_interface.model.{k}" for k in qwen_keys} | {"latent_cot_query_ids"}
    ve = "visual_encoder.encoder."  # app/vjepa_2_1/models/vision_transformer.py (torch hub)
    keys |= {f"{ve}{m}.proj.{p}" for m in ("patch_embed", "patch_embed_img") for p in wb}
    keys |= {f"{ve}img_mod_embed", f"{ve}video_mod_embed"}
    keys |= {
        f"{ve}blocks.{i}.{m}.{p}"
        for i in range(t.wrist_encoder.depth)
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2")
        for p in wb
    }
    keys |= {f"{ve}norms_block.{j}.{p}" for j in range(len(t.wrist_encoder.hierarchical_layers)) for p in wb}
    jp = "jepa_predictor."  # starVLA/model/modules/world_model/vj2_predictor.py
    keys |= {
        f"{jp}{m}.{p}" for m in ("predictor_embed", "action_encoder", "predictor_norm", "predictor_proj") for p in wb
    }
    keys |= {
        f"{jp}predictor_blocks.{i}.{m}.{p}"
        for i in range(t.predictor.depth)
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2")
        for p in wb
    }
    if robotwin:
        keys.add(f"{jp}view_embeddings")
    wa = "wrist_context_adapter."  # QwenSubtaskM2W_w2.py WristFutureContextAdapter
    keys |= {f"{wa}{m}.{p}" for m in ("input_norm", "output_norm", "output_proj") for p in wb} | {f"{wa}query_tokens"}
    keys |= {f"{wa}layers.0.{m}.{p}" for m in ("norm_query", "norm_context", "norm_mlp", "mlp.0", "mlp.3") for p in wb}
    keys |= {
        f"{wa}layers.0.cross_attn.{n}" for n in ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")
    }
    am = "action_model."  # GR00T_ActionHeader.py + flow_matching_head/cross_attention_dit.py
    keys |= {f"{am}action_encoder.layer{i}.{p}" for i in (1, 2, 3) for p in wb}
    keys |= {f"{am}action_decoder.layer{i}.{p}" for i in (1, 2) for p in wb}
    if state_dim:
        keys |= {f"{am}state_encoder.layer{i}.{p}" for i in (1, 2) for p in wb}
    keys |= {f"{am}future_tokens.weight", f"{am}position_embedding.weight"}
    keys |= {f"{am}model.timestep_encoder.timestep_embedder.linear_{i}.{p}" for i in (1, 2) for p in wb}
    keys |= {f"{am}model.proj_out_{i}.{p}" for i in (1, 2) for p in wb}
    keys |= {
        f"{am}model.transformer_blocks.{i}.{m}.{p}"
        for i in range(t.action_head.num_layers)
        for m in (
            "norm1.linear",
            "attn1.to_q",
            "attn1.to_k",
            "attn1.to_v",
            "attn1.to_out.0",
            "ff.net.0.proj",
            "ff.net.2",
        )
        for p in wb
    }
    return keys


def test_official_names_match_the_official_modules(run, base_vlm):
    from transformers import AutoTokenizer, Qwen3VLConfig, Qwen3VLForConditionalGeneration

    # The official VLM: from_pretrained(base_vlm), then resize_token_embeddings(len(tokenizer)) (QWen3.py, and
    # QwenSubtaskM2W_w2.py::_initialize_latent_cot_tokens); tied lm_head listed under its own name too.
    qwen = Qwen3VLForConditionalGeneration(Qwen3VLConfig.from_pretrained(str(base_vlm)))
    qwen.resize_token_embeddings(len(run["model"].tokenizer))
    state_dim = TINY.action_head.state_dim if run["robotwin"] else 0
    want = _expected_official_keys(state_dim, run["robotwin"], list(qwen.state_dict()))
    got = run["state"]
    assert set(got) == want, (sorted(set(got) - want), sorted(want - set(got)))
    d, dw, ids = TINY.vlm.hidden_size, TINY.wrist_encoder.embed_dim, run["model"].vlm.latent_cot_query_ids
    assert got["jepa_predictor.action_encoder.weight"].shape == (dw, d)
    assert got["wrist_context_adapter.output_proj.weight"].shape == (d, dw)
    assert got["wrist_context_adapter.layers.0.cross_attn.in_proj_weight"].shape == (3 * dw, dw)
    assert got["action_model.model.transformer_blocks.0.attn1.to_k.weight"].shape == (TINY.action_head.width, d)
    assert got["qwen_vl_interface.model.lm_head.weight"].shape == qwen.lm_head.weight.shape
    n0 = len(AutoTokenizer.from_pretrained(str(base_vlm)))  # the 16 query tokens follow Qwen's own vocabulary
    assert got["latent_cot_query_ids"].tolist() == ids.tolist() == list(range(n0, n0 + 16))
    if run["robotwin"]:
        assert got["jepa_predictor.view_embeddings"].shape == (2, dw)


# ----------------------------------------------------------------------------------------------- loading
def test_load_run_dir_gives_the_same_outputs(run):
    ck = load_official(run["root"])
    assert ck.extra["source"] == "official" and ck.extra["step"] == 200 and ck.extra["dataset"] == "libero_all"
    cfg, ref = ck.model.cfg, run["model"].cfg
    assert cfg == ref
    assert cfg.wrist_views == (("left_wrist", "right_wrist") if run["robotwin"] else ("wrist",))
    assert cfg.history_stride == (2 if run["robotwin"] else 1)
    assert cfg.action_head.state_dim == (TINY.action_head.state_dim if run["robotwin"] else 0)
    assert (cfg.predictor.depth, cfg.predictor.num_heads, cfg.predictor.width) == (2, 4, 64)
    assert (cfg.adapter.num_queries, cfg.adapter.num_heads, cfg.adapter.mlp_ratio) == (8, 4, 2.0)
    assert (cfg.action_head.width, cfg.action_head.num_heads, cfg.action_head.num_layers) == (64, 4, 4)
    assert cfg.prompt_template == PROMPT and cfg.vlm.num_latent_tokens == 16
    assert ck.normalizers["action"].modes == ("min_max",) * 3 + ("identity",)
    _same(run["model"], ck.model)
    # through w2vla_core.checkpoint.load_checkpoint (what w2vla-serve --ckpt calls)
    again = load_checkpoint(run["root"], step=200)
    assert again.extra["source"] == "official"
    _same(run["model"], again.model)


def test_convert_both_ways_gives_the_same_outputs(run, tmp_path):
    ours = tmp_path / "ours"
    assert convert_main([str(run["root"]), str(ours)]) == 0
    mine = load_checkpoint(ours)
    assert mine.extra["step"] == 200 and "action" in mine.normalizers
    _same(run["model"], mine.model)

    back = tmp_path / "official_run"
    assert convert_main(["--to", "official", str(ours), str(back)]) == 0
    assert (back / "config.yaml").is_file() and (back / "dataset_statistics.json").is_file()
    assert (back / "checkpoints" / "steps_200_pytorch_model.pt").is_file()
    r0, r1 = read_run_dir(run["root"]), read_run_dir(back)
    assert set(r0.state_dict) == set(r1.state_dict)
    for k, v in r0.state_dict.items():
        assert torch.equal(v, r1.state_dict[k]), k
    stats = json.loads((back / "dataset_statistics.json").read_text())
    assert list(stats) == ["libero_all"] and stats["libero_all"]["action"]["mask"] == [True, True, True, False]
    doc = yaml.safe_load((back / "config.yaml").read_text())
    assert doc["framework"]["name"] == run["doc"]["framework"]["name"]
    assert doc["datasets"]["vla_data"]["CoT_prompt"] == PROMPT
    _same(run["model"], load_official(back).model)


def test_our_checkpoint_exported_to_official_loads_back_the_same(tmp_path):
    """Ours -> official -> loaded as a run directory, starting from one of our checkpoints (not from an official run):
    the tiny tokenizer uses fewer ids than the preset's 384 embedding rows, and the exported run must load with the
    rows it was saved with (the loader used to resize them to len(tokenizer): a shape-mismatch error)."""
    from w2vla_server.testing import tiny_libero_run

    ckpt, _ = tiny_libero_run(tmp_path / "tiny")
    mine = load_checkpoint(ckpt)
    rows = mine.model.vlm.qwen.get_input_embeddings().weight.shape[0]
    assert rows > len(mine.model.tokenizer)  # the case this test is about
    run_dir = tmp_path / "official_run"
    assert convert_main(["--to", "official", str(ckpt), str(run_dir)]) == 0
    back = load_checkpoint(run_dir)  # detected as an official run directory
    assert back.model.vlm.qwen.get_input_embeddings().weight.shape[0] == rows
    _same(mine.model, back.model)


# ----------------------------------------------------------------------------------------------- steps and keys
@pytest.fixture(scope="module")
def two_steps(base_vlm, tmp_path_factory):
    doc = _official_yaml(base_vlm, robotwin=False)
    m1, m2 = _build(doc, base_vlm, seed=3), _build(doc, base_vlm, seed=4)
    root = _write_run(
        tmp_path_factory.mktemp("steps") / "run",
        doc,
        _stats(TINY.action_head.action_dim, keys=("libero_10", "libero_goal")),
        {100: official_state_dict(m1), 2000: official_state_dict(m2)},
        wrapped=(False, True),
    )
    return root, m1, m2


def test_step_picks_the_file(two_steps):
    root, m1, m2 = two_steps
    latest = load_official(root, unnorm_key="libero_goal")
    assert latest.extra["step"] == 2000
    _same(m2, latest.model)
    first = load_official(root, step=100, unnorm_key="libero_goal")  # a raw state dict file
    assert first.extra["step"] == 100
    _same(m1, first.model)
    with pytest.raises(OfficialFormatError, match=r"no checkpoint for step 7; available steps: \[100, 2000\]"):
        load_official(root, step=7, unnorm_key="libero_goal")
    # a step file path fixes the step
    assert (
        load_official(root / "checkpoints" / "steps_100_pytorch_model.pt", unnorm_key="libero_goal").extra["step"]
        == 100
    )


def test_ambiguous_dataset_key_lists_the_keys(two_steps):
    root, _, _ = two_steps
    with pytest.raises(AmbiguousDatasetKey, match=r"\['libero_10', 'libero_goal'\].*--unnorm-key"):
        load_official(root)
    with pytest.raises(
        AmbiguousDatasetKey,
        match=r"no dataset key 'libero_90'; available keys: \['libero_10', "
        r"'libero_goal'\]",
    ):
        load_official(root, unnorm_key="libero_90")
    ck = load_official(root, unnorm_key="libero_10")
    assert ck.extra["dataset"] == "libero_10"
    assert ck.normalizers["action"].stats.min[0] == -1.0  # libero_10's block, not libero_goal's (-2.0)


def _variant(run, tmp_path, edit) -> Path:
    state = dict(run["state"])
    edit(state)
    return _write_run(tmp_path / "bad", run["doc"], _stats(TINY.action_head.action_dim), {5: state})


def test_missing_key_is_listed_with_its_shape(single, tmp_path):
    name = "jepa_predictor.predictor_blocks.1.mlp.fc2.weight"
    root = _variant(single, tmp_path, lambda s: s.pop(name))
    with pytest.raises(KeyMismatchError, match=r"missing keys \(1\)") as e:
        load_official(root)
    assert "predictor.predictor_blocks.1.mlp.fc2.weight [64, 256]" in str(e.value)


def test_unexpected_key_is_listed_with_its_shape(single, tmp_path):
    def edit(s):
        s["action_model.model.extra_head.weight"] = torch.zeros(3, 5)
        s["m2w_adapter.action_residual_gate"] = torch.zeros(7)  # no prefix covers it

    with pytest.raises(KeyMismatchError, match=r"unexpected keys \(1\)") as e:
        load_official(_variant(single, tmp_path, edit))
    assert "m2w_adapter.action_residual_gate [7]" in str(e.value)

    def edit2(s):
        s["action_model.model.extra_head.weight"] = torch.zeros(3, 5)

    with pytest.raises(KeyMismatchError, match=r"unexpected keys \(1\)") as e:
        load_official(_variant(single, tmp_path / "2", edit2))
    assert "action_head.model.extra_head.weight [3, 5]" in str(e.value)


def test_shape_mismatch_is_listed(single, tmp_path):
    def edit(s):
        s["wrist_context_adapter.query_tokens"] = torch.zeros(5, TINY.wrist_encoder.embed_dim)

    with pytest.raises(KeyMismatchError, match=r"shape mismatches \(1\)") as e:
        load_official(_variant(single, tmp_path, edit))
    assert "adapter.query_tokens: weights [5, 64] vs model [8, 64]" in str(e.value)


def test_untied_lm_head_in_a_tied_model_is_an_error(single, tmp_path):
    def edit(s):
        s["qwen_vl_interface.model.lm_head.weight"] = s["qwen_vl_interface.model.lm_head.weight"].clone() + 1.0

    with pytest.raises(ValueError, match="tie_word_embeddings"):
        load_official(_variant(single, tmp_path, edit))


def test_absent_lm_head_is_taken_from_the_tied_embedding(single, tmp_path):
    root = _variant(single, tmp_path, lambda s: s.pop("qwen_vl_interface.model.lm_head.weight"))
    _same(single["model"], load_official(root).model)


# ----------------------------------------------------------------------------------------------- backbones, CLI
def test_base_vlm_resolves_locally_or_fails_clearly(single, tmp_path):
    doc = copy.deepcopy(single["doc"])
    doc["framework"]["qwenvl"]["base_vlm"] = "./playground/Pretrained_models/Qwen3-VL-4B-Instruct"
    root = _write_run(tmp_path / "r", doc, _stats(TINY.action_head.action_dim), {1: single["state"]})
    with pytest.raises(BackboneNotFound, match=r"nothing is downloaded.*--base-vlm"):
        load_official(root)
    real = Path(single["doc"]["framework"]["qwenvl"]["base_vlm"])
    _same(single["model"], load_official(root, base_vlm=real).model)  # the flag overrides config.yaml
    assert convert_main([str(root), str(tmp_path / "o")]) == 2  # CLI: the message, exit code 2
    assert convert_main([str(root), str(tmp_path / "o"), "--base-vlm", str(real)]) == 0


def test_serve_cli_flags_reach_the_loader(two_steps):
    from w2vla_server.args import build_parser
    from w2vla_server.launch import load_model

    root, _, m2 = two_steps
    a = build_parser().parse_args(["--ckpt", str(root), "--step", "2000", "--unnorm-key", "libero_goal"])
    ck, source = load_model(a.ckpt, a.preset, step=a.step, unnorm_key=a.unnorm_key, base_vlm=a.base_vlm)
    assert "official run directory" in source and "step 2000" in source and ck.extra["dataset"] == "libero_goal"
    _same(m2, ck.model)


def test_step_flag_on_our_checkpoint_is_an_error(single, tmp_path):
    ours = tmp_path / "ours"
    assert convert_main([str(single["root"]), str(ours)]) == 0
    with pytest.raises(ValueError, match="apply to official run directories"):
        load_checkpoint(ours, step=3)


class _Opaque:
    """An object `torch.load(weights_only=True)` refuses to unpickle (a training script's own class)."""


def test_serve_loads_a_pickled_step_file_without_vjepa_weights_with_its_flags(single, tmp_path):
    """w2vla-convert had --vjepa and --trust-pickle; w2vla-serve had neither, although the loader's errors tell the
    user to pass them. A step file without visual_encoder.encoder.* and with a pickled object now serves with
    `w2vla-serve --ckpt RUN --vjepa FILE --trust-pickle`, the same model as the complete file."""
    from w2vla_server.args import build_parser, config_from_args
    from w2vla_server.launch import load_model_from_args

    ve = "visual_encoder.encoder."
    state = dict(single["state"])
    encoder = {k[len(ve) :]: state.pop(k) for k in [k for k in state if k.startswith(ve)]}
    assert encoder
    torch.save({"ema_encoder": encoder}, tmp_path / "vjepa.pt")
    root = _write_run(tmp_path / "run", single["doc"], _stats(TINY.action_head.action_dim), {5: state})
    step_file = root / "checkpoints" / "steps_5_pytorch_model.pt"
    obj = torch.load(step_file, weights_only=False)
    obj["trainer"] = _Opaque()
    torch.save(obj, step_file)

    argv = ["--ckpt", str(root), "--device", "cpu"]
    a = build_parser().parse_args(argv)
    with pytest.raises(OfficialFormatError, match="pass --trust-pickle"):
        load_model_from_args(a, config_from_args(a))
    a = build_parser().parse_args(argv + ["--trust-pickle", "--vjepa", str(tmp_path / "vjepa.pt")])
    ck, source = load_model_from_args(a, config_from_args(a))
    assert "official run directory" in source and "step 5" in source
    _same(single["model"], ck.model)
    for flags in (["--vjepa", str(tmp_path / "vjepa.pt")], ["--trust-pickle"], ["--base-vlm", "/vlm"]):
        a = build_parser().parse_args(flags)  # without --ckpt they would be dropped without a word
        with pytest.raises(ValueError, match="need --ckpt"):
            load_model_from_args(a, config_from_args(a))


def test_a_pickled_class_whose_module_is_missing_is_one_line_even_with_trust_pickle(tmp_path, monkeypatch):
    """An official step file may pickle a starVLA class; with --trust-pickle and no starVLA here, torch.load raised
    ModuleNotFoundError, which escaped w2vla-serve's (OSError, ValueError) handler as a traceback."""
    import sys

    from w2vla_core.official.rundir import load_step_file

    mod = tmp_path / "w2vla_gone_module.py"
    mod.write_text("class Trainer:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import w2vla_gone_module

    path = tmp_path / "steps_5_pytorch_model.pt"
    torch.save({"model_state_dict": {"w": torch.zeros(2)}, "trainer": w2vla_gone_module.Trainer()}, path)
    monkeypatch.delitem(sys.modules, "w2vla_gone_module")
    mod.unlink()
    with pytest.raises(OfficialFormatError, match="cannot be unpickled even with --trust-pickle: ModuleNotFoundError"):
        load_step_file(path, trust_pickle=True)
    with pytest.raises(OfficialFormatError, match="pass --trust-pickle"):
        load_step_file(path)
