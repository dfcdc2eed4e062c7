"""Refiner R_psi (paper Sec. 3.5): tri-branch joint attention, branch ablations, masked L1."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.attention import MultiBranchBlock
from eva_lab.model.hooks import capture, hook_point_names
from eva_lab.model.refiner import Refiner

CFG = preset("tiny")
B, N, H, DA = 2, CFG.vision.num_tokens, CFG.action.horizon, CFG.action.dim
D_WM, D_V = CFG.world_model.dim, CFG.vision.feature_dim
SWITCHES = [(True, True), (False, True), (True, False), (False, False)]


def make(use_future: bool = True, use_proposal: bool = True) -> Refiner:
    torch.manual_seed(0)
    return Refiner(
        CFG.replace(refiner=dataclasses.replace(CFG.refiner, use_future=use_future, use_proposal=use_proposal))
    )


def inputs(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, D_WM, generator=g), torch.randn(B, N, D_V, generator=g), torch.randn(B, H, DA, generator=g)


@pytest.mark.parametrize("use_future,use_proposal", SWITCHES)
def test_shape_and_every_parameter_gets_gradient(use_future, use_proposal):
    refiner = make(use_future, use_proposal)
    c_t, future, proposal = inputs()
    refined = refiner(c_t, future if use_future else None, proposal if use_proposal else None)
    assert refined.shape == (B, H, DA)
    target = torch.randn(B, H, DA, generator=torch.Generator().manual_seed(2))
    refiner.loss(refined, target, torch.ones(B, H, dtype=torch.bool)).backward()
    missing = [name for name, p in refiner.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []


def test_switches_change_the_parameter_set_and_branches():
    full, no_future, no_proposal = make(), make(use_future=False), make(use_proposal=False)
    names = lambda m: {n for n, _ in m.named_parameters()}  # noqa: E731
    assert {"proj_future.weight", "pos_future", "blocks.0.branches.future.qkv.weight"} <= names(full)
    assert not any("future" in n for n in names(no_future))
    assert "proj_proposal.weight" not in names(no_proposal) and "action_queries" in names(no_proposal)
    assert "action_queries" not in names(full)
    assert sum(p.numel() for p in no_future.parameters()) < sum(p.numel() for p in full.parameters())
    assert full.blocks[0].branch_names == ("current", "future", "proposal")
    assert no_future.blocks[0].branch_names == ("current", "proposal")
    assert {"blocks.0.out.current", "blocks.0.out.future", "blocks.0.out.proposal"} <= set(hook_point_names(full))
    assert "blocks.0.out.future" not in hook_point_names(no_future)
    assert {f"blocks.0.out.{b}" for b in ("current", "proposal")} <= set(hook_point_names(no_proposal))
    last = CFG.refiner.depth - 1
    assert [n for n in hook_point_names(full) if n.startswith(f"blocks.{last}.")] == [
        f"blocks.{last}.out.proposal",
        f"blocks.{last}.attn_weights",
    ]


def test_last_block_equals_a_full_tri_branch_block():
    """The last block skips only the outputs nothing reads: same proposal tokens as a full block."""
    refiner = make()
    readout = refiner.blocks[-1]
    full = MultiBranchBlock(
        ("current", "future", "proposal"), CFG.refiner.dim, CFG.refiner.heads, CFG.refiner.mlp_ratio
    )
    d = CFG.refiner.dim
    with torch.no_grad():
        full.branches["proposal"].load_state_dict(readout.branches["proposal"].state_dict())
        for name in ("current", "future"):
            full.branches[name].norm1.load_state_dict(readout.branches[name].norm1.state_dict())
            full.branches[name].qkv.weight[d:] = readout.branches[name].kv.weight
            full.branches[name].qkv.bias[d:] = readout.branches[name].kv.bias
        g = torch.Generator().manual_seed(4)
        xs = {
            "current": torch.randn(B, N, d, generator=g),
            "future": torch.randn(B, N, d, generator=g),
            "proposal": torch.randn(B, H, d, generator=g),
        }
        expected = full(xs)["proposal"]
        assert (readout(xs)["proposal"] - expected).abs().max().item() <= 1e-6


def test_full_refiner_uses_future_and_proposal():
    refiner = make()
    c_t, future, proposal = inputs()
    with torch.no_grad():
        base = refiner(c_t, future, proposal)
        assert not torch.allclose(base, refiner(c_t, future + 1.0, proposal))
        assert not torch.allclose(base, refiner(c_t, future, proposal + 1.0))
        assert not torch.allclose(base, refiner(c_t.flip(1), future, proposal))


def test_switched_off_branches_ignore_their_input():
    c_t, future, proposal = inputs()
    no_future, no_proposal = make(use_future=False), make(use_proposal=False)
    with torch.no_grad():
        assert torch.equal(no_future(c_t, None, proposal), no_future(c_t, future, proposal))
        assert torch.equal(no_future(c_t, None, proposal), no_future(c_t, future + 5.0, proposal))
        assert torch.equal(no_proposal(c_t, future, None), no_proposal(c_t, future, proposal))
        assert torch.equal(no_proposal(c_t, future, None), no_proposal(c_t, future, proposal + 5.0))
        assert not torch.allclose(no_proposal(c_t, future, None), no_proposal(c_t, future + 1.0, None))


def test_output_is_the_head_not_a_residual_offset():
    refiner = make()
    with torch.no_grad():
        refiner.head.weight.zero_()
        refiner.head.bias.zero_()
        c_t, future, proposal = inputs()
        assert torch.equal(refiner(c_t, future, proposal), torch.zeros(B, H, DA))


def test_attention_has_no_mask():
    """The current branch attends to the proposal: its block output depends on it (Sec. 3.5)."""
    refiner = make()
    c_t, future, proposal = inputs()
    with torch.no_grad(), capture(refiner, ["blocks.0.out.current"]) as cache:
        refiner(c_t, future, proposal)
        refiner(c_t, future, proposal + 1.0)
    first, second = cache["blocks.0.out.current"]
    assert not torch.allclose(first, second)


def test_masked_l1_matches_hand_computation():
    refiner = make()
    refined = torch.zeros(2, H, DA)
    target = torch.zeros(2, H, DA)
    target[0, 0] = torch.tensor([1.0, -2.0, 0.5, 0.5])  # |.|_1 = 4, valid
    target[0, 1] = torch.tensor([3.0, 0.0, 0.0, 1.0])  # |.|_1 = 4, valid
    target[0, 2] = 100.0  # invalid: ignored
    target[1, 0] = torch.tensor([0.0, 0.0, 0.0, 2.0])  # |.|_1 = 2, valid
    target[1, 5] = -7.0  # invalid: ignored
    valid = torch.zeros(2, H, dtype=torch.bool)
    valid[0, :2] = True
    valid[1, 0] = True
    valid[1, 3] = True  # |.|_1 = 0, valid
    expected = (4.0 + 4.0 + 2.0 + 0.0) / (DA * 4)
    assert refiner.loss(refined, target, valid).item() == pytest.approx(expected, abs=1e-7)
    assert refiner.loss(target, target, valid).item() == 0.0


def test_bad_inputs_raise():
    refiner, no_future = make(), make(use_future=False)
    c_t, future, proposal = inputs()
    nan_future = future.clone()
    nan_future[1, 2, 3] = float("nan")
    cases = [
        ("future is None", lambda: refiner(c_t, None, proposal)),
        ("proposal is None", lambda: refiner(c_t, future, None)),
        ("c_t has shape", lambda: refiner(c_t[..., :-1], future, proposal)),
        ("future has shape", lambda: refiner(c_t, future[:, :, :-1], proposal)),
        ("future has shape", lambda: refiner(c_t, future[:1], proposal)),
        ("future has shape", lambda: no_future(c_t, future[:, :-1], proposal)),
        ("future contains 1 NaN", lambda: refiner(c_t, nan_future, proposal)),
        ("c_t has dtype torch.float64; expected torch.float32", lambda: refiner(c_t.double(), future, proposal)),
        ("future has dtype torch.float64; expected torch.float32", lambda: refiner(c_t, future.double(), proposal)),
        ("proposal has dtype torch.int64; expected", lambda: refiner(c_t, future, proposal.long())),
        (r"proposal has shape .*dimension 2 should be 4", lambda: refiner(c_t, future, proposal[..., :3])),
        ("c_t has an empty batch", lambda: refiner(c_t[:0], future[:0], proposal[:0])),
        ("target has shape", lambda: refiner.loss(proposal, proposal[:, :-1], torch.ones(B, H, dtype=torch.bool))),
        ("valid must be a bool", lambda: refiner.loss(proposal, proposal, torch.ones(B, H))),
        ("valid has shape", lambda: refiner.loss(proposal, proposal, torch.ones(B, H - 1, dtype=torch.bool))),
        ("valid has no True", lambda: refiner.loss(proposal, proposal, torch.zeros(B, H, dtype=torch.bool))),
    ]
    for match, call in cases:
        with pytest.raises(ValueError, match=match):
            call()
