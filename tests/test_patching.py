"""Writing through hook points (eva_lab.model.hooks.patching): identities that hold bitwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.eva import Eva
from eva_lab.model.hooks import hook_point_names, run_with_cache, run_with_patches

CONFIG = preset("tiny")
B, TEXT_LEN = 2, 5


@pytest.fixture(scope="module")
def eva() -> Eva:
    torch.manual_seed(0)
    return Eva(CONFIG).eval()


def _features(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim, generator=g)


def _act(eva: Eva, features: torch.Tensor):
    g = torch.Generator().manual_seed(1)
    text = torch.randn(B, TEXT_LEN, CONFIG.text.dim, generator=g)
    mask = torch.ones(B, TEXT_LEN, dtype=torch.bool)
    return lambda: eva.act(features, text, mask, steps=3, imagine=True, generator=torch.Generator().manual_seed(2))


def _outputs(decision) -> tuple[torch.Tensor, ...]:
    return decision.c_t, decision.proposal, decision.proposal_future, decision.refined


def _equal(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(_outputs(a), _outputs(b)))


def test_patching_each_hook_with_its_own_value_changes_nothing_bitwise(eva):
    clean, cache = run_with_cache(eva, _act(eva, _features(0)), attention=True)
    assert set(cache) == set(hook_point_names(eva))
    for name, values in cache.items():
        # Attention is materialised in both runs (a patched attn_weights point attends explicitly).
        patched, _ = run_with_cache(
            eva,
            lambda values=values, name=name: run_with_patches(eva, _act(eva, _features(0)), {name: values}),
            attention=True,
        )
        assert _equal(patched, clean), name
    assert _equal(run_with_patches(eva, _act(eva, _features(0)), cache), clean)


def test_patching_everything_from_another_run_gives_its_output(eva):
    a, b = _act(eva, _features(0)), _act(eva, _features(5))
    clean_a = a()
    clean_b, cache_b = run_with_cache(eva, b)
    assert not torch.equal(clean_a.refined, clean_b.refined)
    assert _equal(run_with_patches(eva, a, cache_b), clean_b)


def test_patching_one_branch_moves_only_what_reads_it(eva):
    last = CONFIG.refiner.depth - 1
    a = _act(eva, _features(0))
    clean = a()
    patched = run_with_patches(
        eva, a, {f"refiner.blocks.{last}.out.proposal": torch.zeros(B, CONFIG.action.horizon, CONFIG.refiner.dim)}
    )
    assert torch.equal(patched.proposal, clean.proposal) and torch.equal(patched.proposal_future, clean.proposal_future)
    expected = eva.refiner.head(eva.refiner.norm(torch.zeros(B, CONFIG.action.horizon, CONFIG.refiner.dim)))
    assert torch.allclose(patched.refined, expected)


def test_a_function_patch_sees_the_activation_and_hooks_are_removed(eva):
    a = _act(eva, _features(0))
    clean = a()
    doubled = run_with_patches(eva, a, {"world_model.current_out": lambda x: 2 * x})
    assert torch.equal(doubled.c_t, 2 * clean.c_t)
    assert all(not m._forward_hooks for m in eva.modules())
    assert _equal(a(), clean)


def test_bad_patches_are_refused_with_the_name(eva):
    a = _act(eva, _features(0))
    with pytest.raises(ValueError, match="no activation named 'world_model.nope'"):
        run_with_patches(eva, a, {"world_model.nope": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"world_model.current_out.*shape"):
        run_with_patches(eva, a, {"world_model.current_out": torch.zeros(1)})
    with pytest.raises(ValueError, match="fired 2 times"):
        run_with_patches(eva, a, {"policy.blocks.0.out": [torch.zeros(B, CONFIG.action.horizon, CONFIG.policy.dim)]})
    assert all(not m._forward_hooks for m in eva.modules())


def test_restored_fraction_is_one_for_the_clean_output_and_zero_for_the_corrupted():
    from probes.patching import restored_fraction

    a, b = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    np.testing.assert_allclose(restored_fraction(a, a, b), 1.0)
    np.testing.assert_allclose(restored_fraction(b, a, b), 0.0, atol=1e-12)
    np.testing.assert_allclose(restored_fraction((a + b) / 2, a, b), 0.5)
    assert np.isnan(restored_fraction(a, a, a)).all()


def test_a_sweep_restores_each_output_at_its_last_block_and_nothing_downstream(eva):
    from probes.patching import block_outputs, sweep

    last = f"refiner.blocks.{CONFIG.refiner.depth - 1}.out.proposal"
    names = block_outputs(eva, ("world_model", "policy", "refiner"))
    assert last in names and all(".attn_weights" not in n for n in names)

    def run(seed: int):
        decide = _act(eva, _features(seed))

        def outputs():
            decision = decide()
            return {"refined": decision.refined, "imagined": decision.proposal_future}

        return outputs

    found = sweep(eva, run(0), run(5), names)
    np.testing.assert_allclose(found[last]["refined"], 1.0)
    np.testing.assert_allclose(found[last]["imagined"], 0.0, atol=1e-12)
    imagination = f"world_model.blocks.{CONFIG.world_model.depth - 1}.out.future"
    np.testing.assert_allclose(found[imagination]["imagined"], 1.0)
    assert np.abs(found[imagination]["refined"] - 1.0).min() > 1e-3  # the refiner reads more than the future
