"""Flow policy pi_phi (paper Sec. 3.4): schedule, cached conditioning, sampling, loss, checks."""

from __future__ import annotations

import math

import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.hooks import capture, hook_point_names
from eva_lab.model.policy import FlowPolicy, flow_schedule, schedule_shift

CFG = preset("tiny")
B, N, H, DA = 3, CFG.vision.num_tokens, CFG.action.horizon, CFG.action.dim
D_WM, D_T, L = CFG.world_model.dim, CFG.text.dim, 7


@pytest.fixture(scope="module")
def policy() -> FlowPolicy:
    torch.manual_seed(0)
    return FlowPolicy(CFG)


def inputs(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    c_t = torch.randn(B, N, D_WM, generator=g)
    text = torch.randn(B, L, D_T, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, 3:] = False
    mask[1, 5:] = False
    mask[:, 6] = False  # padding in every row: trimmed from the context
    noise = torch.randn(B, H, DA, generator=g)
    return c_t, text, mask, noise


# -- schedule ---------------------------------------------------------------------------
@pytest.mark.parametrize("steps", [1, 3, 5, 10])
@pytest.mark.parametrize("shift", [0.5, 1.0, math.sqrt(2.0), 3.7])
def test_schedule_endpoints_exact_and_strictly_decreasing(steps, shift):
    tau = flow_schedule(steps, shift)
    assert tau.shape == (steps + 1,)
    assert tau[0].item() == 1.0 and tau[-1].item() == 0.0
    assert bool((tau[1:] < tau[:-1]).all())


def test_schedule_shift_one_is_uniform_and_larger_shift_moves_toward_one():
    assert torch.equal(flow_schedule(5, 1.0), torch.linspace(1.0, 0.0, 6, dtype=torch.float64).float())
    uniform, shifted = flow_schedule(5, 1.0), flow_schedule(5, 2.0)
    assert bool((shifted[1:-1] > uniform[1:-1]).all())
    assert torch.equal(flow_schedule(0, 2.0), torch.tensor([1.0]))


def test_schedule_shift_from_config():
    assert schedule_shift(CFG) == 1.0  # tiny: H*d_a = 32 = reference
    small = preset("small")
    assert schedule_shift(small) == pytest.approx(math.sqrt(16 * 4 / 32))


@pytest.mark.parametrize(
    "steps,shift,match", [(-1, 1.0, "steps"), (2.5, 1.0, "steps"), (3, 0.0, "shift"), (3, float("nan"), "shift")]
)
def test_schedule_rejects_bad_arguments(steps, shift, match):
    with pytest.raises(ValueError, match=match):
        flow_schedule(steps, shift)


# -- velocity and cached conditioning ---------------------------------------------------
def test_velocity_shape_and_cached_kv_equals_recompute(policy):
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        context = policy.condition(c_t, text, mask)
        for tau in (0.0, 0.37, torch.tensor([0.1, 0.5, 0.9])):
            cached = policy.velocity(noise, tau, context)
            naive = policy.velocity_naive(noise, tau, c_t, text, mask)
            assert cached.shape == (B, H, DA)
            assert (cached - naive).abs().max().item() <= 1e-6
    assert len(context.vision_kv) == len(context.text_kv) == CFG.policy.depth
    assert context.text.shape[1] == L - 1  # the all-padding column is dropped


def test_padded_text_tokens_do_not_matter(policy):
    c_t, text, mask, noise = inputs()
    garbage = text.clone()
    garbage[~mask] = 1e3 * torch.randn(int((~mask).sum()), D_T)
    with torch.no_grad():
        a = policy.velocity_naive(noise, 0.5, c_t, text, mask)
        b = policy.velocity_naive(noise, 0.5, c_t, garbage, mask)
        # a batch-1 instruction with its padding cut off gives the same velocity unmasked
        row = policy.velocity_naive(noise[:1], 0.5, c_t[:1], text[:1, :3], mask[:1, :3])
    assert torch.equal(a, b)
    assert (a[:1] - row).abs().max().item() <= 1e-6


def test_velocity_depends_on_both_conditioning_sequences(policy):
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        base = policy.velocity_naive(noise, 0.5, c_t, text, mask)
        assert not torch.allclose(base, policy.velocity_naive(noise, 0.5, c_t + 1.0, text, mask))
        assert not torch.allclose(base, policy.velocity_naive(noise, 0.5, c_t, text.flip(0), mask))
        assert not torch.allclose(base, policy.velocity_naive(noise, 0.9, c_t, text, mask))


# -- sampling ---------------------------------------------------------------------------
@pytest.mark.parametrize("steps", [1, 3, 5])
def test_sample_with_cached_context_equals_naive_sampler(policy, steps):
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        fast = policy.sample(policy.condition(c_t, text, mask), steps, noise)
        naive = policy.sample_naive(c_t, text, mask, steps, noise)
    assert fast.shape == (B, H, DA)
    assert (fast - naive).abs().max().item() <= 1e-6
    assert not torch.allclose(fast, noise)


def test_sample_one_step_is_one_euler_step(policy):
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        context = policy.condition(c_t, text, mask)
        expected = noise - policy.velocity(noise, 1.0, context)  # tau: 1 -> 0
        assert (policy.sample(context, 1, noise) - expected).abs().max().item() <= 1e-6


def test_zero_steps_returns_the_initial_noise_exactly(policy):
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        context = policy.condition(c_t, text, mask)
        assert torch.equal(policy.sample(context, 0, noise), noise)
        assert torch.equal(policy.sample_naive(c_t, text, mask, 0, noise), noise)
        drawn = policy.sample(context, 0, generator=torch.Generator().manual_seed(7))
    assert torch.equal(drawn, torch.randn(B, H, DA, generator=torch.Generator().manual_seed(7)))


def test_negative_steps_raise(policy):
    c_t, text, mask, noise = inputs()
    context = policy.condition(c_t, text, mask)
    with pytest.raises(ValueError, match="steps"):
        policy.sample(context, -1, noise)
    with pytest.raises(ValueError, match="steps"):
        policy.sample_naive(c_t, text, mask, -1, noise)


def test_sampling_with_a_generator_is_reproducible(policy):
    c_t, text, mask, _ = inputs()
    context = policy.condition(c_t, text, mask)
    with torch.no_grad():
        a = policy.sample(context, 2, generator=torch.Generator().manual_seed(3))
        b = policy.sample(context, 2, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


# -- training objective -----------------------------------------------------------------
def test_loss_is_the_flow_matching_mse(policy):
    c_t, text, mask, actions = inputs()
    loss = policy.loss(actions, c_t, text, mask, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    tau = torch.sigmoid(torch.randn(B, generator=g))
    eps = torch.randn(B, H, DA, generator=g)
    x_tau = (1 - tau[:, None, None]) * actions + tau[:, None, None] * eps
    expected = (policy.velocity_naive(x_tau, tau, c_t, text, mask) - (eps - actions)).pow(2).mean()
    assert loss.shape == ()
    assert (loss - expected).abs().item() <= 1e-6


def test_every_parameter_gets_gradient(policy):
    torch.manual_seed(0)
    fresh = FlowPolicy(CFG)
    c_t, text, mask, actions = inputs()
    fresh.loss(actions, c_t, text, mask, generator=torch.Generator().manual_seed(0)).backward()
    missing = [name for name, p in fresh.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []


# -- named activations ------------------------------------------------------------------
def test_hook_points_and_attention_weights(policy):
    names = hook_point_names(policy)
    for layer in range(CFG.policy.depth):
        assert f"blocks.{layer}.out" in names
        for attn in ("self_attn", "vision_attn", "text_attn"):
            assert f"blocks.{layer}.{attn}.attn_weights" in names
    c_t, text, mask, noise = inputs()
    with torch.no_grad():
        context = policy.condition(c_t, text, mask)
        plain = policy.sample(context, 3, noise)
        with capture(policy, ["blocks.0.out", "blocks.*.text_attn.attn_weights"]) as cache:
            hooked = policy.sample(context, 3, noise)
    assert len(cache["blocks.0.out"]) == 3  # once per Euler step
    weights = cache["blocks.1.text_attn.attn_weights"][0]
    assert weights.shape == (B, CFG.policy.heads, H, L - 1)
    assert torch.allclose(weights.sum(-1), torch.ones(()), atol=1e-6)
    assert bool((weights[0, :, :, 3:] == 0).all()) and bool((weights[1, :, :, 5:] == 0).all())
    assert (plain - hooked).abs().max().item() <= 1e-5


# -- input checks -----------------------------------------------------------------------
def _bad_conditioning():
    c_t, text, mask, _ = inputs()
    nan_c = c_t.clone()
    nan_c[0, 0, 0] = float("nan")
    empty_row = mask.clone()
    empty_row[2] = False
    return [
        ("c_t", (c_t[..., :-1], text, mask)),
        ("c_t", (c_t[:, :-1], text, mask)),
        ("c_t", (c_t[0], text, mask)),
        ("c_t", (nan_c, text, mask)),
        ("c_t", (c_t[:0], text[:0], mask[:0])),
        ("text", (c_t, text[..., :-1], mask)),
        ("c_t has dtype torch.float64; expected torch.float32", (c_t.double(), text, mask)),
        ("text has dtype torch.float64; expected torch.float32", (c_t, text.double(), mask)),
        ("text has dtype torch.int64", (c_t, text.long(), mask)),
        ("text_mask", (c_t, text, mask[:, :-1])),
        ("text_mask", (c_t, text, mask.float())),
        ("text_mask", (c_t, text, empty_row)),
        ("batch sizes differ", (c_t[:2], text, mask)),
    ]


@pytest.mark.parametrize("match,args", _bad_conditioning())
def test_bad_conditioning_raises(policy, match, args):
    with pytest.raises(ValueError, match=match):
        policy.condition(*args)


def test_bad_actions_and_times_raise(policy):
    c_t, text, mask, noise = inputs()
    context = policy.condition(c_t, text, mask)
    with pytest.raises(ValueError, match=r"x has shape .*dimension 2 should be 4"):
        policy.velocity(noise[..., :3], 0.5, context)
    with pytest.raises(ValueError, match="x has shape"):
        policy.velocity(noise[:2], 0.5, context)
    with pytest.raises(ValueError, match="tau"):
        policy.velocity(noise, 1.5, context)
    with pytest.raises(ValueError, match="tau"):
        policy.velocity(noise, torch.zeros(2), context)
    with pytest.raises(ValueError, match="noise"):
        policy.sample(context, 2, noise[:, :-1])
    with pytest.raises(ValueError, match="noise has dtype torch.float64; expected torch.float32"):
        policy.sample(context, 2, noise.double())
    with pytest.raises(ValueError, match="actions has dtype torch.float64"):
        policy.loss(noise.double(), c_t, text, mask)
    with pytest.raises(ValueError, match="actions"):
        policy.loss(noise[..., :2], c_t, text, mask)
    inf_actions = noise.clone()
    inf_actions[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="actions contains 1 NaN/inf"):
        policy.loss(inf_actions, c_t, text, mask)
