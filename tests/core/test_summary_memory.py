"""`python -m w2vla_core.summary --memory`: the printed parameter and byte counts equal a direct count on a real
(tiny) model; the 4B preset has the paper's ~4.97B parameters; the memory plan orders as it must (DDP above FSDP
per GPU, gradient checkpointing below no checkpointing) and its state terms follow the trainer's fp32 masters."""

from __future__ import annotations

import json
import re

import pytest
import torch

from w2vla_core import summary
from w2vla_core.config import get_config
from w2vla_core.model import W2VLA


def _run(capsys, *argv: str) -> tuple[str, dict]:
    summary.main(list(argv))
    out = capsys.readouterr().out
    return out, json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return W2VLA(get_config("tiny"))  # real tensors on the CPU, counted directly below


def _distinct(params):
    return list({id(p): p for p in params}.values())


def test_tiny_printout_matches_a_direct_count(capsys, tiny_model):
    out, d = _run(capsys, "--preset", "tiny", "--memory")
    params = _distinct(tiny_model.parameters())
    total = sum(p.numel() for p in params)
    trainable = sum(p.numel() for p in params if p.requires_grad)
    assert d["total_params"] == total and d["trainable_params"] == trainable
    # The text table says the same as the JSON line.
    assert re.search(rf"^total\s+{total:,}$", out, re.M), out
    assert re.search(rf"^trainable\s+{trainable:,}$", out, re.M), out
    direct_modules = {
        "vlm.qwen.visual": tiny_model.vlm.qwen.model.visual,
        "vlm.qwen.language_model": tiny_model.vlm.qwen.model.language_model,
        "wrist_encoder (frozen)": tiny_model.wrist_encoder,
        "predictor": tiny_model.predictor,
        "adapter": tiny_model.adapter,
        "action_head.dit": tiny_model.action_head.model,
    }
    for name, mod in direct_modules.items():
        n = sum(p.numel() for p in _distinct(mod.parameters()))
        assert d["modules"][name] == n, name
        assert re.search(rf"^{re.escape(name)}\s+{n:,}\s", out, re.M), name
    # Weight bytes per stored dtype.
    per_dtype: dict[str, int] = {}
    for p in params:
        k = str(p.dtype).replace("torch.", "")
        per_dtype[k] = per_dtype.get(k, 0) + p.numel() * p.element_size()
    w = d["weights"]
    assert w["stored_bytes_per_dtype"] == per_dtype
    assert w["float32_bytes"] == 4 * total and w["bf16_bytes"] == 2 * total
    for dt, b in per_dtype.items():
        assert f"stored in {dt}: {b / 2**30:.2f} GiB ({b:,} bytes)" in out
    # The plan's state terms are the trainer's: fp32 masters + grads + two AdamW moments per trainable parameter,
    # frozen weights as stored.
    frozen = sum(p.numel() * p.element_size() for p in params if not p.requires_grad)
    mem = d["memory"]
    ddp = mem["plans"]["ddp"]["state"]
    assert ddp["weights"] == 4 * trainable + frozen and mem["frozen_bytes"] == frozen
    assert ddp["gradients"] == 4 * trainable and ddp["AdamW moments"] == 8 * trainable
    fsdp = mem["plans"]["fsdp"]["state"]
    assert fsdp["AdamW moments"] == 8 * trainable // 8 and mem["gpus"] == 8 and mem["batch_per_gpu"] == 8
    for plan in mem["plans"].values():
        assert plan["total_bytes"] == plan["state_bytes"] + plan["activation_bytes"]
        assert plan["state_bytes"] == sum(plan["state"].values())


def test_4b_parameters_and_the_memory_plan(capsys):
    out, d = _run(capsys, "--preset", "w2vla-4b", "--memory")
    # The paper's 4.97B (Qwen3-VL-4B + V-JEPA 2.1 ViT-L + predictor + adapter + DiT-B).
    assert abs(d["total_params"] - 4.97e9) / 4.97e9 < 0.002, d["total_params"]
    # The VLM is stored in bf16, the rest (V-JEPA included) in float32.
    w = d["weights"]
    vlm = d["modules"]["vlm.qwen.visual"] + d["modules"]["vlm.qwen.language_model"]
    assert w["stored_bytes_per_dtype"]["bfloat16"] == 2 * vlm
    assert w["stored_bytes_per_dtype"]["float32"] == 4 * (d["total_params"] - vlm)
    plans = d["memory"]["plans"]
    for ckpt in ("", "+ckpt"):
        assert plans["ddp" + ckpt]["total_bytes"] > plans["fsdp" + ckpt]["total_bytes"]
        assert plans["ddp" + ckpt]["activation_bytes"] == plans["fsdp" + ckpt]["activation_bytes"]
    for strategy in ("ddp", "fsdp"):
        assert plans[strategy + "+ckpt"]["activation_bytes"] < plans[strategy]["activation_bytes"]
        assert plans[strategy + "+ckpt"]["state_bytes"] == plans[strategy]["state_bytes"]
    acts = d["memory"]["activations"]
    for stack in ("vlm.visual", "vlm.language_model", "predictor", "action_head.dit"):
        assert 0 < acts["ckpt"][stack] < acts["no_ckpt"][stack], stack
    assert acts["no_ckpt"]["wrist_encoder (frozen, no grad)"] == 0  # frozen and run without gradients
    # fp32 masters, their grads and AdamW alone are 16 bytes per trainable parameter: DDP cannot hold 4.97B on an
    # 80 GB card, FSDP over 8 can.
    assert plans["ddp+ckpt"]["total_bytes"] > 80e9 > plans["fsdp+ckpt"]["total_bytes"]
    assert "ddp+ckpt" in out and "fsdp+ckpt" in out and "Activations per GPU by stack" in out


def test_activation_estimate_scales_with_batch_and_text():
    model = summary.build_meta("w2vla-4b")
    a8 = summary.memory_plan(model, batch=8)["plans"]["ddp"]["activation_bytes"]
    a16 = summary.memory_plan(model, batch=16)["plans"]["ddp"]["activation_bytes"]
    assert a16 == 2 * a8  # every kept tensor is per sample
    more_text = summary.memory_plan(model, batch=8, text_tokens=160)["plans"]["ddp"]["activation_bytes"]
    assert more_text > a8
    f4 = summary.memory_plan(model, gpus=4)["plans"]["fsdp"]["state_bytes"]
    f8 = summary.memory_plan(model, gpus=8)["plans"]["fsdp"]["state_bytes"]
    assert f4 > f8


@pytest.mark.parametrize("argv", [["--batch", "0"], ["--gpus", "0"], ["--cot-tokens", "-1"]])
def test_bad_plan_arguments_exit_2(argv):
    with pytest.raises(SystemExit) as e:
        summary.main(["--preset", "tiny", "--memory", *argv])
    assert e.value.code == 2


def test_activation_formula_against_what_autograd_keeps(tiny_model):
    """Count the tensors autograd saves for the backward (bf16 autocast over float32 masters, as the trainer runs)
    per stack of the real tiny model, and compare with the estimate for the same token counts."""
    from w2vla_core.batch import random_batch
    from w2vla_core.vlm.prompt import ROLE_COT, ROLE_VISUAL

    model, cfg, b = tiny_model, tiny_model.cfg, 4
    batch = random_batch(cfg, b)
    prompt = model.prompts.build(batch.instructions, batch.cot)
    assert bool((prompt.roles == ROLE_COT).sum(1).eq((prompt.roles == ROLE_COT).sum(1)[0]).all())
    cot = int((prompt.roles == ROLE_COT).sum(1)[0])
    visual = int((prompt.roles == ROLE_VISUAL).sum(1)[0])
    text = prompt.input_ids.shape[1] - visual - cfg.vlm.num_latent_tokens - cot
    mods = {
        "vlm.visual": model.vlm.qwen.model.visual,
        "vlm.language_model": model.vlm.qwen.model.language_model,
        "predictor": model.predictor,
        "adapter": model.adapter,
        "action_head.dit": model.action_head.model,
    }
    current = ["other"]
    hooks = []
    for name, mod in mods.items():
        hooks.append(mod.register_forward_pre_hook(lambda m, a, name=name: current.append(name)))
        hooks.append(mod.register_forward_hook(lambda m, a, o: (current.pop(), None)[1]))
    param_shapes = {tuple(p.shape) for p in model.parameters()}
    param_ptrs = {p.untyped_storage().data_ptr() for p in model.parameters()}
    saved: dict[int, tuple[int, str]] = {}

    def pack(t):
        st = t.untyped_storage()
        cast_weight = tuple(t.shape) in param_shapes and t.dtype == torch.bfloat16  # autocast's weight copies
        if st.data_ptr() not in param_ptrs and not cast_weight:
            saved.setdefault(st.data_ptr(), (st.nbytes(), current[-1]))
        return t

    model.train()
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), torch.autocast("cpu", dtype=torch.bfloat16):
            model(batch)
    finally:
        for h in hooks:
            h.remove()
    measured = {name: sum(n for n, s in saved.values() if s == name) for name in mods}
    est = summary.activation_bytes(cfg, b, False, text, cot)
    for name in mods:
        assert measured[name] > 0, name
        assert 0.6 < est[name] / measured[name] < 1.25, (name, est[name], measured[name])
