"""Parameters per module of a preset and, with ``--memory``, its weight bytes and a per-GPU training-memory estimate.

    python -m w2vla_core.summary --preset w2vla-4b
    python -m w2vla_core.summary --preset w2vla-4b --memory                  # batch 8 per GPU, 8 GPUs
    python -m w2vla_core.summary --preset w2vla-4b --memory --batch 16 --gpus 4

The model is built on the meta device: shapes and dtypes only, no memory and no weights. Tied tensors (Qwen's
lm_head = embed_tokens) are counted once. The output ends with one JSON line: ``{"preset", "total_params",
"trainable_params", "modules": {name: N}}``, with ``--memory`` also ``"weights"`` and ``"memory"`` (below).

Weights
-------
Per module: parameters, the dtype the preset stores them in (the VLM in ``vlm.dtype``, bf16 for w2vla-4b; the rest
float32) and their bytes stored, in float32 and in bf16/fp16 (what ``w2vla-serve --dtype bfloat16`` holds); totals
per stored dtype.

Training memory per GPU (``--memory``)
--------------------------------------
An estimate of what `w2vla-train` keeps on one GPU, in the way the trainer keeps it: every trainable parameter is a
float32 master (``fp32_master_weights``: a bf16-stored VLM is trained in float32 under bf16 autocast), the frozen
V-JEPA encoder stays in its stored dtype, AdamW holds two float32 moments per trainable parameter. With P_t trainable
parameters, W_f the bytes of the frozen ones and N GPUs:

==================  =================================  ==========================================================
term                DDP                                FSDP (FULL_SHARD over N GPUs)
==================  =================================  ==========================================================
weights             4 P_t + W_f                        (4 P_t + W_f) / N
autocast copies     2 P_t (bf16 casts autocast caches  in ``gathered``
                    for the forward and backward)
gradients           4 P_t                              4 P_t / N
DDP buckets         4 P_t (``gradient_as_bucket_view``  -
                    is False by default in torch DDP)
AdamW moments       8 P_t                              8 P_t / N
gathered units      -                                  10 (U_root + 2 U_max): the unsharded root unit (parameters
                                                       outside the repeated blocks: embeddings, merger, heads) and
                                                       the largest block with its prefetched neighbour, as float32
                                                       parameters (4) + their bf16 cast (2) + float32 gradients
                                                       before the reduce-scatter (4)
activations         A (below)                          A (the same: FSDP shards state, not activations)
==================  =================================  ==========================================================

Activations A, for B samples per GPU, summed over the transformer stacks: the tensors autograd keeps for the
backward under bf16 autocast with float32 master weights. For one layer of width h with q = heads x head_dim,
k = kv_heads x head_dim, MLP inner width f, the bytes kept per token are::

    a_self  = 2 n_norm 4h  +  2 * ((p_attn + p_mlp) h + 5q + m f)  +  6 (q + k) [QK-norm]  +  2h [dropout]
    a_cross = 2 n_norm 4h  +  2 * ((1 + p_mlp) h + 3q + m f)  +  6q [QK-norm]  +  2h [dropout]
              plus per context token  2 * (2c + 2q)

* 2 n_norm 4h: the two norms' float32 inputs (the residual stream is float32 with float32 weights); n_norm = 2 for
  transformers' RMSNorm, which also keeps its normalized output in float32, 1 for LayerNorm;
* p h: one bf16 copy of a norm output per projection that reads it (autocast casts per op): p_attn = 3 (q, k, v) or
  1 (a fused qkv, or the query of a cross-attention), p_mlp = 2 for SwiGLU (gate, up), 1 for GELU;
* 5q: Q, K and V as SDPA keeps them (transformers repeats K and V to the query heads), the attention output, and
  the output projection's input (3q in a cross-attention, whose K and V come from the context);
* m f: the MLP tensors of width f, m = 4 for SwiGLU (gate, up, act, product), 2 for GELU (fc1 out, act out);
* 6 (q + k): Qwen3's RMSNorm on Q and K (float32 input, bf16 projection output);
* 2h: one byte of dropout mask per element of the two residual branches, for stacks with dropout (the DiT: 0.2);
* per context token of width c: its bf16 cast for the K and for the V projection, and K and V.

SDPA (flash / memory-efficient) keeps no L x L score matrix; masks, positions and embeddings are not counted (a few
percent). A stack of n layers over T tokens per sample keeps ``B * T * n * a``; with gradient checkpointing it keeps
only each layer's input, ``B * T * n * 4h``, plus one layer's full activations while that layer is recomputed
(the adapter's one block is not checkpointed).
On the tiny preset the formula gives 72-99 % per stack of what autograd keeps (tests/core/test_summary_memory.py
counts the saved tensors). Stacks and tokens per sample (w2vla-4b, the defaults of ``--text-tokens`` 80 and
``--cot-tokens`` 96):

* Qwen3-VL vision tower (GELU MLP): the vision patches of every VLM view (2 views x 256 patches at 224 px);
* Qwen3-VL text model (SwiGLU): 2 x 64 visual tokens + the prompt, chat template and instruction (``--text-tokens``)
  + the 16 latent tokens + the CoT answer (``--cot-tokens``);
* V-JEPA 2.1: frozen and run without gradients, nothing is kept but its output latents (history and future clips,
  float32);
* predictor (GELU): T' (K + V N) = 4 x (16 + 196) tokens;
* adapter: 32 queries cross-attending to the 784 predicted latents;
* DiT (GELU, dropout): the ``repeated_diffusion_steps`` (8) copies of each sample, each 32 future tokens + the chunk
  (+ a state token), its even layers cross-attending to the context (visual + 16 instruction + 16 latent tokens and
  the 32 adapter tokens, width 2560);
* the CoT loss: ``B * cot_tokens * vocab`` logits, bf16 plus the float32 log-probabilities the cross entropy keeps
  (6 bytes each).

The token counts of the text (prompt, instruction, CoT) depend on the dataset; the flags set them. Not counted:
the CUDA context and allocator fragmentation (typically 1-3 GB), NCCL buffers, the data loader, and FSDP's mixed
precision (when it gathers bf16 instead of float32 the gathered term shrinks). The estimate is a plan, not a
measurement: a GPU run's ``torch.cuda.max_memory_allocated`` is the figure to trust.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from typing import Any

import torch
from torch import nn

from w2vla_core.config import W2VLAConfig, get_config

GIB = 2**30
# Bytes of the trainer's per-parameter state (see the module docstring).
MASTER_BYTES, CAST_BYTES, GRAD_BYTES, BUCKET_BYTES, ADAMW_BYTES = 4, 2, 4, 4, 8
RESIDUAL_BYTES, COMPUTE_BYTES, LOGIT_BYTES = 4, 2, 6
INSTRUCTION_TOKENS = 16  # the instruction's share of the DiT context (the rest of the prompt is not context)


def unique_params(module: nn.Module, trainable_only: bool = False) -> int:
    seen: set[int] = set()
    n = 0
    for p in module.parameters():  # parameters() already skips tied duplicates; ids guard shared submodules
        if id(p) in seen or (trainable_only and not p.requires_grad):
            continue
        seen.add(id(p))
        n += p.numel()
    return n


def param_bytes(module: nn.Module) -> dict[str, int]:
    """Bytes of the module's distinct parameters per stored dtype ({"bfloat16": n, "float32": m})."""
    out: dict[str, int] = {}
    seen: set[int] = set()
    for p in module.parameters():
        if id(p) in seen:
            continue
        seen.add(id(p))
        name = str(p.dtype).replace("torch.", "")
        out[name] = out.get(name, 0) + p.numel() * p.element_size()
    return out


def build_meta(preset: str | W2VLAConfig):
    from w2vla_core.model import W2VLA

    cfg = get_config(preset) if isinstance(preset, str) else preset
    with torch.device("meta"):
        return W2VLA(cfg, load_pretrained=False)


def module_rows(model: nn.Module) -> dict[str, nn.Module | None]:
    """The table's rows: name -> module (None: the action head's parameters outside the DiT)."""
    return {
        "vlm.qwen.visual": model.vlm.qwen.model.visual,
        "vlm.qwen.language_model": model.vlm.qwen.model.language_model,
        "wrist_encoder (frozen)": model.wrist_encoder,
        "predictor": model.predictor,
        "adapter": model.adapter,
        "action_head.dit": model.action_head.model,
        "action_head.extras": None,
    }


def summarize(preset: str | W2VLAConfig, model: nn.Module | None = None) -> dict:
    """Parameters per module of a preset (built on the meta device unless `model` is given)."""
    model = build_meta(preset) if model is None else model
    rows = module_rows(model)
    modules: dict[str, int] = {}
    for name, mod in rows.items():
        if mod is None:
            modules[name] = unique_params(model.action_head) - unique_params(model.action_head.model)
        else:
            modules[name] = unique_params(mod)
    lm_head_extra = unique_params(model.vlm.qwen) - modules["vlm.qwen.visual"] - modules["vlm.qwen.language_model"]
    if lm_head_extra:
        modules["vlm.qwen.lm_head (untied)"] = lm_head_extra
    total = unique_params(model)
    assert total == sum(modules.values()), "the table covers every parameter exactly once"
    return {
        "preset": model.cfg.name,
        "total_params": total,
        "trainable_params": unique_params(model, trainable_only=True),
        "modules": modules,
    }


# ----------------------------------------------------------------------------------------------- weights
def weight_table(model: nn.Module) -> dict[str, Any]:
    """Per row: params, stored dtype(s), bytes stored / in float32 / in 16 bits; totals per stored dtype."""
    rows: dict[str, dict[str, Any]] = {}
    for name, mod in module_rows(model).items():
        if mod is None:  # the action head outside the DiT
            dit = {id(p) for p in model.action_head.model.parameters()}
            params = [p for p in model.action_head.parameters() if id(p) not in dit]
        else:
            params = list({id(p): p for p in mod.parameters()}.values())
        stored: dict[str, int] = {}
        for p in params:
            k = str(p.dtype).replace("torch.", "")
            stored[k] = stored.get(k, 0) + p.numel() * p.element_size()
        n = sum(p.numel() for p in params)
        rows[name] = {
            "params": n,
            "stored": stored,
            "stored_bytes": sum(stored.values()),
            "float32_bytes": 4 * n,
            "bf16_bytes": 2 * n,
        }
    per_dtype = param_bytes(model)
    n_all = unique_params(model)
    return {
        "modules": rows,
        "stored_bytes_per_dtype": per_dtype,
        "stored_bytes": sum(per_dtype.values()),
        "float32_bytes": 4 * n_all,
        "bf16_bytes": 2 * n_all,
    }


# ----------------------------------------------------------------------------------------------- activations
@dataclasses.dataclass(frozen=True)
class Stack:
    """A transformer stack for the activation estimate (the formula in the module docstring)."""

    name: str
    layers: int
    tokens: int  # per sample (times `copies`)
    width: int  # h
    q: int  # heads x head_dim
    k: int  # kv heads x head_dim (K and V each, as projected)
    ffn: int  # f
    swiglu: bool = False  # SwiGLU MLP (gate, up, down) instead of GELU (fc1, fc2)
    rms_norm: bool = False  # RMSNorm as transformers writes it (keeps input and normalized, float32)
    qk_norm: bool = False  # RMSNorm on Q and K per head (Qwen3)
    fused_qkv: bool = False  # one qkv projection (one cast of its input) instead of three
    dropout: bool = False
    cross_layers: int = 0  # of `layers`, those that cross-attend to a context instead of self-attending
    ctx_tokens: int = 0
    ctx_width: int = 0
    copies: int = 1  # the DiT's repeated diffusion steps
    grad: bool = True  # False: run without gradients (frozen), keeps nothing
    checkpointed: bool = True  # --gradient-checkpointing covers it (Qwen3-VL, predictor, DiT; not the adapter)

    def per_token(self, cross: bool) -> int:
        h, q, k, f = self.width, self.q, self.k, self.ffn
        norms = 2 * (2 if self.rms_norm else 1) * RESIDUAL_BYTES * h
        mlp_in, mlp_t = (2, 4) if self.swiglu else (1, 2)
        attn_in = 1 if (cross or self.fused_qkv) else 3
        attn = (
            3 if cross else 5
        ) * q  # Q (K, V at the query heads), the attention output, the output projection's input
        qk = (RESIDUAL_BYTES + COMPUTE_BYTES) * ((q if cross else q + k) if self.qk_norm else 0)
        mask = 2 * h if self.dropout else 0
        return norms + COMPUTE_BYTES * ((attn_in + mlp_in) * h + attn + mlp_t * f) + qk + mask

    def per_context_token(self) -> int:
        return COMPUTE_BYTES * (2 * self.ctx_width + 2 * self.q)  # the context cast for K and for V; K and V

    def layer_bytes(self, batch: int, cross: bool) -> int:
        n = batch * self.copies
        ctx = n * self.ctx_tokens * self.per_context_token() if cross else 0
        return n * self.tokens * self.per_token(cross) + ctx

    def bytes(self, batch: int, checkpointing: bool) -> int:
        if not self.grad:
            return 0
        n_cross, n_self = self.cross_layers, self.layers - self.cross_layers
        full = n_self * self.layer_bytes(batch, False) + n_cross * self.layer_bytes(batch, True)
        if not (checkpointing and self.checkpointed):
            return full
        inputs = self.layers * batch * self.copies * self.tokens * RESIDUAL_BYTES * self.width
        biggest = max(self.layer_bytes(batch, False) if n_self else 0, self.layer_bytes(batch, True) if n_cross else 0)
        return inputs + biggest


def stacks(cfg: W2VLAConfig, text_tokens: int, cot_tokens: int) -> list[Stack]:
    """The model's transformer stacks with their tokens per sample (module docstring)."""
    from w2vla_core.vlm.backbone import tokens_per_image

    v, we, pr, ad, ah = cfg.vlm, cfg.wrist_encoder, cfg.predictor, cfg.adapter, cfg.action_head
    views = len(cfg.vlm_views)
    llm_per_image = tokens_per_image(v)
    visual = views * llm_per_image
    n_wrist = len(cfg.wrist_views) * we.tokens_per_step  # V N
    steps = cfg.latent_steps  # T'
    k_lat = v.num_latent_tokens
    ctx = visual + INSTRUCTION_TOKENS + k_lat + ad.num_queries
    return [
        Stack(
            "vlm.visual",
            v.vision_depth,
            views * llm_per_image * v.spatial_merge_size**2,
            v.vision_hidden_size,
            v.vision_hidden_size,
            v.vision_hidden_size,
            v.vision_intermediate_size,
            fused_qkv=True,
        ),
        Stack(
            "vlm.language_model",
            v.num_layers,
            visual + text_tokens + k_lat + cot_tokens,
            v.hidden_size,
            v.num_heads * v.head_dim,
            v.num_kv_heads * v.head_dim,
            v.intermediate_size,
            swiglu=True,
            rms_norm=True,
            qk_norm=True,
        ),
        Stack(
            "wrist_encoder (frozen, no grad)",
            we.depth,
            2 * steps * n_wrist,
            we.embed_dim,
            we.embed_dim,
            we.embed_dim,
            int(we.mlp_ratio * we.embed_dim),
            fused_qkv=True,
            grad=False,
        ),
        Stack(
            "predictor",
            pr.depth,
            steps * (k_lat + n_wrist),
            pr.width,
            pr.width,
            pr.width,
            int(pr.mlp_ratio * pr.width),
            fused_qkv=True,
            dropout=pr.dropout > 0,
        ),
        Stack(
            "adapter",
            ad.num_blocks,
            ad.num_queries,
            we.embed_dim,
            we.embed_dim,
            we.embed_dim,
            int(ad.mlp_ratio * we.embed_dim),
            dropout=ad.dropout > 0,
            cross_layers=ad.num_blocks,
            ctx_tokens=steps * n_wrist,
            ctx_width=we.embed_dim,
            checkpointed=False,
        ),
        Stack(
            "action_head.dit",
            ah.num_layers,
            (1 if ah.state_dim else 0) + ah.num_future_tokens + ah.action_horizon,
            ah.width,
            ah.width,
            ah.width,
            4 * ah.width,
            dropout=ah.dropout > 0,
            cross_layers=(ah.num_layers + 1) // 2,
            ctx_tokens=ctx,
            ctx_width=v.hidden_size,
            copies=ah.repeated_diffusion_steps,
        ),
    ]


def activation_bytes(
    cfg: W2VLAConfig, batch: int, checkpointing: bool, text_tokens: int, cot_tokens: int
) -> dict[str, int]:
    """Bytes kept for the backward per stack, the CoT logits and the wrist latents, for `batch` samples."""
    out = {s.name: s.bytes(batch, checkpointing) for s in stacks(cfg, text_tokens, cot_tokens)}
    vocab = cfg.vlm.vocab_size
    out["cot logits"] = batch * cot_tokens * vocab * LOGIT_BYTES if cfg.loss.lambda_cot > 0 else 0
    we = cfg.wrist_encoder
    out["wrist latents (history + future)"] = (
        batch * 2 * cfg.latent_steps * len(cfg.wrist_views) * we.tokens_per_step * we.embed_dim * 4
    )
    return out


# ----------------------------------------------------------------------------------------------- memory plan
REPEATED_BLOCKS = (
    "vlm.qwen.model.visual.blocks",
    "vlm.qwen.model.language_model.layers",
    "wrist_encoder.encoder.blocks",
    "predictor.predictor_blocks",
    "action_head.model.transformer_blocks",
)


def fsdp_units(model: nn.Module) -> tuple[int, int]:
    """(root parameters outside the repeated blocks, parameters of the largest block): FSDP wraps each block."""
    blocks: list[int] = []
    for path in REPEATED_BLOCKS:
        mod = model.get_submodule(path)
        blocks.extend(unique_params(b) for b in mod)
    return unique_params(model) - sum(blocks), max(blocks)


def memory_plan(
    model: nn.Module,
    *,
    batch: int = 8,
    gpus: int = 8,
    text_tokens: int = 80,
    cot_tokens: int = 96,
) -> dict[str, Any]:
    """Estimated bytes per GPU for DDP and FSDP, with and without gradient checkpointing (module docstring)."""
    cfg = model.cfg
    trainable = unique_params(model, trainable_only=True)
    frozen_params = [p for p in {id(p): p for p in model.parameters()}.values() if not p.requires_grad]
    frozen_bytes = sum(p.numel() * p.element_size() for p in frozen_params)
    root, largest = fsdp_units(model)
    state_ddp = {
        "weights": MASTER_BYTES * trainable + frozen_bytes,
        "autocast copies": CAST_BYTES * trainable,
        "gradients": GRAD_BYTES * trainable,
        "DDP buckets": BUCKET_BYTES * trainable,
        "AdamW moments": ADAMW_BYTES * trainable,
    }
    state_fsdp = {
        "weights": (MASTER_BYTES * trainable + frozen_bytes) // gpus,
        "gradients": GRAD_BYTES * trainable // gpus,
        "AdamW moments": ADAMW_BYTES * trainable // gpus,
        "gathered units": (MASTER_BYTES + CAST_BYTES + GRAD_BYTES) * (root + 2 * largest),
    }
    acts = {ckpt: activation_bytes(cfg, batch, ckpt, text_tokens, cot_tokens) for ckpt in (False, True)}
    plans: dict[str, Any] = {}
    for strategy, state in (("ddp", state_ddp), ("fsdp", state_fsdp)):
        for ckpt in (False, True):
            a = sum(acts[ckpt].values())
            s = sum(state.values())
            plans[f"{strategy}{'+ckpt' if ckpt else ''}"] = {
                "state": state,
                "state_bytes": s,
                "activation_bytes": a,
                "total_bytes": s + a,
            }
    return {
        "batch_per_gpu": batch,
        "gpus": gpus,
        "text_tokens": text_tokens,
        "cot_tokens": cot_tokens,
        "trainable_params": trainable,
        "frozen_bytes": frozen_bytes,
        "fsdp_root_params": root,
        "fsdp_largest_block_params": largest,
        "activations": {"no_ckpt": acts[False], "ckpt": acts[True]},
        "plans": plans,
    }


# ----------------------------------------------------------------------------------------------- CLI
def gib(n: int | float) -> str:
    return f"{n / GIB:.2f}"


def print_memory(model: nn.Module, w: dict[str, Any], mem: dict[str, Any]) -> None:
    width = max(len(k) for k in w["modules"]) + 2
    print()
    print("Weights, GiB")
    print(f"{'module':<{width}}{'stored as':>20}{'stored':>10}{'float32':>10}{'bf16':>10}")
    for k, r in w["modules"].items():
        dt = "+".join(sorted(r["stored"])) or "-"
        print(
            f"{k:<{width}}{dt:>20}{gib(r['stored_bytes']):>10}{gib(r['float32_bytes']):>10}{gib(r['bf16_bytes']):>10}"
        )
    print(
        f"{'total':<{width}}{'':>20}{gib(w['stored_bytes']):>10}{gib(w['float32_bytes']):>10}{gib(w['bf16_bytes']):>10}"
    )
    for dt, b in sorted(w["stored_bytes_per_dtype"].items()):
        print(f"  stored in {dt}: {gib(b)} GiB ({b:,} bytes)")
    print()
    print(
        f"Training memory per GPU, GiB (estimate; batch {mem['batch_per_gpu']} per GPU, FSDP over {mem['gpus']} GPUs, "
        f"{mem['text_tokens']} prompt + {mem['cot_tokens']} CoT tokens; formulas: the docstring of w2vla_core/summary.py "
        "and docs/scale.md)"
    )
    names = list(mem["plans"])
    terms: list[str] = []
    for p in mem["plans"].values():
        terms.extend(t for t in p["state"] if t not in terms)
    tw = max(len(t) for t in [*terms, "activations", "  of which cot logits"]) + 2
    print(f"{'':<{tw}}" + "".join(f"{n:>12}" for n in names))
    for t in terms:
        cells = [gib(p["state"][t]) if t in p["state"] else "-" for p in mem["plans"].values()]
        print(f"{t:<{tw}}" + "".join(f"{c:>12}" for c in cells))
    print(f"{'activations':<{tw}}" + "".join(f"{gib(p['activation_bytes']):>12}" for p in mem["plans"].values()))
    print(f"{'total':<{tw}}" + "".join(f"{gib(p['total_bytes']):>12}" for p in mem["plans"].values()))
    print()
    print("Activations per GPU by stack, GiB")
    acts = mem["activations"]
    aw = max(len(k) for k in acts["no_ckpt"]) + 2
    print(f"{'':<{aw}}{'no ckpt':>10}{'ckpt':>10}")
    for k in acts["no_ckpt"]:
        print(f"{k:<{aw}}{gib(acts['no_ckpt'][k]):>10}{gib(acts['ckpt'][k]):>10}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="w2vla-4b", help="model preset to count (tiny, w2vla-4b)")
    ap.add_argument("--memory", action="store_true", help="also weight bytes per dtype and the per-GPU memory plan")
    ap.add_argument("--batch", type=int, default=8, help="samples per GPU of the memory plan (default 8)")
    ap.add_argument("--gpus", type=int, default=8, help="GPUs FSDP shards over (default 8)")
    ap.add_argument("--text-tokens", type=int, default=80, help="prompt + chat template + instruction tokens (80)")
    ap.add_argument("--cot-tokens", type=int, default=96, help="CoT answer tokens per sample (96)")
    args = ap.parse_args(argv)
    for name in ("batch", "gpus"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: expected >= 1, got {getattr(args, name)}")
    for name in ("text_tokens", "cot_tokens"):
        if getattr(args, name) < 0:
            ap.error(f"--{name.replace('_', '-')}: expected >= 0, got {getattr(args, name)}")
    logging.basicConfig(level=logging.WARNING, force=True)
    model = build_meta(args.preset)
    s = summarize(args.preset, model)
    width = max(len(k) for k in s["modules"]) + 2
    print(f"{'module':<{width}}{'params':>16}{'share':>9}")
    for k, v in s["modules"].items():
        print(f"{k:<{width}}{v:>16,}{v / s['total_params']:>9.2%}")
    print(f"{'total':<{width}}{s['total_params']:>16,}")
    print(f"{'trainable':<{width}}{s['trainable_params']:>16,}")
    if args.memory:
        w = weight_table(model)
        mem = memory_plan(
            model, batch=args.batch, gpus=args.gpus, text_tokens=args.text_tokens, cot_tokens=args.cot_tokens
        )
        print_memory(model, w, mem)
        s["weights"] = w
        s["memory"] = mem
    print(json.dumps(s))


if __name__ == "__main__":
    main()
