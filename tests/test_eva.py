"""Envision-Verify-Act (paper Sec. 3.6, Alg. 2): fast == naive, rounds, modes, module assembly."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.eva import PHASES, Eva
from eva_lab.model.hooks import hook_point_names
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel

CFG = preset("tiny")
B, N, H, DA = 2, CFG.vision.num_tokens, CFG.action.horizon, CFG.action.dim
D_V, D_T, L = CFG.vision.feature_dim, CFG.text.dim, 6


@pytest.fixture(scope="module")
def eva() -> Eva:
    torch.manual_seed(0)
    return Eva(CFG).eval()


def inputs(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(B, N, D_V, generator=g)
    text = torch.randn(B, L, D_T, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[1, 4:] = False
    noise = torch.randn(B, H, DA, generator=g)
    return features, text, mask, noise


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a - b).abs().max().item()


@pytest.mark.parametrize("steps,rounds", [(3, 1), (1, 3), (0, 2)])
def test_fast_and_naive_paths_give_the_same_decision(eva, steps, rounds):
    features, text, mask, noise = inputs()
    fast = eva.act(features, text, mask, steps=steps, rounds=rounds, noise=noise)
    naive = eva.act(features, text, mask, steps=steps, rounds=rounds, noise=noise, fast=False)
    for name in ("c_t", "proposal", "proposal_future", "refined", "executed"):
        assert max_diff(getattr(fast, name), getattr(naive, name)) <= 1e-5, name
    for (f_future, f_refined), (n_future, n_refined) in zip(fast.rounds, naive.rounds, strict=True):
        assert max_diff(f_future, n_future) <= 1e-5 and max_diff(f_refined, n_refined) <= 1e-5


def test_decision_is_the_composition_of_the_three_modules(eva):
    features, text, mask, noise = inputs()
    d = eva.act(features, text, mask, noise=noise)
    with torch.no_grad():
        future, c_t = eva.world_model(features, torch.zeros(B, H, DA))
        proposal = eva.policy.sample_naive(c_t, text, mask, CFG.policy.euler_steps, noise)
        imagined = eva.world_model(features, proposal)[0]
        refined = eva.refiner(c_t, imagined, proposal)
    assert d.steps == CFG.policy.euler_steps and d.mode == "refined"
    assert d.proposal.shape == (B, H, DA) and d.proposal_future.shape == (B, N, D_V)
    assert max_diff(d.c_t, c_t) <= 1e-5 and max_diff(d.proposal, proposal) <= 1e-5
    assert max_diff(d.proposal_future, imagined) <= 1e-5 and max_diff(d.refined, refined) <= 1e-5
    assert d.executed is d.refined and d.rounds == []
    assert not d.executed.requires_grad  # act runs under torch.no_grad


def test_rounds_reimagine_and_refine_the_previous_chunk(eva):
    features, text, mask, noise = inputs()
    d = eva.act(features, text, mask, rounds=3, noise=noise)
    assert len(d.rounds) == 2
    previous = d.refined
    with torch.no_grad():
        for future, refined in d.rounds:
            expected_future = eva.world_model(features, previous)[0]
            assert max_diff(future, expected_future) <= 1e-5
            assert max_diff(refined, eva.refiner(d.c_t, expected_future, previous)) <= 1e-5
            previous = refined
    assert d.executed is d.rounds[-1][1]
    assert max_diff(d.refined, eva.act(features, text, mask, rounds=1, noise=noise).refined) == 0.0


def test_mode_selects_the_executed_chunk(eva):
    features, text, mask, noise = inputs()
    proposal_only = eva.act(features, text, mask, mode="proposal", noise=noise)
    assert proposal_only.executed is proposal_only.proposal
    assert proposal_only.refined is None and proposal_only.proposal_future is None  # no imagination
    imagined = eva.act(features, text, mask, mode="proposal", noise=noise, imagine=True)
    assert torch.equal(imagined.proposal, proposal_only.proposal) and imagined.proposal_future.shape == (B, N, D_V)
    both = eva.act(features, text, mask, mode="proposal", refine=True, noise=noise)
    assert both.executed is both.proposal and both.refined is not None
    refined = eva.act(features, text, mask, mode="refined", noise=noise)
    assert torch.equal(refined.executed, both.refined)
    assert not torch.equal(refined.executed, refined.proposal)


def test_zero_steps_proposes_the_noise_itself(eva):
    features, text, mask, noise = inputs()
    for fast in (True, False):
        d = eva.act(features, text, mask, steps=0, noise=noise, fast=fast)
        assert torch.equal(d.proposal, noise) and d.steps == 0


def test_timings_cover_every_phase(eva):
    features, text, mask, noise = inputs()
    d = eva.act(features, text, mask, rounds=2, noise=noise)
    assert set(d.timings_ms) == set(PHASES)
    assert all(v > 0 for v in d.timings_ms.values())
    parts = sum(v for k, v in d.timings_ms.items() if k != "total")
    assert d.timings_ms["total"] >= parts
    proposal_only = eva.act(features, text, mask, mode="proposal", noise=noise).timings_ms
    assert proposal_only["refinement"] == 0.0 and proposal_only["imagination"] == 0.0


def test_generator_makes_decisions_reproducible(eva):
    features, text, mask, _ = inputs()
    a = eva.act(features, text, mask, generator=torch.Generator().manual_seed(9))
    b = eva.act(features, text, mask, generator=torch.Generator().manual_seed(9), fast=False)
    assert max_diff(a.executed, b.executed) <= 1e-5


def test_stage2_policy_without_refiner():
    torch.manual_seed(0)
    wm, policy = WorldModel(CFG), FlowPolicy(CFG)
    stage2 = Eva.from_modules(CFG, wm, policy)
    assert stage2.refiner is None and not any(n.startswith("refiner") for n, _ in stage2.named_parameters())
    features, text, mask, noise = inputs()
    d = stage2.act(features, text, mask, mode="proposal", noise=noise)
    assert d.executed is d.proposal and d.refined is None
    assert d.proposal_future is None
    d = stage2.act(features, text, mask, mode="proposal", noise=noise, imagine=True)
    assert max_diff(d.proposal_future, wm(features, d.proposal)[0].detach()) <= 1e-5
    with pytest.raises(ValueError, match="needs a refiner"):
        stage2.act(features, text, mask, noise=noise)
    with pytest.raises(ValueError, match="needs a refiner"):
        stage2.act(features, text, mask, mode="proposal", refine=True, noise=noise)


def test_imagination_can_use_another_world_model():
    torch.manual_seed(0)
    wm, stage1_wm, policy, refiner = WorldModel(CFG), WorldModel(CFG), FlowPolicy(CFG), Refiner(CFG)
    eva = Eva.from_modules(CFG, wm, policy, refiner, imagine_world_model=stage1_wm)
    assert eva.imaginer is stage1_wm
    assert any(n.startswith("imagine_world_model.") for n, _ in eva.named_parameters())
    features, text, mask, noise = inputs()
    fast = eva.act(features, text, mask, noise=noise, rounds=2)
    naive = eva.act(features, text, mask, noise=noise, rounds=2, fast=False)
    with torch.no_grad():
        c_t = wm.encode_current(features).c_t
        assert max_diff(fast.c_t, c_t) <= 1e-5  # c_t from the main world model
        assert max_diff(fast.proposal_future, stage1_wm(features, fast.proposal)[0]) <= 1e-5
        assert max_diff(fast.proposal_future, wm(features, fast.proposal)[0]) > 1e-3
    assert max_diff(fast.executed, naive.executed) <= 1e-5
    same = Eva.from_modules(CFG, wm, policy, refiner, imagine_world_model=wm)
    assert same.imagine_world_model is None and same.imaginer is wm
    assert len(same.state_dict()) == len(Eva.from_modules(CFG, wm, policy, refiner).state_dict())


def test_refiner_ablations_run_inside_eva():
    torch.manual_seed(0)
    features, text, mask, noise = inputs()
    for use_future, use_proposal in ((False, True), (True, False)):
        cfg = CFG.replace(refiner=dataclasses.replace(CFG.refiner, use_future=use_future, use_proposal=use_proposal))
        eva = Eva(cfg)
        fast, naive = eva.act(features, text, mask, noise=noise), eva.act(features, text, mask, noise=noise, fast=False)
        assert fast.executed.shape == (B, H, DA) and max_diff(fast.executed, naive.executed) <= 1e-5


def test_hook_names_carry_the_module_prefix(eva):
    names = set(hook_point_names(eva))
    assert {
        "world_model.blocks.0.out.current",
        "policy.blocks.0.out",
        "policy.blocks.1.text_attn.attn_weights",
        "refiner.blocks.0.out.future",
        "refiner.blocks.1.out.proposal",
    } <= names


def test_from_modules_rejects_mismatched_modules():
    torch.manual_seed(0)
    other = CFG.replace(action=dataclasses.replace(CFG.action, horizon=4))
    with pytest.raises(ValueError, match="policy was built for"):
        Eva.from_modules(CFG, WorldModel(CFG), FlowPolicy(other))
    with pytest.raises(ValueError, match="world_model must be a WorldModel"):
        Eva.from_modules(CFG, FlowPolicy(CFG), FlowPolicy(CFG))
    wider = CFG.replace(world_model=dataclasses.replace(CFG.world_model, dim=64))
    with pytest.raises(ValueError, match="c_t of width"):
        Eva.from_modules(CFG, WorldModel(wider), FlowPolicy(CFG))


def test_bad_inputs_raise(eva):
    features, text, mask, noise = inputs()
    nan_features = features.clone()
    nan_features[0, 1, 2] = float("nan")
    cases = [
        ("features has shape", dict(features=features[..., :-1])),
        ("features contains 1 NaN", dict(features=nan_features)),
        (
            "features has an empty batch",
            dict(features=features[:0], text=text[:0], text_mask=mask[:0], noise=noise[:0]),
        ),
        ("features has dtype torch.float64; expected torch.float32", dict(features=features.double())),
        ("features has dtype torch.int64", dict(features=features.long())),
        ("text has shape", dict(text=text[..., :-1])),
        ("text has dtype torch.float64; expected torch.float32", dict(text=text.double())),
        ("noise has dtype torch.float64; expected torch.float32", dict(noise=noise.double())),
        ("text_mask has shape", dict(text_mask=mask[:, :-1])),
        ("noise has shape", dict(noise=noise[..., :-1])),
        ("steps", dict(steps=-1)),
        ("mode", dict(mode="plan")),
        ("rounds", dict(rounds=0)),
        ("rounds=2 needs refinement", dict(rounds=2, mode="proposal")),
    ]
    for match, changes in cases:
        kwargs = dict(features=features, text=text, text_mask=mask, noise=noise) | changes
        with pytest.raises(ValueError, match=match):
            eva.act(**kwargs)
        with pytest.raises(ValueError, match=match):
            eva.act(**kwargs, fast=False)


@pytest.mark.parametrize("rounds", [1, 2])
def test_a_refiner_without_future_branch_skips_the_imagination(rounds):
    """The "w/o imagined future" variant does only its own work: no world-model imagination is run."""
    torch.manual_seed(0)
    config = CFG.replace(refiner=dataclasses.replace(CFG.refiner, use_future=False))
    eva = Eva(config).eval()
    features, text, mask, noise = inputs()
    d = eva.act(features, text, mask, noise=noise, rounds=rounds)
    assert d.proposal_future is None and d.timings_ms["imagination"] == 0.0
    assert all(future is None for future, _ in d.rounds)
    refined = eva.refiner(d.c_t, None, d.proposal)
    assert max_diff(d.refined, refined) == 0.0
