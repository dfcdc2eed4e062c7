"""The branch-visibility mask (paper Sec. 3.3, matrix M) and the multi-branch joint-attention block."""

from __future__ import annotations

import pytest
import torch

from eva_lab.model.attention import (
    WORLD_MODEL_BRANCHES,
    WORLD_MODEL_VISIBILITY,
    MultiBranchBlock,
    branch_visibility_mask,
)
from eva_lab.model.hooks import capture

M = WORLD_MODEL_VISIBILITY


def test_world_model_visibility_is_the_papers_matrix_m():
    assert WORLD_MODEL_BRANCHES == ("current", "action", "future")
    assert [[int(v) for v in row] for row in M] == [[1, 0, 0], [1, 1, 0], [1, 1, 1]]


@pytest.mark.parametrize(
    "sizes, expected",
    [
        (
            (2, 1, 2),
            [
                [1, 1, 0, 0, 0],
                [1, 1, 0, 0, 0],
                [1, 1, 1, 0, 0],
                [1, 1, 1, 1, 1],
                [1, 1, 1, 1, 1],
            ],
        ),
        (
            (1, 2, 1),
            [
                [1, 0, 0, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 1],
            ],
        ),
        (
            (3, 0, 1),
            [
                [1, 1, 1, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 1],
            ],
        ),
    ],
)
def test_mask_matches_hand_written_token_masks(sizes, expected):
    mask = branch_visibility_mask(sizes, M)
    assert mask.dtype == torch.bool
    assert torch.equal(mask, torch.tensor(expected, dtype=torch.bool))


@pytest.mark.parametrize("sizes", [(1, 1, 1), (4, 2, 3), (5, 3, 5), (7, 16, 7)])
def test_every_token_pair_follows_its_branch_pair(sizes):
    mask = branch_visibility_mask(sizes, M)
    total = sum(sizes)
    assert mask.shape == (total, total)
    branch_of = [b for b, size in enumerate(sizes) for _ in range(size)]
    for i in range(total):
        for j in range(total):
            assert bool(mask[i, j]) == M[branch_of[i]][branch_of[j]], (i, j)


def test_all_true_visibility_gives_a_full_mask():
    assert bool(branch_visibility_mask((2, 3), ((True, True), (True, True))).all())


@pytest.mark.parametrize(
    "sizes, visibility",
    [
        ((), ()),
        ((2, -1, 2), M),
        ((2, 1.5, 2), M),
        ((2, 1), M),
        ((2, 1, 2), ((True, False), (True, True))),
        ((2, 1, 2), ((True, False, False), (True, True), (True, True, True))),
    ],
)
def test_bad_sizes_or_visibility_raise(sizes, visibility):
    with pytest.raises(ValueError, match="sizes|visibility"):
        branch_visibility_mask(sizes, visibility)


def _block(context_only=(), dim=16, heads=4, seed=0):
    torch.manual_seed(seed)
    return MultiBranchBlock(WORLD_MODEL_BRANCHES, dim, heads, 2.0, context_only=context_only).eval()


def _inputs(sizes, dim=16, batch=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {name: torch.randn(batch, size, dim, generator=g) for name, size in zip(WORLD_MODEL_BRANCHES, sizes)}


@pytest.mark.parametrize("context_only", [(), ("action",)])
def test_prefix_kv_pass_equals_the_joint_pass(context_only):
    sizes = (5, 3, 5)
    block, xs = _block(context_only), _inputs(sizes)
    mask = branch_visibility_mask(sizes, M)
    joint = block(xs, mask=mask)
    current, kv = block({"current": xs["current"]}, return_kv=True)
    rest = block({"action": xs["action"], "future": xs["future"]}, mask=mask[sizes[0] :], prefix_kv=kv)
    assert (current["current"] - joint["current"]).abs().max() <= 1e-6
    assert (rest["future"] - joint["future"]).abs().max() <= 1e-6
    if context_only:
        assert "action" not in joint and "action" not in rest
    else:
        assert (rest["action"] - joint["action"]).abs().max() <= 1e-6


def test_context_only_branch_exposes_keys_and_values_only():
    block = _block(("action",))
    action = block.branches["action"]
    assert sorted(name for name, _ in action.named_children()) == ["kv", "norm1"]
    assert "action" not in block.out
    sizes = (4, 2, 4)
    xs = _inputs(sizes)
    mask = branch_visibility_mask(sizes, M)
    changed = dict(xs, action=torch.randn_like(xs["action"]))
    # The future branch reads the action tokens' keys/values; the current branch does not.
    assert not torch.allclose(block(xs, mask=mask)["future"], block(changed, mask=mask)["future"])
    assert torch.equal(block(xs, mask=mask)["current"], block(changed, mask=mask)["current"])


def test_attention_weights_are_probabilities_and_zero_where_masked():
    sizes = (4, 2, 4)
    block, xs = _block(), _inputs(sizes)
    mask = branch_visibility_mask(sizes, M)
    fused = block(xs, mask=mask)
    with capture(block, ["attn_weights"]) as cache:
        explicit = block(xs, mask=mask)
    (weights,) = cache["attn_weights"]
    assert weights.shape == (3, 4, sum(sizes), sum(sizes))
    assert torch.allclose(weights.sum(dim=-1), torch.ones(3, 4, sum(sizes)), atol=1e-6)
    assert bool((weights[..., ~mask] == 0).all())
    assert bool((weights[..., mask] > 0).all())
    for name in fused:
        assert (explicit[name] - fused[name]).abs().max() <= 1e-6


def test_block_rejects_bad_construction_and_inputs():
    with pytest.raises(ValueError, match="dim=10 must be divisible by heads=4"):
        MultiBranchBlock(WORLD_MODEL_BRANCHES, 10, 4, 2.0)
    with pytest.raises(ValueError, match="context_only"):
        MultiBranchBlock(WORLD_MODEL_BRANCHES, 16, 4, 2.0, context_only=("proposal",))
    with pytest.raises(ValueError, match="context_only"):
        MultiBranchBlock(WORLD_MODEL_BRANCHES, 16, 4, 2.0, context_only=WORLD_MODEL_BRANCHES)
    block = _block(("action",))
    with pytest.raises(ValueError, match=r"unknown branch\(es\) \['proposal'\]"):
        block({"current": torch.zeros(1, 2, 16), "proposal": torch.zeros(1, 2, 16)})
    with pytest.raises(ValueError, match="all context-only"):
        block({"action": torch.zeros(1, 2, 16)})
