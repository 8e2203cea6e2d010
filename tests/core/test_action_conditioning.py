"""Training-time action conditioning (`action_head.prefix_max_delay`, RTC mode "prefix"): the head takes the first d
actions of a chunk clean, with their own timestep, and is trained only on the rest."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from w2vla_core.action_head import rtc
from w2vla_core.action_head.dit import CrossAttentionDiT
from w2vla_core.action_head.flow_head import FlowMatchingActionHead
from w2vla_core.config import ActionHeadConfig

H, A, C = 8, 4, 12


def _head(prefix_max_delay: int = 0, seed: int = 0, **prefix: float) -> FlowMatchingActionHead:
    torch.manual_seed(seed)
    cfg = ActionHeadConfig(
        num_layers=2,
        width=32,
        num_heads=2,
        dropout=0.0,
        output_dim=32,
        hidden_size=32,
        num_future_tokens=3,
        max_seq_len=16,
        action_dim=A,
        action_horizon=H,
        state_dim=2,
        repeated_diffusion_steps=2,
        prefix_max_delay=prefix_max_delay,
        **prefix,
    )
    return FlowMatchingActionHead(cfg, C).eval()


def _inputs(b: int = 3, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 5, C, generator=g),
        torch.randn(b, 2, generator=g),
        torch.randn(b, H, A, generator=g),
    )


def test_per_token_buckets_that_are_all_equal_give_the_per_sample_dit():
    dit = CrossAttentionDiT(_head().cfg, C).eval()
    g = torch.Generator().manual_seed(0)
    x, ctx = torch.randn(2, 6, 32, generator=g), torch.randn(2, 5, C, generator=g)
    k = torch.tensor([3, 917])
    one = dit(x, ctx, None, k)
    per_token = dit(x, ctx, None, k[:, None].expand(2, 6))
    torch.testing.assert_close(per_token, one, rtol=1e-5, atol=1e-6)
    # a different bucket on one token changes that token's output and, through self-attention, the others'
    k2 = k[:, None].expand(2, 6).clone()
    k2[:, 4] = 999
    out = dit(x, ctx, None, k2)
    assert not torch.allclose(out[:, 4], one[:, 4], atol=1e-4)
    with pytest.raises(ValueError, match="timestep_bucket"):
        dit(x, ctx, None, k[:, None].expand(2, 5))


def test_an_empty_prefix_is_the_plain_velocity_and_a_prefix_changes_it():
    head = _head()
    ctx, state, x = _inputs()
    plain = head.velocity(x, 400, ctx, None, state)
    zero = head.velocity(x, 400, ctx, None, state, prefix_len=torch.zeros(3, dtype=torch.long))
    torch.testing.assert_close(zero, plain, rtol=1e-5, atol=1e-6)
    three = head.velocity(x, 400, ctx, None, state, prefix_len=torch.tensor([3, 3, 3]))
    assert not torch.allclose(three, plain, atol=1e-4)
    for bad in (torch.tensor([0, 9, 0]), torch.tensor([1.0, 1.0, 1.0]), torch.tensor([1, 2])):
        with pytest.raises(ValueError, match="prefix_len"):
            head.velocity(x, 400, ctx, None, state, prefix_len=bad)


def _spy_loss(head, monkeypatch, b=4, seed=5):
    """The loss of ``head`` on ``_inputs(b)``, with what it handed its velocity net (the noised chunk x and the
    prefix lengths) and what that returned; and the targets repeated as the loss repeats them."""
    ctx, state, actions = _inputs(b=b)
    seen = {}
    orig = head.velocity

    def spy(x, bucket, context, mask, st=None, prefix_len=None):
        out = orig(x, bucket, context, mask, st, prefix_len=prefix_len)
        seen.update(
            x=x.detach().clone(),
            prefix_len=None if prefix_len is None else prefix_len.clone(),
            pred=out.detach().clone(),
        )
        return out

    monkeypatch.setattr(head, "velocity", spy)
    loss = head.loss(ctx, None, actions, state=state, generator=torch.Generator().manual_seed(seed))
    return loss, seen, actions.repeat(head.cfg.repeated_diffusion_steps, 1, 1)


def test_training_gives_the_prefix_clean_and_takes_the_loss_on_the_rest_only(monkeypatch):
    head = _head(prefix_max_delay=5)
    loss, seen, target_actions = _spy_loss(head, monkeypatch)
    d = seen["prefix_len"]  # 4 samples x repeated_diffusion_steps = 2
    assert d.shape == (8,) and int(d.min()) >= 0 and int(d.max()) <= 5 and len(set(d.tolist())) > 1
    # the prefix is the ground truth, the rest is noisy
    for i, di in enumerate(d.tolist()):
        assert torch.equal(seen["x"][i, :di], target_actions[i, :di])
        assert not torch.allclose(seen["x"][i, di:], target_actions[i, di:])
    # the loss is the MSE against v = A - eps over the non-prefix entries: recover eps from x on the rest
    tau = head.sample_tau(8, generator=torch.Generator().manual_seed(5))
    t = tau[:, None, None]
    eps = (seen["x"] - t * target_actions) / (1 - t)
    keep = torch.arange(H)[None, :] >= d[:, None]
    sq = ((seen["pred"] - (target_actions - eps)) ** 2)[keep]
    torch.testing.assert_close(loss.detach(), sq.mean(), rtol=1e-4, atol=1e-6)


def test_without_prefix_training_the_loss_is_the_plain_flow_matching_mse(monkeypatch):
    """prefix_max_delay = 0: no prefix reaches the velocity net, every entry of x is noised, and the loss is the
    MSE against v = A - eps over all entries (eps recovered from x with the loss's own tau draws)."""
    head = _head(0)
    loss, seen, target_actions = _spy_loss(head, monkeypatch)
    assert seen["prefix_len"] is None or int(seen["prefix_len"].abs().max()) == 0
    tau = head.sample_tau(8, generator=torch.Generator().manual_seed(5))
    t = tau[:, None, None]
    assert not torch.allclose(seen["x"][:, :1], target_actions[:, :1])  # the first action is noised too
    eps = (seen["x"] - t * target_actions) / (1 - t)
    torch.testing.assert_close(
        loss.detach(), ((seen["pred"] - (target_actions - eps)) ** 2).mean(), rtol=1e-4, atol=1e-6
    )
    ctx, state, actions = _inputs()
    plain = _head(0).loss(ctx, None, actions, state=state, generator=torch.Generator().manual_seed(3))
    conditioned = _head(4).loss(ctx, None, actions, state=state, generator=torch.Generator().manual_seed(3))
    assert not torch.equal(conditioned, plain)


def test_sampling_with_a_prefix_returns_it_unchanged_and_an_empty_one_is_plain_sampling():
    head = _head(prefix_max_delay=5)
    ctx, state, prefix = _inputs()
    noise = torch.randn(3, H, A, generator=torch.Generator().manual_seed(9))
    d = torch.tensor([0, 2, 5])
    out = head.sample_with_prefix(ctx, None, state, prefix, d, noise=noise)
    for i, di in enumerate(d.tolist()):
        assert torch.equal(out[i, :di], prefix[i, :di])
    plain = head.sample(ctx, None, state=state, noise=noise)
    torch.testing.assert_close(out[0], plain[0], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(out[2, 5:], plain[2, 5:], atol=1e-4)  # the rest depends on the prefix


def test_the_prefix_rtc_mode_reads_the_hard_mask_of_the_guide():
    head = _head(prefix_max_delay=5)
    ctx, state, prev = _inputs(b=1)
    noise = torch.randn(1, H, A, generator=torch.Generator().manual_seed(4))
    d, s = 3, 2
    y = rtc.shift_chunk(prev[0], s)
    guide = rtc.Guide("prefix", rtc.prefix_weights(H, d, s, "zeros"), y, 1.0)
    out = rtc.sample_guided(head, ctx, None, state, [guide], num_steps=4, noise=noise)
    direct = head.sample_with_prefix(ctx, None, state, y[None], torch.tensor([d]), num_steps=4, noise=noise)
    assert torch.equal(out, direct)
    assert torch.equal(out[0, :d], prev[0, s : s + d])


def test_a_prefix_as_long_as_the_chunk_is_refused_by_name():
    with pytest.raises(ValueError, match="action_head.prefix_max_delay"):
        dataclasses.replace(_head().cfg, prefix_max_delay=H)


def test_prefix_zero_prob_one_trains_every_chunk_without_a_prefix(monkeypatch):
    loss, seen, _ = _spy_loss(_head(5, prefix_zero_prob=1.0), monkeypatch)
    assert torch.equal(seen["prefix_len"], torch.zeros(8, dtype=torch.long))
    # and the loss is the plain loss of the same weights on the same tau and eps (drawn before the prefix)
    ctx, state, actions = _inputs(b=4)
    plain = _head(0).loss(ctx, None, actions, state=state, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(loss, plain, rtol=1e-5, atol=1e-6)
    # a fraction in between empties some prefixes that U{0..5} alone would have kept
    _, half, _ = _spy_loss(_head(5, prefix_zero_prob=0.5), monkeypatch, b=64)
    zeros = float((half["prefix_len"] == 0).float().mean())
    assert 0.5 < zeros < 0.75, zeros  # 0.5 + 0.5 / 6 expected


def test_prefix_noise_std_gives_an_approximate_prefix_and_leaves_the_rest_alone(monkeypatch):
    _, exact, target = _spy_loss(_head(5), monkeypatch)
    _, noisy, _ = _spy_loss(_head(5, prefix_noise_std=0.3), monkeypatch)
    d = noisy["prefix_len"]
    assert torch.equal(d, exact["prefix_len"])  # the noise is drawn after d
    diffs = []
    for i, di in enumerate(d.tolist()):
        torch.testing.assert_close(noisy["x"][i, di:], exact["x"][i, di:])  # the noised rest: unchanged
        diffs.append(noisy["x"][i, :di] - target[i, :di])
    diff = torch.cat(diffs)
    assert diff.numel() > 20 and 0.15 < float(diff.std()) < 0.45, float(diff.std())


def test_prefix_options_without_a_prefix_are_refused_by_name():
    with pytest.raises(ValueError, match="action_head.prefix_zero_prob"):
        dataclasses.replace(_head().cfg, prefix_zero_prob=0.5)
    with pytest.raises(ValueError, match="action_head.prefix_noise_std"):
        dataclasses.replace(_head().cfg, prefix_noise_std=0.1)
    with pytest.raises(ValueError, match="action_head.prefix_zero_prob"):
        dataclasses.replace(_head(5).cfg, prefix_zero_prob=1.5)
