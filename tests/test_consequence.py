"""Consequence sensitivity of the world model (probes/consequence.py) on the tiny run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eva_lab.agent import EvaAgent
from eva_lab.data.demos import DemoFile
from eva_lab.envs import make_env
from eva_lab.run import RunDir
from probes.common import evaluation_demos, evaluation_episodes
from probes.consequence import (
    KINDS,
    consequence_reading,
    consequence_rows,
    demo_resolution,
    demo_states,
    draw_consequence,
    measure_consequence,
    pairwise,
    spearman,
    state_futures,
)
from probes.simulate import Simulators, StatePoint


def test_spearman_is_one_for_equal_distances_and_minus_one_reversed():
    distances = np.array([0.3, 1.2, 0.1, 4.0, 2.2])
    assert spearman(distances, distances) == pytest.approx(1.0)
    assert spearman(distances, -distances) == pytest.approx(-1.0)
    assert spearman(distances, distances**3) == pytest.approx(1.0)
    assert np.isnan(spearman(distances, np.ones(5)))


def test_pairwise_holds_every_pair_once():
    futures = torch.arange(4.0)[:, None, None].expand(4, 2, 3)
    assert pairwise(futures).tolist() == [1.0, 4.0, 9.0, 1.0, 4.0, 1.0]


def test_expert_candidate_true_future_is_the_encoded_replay(tiny_run):
    run = RunDir(tiny_run)
    agent = EvaAgent.from_run(tiny_run, "stage3")
    episodes, _ = evaluation_episodes(run, run.config())
    point = demo_states(tiny_run, episodes, 2, agent.horizon)[1]
    resolution = demo_resolution(tiny_run)
    with Simulators(resolution) as sims, DemoFile(evaluation_demos(tiny_run)) as demos:
        futures = state_futures(agent, sims, point, 5, torch.Generator().manual_seed(0), demos)
        actions = demos.read(point.key, images=False).actions[point.t : point.t + agent.horizon]
    assert futures.kinds == ("proposal", "proposal", "expert", "noisy", "reversed")
    expert = futures.kinds.index("expert")
    np.testing.assert_array_equal(futures.chunks[expert], actions)
    with make_env(point.task, resolution=resolution) as env:
        env.reset(point.seed)
        env.set_state(point.state)
        low, high = env.action_bounds
        for action in np.clip(actions, low, high):
            observation = env.step(action).observation
        torch.testing.assert_close(futures.true[expert], agent.encode_observation(observation).features)
    assert not torch.equal(futures.true[0], futures.true[expert])


def test_rollout_states_use_the_scripted_expert(tiny_run):
    run = RunDir(tiny_run)
    episodes, _ = evaluation_episodes(run, run.config())
    demo = demo_states(tiny_run, episodes, 1, 16)[0]
    rollout = StatePoint(demo.task, demo.seed, demo.t, demo.state, "rollout", "reach-v3#0")
    data = measure_consequence(tiny_run, states=[demo, rollout], candidates=4, progress=False).to_dict()
    assert [group["source"] for group in data["sources"]] == ["held-out demonstration", "rollout"]
    chunks = {s["source"]: s for s in data["states"]}
    assert chunks["rollout"]["kinds"] == ["proposal", "expert", "noisy", "reversed"]
    assert chunks["rollout"]["imagination_error"] != chunks["held-out demonstration"]["imagination_error"]


def test_measure_consequence_rows_reading_figure(tiny_run):
    data = measure_consequence(tiny_run, points=3, candidates=5, progress=False).to_dict()
    (group,) = data["sources"]
    assert group["states"] == 3 and set(group["errors"]) == set(KINDS)
    assert len(data["states"][0]["imagined_pairwise"]) == 10
    headers, rows = consequence_rows(data)
    assert len(rows) == len(KINDS) + 2 and all(len(r) == len(headers) for r in rows)
    assert f"{group['top1']['agree']}/3 states" in consequence_reading(data)
    assert len(draw_consequence(data).axes) == 2
