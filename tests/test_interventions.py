"""Offline interventions on the Verify step (probes/interventions.py) on the tiny run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eva_lab.agent import EvaAgent
from eva_lab.envs import make_env
from eva_lab.futures import FUTURES
from eva_lab.run import RunDir
from probes.common import evaluation_episodes
from probes.interventions import (
    decide_frames,
    expert_targets,
    frame_points,
    interventions_reading,
    interventions_rows,
    load_refining_agent,
    masked_l1,
    measure_interventions,
    pick_frames,
    substitute_futures,
    true_outcomes,
)


@pytest.fixture(scope="module")
def setting(tiny_run):
    """The tiny run's agent and a few evenly spaced held-out frames with their features and noise."""
    torch.set_num_threads(1)
    run = RunDir(tiny_run)
    agent = EvaAgent.from_run(tiny_run, "stage3")
    episodes, _ = evaluation_episodes(run, run.config())
    frames = pick_frames(episodes, 6)
    features = torch.stack([episodes[e].features[t].float() for e, t in frames])
    noise = torch.randn((len(frames), agent.horizon, agent.action_dim), generator=torch.Generator().manual_seed(0))
    return agent, episodes, frames, features, [episodes[e].instruction for e, _ in frames], noise


def test_every_future_sees_the_same_proposal_and_imagined_changes_nothing(setting, tiny_run):
    agent, episodes, frames, features, instructions, noise = setting
    points, resolution = frame_points(tiny_run, episodes, frames)
    imagined = decide_frames(agent, features, instructions, noise, None, batch=4)
    raw = agent.normalizer.unnormalize(imagined.proposal.numpy())
    futures, _ = substitute_futures(
        agent, tiny_run, points, features, true_outcomes(agent, points, raw, resolution, False).features
    )
    assert list(futures) == list(FUTURES)
    changes = {}
    for name, future in futures.items():
        d = decide_frames(agent, features, instructions, noise, future, batch=4)
        assert torch.equal(d.proposal, imagined.proposal), name
        changes[name] = (d.refined - d.default_refined).abs().max().item()
        assert torch.equal(d.default_refined, imagined.refined), name
        assert torch.equal(d.imagined, imagined.imagined), name  # the imagination, whichever future was read
    assert changes["imagined"] == 0.0
    assert changes["shuffled"] > 0.0 and changes["current"] > 0.0


def test_oracle_future_is_the_encoded_replay_in_a_fresh_env(setting, tiny_run):
    agent, episodes, frames, features, instructions, noise = setting
    points, resolution = frame_points(tiny_run, episodes, frames[:2])
    raw = agent.normalizer.unnormalize(
        decide_frames(agent, features[:2], instructions[:2], noise[:2], None).proposal.numpy()
    )
    oracle = true_outcomes(agent, points, raw, resolution, False).features
    for point, chunk, future in zip(points, raw, oracle):
        with make_env(point.task, resolution=resolution) as env:
            env.reset(point.seed)
            env.set_state(point.state)
            low, high = env.action_bounds
            for action in np.clip(chunk, low, high):
                observation = env.step(action).observation
            torch.testing.assert_close(future, agent.encode_observation(observation).features)


def test_a_decisions_imagination_is_the_world_models_future_of_its_proposal(setting, tiny_run):
    agent, _, _, features, instructions, noise = setting
    decided = decide_frames(agent, features, instructions, noise, None, batch=len(features))
    torch.testing.assert_close(decided.imagined, agent.imagine_proposals(features, instructions, noise))
    swapped, _ = load_refining_agent(tiny_run, "stage3", imagine_with="stage1")
    other = decide_frames(swapped, features, instructions, noise, None, batch=len(features))
    assert torch.equal(other.proposal, decided.proposal)  # c_t and the policy are the checkpoint's own
    assert not torch.allclose(other.imagined, decided.imagined)  # the Stage 1 world model imagines
    with pytest.raises(ValueError, match="nope"):
        load_refining_agent(tiny_run, "stage3", imagine_with="nope")


def test_masked_l1_of_the_expert_chunk_is_zero_and_counts_only_valid_steps(setting):
    agent, episodes, frames, *_ = setting
    last = [(0, episodes[0].length - 2)]  # one valid step left before the episode ends
    target, valid = expert_targets(agent, [episodes[0]], [*frames[:2], *last])
    assert torch.equal(masked_l1(target, target, valid), torch.zeros(3))
    assert valid[-1].sum() == 2 and valid[0].all()
    moved = target.clone()
    moved[-1, 2:] += 5.0  # beyond the episode's end: masked out
    assert masked_l1(moved, target, valid)[-1] == 0.0
    moved[-1, 0] += 1.0
    assert masked_l1(moved, target, valid)[-1] == pytest.approx(agent.action_dim / (agent.action_dim * 2))


def test_measure_interventions_rows_and_reading(tiny_run):
    data = measure_interventions(tiny_run, max_frames=5, progress=False).to_dict()
    assert [row["future"] for row in data["rows"]] == ["proposal", *FUTURES]
    assert data["frames"]["frames"] == 5 and data["timing"]["oracle_s"] > 0
    rows = {row["future"]: row for row in data["rows"]}
    assert rows["imagined"]["change"]["mean"] == 0.0 and rows["imagined"]["l1_minus_imagined"] is None
    headers, table = interventions_rows(data)
    assert len(table) == len(FUTURES) + 1 and all(len(r) == len(headers) for r in table)
    reading = interventions_reading(data)
    best = min(FUTURES, key=lambda name: rows[name]["l1"]["mean"])
    assert f"the {best} future" in reading
    assert f"{rows['shuffled']['change']['mean']:.3f}" in reading
