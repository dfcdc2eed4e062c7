"""Chained imagination: the chain's algebra, the probe end to end on the tiny run, its report."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.agent import EvaAgent  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402
from probes import dream, dream_chain, dream_measure  # noqa: E402
from probes.dream_table import dream_reading  # noqa: E402
from reports.blocks import FigureBlock, Missing, Report, TableBlock  # noqa: E402
from reports.dream import dream_section  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

CHAINS, MAX_STEPS = 2, 24


@pytest.fixture(scope="module")
def agent(tiny_run):
    torch.set_num_threads(1)
    return EvaAgent.from_run(tiny_run, "stage3")


@pytest.fixture(scope="module")
def trajectory(tiny_run):
    run = RunDir(tiny_run)
    trajectories, _ = dream_chain.demo_trajectories(run, run.config())
    return trajectories[0]


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    """The probe on a private copy of the tiny run: (run, result, JSON path)."""
    torch.set_num_threads(1)
    run = private_copy(tiny_run, tmp_path_factory.mktemp("dream") / "run")
    result, path = dream.run_probe(run, chains=CHAINS, rollouts=1, max_steps=MAX_STEPS, progress=False)
    return run, result, path


def test_chaining_one_chunk_equals_the_one_chunk_imagination(agent, trajectory):
    features, chunk = trajectory.features[0], trajectory.chunks[0]
    (chained,) = dream_chain.dream_chain(agent, features, [chunk])
    assert torch.equal(chained, agent.imagine_prefix(features, [chunk], agent.horizon)[0])
    assert not torch.equal(chained, features)


def test_a_chain_of_two_imagines_the_second_chunk_from_the_first_output(agent, trajectory):
    features, (first, second) = trajectory.features[0], trajectory.chunks[:2]
    out = dream_chain.dream_chain(agent, features, [first, second])
    assert len(out) == 2 and out[1].shape == features.shape
    assert torch.equal(out[1], agent.imagine_prefix(out[0], [second], agent.horizon)[0])
    # the second link starts from the imagination, not from the frame that really followed
    assert not torch.equal(out[1], agent.imagine_prefix(trajectory.features[1], [second], agent.horizon)[0])


def test_dream_chain_refuses_bad_input(agent, trajectory):
    with pytest.raises(ValueError, match="non-empty list"):
        dream_chain.dream_chain(agent, trajectory.features[0], [])
    with pytest.raises(ValueError, match="chunk must have shape"):
        dream_chain.dream_chain(agent, trajectory.features[0], [trajectory.chunks[0][:3]])
    with pytest.raises(ValueError, match="features must be"):
        dream_chain.dream_chain(agent, trajectory.features[:2], [trajectory.chunks[0]])


def test_the_probe_scores_each_chain_link_against_the_frame_that_followed(tiny_run, trajectory):
    plan = dream.plan_probe(tiny_run, "stage3", CHAINS, None, 0, 8, None, 0)
    samples = dream_measure.Samples()
    dream_measure.measure_trajectory(plan, trajectory, 0, samples, strip=False)
    horizon, points = plan.config.action.horizon, trajectory.points
    assert trajectory.features.shape[0] == points >= CHAINS + 1 and trajectory.chunks.shape[1] == horizon
    expected = [(p, r) for r in range(1, CHAINS + 1) for p in range(points - 1) if p + r < points]
    assert list(zip(samples.start, samples.r)) == expected
    # the first start's r = 2 value is the two-chunk dream against the features two chunks on
    chained = dream_chain.dream_chain(plan.agent, trajectory.features[0], list(trajectory.chunks[:2]))
    at = expected.index((0, 2))
    target = trajectory.features[2]
    np.testing.assert_allclose(
        samples.values["dream"]["latent_l1"][at], float((chained[1] - target).abs().mean()), rtol=1e-5
    )
    copy = float((trajectory.features[0] - target).abs().double().mean())
    np.testing.assert_allclose(samples.values["copy_current"]["latent_l1"][at], copy, rtol=1e-9)


def test_run_probe_writes_rows_for_demos_and_rollouts_and_both_figures(measured):
    run, result, path = measured
    data = json.loads(path.read_text())
    assert (data["format"], data["probe"], data["chains"]) == ("eva-lab/probe/v1", "dream", CHAINS)
    for name in (data["figure"], data["filmstrip"]):
        assert (run / "probes" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data["frames"]["source"].startswith("held-out demonstrations (heldout/")
    assert [e["points"] for e in data["rollouts"]["episodes"]] == [MAX_STEPS // data["horizon"] + 1]
    for source in dream_chain.SOURCES:
        rows = [row for row in data["rows"] if row["source"] == source]
        assert [row["r"] for row in rows] == list(range(1, CHAINS + 1))
        assert all(a["chains"] >= b["chains"] for a, b in zip(rows, rows[1:]))
        for row in rows:
            assert row["steps_ahead"] == row["r"] * data["horizon"]
            for metric in dream_measure.METRICS:
                stats = row[metric] if metric != "ssim" else row["ssim"]
                assert all(s["low"] <= s["mean"] <= s["high"] and s["n"] == row["episodes"] for s in stats.values())
                change = row["dream_minus_copy"][metric]
                gap = stats["dream"]["mean"] - stats["copy_current"]["mean"]
                assert change["mean"] == pytest.approx(gap, abs=1e-9)
            assert set(row["ssim"]) == set(dream_measure.SSIM_CONDITIONS)
    assert result.to_dict()["rows"] == data["rows"]


def test_report_section_has_the_table_its_reading_and_both_figures(measured, tmp_path, tiny_run):
    run, _, _ = measured
    report = Report(RunDir(run))
    dream_section(report)
    tables = [b for b in report.blocks if isinstance(b, TableBlock)]
    assert len(tables) == 1 and tables[0].reading and "copy-current" in tables[0].reading
    assert len(tables[0].rows) == len(json.loads(RunDir(run).probe_result("dream").read_text())["rows"])
    assert len([b for b in report.blocks if isinstance(b, FigureBlock)]) == 2 and not report.missing
    empty = Report(RunDir(private_copy(tiny_run, tmp_path / "bare")))
    dream_section(empty)
    assert len(empty.missing) == 1 and "eva-lab probe dream" in empty.missing[0].command
    assert isinstance(empty.blocks[-1], Missing)


def _row(source: str, r: int, low: float, high: float, n: int = 5) -> dict:
    stats = {"mean": 0.0, "low": 0.0, "high": 0.0, "n": n}
    change = {"mean": (low + high) / 2, "low": low, "high": high, "n": n}
    return {
        "source": source,
        "r": r,
        "episodes": n,
        "latent_l1": {"dream": {**stats, "mean": 0.2 + change["mean"]}, "copy_current": {**stats, "mean": 0.2}},
        "dream_minus_copy": {"latent_l1": change},
    }


def test_reading_follows_the_paired_intervals():
    data = {"rows": [_row("demos", 1, -0.3, -0.1), _row("demos", 2, -0.2, -0.05), _row("demos", 3, -0.1, 0.1)]}
    text = dream_reading(data)
    assert "up to r = 2" in text and "at r = 3 it is not distinguishable at n = 5" in text
    data["rows"].append(_row("rollouts", 1, 0.1, 0.2, n=3))
    text = dream_reading(data)
    assert "closed-loop rollouts" in text and "already at r = 1 it is above copy-current" in text
    everywhere = dream_reading({"rows": [_row("demos", 1, -0.3, -0.1), _row("demos", 2, -0.3, -0.2)]})
    assert "at every r = 1..2" in everywhere and "not distinguishable" not in everywhere
    assert "no verdict" in dream_reading({"rows": [_row("demos", 1, -0.3, -0.3, n=1)]})


def test_bad_arguments_are_refused_before_any_work(tiny_run):
    with pytest.raises(ValueError, match="chains"):
        dream.measure_dream(tiny_run, chains=0, progress=False)
    with pytest.raises(ValueError, match="must divide the horizon"):
        dream.measure_dream(tiny_run, execute=3, progress=False)
    with pytest.raises(ValueError, match="checkpoint"):
        dream.measure_dream(tiny_run, checkpoint="../stage3", progress=False)


# -- the dashboard's dream mode: dream_rollout ----------------------------------------------------
ROUNDS, SEED = 3, 3


def moves(agent) -> np.ndarray:
    """A few fixed actions that take the episode off its start before it dreams."""
    return np.tile(np.linspace(-0.5, 0.5, agent.action_dim, dtype=np.float32), (5, 1))


def replayed(agent, actions: np.ndarray):
    """A fresh reach-v3 env from SEED with ``actions`` (clipped) executed, and its observation."""
    from eva_lab.envs import make_env

    env = make_env("reach-v3", resolution=agent.config.vision.resolution)
    env.reset(SEED)
    low, high = env.action_bounds
    for action in np.clip(actions, low, high):
        env.step(action, observe=False)
    return env, env.observe()


@pytest.fixture(scope="module")
def dreamed(agent):
    """A dream of ROUNDS chunks a few steps into an episode: (rollout, states before and after, o_t, instruction)."""
    env, observation = replayed(agent, moves(agent))
    with env:
        before = env.get_state().copy()
        rollout = dream.dream_rollout(agent, env, observation, env.instruction, chunks=ROUNDS, seed=SEED)
        return rollout, before, env.get_state().copy(), observation, env.instruction


def test_a_dream_chains_the_policys_own_proposals_as_dream_chain_does(agent, dreamed):
    from eva_lab.agent import Encoded

    rollout, _, _, observation, instruction = dreamed
    assert [d.r for d in rollout.rounds] == list(range(1, ROUNDS + 1))
    chained = dream_chain.dream_chain(agent, rollout.start, rollout.chunks)
    assert all(torch.equal(ours, theirs) for ours, theirs in zip((d.dreamed for d in rollout.rounds), chained))
    torch.testing.assert_close(rollout.start, agent.encode_observation(observation).features)
    # round r's chunk is the proposal from the last dream (round 1: from I_t) under round r's noise
    noise = dream.dream_noise("reach-v3", SEED, ROUNDS, agent.horizon, agent.action_dim)
    froms = [rollout.start] + [d.dreamed for d in rollout.rounds[:-1]]
    for d, features, sample in zip(rollout.rounds, froms, noise):
        decision = agent.decide(
            observation, instruction, mode="proposal", noise=sample, encoded=Encoded(features=features, ms=0.0)
        )
        np.testing.assert_array_equal(d.chunk, decision.proposal_actions)
    assert not np.array_equal(rollout.chunks[0], rollout.chunks[1])  # the second is proposed from a dream
    again = dream.dream_rollout(agent, *replayed(agent, moves(agent)), instruction, chunks=ROUNDS, seed=SEED)
    assert all(np.array_equal(a, b) for a, b in zip(again.chunks, rollout.chunks))  # deterministic noise


def test_the_simulator_executes_the_same_chunks_one_after_the_other_and_is_left_as_it_was(agent, dreamed):
    from eva_lab.futures import feature_mse

    rollout, before, after, _, _ = dreamed
    np.testing.assert_array_equal(after, before)  # bit for bit
    executed = moves(agent)
    for d in rollout.rounds:
        executed = np.concatenate([executed, d.chunk])
        env, observation = replayed(agent, executed)
        env.close()
        for view, image in observation.images.items():
            np.testing.assert_array_equal(d.true_images[view], image)
        torch.testing.assert_close(d.true_features, agent.encode_observation(observation).features)
        assert d.latent_error == float(feature_mse(d.dreamed, d.true_features))
        assert d.copy_error == float(feature_mse(rollout.start, d.true_features))
    data = json.loads(json.dumps(rollout.to_dict()))
    assert [r["r"] for r in data["rounds"]] == [1, 2, 3] and data["noise_decisions"][0] == dream.DREAM_NOISE_OFFSET + 1


def test_dream_rollout_refuses_bad_input(agent):
    env, observation = replayed(agent, moves(agent)[:1])
    with env:
        with pytest.raises(ValueError, match="chunks must be"):
            dream.dream_rollout(agent, env, observation, "reach", chunks=0)
        with pytest.raises(ValueError, match=r"one flow sample per round \(2\), got 1"):
            dream.dream_rollout(agent, env, observation, "reach", chunks=2, noise=[torch.zeros(1, 8, 4)])
