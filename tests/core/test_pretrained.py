"""No silent random paper-size model: w2vla-train refuses a non-tiny model without its local Qwen3-VL and V-JEPA
paths (one line, rc 2) unless --allow-random-init; and a Qwen3-VL folder saved by transformers, with a tokenizer
that has Qwen's real special-token ids, loads through the production path (W2VLA(cfg) with vlm.pretrained_path)."""

from __future__ import annotations

import json

import pytest
import torch

from w2vla_core.config import get_config
from w2vla_core.pretrained import RandomInitError, check_pretrained_paths
from w2vla_core.train.cli import main
from w2vla_core.train.trainer import TrainConfig, base_model_config, check_weights_source

# Qwen3-VL's added tokens, ids 151643.. (its tokenizer_config.json added_tokens_decoder); the BPE vocab is below.
QWEN_SPECIAL = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>",
)  # fmt: skip
QWEN_ADDED = (
    "<tool_call>", "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>", "<|fim_pad|>",
    "<|repo_name|>", "<|file_sep|>", "<tool_response>", "</tool_response>", "<think>", "</think>",
)  # fmt: skip
FIRST_SPECIAL = 151643
IDS = {"pad": 151643, "im_start": 151644, "im_end": 151645, "vision_start": 151652, "vision_end": 151653}
IDS |= {"image_pad": 151655, "video_pad": 151656}


def test_paper_size_without_paths_is_refused_in_one_line(tmp_path, capsys):
    rc = main(["--preset", "w2vla-4b", "--dataset", str(tmp_path / "no-such-dataset"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for name in ("vlm.pretrained_path", "--vlm-path", "wrist_encoder.checkpoint", "--wrist-checkpoint"):
        assert name in err
    assert "--allow-random-init" in err
    # A path that is given but does not exist is named too, even with --allow-random-init.
    rc = main(
        [
            "--preset",
            "w2vla-4b",
            "--dataset",
            str(tmp_path),
            "--vlm-path",
            str(tmp_path / "nope"),
            "--allow-random-init",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "nope" in err and "does not exist" in err


def test_which_runs_need_the_paths(tmp_path):
    four_b = get_config("w2vla-4b")
    with pytest.raises(RandomInitError, match="vlm.pretrained_path.*wrist_encoder.checkpoint"):
        check_pretrained_paths(four_b, allow_random_init=False)
    check_pretrained_paths(four_b, allow_random_init=True)
    check_pretrained_paths(get_config("tiny"), allow_random_init=False)  # tests and demos are exempt
    # The serving side names its own flags.
    with pytest.raises(RandomInitError, match="--vlm MYDIR"):
        check_pretrained_paths(four_b, allow_random_init=False, flags={"vlm.pretrained_path": "--vlm MYDIR"})
    vlm, pt = tmp_path / "qwen", tmp_path / "vjepa.pt"
    vlm.mkdir()
    pt.write_bytes(b"")
    tc = TrainConfig(preset="w2vla-4b", vlm_path=str(vlm), wrist_checkpoint=str(pt))
    cfg = check_weights_source(tc)
    assert cfg.vlm.pretrained_path == str(vlm) and cfg.wrist_encoder.checkpoint == str(pt)
    with pytest.raises(RandomInitError, match="wrist_encoder.checkpoint"):  # half the paths is not enough
        check_weights_source(TrainConfig(preset="w2vla-4b", vlm_path=str(vlm)))
    check_weights_source(TrainConfig(preset="w2vla-4b", init_weights=str(tmp_path)))  # weights from a checkpoint


def _qwen_tokenizer_folder(path) -> None:
    """Byte-level BPE (256 byte tokens + fillers up to 151643) with Qwen3-VL's added tokens at their real ids."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from w2vla_core.vlm.tokenizer import _bytes_to_unicode

    vocab = {ch: i for i, ch in enumerate(_bytes_to_unicode().values())}
    vocab |= {f"<|filler_{i}|>": i for i in range(len(vocab), FIRST_SPECIAL)}
    core = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=None))
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    core.decoder = decoders.ByteLevel()
    core.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN_SPECIAL])
    core.add_tokens([AddedToken(t, special=False, normalized=False) for t in QWEN_ADDED])
    tok = PreTrainedTokenizerFast(tokenizer_object=core, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tok.save_pretrained(str(path))
    cfg_file = path / "tokenizer_config.json"
    doc = json.loads(cfg_file.read_text())
    doc |= {"tokenizer_class": "Qwen2Tokenizer", "unk_token": None}  # as in Qwen's folders
    cfg_file.write_text(json.dumps(doc))


def _qwen_model_folder(path, vlm) -> dict[str, torch.Tensor]:
    """A Qwen3-VL at tiny widths with Qwen's vocabulary and token ids, saved by transformers."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    qc = Qwen3VLConfig(
        text_config=dict(
            vocab_size=151936, hidden_size=vlm.hidden_size, intermediate_size=vlm.intermediate_size,
            num_hidden_layers=vlm.num_layers, num_attention_heads=vlm.num_heads, num_key_value_heads=vlm.num_kv_heads,
            head_dim=vlm.head_dim, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
            "mrope_section": list(vlm.mrope_section), "mrope_interleaved": True}, tie_word_embeddings=True,
        ),
        vision_config=dict(
            depth=vlm.vision_depth, hidden_size=vlm.vision_hidden_size, intermediate_size=vlm.vision_intermediate_size,
            num_heads=vlm.vision_num_heads, patch_size=vlm.patch_size, out_hidden_size=vlm.hidden_size,
            num_position_embeddings=vlm.vision_num_position_embeddings,
            deepstack_visual_indexes=list(vlm.deepstack_visual_indexes),
        ),
        image_token_id=IDS["image_pad"], video_token_id=IDS["video_pad"], vision_start_token_id=IDS["vision_start"],
        vision_end_token_id=IDS["vision_end"], tie_word_embeddings=True,
    )  # fmt: skip
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration(qc)
    model.save_pretrained(str(path))
    return {k: v.clone() for k, v in model.state_dict().items() if "layers.0.self_attn.q_proj" in k}


def test_qwen3vl_folder_loads_through_the_production_path(tmp_path):
    from w2vla_core.model import W2VLA
    from w2vla_core.vlm.backbone import tokens_per_image

    folder = tmp_path / "Qwen3-VL-tiny"
    tiny = get_config("tiny")
    over = {"vlm": {"hidden_size": 64, "num_heads": 2, "num_kv_heads": 1, "vocab_size": 151936}}
    cfg = base_model_config(TrainConfig(preset="tiny", model=over, vlm_path=str(folder)))
    assert cfg.vlm.pretrained_path == str(folder) and cfg.name == tiny.name
    saved = _qwen_model_folder(folder, cfg.vlm)
    _qwen_tokenizer_folder(folder)

    model = W2VLA(cfg)  # what the trainer builds: Qwen's weights and tokenizer from the folder
    k = cfg.vlm.num_latent_tokens
    sp = model.prompts.special
    assert {name: getattr(sp, name) for name in IDS} == IDS
    n_qwen = FIRST_SPECIAL + len(QWEN_SPECIAL) + len(QWEN_ADDED)  # 151669
    assert sp.latent == tuple(range(n_qwen, n_qwen + k))  # the latent tokens follow Qwen's vocabulary
    assert model.vlm.qwen.get_input_embeddings().weight.shape[0] == len(model.tokenizer) == n_qwen + k
    assert model.vlm.qwen.lm_head.weight is model.vlm.qwen.get_input_embeddings().weight
    assert saved
    for name, t in saved.items():  # the saved weights, not a fresh init
        assert torch.equal(dict(model.vlm.qwen.named_parameters())[name].detach(), t), name

    prompt = model.prompts.build(["pick up the red cube"])
    ids = prompt.input_ids[0][prompt.attention_mask[0].bool()].tolist()
    n_img, views = tokens_per_image(cfg.vlm), len(cfg.vlm_views)
    assert ids[0] == IDS["im_start"]
    assert ids.count(IDS["image_pad"]) == n_img * views and ids.count(IDS["video_pad"]) == 0
    starts = [i for i, t in enumerate(ids) if t == IDS["vision_start"]]
    assert len(starts) == views
    for s in starts:  # <|vision_start|> <|image_pad|> x n <|vision_end|>
        assert ids[s + 1 : s + 1 + n_img] == [IDS["image_pad"]] * n_img and ids[s + 1 + n_img] == IDS["vision_end"]
    assert [t for t in ids if t in sp.latent] == list(sp.latent)
    text = model.tokenizer.encode("pick up the red cube", add_special_tokens=False)
    assert max(text) < 256 and any(ids[i : i + len(text)] == text for i in range(len(ids)))  # byte-level text ids

    # One forward: Qwen checks that the placeholders match the vision features it computes.
    images = torch.rand(1, views, 3, cfg.vlm.image_size, cfg.vlm.image_size)
    with torch.no_grad():
        hidden = model.vlm(prompt, images)
    assert hidden.shape == (1, prompt.input_ids.shape[1], 64) and torch.isfinite(hidden).all()
