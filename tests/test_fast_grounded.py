"""Grounded futures' bookkeeping in seconds, on a synthetic run: the seeded proposal noise and the
cache identity (what a cached future depends on), without replaying a demonstration in MuJoCo."""

from __future__ import annotations

import pytest
import torch

from eva_lab.loop import decision_noise
from eva_lab.model.checkpoint import save_checkpoint
from eva_lab.model.eva import Eva
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.world_model import WorldModel
from eva_lab.train import grounded
from tests.test_evaluate import make_run


def test_proposal_noise_is_the_decision_noise_of_each_frame_and_sample_under_the_demos_key():
    noise = grounded.proposal_noise("demo_3", length=4, samples=2, horizon=8, action_dim=4)
    assert noise.shape == (4, 2, 8, 4) and noise.dtype == torch.float32
    for t in range(4):
        for p in range(2):
            expected = decision_noise(f"{grounded.NOISE_SCHEME}/demo_3", t, p, 8, 4)[0]
            assert torch.equal(noise[t, p], expected)
    assert torch.equal(noise, grounded.proposal_noise("demo_3", 4, 2, 8, 4))  # the same in every call
    assert not torch.equal(noise, grounded.proposal_noise("demo_4", 4, 2, 8, 4))


def test_the_identity_follows_the_stage2_checkpoint_and_the_samples(tmp_path):
    run = make_run(tmp_path / "run", stage=2)
    fields = grounded.identity_fields(run.root, samples=2)
    assert fields["samples"] == 2 and fields["noise_scheme"] == grounded.NOISE_SCHEME
    assert grounded.identity(fields) == grounded.identity(grounded.identity_fields(run.root, samples=2))
    assert grounded.identity(fields) != grounded.identity(grounded.identity_fields(run.root, samples=3))
    config = run.config()
    torch.manual_seed(1)  # a retrained Stage 2: other weights, another identity
    retrained = Eva.from_modules(config, WorldModel(config), FlowPolicy(config))
    save_checkpoint(run.checkpoint("stage2"), retrained, config, {"stage": 2, "variant": "", "step": 1, "steps": 1})
    assert grounded.identity(grounded.identity_fields(run.root, samples=2)) != grounded.identity(fields)
    with pytest.raises(ValueError, match="Stage 2 checkpoint"):
        grounded.identity_fields(make_run(tmp_path / "stage3-only").root, samples=2)
