"""Probes on synthetic data in seconds: the invariance probe's measurement (paper Sec. 4.3,
Table "Action-invariance") on a random-weight world model of the tiny preset and synthetic
episodes, with a model whose mask lets c_t see the actions as the control it must catch; the
failure anatomy on synthetic decision traces; the interventions probe's loss and frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eva_lab.data.normalize import ActionNormalizer
from eva_lab.model.world_model import WorldModel
from probes import anatomy, interventions, invariance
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


def decision(episode: int, index: int, oracle_error: float) -> anatomy.DecisionTrace:
    """A synthetic decision of episode ``episode`` (seed = episode) with the given oracle error."""
    tokens = torch.zeros(3, 4)
    return anatomy.DecisionTrace(
        task="reach-v3",
        episode=episode,
        seed=episode,
        index=index,
        t=8 * index,
        executed=8,
        refinement=0.1 * index,
        imagined=tokens,
        true=tokens,
        current_pooled=torch.zeros(4),
        oracle_error=oracle_error,
        copy_error=1.0,
        imagined_norm=0.0,
        true_norm=0.0,
        current_norm=0.0,
        displacement=0.0,
        images={"agentview": np.zeros((2, 8, 8, 3), np.uint8)},
    )


def test_the_anatomy_traces_the_failed_episode_and_picks_its_worst_decisions():
    errors = {0: [0.1, 0.2, 0.3], 1: [0.5, 0.9, 0.7, 0.4]}  # episode 1 fails
    decisions = [decision(e, i, err) for e, values in errors.items() for i, err in enumerate(values)]
    episodes = [
        {"task": "reach-v3", "episode": e, "seed": e, "success": e == 0, "steps": 8 * len(v), "decisions": len(v)}
        for e, v in errors.items()
    ]
    traces = anatomy.Traces(decisions, episodes, {}, {}, wall_s=0.0, view="agentview", decoder=False)
    result = anatomy.anatomy(traces, worst=2)
    assert (result.episodes, result.failed) == (2, 1)
    [failed] = result.failed_episodes
    assert (failed["episode"], failed["decisions"]) == (1, 4)
    assert failed["max_oracle_error"] == 0.9 and failed["mean_oracle_error"] == pytest.approx(np.mean(errors[1]))
    assert [(w["episode"], w["oracle_error"]) for w in result.worst] == [(1, 0.9), (1, 0.7)]
    assert result.failed_minus_succeeded["failed_decisions"] == 4
    assert result.figure.startswith("skipped")  # no decoder to draw the worst decisions with


def test_the_interventions_masked_l1_counts_only_the_valid_steps_of_each_chunk():
    chunk, target = torch.zeros(2, 3, 4), torch.ones(2, 3, 4)
    target[0, 2] = 5.0
    valid = torch.tensor([[True, True, False], [True, False, False]])
    assert torch.equal(interventions.masked_l1(chunk, target, valid), torch.tensor([1.0, 1.0]))
    valid[0, 2] = True
    assert interventions.masked_l1(chunk, target, valid)[0].item() == pytest.approx((4 + 4 + 20) / 12)


def test_the_interventions_frames_are_stage3s_index_set_evenly_subsampled():
    config = tiny_config()
    episodes = [dynamics_episodes(config, count=1, length=n, episode_seed=n)[0] for n in (5, 3)]
    every = interventions.pick_frames(episodes, None)
    assert every == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1)]  # t <= T - 2 in each episode
    assert interventions.pick_frames(episodes, 3) == [every[0], every[2], every[5]]
    assert interventions.pick_frames(episodes, 10) == every


def test_a_probe_command_prints_its_table_then_its_reading_then_what_it_wrote(capsys):
    from probes.common import print_result

    print_result("a title", ["layer", "restored"], [["0", "0.25"], ["1", "0.75"]], "layer 1 carries it", "wrote x.json")
    out = capsys.readouterr().out
    assert out.index("a title") < out.index("0.75") < out.index("layer 1 carries it") < out.index("wrote x.json")
    assert "restored" in out
