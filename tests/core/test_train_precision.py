"""Mixed precision that learns: the VLM stored in bf16 trains through float32 master weights (bf16 autocast), the
checkpoints keep the dtype the model config names, and the CoT loss is right in and out of autocast."""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("accelerate")

from safetensors import safe_open

from w2vla_core.batch import random_batch
from w2vla_core.checkpoint import init_weights, load_checkpoint
from w2vla_core.config import W2VLAConfig, get_config
from w2vla_core.data.dataset import COT_PATH
from w2vla_core.data.lerobot_writer import write_demo_dataset
from w2vla_core.model import W2VLA
from w2vla_core.train.cli import main
from w2vla_core.train.trainer import fp32_master_weights, resolve_mixed_precision
from w2vla_core.vlm.prompt import ROLE_COT

CAMS = "main=observation.images.main,wrist=observation.images.wrist"
TINY_CKPT = "w2vla_sim/assets/tiny"


def _with_cot(root, lengths) -> None:
    """W2-CoT annotations for every frame (the CoT loss reaches every embedding row through the tied LM head)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / COT_PATH).parent.mkdir(parents=True, exist_ok=True)
    eps = [e for e, n in enumerate(lengths) for _ in range(n)]
    frames = [i for n in lengths for i in range(n)]
    text = ["Subtask: reach the cube. Reasoning: it is ahead. Wrist: open, approaching."] * len(eps)
    pq.write_table(pa.table({"episode_index": eps, "frame_index": frames, "cot": text}), str(root / COT_PATH))


def test_bf16_vlm_learns_and_the_checkpoint_stays_bf16(tmp_path, capsys):
    lengths = [10, 9]
    root = write_demo_dataset(tmp_path / "ds", episodes=2, length=lengths, fps=15)
    _with_cot(root, lengths)
    out = tmp_path / "run"
    rc = main(
        [
            "--dataset", str(root), "--out", str(out), "--preset", "tiny", "--init-weights", TINY_CKPT,
            "--set", 'vlm.dtype="bfloat16"', "--steps", "5", "--batch-size", "1", "--warmup", "0",
            "--camera-map", CAMS, "--log-every", "5", "--no-progress", "--no-tensorboard",
        ]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["lambda_cot"] > 0 and doc["cot"] > 0

    # The starting point: the bundled checkpoint as the bf16-stored VLM holds it.
    cfg = load_checkpoint(out).model.cfg
    assert cfg.vlm.dtype == "bfloat16"
    start = W2VLA(cfg, load_pretrained=False)
    init_weights(start, TINY_CKPT)
    before = {k: v for k, v in start.state_dict().items() if k.startswith("vlm.") and v.is_floating_point()}
    assert {v.dtype for v in before.values()} == {torch.bfloat16}

    # The master weights the trainer resumes from are float32 and >= 95% of the VLM's weights moved (lr 1e-5).
    with safe_open(str(out / "trainer_state" / "model.safetensors"), framework="pt") as f:
        master = {k: f.get_tensor(k) for k in f.keys() if k in before}  # noqa: SIM118
    total = sum(before[k].numel() for k in master)
    changed = sum(int((master[k].float() != before[k].float()).sum()) for k in master)
    assert total > 0.9 * sum(v.numel() for v in before.values())  # tied lm_head stored once
    assert changed / total >= 0.95, f"only {changed / total:.1%} of the VLM's weights changed"
    assert {v.dtype for v in master.values()} == {torch.float32}

    # The servable checkpoint stores the VLM in the config's dtype and loads back in it.
    with safe_open(str(out / "model.safetensors"), framework="pt") as f:
        dtypes = {f.get_slice(k).get_dtype() for k in f.keys() if k.startswith("vlm.") and k in before}  # noqa: SIM118
        head = {f.get_slice(k).get_dtype() for k in f.keys() if k.startswith("action_head.")}  # noqa: SIM118
    assert dtypes == {"BF16"} and head == {"F32"}
    ck = load_checkpoint(out)
    assert {p.dtype for p in ck.model.vlm.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in ck.model.action_head.parameters()} == {torch.float32}


def test_master_weights_and_precision_choice():
    cfg = get_config("tiny")
    m = W2VLA(cfg.__class__.from_dict({**cfg.to_dict(), "vlm": {**cfg.to_dict()["vlm"], "dtype": "bfloat16"}}))
    frozen = {p.dtype for p in m.wrist_encoder.parameters()}
    n = fp32_master_weights(m)
    assert n == sum(p.numel() for p in m.vlm.parameters())
    assert {p.dtype for p in m.parameters() if p.requires_grad} == {torch.float32}
    assert {p.dtype for p in m.wrist_encoder.parameters()} == frozen  # frozen weights keep their dtype
    assert m.vlm.qwen.lm_head.weight is m.vlm.qwen.get_input_embeddings().weight  # still tied
    assert fp32_master_weights(m) == 0
    bf16 = m.cfg
    assert resolve_mixed_precision("auto", bf16, use_cuda=False) == "bf16"  # the VLM computes in bf16 on CPU too
    assert resolve_mixed_precision("auto", cfg, use_cuda=False) == "no"
    assert resolve_mixed_precision("no", bf16, use_cuda=False) == "no"


def _bf16_tiny() -> W2VLA:
    d = get_config("tiny").to_dict()
    d["vlm"]["dtype"] = "bfloat16"
    d["loss"]["lambda_cot"] = 0.1
    return W2VLA(W2VLAConfig.from_dict(d))


def _reference_cot(model: W2VLA, hidden: torch.Tensor, prompt) -> float:
    """Float64 CE over the CoT target positions, from the same states and the LM head's weights."""
    keep = prompt.roles[:, 1:] == ROLE_COT
    w = model.vlm.qwen.lm_head.weight.detach().double()
    logits = hidden[:, :-1][keep].double() @ w.T
    return float(torch.nn.functional.cross_entropy(logits, prompt.input_ids[:, 1:][keep]))


@pytest.mark.parametrize("masters", [False, True], ids=["bf16-weights", "fp32-masters"])
def test_cot_loss_in_and_out_of_autocast(masters):
    """The CoT loss on fp32 hidden states with a bf16 (or fp32 master) LM head, with and without bf16 autocast."""
    torch.manual_seed(0)
    model = _bf16_tiny()
    if masters:
        fp32_master_weights(model)
    batch = random_batch(model.cfg, 2)
    with torch.no_grad():
        enc = model.encode(batch, with_cot=True)
    assert enc.hidden.dtype == torch.float32 and bool((enc.prompt.roles == ROLE_COT).any())
    ref = _reference_cot(model, enc.hidden, enc.prompt)
    plain = model.vlm.cot_loss(enc.hidden, enc.prompt)  # outside autocast
    with torch.autocast("cpu", dtype=torch.bfloat16):
        auto = model.vlm.cot_loss(enc.hidden, enc.prompt)
    assert plain.dtype == auto.dtype == torch.float32
    tol = 0.05 if not masters else 1e-4  # bf16 logits (stored bf16 head) vs float64
    assert plain.item() == pytest.approx(ref, rel=tol)
    assert auto.item() == pytest.approx(ref, rel=0.05)  # autocast: bf16 matmul
    # The whole training forward, both ways, and its gradient reaches the LM head.
    out = model(batch, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out_auto = model(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out["cot"]) and torch.isfinite(out_auto["cot"]) and out["cot"].item() > 0
    out_auto["total"].backward()
    assert model.vlm.qwen.lm_head.weight.grad is not None
