"""Tests of the DiT flow-matching action head (``w2vla_core.action_head``): parameter counts, block layout,
mask semantics, the tau sampler, a small flow-matching fit, gradients, determinism and input validation."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from w2vla_core.action_head.dit import CrossAttentionDiT, timestep_sinusoid
from w2vla_core.action_head.flow_head import FlowMatchingActionHead, bucket_sinusoid, sample_beta
from w2vla_core.config import ActionHeadConfig, get_config

torch.set_num_threads(2)

CTX = 16  # context width used by the small tests


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def tiny_cfg(**kw) -> ActionHeadConfig:
    return dataclasses.replace(get_config("tiny").action_head, **kw)


def make_context(b: int, n_ctx: int = 6, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n_ctx, CTX, generator=g), torch.ones(b, n_ctx, dtype=torch.bool)


# ---------------------------------------------------------------------------------------------- counts


def test_dit_b_parameter_count_meta() -> None:
    cfg = ActionHeadConfig()  # DiT-B: 16 blocks, 768 wide, 12 heads, output 1024
    with torch.device("meta"):
        dit = CrossAttentionDiT(cfg, cross_attention_dim=2560)
    assert count_parameters(dit) == 157_032_448
    assert count_parameters(dit.transformer_blocks[0]) == 11_018_496  # cross block
    assert count_parameters(dit.transformer_blocks[1]) == 8_265_984  # self block


def test_head_extras_parameter_count_meta() -> None:
    # Hand count (A = S = 7, D = 768, hidden 1024): action encoder 6,144 + 1,180,416 + 590,592 = 1,777,152;
    # state encoder 8,192 + 787,200 = 795,392; decoder 1,049,600 + 7,175 = 1,056,775; future tokens 24,576;
    # position table 786,432. Total 4,440,327 (3,644,935 without the state encoder).
    with torch.device("meta"):
        head = FlowMatchingActionHead(dataclasses.replace(ActionHeadConfig(), state_dim=7), context_dim=2560)
        head_ns = FlowMatchingActionHead(ActionHeadConfig(), context_dim=2560)
    assert count_parameters(head.model) == 157_032_448
    assert count_parameters(head) - count_parameters(head.model) == 4_440_327
    assert count_parameters(head_ns) - count_parameters(head_ns.model) == 3_644_935
    with torch.device("meta"):
        bi = FlowMatchingActionHead(
            dataclasses.replace(ActionHeadConfig(), action_dim=14, state_dim=14, action_horizon=16), context_dim=2560
        )
    assert count_parameters(bi) - count_parameters(bi.model) == 4_460_046


def test_block_layout_even_cross_odd_self() -> None:
    cfg = ActionHeadConfig()
    with torch.device("meta"):
        dit = CrossAttentionDiT(cfg, cross_attention_dim=2560)
    assert len(dit.transformer_blocks) == 16
    for i, block in enumerate(dit.transformer_blocks):
        k_in, v_in = block.attn1.to_k.in_features, block.attn1.to_v.in_features
        if i % 2 == 0:
            assert block.is_cross and k_in == v_in == 2560
        else:
            assert not block.is_cross and k_in == v_in == 768
        assert block.attn1.num_heads == 12 and block.attn1.head_dim == 64
        assert block.attn1.to_q.bias is not None and block.ff.net[0].proj.out_features == 3072
    assert dit.proj_out_2.out_features == 1024


def test_state_dict_names_follow_starvla() -> None:
    with torch.device("meta"):
        head = FlowMatchingActionHead(tiny_cfg(), context_dim=CTX)
    keys = set(head.state_dict())
    for k in (
        "action_encoder.layer1.weight",
        "action_encoder.layer3.bias",
        "state_encoder.layer2.weight",
        "action_decoder.layer1.weight",
        "future_tokens.weight",
        "position_embedding.weight",
        "model.timestep_encoder.timestep_embedder.linear_1.weight",
        "model.transformer_blocks.0.norm1.linear.weight",
        "model.transformer_blocks.0.attn1.to_k.weight",
        "model.transformer_blocks.1.attn1.to_out.0.bias",
        "model.transformer_blocks.0.ff.net.0.proj.weight",
        "model.transformer_blocks.0.ff.net.2.weight",
        "model.proj_out_1.weight",
        "model.proj_out_2.bias",
    ):
        assert k in keys, k


def test_sinusoids_match_reference_formulas() -> None:
    t = torch.tensor([0, 1, 250])
    emb = timestep_sinusoid(t, dim=4)  # freqs exp(-ln(1e4) * j / (2 - 1)) = [1, 1e-4]; order [cos, sin]
    f = torch.tensor([1.0, 1e-4])
    ref = torch.cat([torch.cos(t[:, None] * f), torch.sin(t[:, None] * f)], dim=-1)
    torch.testing.assert_close(emb, ref)
    enc = bucket_sinusoid(t, dim=4)  # freqs exp(-ln(1e4) * j / 2) = [1, 1e-2]; order [sin, cos]
    f = torch.tensor([1.0, 1e-2])
    ref = torch.cat([torch.sin(t[:, None] * f), torch.cos(t[:, None] * f)], dim=-1)
    torch.testing.assert_close(enc, ref)
    assert timestep_sinusoid(t).shape == (3, 256)


# ------------------------------------------------------------------------------------------------ masks


def test_mask_equals_dropping_tokens() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    dit = CrossAttentionDiT(cfg, CTX).eval()
    b, n, n_ctx = 3, 7, 6
    hidden = torch.randn(b, n, cfg.width)
    ctx = torch.randn(b, n_ctx, CTX)
    keep = [[0, 2, 5], [0, 1, 2, 3, 4, 5], [4]]
    mask = torch.zeros(b, n_ctx, dtype=torch.bool)
    for i, idx in enumerate(keep):
        mask[i, idx] = True
    k = torch.tensor([0, 500, 999])
    with torch.no_grad():
        out = dit(hidden, ctx, mask, k)
        # Changing the context at masked positions does not change the output.
        ctx2 = torch.where(mask[..., None], ctx, 1e3 * torch.randn_like(ctx))
        torch.testing.assert_close(dit(hidden, ctx2, mask, k), out, rtol=0, atol=1e-5)
        # Equivalent to deleting the masked tokens.
        for i, idx in enumerate(keep):
            ref = dit(hidden[i : i + 1], ctx[i : i + 1, idx], None, k[i : i + 1])
            torch.testing.assert_close(out[i : i + 1], ref, rtol=1e-5, atol=1e-5)


def test_all_masked_row_is_finite_and_context_independent() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    dit = CrossAttentionDiT(cfg, CTX).eval()
    hidden = torch.randn(2, 5, cfg.width)
    ctx = torch.randn(2, 4, CTX)
    mask = torch.tensor([[False] * 4, [True, True, False, False]])
    k = torch.tensor([10, 20])
    with torch.no_grad():
        out = dit(hidden, ctx, mask, k)
        out2 = dit(hidden, torch.randn_like(ctx) * 100, mask, k)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0], out2[0])


def test_head_velocity_ignores_masked_context() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX).eval()
    ctx, mask = make_context(2, 6)
    mask[:, 3:] = False
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    with torch.no_grad():
        v1 = head.velocity(x, 250, ctx, mask)
        ctx2 = ctx.clone()
        ctx2[:, 3:] = 50.0
        v2 = head.velocity(x, 250, ctx2, mask)
        v3 = head.velocity(x, 250, ctx[:, :3], None)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-5)
    torch.testing.assert_close(v1, v3, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------- time


def test_tau_sampler_mean_range_and_seed() -> None:
    head = FlowMatchingActionHead(tiny_cfg(), CTX)
    tau = head.sample_tau(200_000, generator=torch.Generator().manual_seed(0))
    assert tau.shape == (200_000,) and tau.dtype == torch.float32
    assert tau.min() >= 0.0 and tau.max() <= 1.0
    # E[tau] = 1 - E[u] / s = 1 - 0.6 / 0.999 = 0.3994 for u ~ Beta(1.5, 1).
    assert abs(tau.mean().item() - (1 - 0.6 / 0.999)) < 0.01
    a = head.sample_tau(1000, generator=torch.Generator().manual_seed(7))
    b = head.sample_tau(1000, generator=torch.Generator().manual_seed(7))
    c = head.sample_tau(1000, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("alpha,beta", [(2.0, 3.0), (0.5, 0.5), (1.0, 2.5), (1.5, 1.0)])
def test_beta_sampler_general_case_moments(alpha: float, beta: float) -> None:
    u = sample_beta(alpha, beta, 200_000, generator=torch.Generator().manual_seed(1))
    mean = alpha / (alpha + beta)
    var = alpha * beta / ((alpha + beta) ** 2 * (alpha + beta + 1))
    assert u.min() >= 0 and u.max() <= 1
    assert abs(u.mean().item() - mean) < 0.005
    assert abs(u.var().item() - var) < 0.05 * var
    # Beta CDF at the mean vs torch.distributions (which cannot take a generator) through a large sample.
    ref = torch.distributions.Beta(alpha, beta).sample((200_000,))
    assert abs((u < mean).double().mean().item() - (ref < mean).double().mean().item()) < 0.01


def test_bucket() -> None:
    head = FlowMatchingActionHead(tiny_cfg(), CTX)
    k = head.bucket(torch.tensor([0.0, 0.0004, 0.25, 0.5, 0.9999, 1.0]))
    assert k.dtype == torch.long
    assert k.tolist() == [0, 0, 250, 500, 999, 999]


# ---------------------------------------------------------------------------------------- flow matching


def test_flow_matching_fits_context_selected_modes() -> None:
    """Two target chunks selected by a context bit, plus N(0, 0.05^2) noise; the 4-step sampler recovers them."""
    torch.manual_seed(0)
    cfg = tiny_cfg(
        num_layers=2,
        width=32,
        num_heads=2,
        output_dim=32,
        hidden_size=64,
        num_future_tokens=2,
        max_seq_len=8,
        action_dim=2,
        action_horizon=4,
        state_dim=0,
        repeated_diffusion_steps=2,
    )
    head = FlowMatchingActionHead(cfg, CTX)
    sigma = 0.05
    steps = torch.linspace(0, 1, cfg.action_horizon)
    modes = torch.stack([torch.stack([steps, -steps], -1), torch.stack([1 - steps, 0.5 * steps + 0.2], -1)])  # (2,H,A)
    codes = torch.zeros(2, 2, CTX)
    codes[0, :, 0] = 1.0
    codes[1, :, 1] = 1.0
    codes[:, 1, 2] = 1.0  # a second, constant token

    def batch(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        bit = torch.randint(0, 2, (n,), generator=g)
        acts = modes[bit] + sigma * torch.randn(n, cfg.action_horizon, cfg.action_dim, generator=g)
        return codes[bit], acts

    g = torch.Generator().manual_seed(0)
    steps = 400
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    mask = torch.ones(64, 2, dtype=torch.bool)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tensors this small gain nothing from a second thread and stall when a core is busy
    try:
        for _ in range(steps):
            ctx, acts = batch(64, g)
            loss = head.loss(ctx, mask, acts, generator=g)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    finally:
        torch.set_num_threads(threads)
    head.eval()
    n = 256
    gs = torch.Generator().manual_seed(123)
    for bit in (0, 1):
        ctx = codes[bit].expand(n, -1, -1)
        samples = head.sample(ctx, torch.ones(n, 2, dtype=torch.bool), generator=gs)  # (n, H, A)
        assert samples.shape == (n, cfg.action_horizon, cfg.action_dim)
        mean_err = (samples.mean(0) - modes[bit]).abs().max().item()
        assert mean_err < 0.6 * sigma, mean_err  # measured ~0.016
        d_own = (samples - modes[bit]).flatten(1).norm(dim=1)
        d_other = (samples - modes[1 - bit]).flatten(1).norm(dim=1)
        assert (d_own < d_other).float().mean().item() > 0.99
        assert samples.std(0).mean().item() < 4 * sigma


# ----------------------------------------------------------------------------------- loss / grad / seeds


def test_loss_repeated_backprops_into_all_parameters() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg(repeated_diffusion_steps=3)
    head = FlowMatchingActionHead(cfg, CTX)
    ctx, mask = make_context(2)
    acts = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    state = torch.randn(2, cfg.state_dim)
    loss = head.loss(ctx, mask, acts, state=state, generator=torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # (B, 1, S) state is accepted too and gives the same loss.
    loss2 = head.loss(ctx, mask, acts, state=state[:, None], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(loss2, loss.detach())


def test_velocity_is_differentiable_wrt_x() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX).eval()
    ctx, mask = make_context(2)
    x = torch.randn(2, cfg.action_horizon, cfg.action_dim, requires_grad=True)
    head.velocity(x, torch.tensor([0, 500]), ctx, mask).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def _eval_head_and_inputs(b: int):
    """A seeded tiny head in eval mode, its config, and a context, mask and state for `b` samples."""
    torch.manual_seed(0)
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX).eval()
    ctx, mask = make_context(b)
    return head, cfg, ctx, mask, torch.randn(b, cfg.state_dim)


def test_seeded_sample_is_deterministic() -> None:
    head, cfg, ctx, mask, state = _eval_head_and_inputs(3)
    a = head.sample(ctx, mask, state=state, generator=torch.Generator().manual_seed(5))
    b = head.sample(ctx, mask, state=state, generator=torch.Generator().manual_seed(5))
    c = head.sample(ctx, mask, state=state, generator=torch.Generator().manual_seed(6))
    assert a.shape == (3, cfg.action_horizon, cfg.action_dim) and not a.requires_grad
    assert torch.equal(a, b) and not torch.equal(a, c)
    noise = torch.randn(3, cfg.action_horizon, cfg.action_dim)
    d = head.sample(ctx, mask, state=state, noise=noise, num_steps=2)
    e = head.sample(ctx, mask, state=state, noise=noise, num_steps=2)
    assert torch.equal(d, e)
    # One Euler step from the noise with bucket 0.
    with torch.no_grad():
        one = noise + head.velocity(noise, 0, ctx, mask, state)
    torch.testing.assert_close(head.sample(ctx, mask, state=state, noise=noise, num_steps=1), one)
    assert head.sample(ctx, mask, noise=noise, enable_grad=True).requires_grad


def test_inference_noise_scale_scales_the_starting_chunk() -> None:
    head, cfg, ctx, mask, state = _eval_head_and_inputs(2)
    g = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
    shape = (2, cfg.action_horizon, cfg.action_dim)
    # 1 (the default, the paper's sampling): a_0 is the generator's N(0, I) draw, bit for bit
    assert cfg.inference_noise_scale == 1.0
    drawn = head.sample(ctx, mask, state=state, generator=g(5))
    assert torch.equal(drawn, head.sample(ctx, mask, state=state, noise=torch.randn(shape, generator=g(5))))
    # 0: every generator gives the flow from the zero chunk
    zero = FlowMatchingActionHead(dataclasses.replace(cfg, inference_noise_scale=0.0), CTX).eval()
    zero.load_state_dict(head.state_dict())
    z5, z6 = (zero.sample(ctx, mask, state=state, generator=g(s)) for s in (5, 6))
    assert torch.equal(z5, z6) and not torch.equal(z5, drawn)
    assert torch.equal(z5, head.sample(ctx, mask, state=state, noise=torch.zeros(shape)))
    # 0.5: half the draw; an explicit `noise` is a_0 as given, whatever the scale
    half = FlowMatchingActionHead(dataclasses.replace(cfg, inference_noise_scale=0.5), CTX).eval()
    half.load_state_dict(head.state_dict())
    h5 = half.sample(ctx, mask, state=state, generator=g(5))
    torch.testing.assert_close(h5, head.sample(ctx, mask, state=state, noise=0.5 * torch.randn(shape, generator=g(5))))
    n = torch.randn(shape, generator=g(7))
    assert torch.equal(half.sample(ctx, mask, state=state, noise=n), head.sample(ctx, mask, state=state, noise=n))
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="action_head.inference_noise_scale"):
            tiny_cfg(inference_noise_scale=bad)


def test_loss_is_seeded() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX)
    ctx, mask = make_context(2)
    acts = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    l1 = head.loss(ctx, mask, acts, generator=torch.Generator().manual_seed(3))
    l2 = head.loss(ctx, mask, acts, generator=torch.Generator().manual_seed(3))
    assert torch.equal(l1, l2)


def test_action_mask_excludes_padded_entries() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX).eval()
    b, h, a = 2, cfg.action_horizon, cfg.action_dim
    ctx, mask = make_context(b)
    acts = torch.randn(b, h, a)

    def loss(m: torch.Tensor | None) -> torch.Tensor:
        with torch.no_grad():
            return head.loss(ctx, mask, acts, generator=torch.Generator().manual_seed(11), action_mask=m)

    full = loss(None)
    torch.testing.assert_close(loss(torch.ones(b, h, a, dtype=torch.bool)), full)
    # Partition the entries: the masked losses are means over their own entries only.
    m1 = torch.zeros(b, h, a, dtype=torch.bool)
    m1[:, : h // 2] = True
    m1[1, :, -1] = True
    m2 = ~m1
    n1, n2 = m1.sum().item(), m2.sum().item()
    l1, l2 = loss(m1), loss(m2)
    torch.testing.assert_close((l1 * n1 + l2 * n2) / (n1 + n2), full)
    assert not torch.isclose(l1, full)
    # A (B, H) mask means whole time steps.
    mh = torch.zeros(b, h, dtype=torch.bool)
    mh[:, : h // 2] = True
    torch.testing.assert_close(loss(mh), loss(mh[:, :, None].expand(b, h, a).clone()))
    # No valid entry: exactly zero, not NaN.
    assert loss(torch.zeros(b, h, dtype=torch.bool)).item() == 0.0


# ------------------------------------------------------------------------------------------- validation


def test_bad_inputs_raise_value_error_naming_argument() -> None:
    cfg = tiny_cfg()
    head = FlowMatchingActionHead(cfg, CTX)
    ctx, mask = make_context(2)
    h, a = cfg.action_horizon, cfg.action_dim
    acts = torch.randn(2, h, a)
    with pytest.raises(ValueError, match="actions"):
        head.loss(ctx, mask, torch.randn(2, h + 1, a))
    with pytest.raises(ValueError, match="actions"):
        head.loss(ctx, mask, torch.randn(3, h, a))
    with pytest.raises(ValueError, match="context"):
        head.loss(torch.randn(2, 6, CTX + 1), mask, acts)
    with pytest.raises(ValueError, match="context_mask"):
        head.loss(ctx, mask[:, :4], acts)
    with pytest.raises(ValueError, match="context_mask"):
        head.loss(ctx, mask.long(), acts)
    with pytest.raises(ValueError, match="state"):
        head.loss(ctx, mask, acts, state=torch.randn(2, cfg.state_dim + 1))
    with pytest.raises(ValueError, match="action_mask"):
        head.loss(ctx, mask, acts, action_mask=torch.ones(2, h + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="x"):
        head.velocity(torch.randn(2, h, a + 1), 0, ctx, mask)
    with pytest.raises(ValueError, match="bucket"):
        head.velocity(acts, cfg.num_timestep_buckets, ctx, mask)
    with pytest.raises(ValueError, match="noise"):
        head.sample(ctx, mask, noise=torch.randn(2, h, a + 1))
    with pytest.raises(ValueError, match="num_steps"):
        head.sample(ctx, mask, num_steps=0)
    no_state = FlowMatchingActionHead(tiny_cfg(state_dim=0), CTX)
    with pytest.raises(ValueError, match="state"):
        no_state.loss(ctx, mask, acts, state=torch.randn(2, 4))
    with pytest.raises(ValueError, match="state"):
        no_state.sample(ctx, mask, state=torch.randn(2, 4))
    dit = head.model
    with pytest.raises(ValueError, match="hidden"):
        dit(torch.randn(2, 5, cfg.width + 1), ctx, mask, torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="timestep_bucket"):
        dit(torch.randn(2, 5, cfg.width), ctx, mask, torch.zeros(2))
