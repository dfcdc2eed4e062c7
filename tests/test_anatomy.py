"""Traced closed-loop decisions, imagination vs reality, and the failure anatomy (probes/anatomy.py)."""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import numpy as np
import pytest
import torch

from eva_lab.envs import eval_seed, make_env
from eva_lab.eval.evaluate import EvalRequest, plan_evaluation, run_evaluation
from eva_lab.eval.rollout import RolloutSettings, run_episodes
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionLoop
from probes import anatomy as A
from tests.fixtures_tiny_run import private_copy

MAX_STEPS = 24


@pytest.fixture(scope="module")
def traced(tiny_run, tmp_path_factory):
    """A private tiny run with a stored default evaluation (1 episode, 24 steps) and its traces."""
    run = private_copy(tiny_run, tmp_path_factory.mktemp("anatomy") / "run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        stored = run_evaluation(run, EvalRequest(episodes_per_task=1, max_steps=MAX_STEPS))
        traces = A.trace_rollouts(run, max_steps=MAX_STEPS, progress=False)
    finally:
        torch.set_num_threads(before)
    return run, stored, traces


def test_one_record_per_decision_with_finite_errors(traced):
    _, stored, traces = traced
    assert traces.settings["episodes_per_task"] == 1  # taken from the stored evaluation
    assert len(traces.episodes) == 1
    episode = traces.episodes[0]
    assert len(traces.decisions) == episode["decisions"] == stored.data["episodes"][0]["decisions"]
    assert [d.index for d in traces.decisions] == list(range(episode["decisions"]))
    ts = [d.t for d in traces.decisions]
    assert ts == [0] + list(np.cumsum([d.executed for d in traces.decisions])[:-1])
    for d in traces.decisions:
        for value in (d.refinement, d.consequence_error, d.oracle_error, d.copy_error, d.displacement):
            assert math.isfinite(value)
        assert d.imagined.shape == d.true.shape
        assert d.oracle_error == pytest.approx(float(feature_mse(d.imagined, d.true)))


def test_oracle_queries_leave_the_episode_as_a_plain_rollout(traced):
    run, stored, traces = traced
    assert traces.success_check["stored"] == stored.path.name
    assert traces.success_check["compared"] == 1 and traces.success_check["equal"] is True
    plan = plan_evaluation(run, EvalRequest(episodes_per_task=1, max_steps=MAX_STEPS))
    from eva_lab.agent import EvaAgent

    settings = RolloutSettings(
        mode="refined", execute=plan.settings.execute, steps=plan.settings.steps, max_steps=MAX_STEPS, split="test"
    )
    env_factory = functools.partial(make_env, resolution=plan.identity["env_resolution"], max_steps=MAX_STEPS)
    (plain,) = run_episodes(
        plan.episodes, settings, functools.partial(EvaAgent.from_run, run), env_factory, progress=False
    )
    assert plain.success == traces.episodes[0]["success"] and plain.steps == traces.episodes[0]["steps"]
    # the same states give the same decisions: every refinement equals the undisturbed rollout's
    np.testing.assert_allclose([d.refinement for d in traces.decisions], plain.refinement, rtol=1e-5)


def test_copy_current_error_is_recomputed_from_a_fresh_loop(traced):
    run, _, traces = traced
    from eva_lab.agent import EvaAgent

    agent = EvaAgent.from_run(run)
    plan = plan_evaluation(run, EvalRequest(episodes_per_task=1, max_steps=MAX_STEPS))
    env = make_env("reach-v3", resolution=plan.identity["env_resolution"], max_steps=MAX_STEPS)
    loop = DecisionLoop(agent, env, plan.settings, query_oracle=True)
    loop.reset(eval_seed(0))
    errors = []
    while not loop.finished:
        event = loop.step()
        errors.append(float(feature_mse(event.decision.features, event.true_future)))
    env.close()
    np.testing.assert_allclose([d.copy_error for d in traces.decisions], errors, rtol=1e-5)
    data = A.distributions(traces)
    assert data["errors"]["all"]["copy_current_error"]["mean"] == pytest.approx(np.mean(errors), rel=1e-5)
    headers, rows = A.distributions_rows(data)
    assert len(headers) == len(rows[0]) and rows[0][3].startswith(f"{np.mean(errors):.4g}")
    assert "copy-current" in A.distributions_reading(data)


def test_a_set_against_itself_has_no_distance(traced):
    _, _, traces = traced
    same = dataclasses.replace(traces, decisions=[dataclasses.replace(d, imagined=d.true) for d in traces.decisions])
    data = A.distributions(same)
    assert abs(data["frechet"]["imagined_vs_true"]["mean"]) < 1e-3  # fitted covariances are rank-deficient here
    assert data["channels"]["mean_abs_difference"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert data["channels"]["std_ratio"]["mean"] == pytest.approx(1.0)
    assert A.distributions(traces)["frechet"]["imagined_vs_true"]["mean"] > 1.0


def test_moved_split_partitions_the_decisions(traced):
    _, _, traces = traced
    decisions = [dataclasses.replace(d, displacement=0.0 if i % 2 else 0.5) for i, d in enumerate(traces.decisions)]
    data = A.distributions(dataclasses.replace(traces, decisions=decisions))
    errors = data["errors"]
    assert errors["moved"]["decisions"] + errors["still"]["decisions"] == errors["all"]["decisions"] == len(decisions)
    still = [d.oracle_error for d in decisions if d.displacement <= A.MOVED_M]
    assert errors["still"]["imagined_error"]["mean"] == pytest.approx(np.mean(still))


def test_anatomy_of_failed_episodes(traced):
    _, _, traces = traced
    result = A.anatomy(traces, worst=2)
    data = json.loads(json.dumps(result.to_dict()))
    failed = [e for e in traces.episodes if not e["success"]]
    assert failed, "a tiny run trained for a few steps does not reach the goal in 24 steps"
    assert data["failed"] == len(failed) and len(data["failed_episodes"]) == len(failed)
    headers, rows = A.anatomy_rows(data)
    assert len(rows) == len(failed) and len(headers) == len(rows[0])
    errors = sorted((d.oracle_error for d in traces.decisions), reverse=True)
    assert [w["oracle_error"] for w in data["worst"]] == errors[:2]
    assert data["failed_episodes"][0]["max_oracle_error"] == errors[0]
    assert len(data["failed_episodes"][0]["trace"]) == len(traces.decisions)
    assert A.draw_worst(traces, None) is None
    assert "no diagnostic decoder" in A.anatomy(dataclasses.replace(traces, decoder=False)).figure
    assert A.draw_traces(data).axes
    assert f"{data['failed']} of {data['episodes']}" in A.anatomy_reading(data)


def test_bad_input_is_refused(tiny_run):
    with pytest.raises(ValueError, match="episodes_per_task"):
        A.trace_rollouts(tiny_run, episodes_per_task=0)
    with pytest.raises(ValueError, match="values"):
        A.episode_interval([], [])
