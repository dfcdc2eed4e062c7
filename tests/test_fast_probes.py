"""Probes on synthetic data in seconds: the invariance probe's measurement (paper Sec. 4.3,
Table "Action-invariance") on a random-weight world model of the tiny preset and synthetic
episodes, with a model whose mask lets c_t see the actions as the control it must catch."""

from __future__ import annotations

import numpy as np
import torch

from eva_lab.data.normalize import ActionNormalizer
from eva_lab.model.world_model import WorldModel
from probes import invariance
from tests.test_train import dynamics_episodes, tiny_config


def measured(world_model: WorldModel) -> list[invariance.CheckpointInvariance]:
    config = tiny_config()
    episodes = dynamics_episodes(config, count=2, length=config.action.horizon + 4)
    dim = config.action.dim
    normalizer = ActionNormalizer(mean=np.zeros(dim), std=np.ones(dim))
    return invariance.measure({"stage1": world_model}, episodes, config, normalizer, seed=0, batch_size=4)


def test_c_t_is_bitwise_invariant_to_every_action_chunk_under_the_mask():
    torch.manual_seed(0)
    [result] = measured(WorldModel(tiny_config()))
    assert [c.comparison for c in result.comparisons] == list(invariance.COMPARISONS)
    for comparison in result.comparisons:
        assert comparison.frames == 2 * 4  # every frame with H expert actions ahead
        assert (comparison.max_abs_diff, comparison.differing_frames) == (0.0, 0)
    assert result.first_offender is None


def test_the_probe_catches_current_tokens_that_see_the_actions():
    torch.manual_seed(0)
    model = WorldModel(tiny_config())
    model.mask = torch.ones_like(model.mask)  # every token attends to every other: c_t depends on a
    [result] = measured(model)
    for comparison in result.comparisons:
        assert comparison.max_abs_diff > 0 and comparison.differing_frames == comparison.frames
    assert result.first_offender is not None
