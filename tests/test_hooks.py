"""Named activations (eva_lab.model.hooks): capture by name or glob, the naming scheme, clean removal."""

from __future__ import annotations

import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.eva import Eva
from eva_lab.model.hooks import HookPoint, capture, hook_point_names, run_with_cache

CONFIG = preset("tiny")
L_WM, L_PI, L_R = CONFIG.world_model.depth, CONFIG.policy.depth, CONFIG.refiner.depth
B, TEXT_LEN = 2, 5


@pytest.fixture(scope="module")
def eva() -> Eva:
    torch.manual_seed(0)
    return Eva(CONFIG).eval()


def _inputs():
    g = torch.Generator().manual_seed(1)
    features = torch.randn(B, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim, generator=g)
    text = torch.randn(B, TEXT_LEN, CONFIG.text.dim, generator=g)
    text_mask = torch.tensor([[True] * TEXT_LEN, [True, True, True, False, False]])
    return features, text, text_mask


def _act(eva: Eva, steps: int = 2):
    features, text, text_mask = _inputs()
    return eva.act(features, text, text_mask, steps=steps, generator=torch.Generator().manual_seed(2))


def _no_hooks_left(model: torch.nn.Module) -> bool:
    return all(not m._forward_hooks and not m._forward_pre_hooks for m in model.modules())


def test_block_outputs_follow_the_documented_scheme(eva):
    names = set(hook_point_names(eva))
    expected = set()
    for layer in range(L_WM):
        branches = ("future",) if layer == L_WM - 1 else ("current", "action", "future")
        expected |= {f"world_model.blocks.{layer}.out.{b}" for b in branches} | {
            f"world_model.blocks.{layer}.attn_weights"
        }
    expected |= {"world_model.current_out", "world_model.future_out"}
    for layer in range(L_PI):
        expected |= {f"policy.blocks.{layer}.out"} | {
            f"policy.blocks.{layer}.{a}.attn_weights" for a in ("self_attn", "vision_attn", "text_attn")
        }
    for layer in range(L_R):
        branches = ("proposal",) if layer == L_R - 1 else ("current", "future", "proposal")
        expected |= {f"refiner.blocks.{layer}.out.{b}" for b in branches} | {f"refiner.blocks.{layer}.attn_weights"}
    assert names == expected
    # Last blocks update only the groups something reads: nothing reads A^L, C^{L_r} or F^{L_r}.
    assert not {f"world_model.blocks.{L_WM - 1}.out.{b}" for b in ("current", "action")} & names


def test_capture_by_exact_name(eva):
    name = "world_model.blocks.0.out.current"
    with capture(eva, [name]) as cache:
        _act(eva)
    assert list(cache) == [name]
    (tensor,) = cache[name]
    assert tensor.shape == (B, CONFIG.vision.num_tokens, CONFIG.world_model.dim)
    assert not tensor.requires_grad


def test_capture_by_glob(eva):
    with capture(eva, ["world_model.blocks.*.out.future", "refiner.blocks.*.out.proposal"]) as cache:
        _act(eva)
    assert sorted(cache) == sorted(
        [f"world_model.blocks.{layer}.out.future" for layer in range(L_WM)]
        + [f"refiner.blocks.{layer}.out.proposal" for layer in range(L_R)]
    )


def test_capture_everything_records_all_block_outputs_but_no_attention(eva):
    with capture(eva) as cache:
        _act(eva)
    expected = [n for n in hook_point_names(eva) if not n.endswith("attn_weights")]
    assert sorted(cache) == sorted(expected)


def test_policy_block_fires_once_per_euler_step(eva):
    with capture(eva, ["policy.blocks.0.out"]) as cache:
        _act(eva, steps=3)
    assert len(cache["policy.blocks.0.out"]) == 3


def test_attention_weights_only_when_requested(eva):
    with capture(eva, ["world_model.blocks.*"]) as cache:
        seen_active = [m.active for n, m in eva.named_modules() if n.endswith("attn_weights")]
        _act(eva)
    assert not any(n.endswith("attn_weights") for n in cache)
    assert not any(seen_active)  # the fused kernel ran: nobody listened to the probabilities

    with capture(eva, ["world_model.blocks.0.attn_weights"]) as cache:
        _act(eva)
    assert list(cache) == ["world_model.blocks.0.attn_weights"]

    with capture(eva, ["world_model.blocks.*"], attention=True) as cache:
        _act(eva)
    assert {f"world_model.blocks.{layer}.attn_weights" for layer in range(L_WM)} <= set(cache)
    weights = cache["world_model.blocks.0.attn_weights"][0]
    assert torch.allclose(weights.sum(-1), torch.ones(weights.shape[:-1]), atol=1e-5)


def test_hooks_are_removed_afterwards_even_on_error(eva):
    with capture(eva, attention=True):
        _act(eva)
    assert _no_hooks_left(eva)
    with pytest.raises(RuntimeError, match="boom"):
        with capture(eva, attention=True):
            raise RuntimeError("boom")
    assert _no_hooks_left(eva)
    assert not any(m.active for m in eva.modules() if isinstance(m, HookPoint))


def test_unknown_name_lists_the_available_names(eva):
    with pytest.raises(ValueError, match="no activation named 'world_model.blocks.0.out.proposal'") as err:
        with capture(eva, ["world_model.blocks.0.out.proposal"]):
            pass
    message = str(err.value)
    for pattern in (
        "world_model.blocks.*.out.current",
        "policy.blocks.*.out",
        "refiner.blocks.*.attn_weights",
        "world_model.current_out",
    ):
        assert pattern in message
    assert _no_hooks_left(eva)


def test_current_output_of_the_second_last_block_is_c_t(eva):
    """c_t = C^{L-1}: the current tokens the last block's future queries read (world_model.py)."""
    last = f"world_model.blocks.{L_WM - 2}.out.current"
    decision, cache = run_with_cache(
        eva, lambda: _act(eva), [last, "world_model.current_out", "world_model.future_out"]
    )
    assert torch.equal(cache[last][0], decision.c_t)
    assert torch.equal(cache["world_model.current_out"][0], decision.c_t)
    assert torch.equal(cache["world_model.future_out"][0], decision.proposal_future)

    features, _, _ = _inputs()
    with torch.no_grad(), capture(eva.world_model, [f"blocks.{L_WM - 2}.out.current"]) as bare:
        _, c_t = eva.world_model(features, eva.world_model.dummy_actions(B))
    assert torch.equal(bare[f"blocks.{L_WM - 2}.out.current"][0], c_t)
