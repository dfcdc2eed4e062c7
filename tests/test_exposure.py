"""The exposure gap probe: demonstration frames against expert-labelled visited states (issue 16)."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from eva_lab.envs import make_env
from eva_lab.envs.metaworld_env import expert
from eva_lab.eval.evaluate import EvalRequest, plan_evaluation
from eva_lab.eval.rollout import run_episodes
from eva_lab.run import RunDir
from probes import exposure as X
from probes.interventions import masked_l1
from reports.build import Heading, Missing, Report, TableBlock
from reports.exposure import exposure_section
from tests.fixtures_tiny_run import private_copy

MAX_STEPS = 24


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    """A private tiny run, its visits (1 episode, 24 steps) and the written probe result."""
    run = private_copy(tiny_run, tmp_path_factory.mktemp("exposure") / "run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        visits = X.visit(RunDir(run), "stage3", 1, MAX_STEPS, False)
        result, path = X.run_probe(run, frames=6, visited=2, episodes_per_task=1, max_steps=MAX_STEPS, progress=False)
    finally:
        torch.set_num_threads(before)
    return run, visits, result, path


def test_an_expert_label_is_the_scripted_expert_replayed_from_a_fresh_env(measured):
    _, visits, _, _ = measured
    assert len(visits.decisions) >= 2
    point = visits.decisions[-1].point  # a state the policy reached, not the start
    assert point.t > 0
    horizon = visits.agent.horizon
    label = X.expert_labels([point], horizon, visits.resolution, False)[0]
    env = make_env(point.task, resolution=visits.resolution)
    try:
        env.reset(point.seed)
        env.set_state(point.state)
        policy, replayed = expert(point.task), []
        for _ in range(horizon):
            replayed.append(policy(env))
            env.step(replayed[-1], observe=False)
    finally:
        env.close()
    np.testing.assert_array_equal(label, np.stack(replayed).astype(np.float32))


def test_labelling_leaves_the_rollouts_as_a_plain_evaluation(measured):
    run, visits, result, _ = measured
    plan = plan_evaluation(RunDir(run), EvalRequest(episodes_per_task=1, max_steps=MAX_STEPS))
    env_factory = functools.partial(make_env, resolution=visits.resolution, max_steps=MAX_STEPS)
    plain = run_episodes(plan.episodes, plan.settings, lambda: visits.agent, env_factory, progress=False)
    expected = [{"success": e.success, "steps": e.steps, "decisions": e.decisions} for e in plain]
    assert [{k: e[k] for k in ("success", "steps", "decisions")} for e in result.episodes] == expected
    assert result.settings["decisions"] == sum(e.decisions for e in plain) == len(visits.decisions)


def test_targets_are_valid_and_score_zero_against_themselves(measured):
    run, visits, _, _ = measured
    from probes.common import evaluation_episodes, open_run

    rundir, config = open_run(run)
    episodes, _ = evaluation_episodes(rundir, config)
    demo = X.demonstration_states(visits.agent, rundir, episodes, 5, 0, False)
    seen = X.visited_states(visits.agent, visits.decisions[:3], visits.resolution, False)
    for states in (demo, seen):
        assert torch.all(masked_l1(states.target, states.target, states.valid) == 0)
        values = states.values()
        np.testing.assert_allclose(values["gain"], values["proposal_l1"] - values["refined_l1"])
        assert np.all(values["proposal_l1"] > 0)  # the proposal is not the expert's chunk
    assert bool(seen.valid.all())
    labels = X.expert_labels([d.point for d in visits.decisions[:3]], visits.agent.horizon, visits.resolution, False)
    np.testing.assert_allclose(seen.target.numpy(), visits.agent.normalizer.normalize(labels), rtol=1e-6)


def test_the_probe_runs_end_to_end_and_the_report_shows_it(measured):
    run, _, result, path = measured
    data = json.loads(path.read_text())
    assert data["probe"] == "exposure" and [r["task"] for r in data["rows"]] == ["reach-v3", "all"]
    overall = data["rows"][-1]
    assert overall["visited"]["states"] == 2 and overall["demonstration"]["states"] == 6
    gap = overall["gap"]["gain"]
    assert gap["mean"] == pytest.approx(overall["visited"]["gain"]["mean"] - overall["demonstration"]["gain"]["mean"])
    assert gap["low"] <= gap["mean"] <= gap["high"]
    report = Report(RunDir(run))
    exposure_section(report)
    assert [type(b) for b in report.blocks] == [Heading, TableBlock]
    table = report.blocks[1]
    assert len(table.rows) == 3 * len(data["rows"]) and table.reading == X.exposure_reading(data)
    assert table.reading.startswith("On visited states the refiner's gain is")


def test_the_report_says_what_to_run_when_the_probe_is_missing(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    (run / "probes" / "exposure.json").unlink(missing_ok=True)
    report = Report(RunDir(run))
    exposure_section(report)
    assert [type(b) for b in report.blocks] == [Heading, Missing]


def test_not_distinguishable_exactly_when_the_gap_interval_contains_zero():
    def stats(low, high):
        return {"mean": (low + high) / 2, "low": low, "high": high, "n": 7, "episodes": 3}

    def row(gain_gap):
        part = {q: stats(0.1, 0.2) for q in X.QUANTITIES}
        return {"rows": [{"task": "all", "visited": part, "demonstration": part, "gap": part | {"gain": gain_gap}}]}

    assert "not distinguishable at n = 7" in X.exposure_reading(row(stats(-0.1, 0.2))).split(" Visited minus")[0]
    assert "not distinguishable" not in X.exposure_reading(row(stats(0.05, 0.2))).split(" Visited minus")[0]


@pytest.mark.parametrize("field", [{"frames": 0}, {"visited": 0}, {"seed": -1}, {"checkpoint": "../x"}])
def test_bad_input_is_refused(tiny_run, field):
    with pytest.raises(ValueError):
        X.measure_exposure(tiny_run, progress=False, **field)
