"""Linear probes: the ridge + CV on synthetic data, and the probe and its report section on the tiny run."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from probes import linear, linear_frames, linear_measure, linear_table, ridge  # noqa: E402
from reports.blocks import FigureBlock, Heading, Missing, Report, TableBlock  # noqa: E402
from reports.linear import linear_section  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402


def synthetic(noise: float, seed: int = 0, episodes: int = 12, frames: int = 40, width: int = 20):
    """Features, a target y = x w + noise, and the episode of each frame."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((episodes * frames, width))
    y = x @ rng.standard_normal((width, 3)) + noise * rng.standard_normal((episodes * frames, 3))
    return x, y, np.repeat(np.arange(episodes), frames)


def held_out_r2(x, y, groups, split: int = 9):
    fit, new = groups < split, groups >= split
    probe = ridge.fit_probe(x[fit], y[fit], groups[fit], x[new], ridge.DEFAULT_ALPHAS, folds=4, seed=0)
    weights = ridge.episode_weights(int(np.unique(groups[new]).size), 200, seed=0)
    scores = ridge.episode_scores(y[new], probe.predict_new, groups[new] - split, weights)
    return probe, ridge.interval(scores["r2"], int(new.sum()), int(np.unique(groups[new]).size))


def test_an_exact_linear_function_of_the_features_reaches_r2_near_one():
    x, y, groups = synthetic(noise=0.0)
    probe, r2 = held_out_r2(x, y, groups)
    assert r2["mean"] > 0.999 and r2["low"] > 0.999
    assert probe.alpha == min(ridge.DEFAULT_ALPHAS)  # nothing to regularise away


def test_random_features_score_at_most_zero():
    x, y, groups = synthetic(noise=0.0)
    noise = np.random.default_rng(1).standard_normal(x.shape)
    probe, r2 = held_out_r2(noise, y, groups)
    assert r2["mean"] <= 0.02
    assert probe.alpha > 100 * min(ridge.DEFAULT_ALPHAS)


def test_cross_validation_picks_a_larger_alpha_on_noisier_data():
    alphas = [held_out_r2(*synthetic(noise=s, seed=2, frames=8, width=60))[0].alpha for s in (0.1, 3.0, 30.0)]
    assert alphas[0] < alphas[1] < alphas[2]


def test_within_task_r2_is_zero_for_the_task_means_and_bootstrap_rows_resample_episodes():
    task = np.repeat([0, 1], 20)  # two tasks, four episodes of ten frames each
    episode = np.repeat(np.arange(4), 10)
    y = np.where(task[:, None] == 0, -5.0, 5.0) + np.random.default_rng(0).standard_normal((40, 2))
    task_means = np.stack([y[task == t].mean(axis=0) for t in task])
    weights = ridge.episode_weights(4, 50, seed=0)
    assert weights.shape == (51, 4) and np.all(weights[0] == 1) and np.all(weights[1:].sum(axis=1) == 4)
    scores = ridge.episode_scores(y, task_means, episode, weights, task=np.array([0, 0, 1, 1]))
    assert scores["r2"][0] > 0.9 and abs(scores["r2_task"][0]) < 1e-12
    np.testing.assert_allclose(scores["rmse"][0], np.sqrt(((y - task_means) ** 2).sum(axis=1).mean()))


def test_ridge_path_matches_the_normal_equations():
    x, y, _ = synthetic(noise=0.5, seed=3)
    alpha = 7.0
    xm, xs, ym, ys = x.mean(0), x.std(0), y.mean(0), y.std(0)
    z, t = (x - xm) / xs, (y - ym) / ys
    w = np.linalg.solve(z.T @ z + alpha * np.eye(z.shape[1]), z.T @ t)
    np.testing.assert_allclose(ridge.ridge_path(x, y, x[:5], [alpha])[0], (z[:5] @ w) * ys + ym, atol=1e-8)


def test_folds_split_by_episode_and_need_two_episodes():
    groups = np.repeat(np.arange(7), 5)
    fold = ridge.episode_folds(groups, 3, seed=0)
    assert all(np.unique(fold[groups == g]).size == 1 for g in range(7)) and set(fold) == {0, 1, 2}
    with pytest.raises(ValueError, match="at least 2 training episodes"):
        ridge.episode_folds(np.zeros(5, dtype=int), 3, seed=0)


def test_bad_alphas_are_refused():
    for bad in ([], [0.0, 1.0], "1", [float("nan")]):
        with pytest.raises(ValueError, match="alphas"):
            ridge.check_alphas(bad)


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    run = private_copy(tiny_run, tmp_path_factory.mktemp("linear") / "run")
    result, path = linear.run_probe(run, progress=False)
    return run, result, path


def test_probe_writes_every_representation_and_quantity(measured):
    run, result, path = measured
    data = json.loads(path.read_text())
    assert (data["format"], data["probe"]) == ("eva-lab/probe/v1", "linear")
    assert set(data["scores"]) == set(linear_measure.REPRESENTATIONS)
    assert set(data["quantities"]) == set(linear_frames.QUANTITIES)
    measured_names = [n for n, q in data["quantities"].items() if q["measured"]]
    assert {"ee", "gripper", "ee_future"} <= set(measured_names)
    assert not data["quantities"]["object2"]["measured"]  # reach-v3 has one object: its slot 2 is all zeros
    for rep in linear_measure.REPRESENTATIONS:
        assert set(data["scores"][rep]) == set(measured_names)
        ee = data["scores"][rep]["ee"]
        assert ee["alpha"] in data["settings"]["alphas"] and ee["rmse"]["mean"] > 0 and ee["r2_task"] is not None
        assert ee["episodes"] == data["frames"]["eval"]["episodes"] == 1
    horizon = json.loads((run / "config.json").read_text())["action"]["horizon"]
    assert data["scores"]["raw"]["ee_future"]["frames"] == data["frames"]["eval"]["frames"] - horizon
    assert set(data["differences"]) == {f"{a} - {b}" for a, b in linear_measure.COMPARISONS}
    assert (run / "probes" / data["figure"]).read_bytes()[:4] == b"\x89PNG"


def test_targets_are_the_stored_end_effector(tiny_run):
    from eva_lab.data.demos import DemoFile

    path = tiny_run / "heldout" / "demos.h5"
    with DemoFile(path) as demos:
        key = demos.keys()[0]
        demo = demos.read(key, images=False)
    task, obs, future = linear_frames.simulator_targets(path, [key], 8, 64)[key]
    assert task == demo.task
    np.testing.assert_allclose(obs[:, 0:3], demo.ee_pos, atol=1e-9)
    np.testing.assert_allclose(future[:-8], obs[8:, 0:3])
    assert np.all(np.isnan(future[-8:]))


def test_report_section_has_the_table_and_reading(measured):
    from eva_lab.run import RunDir

    run, result, _ = measured
    report = Report(RunDir(run))
    linear_section(report)
    assert isinstance(report.blocks[0], Heading) and not report.missing
    tables = [b for b in report.blocks if isinstance(b, TableBlock)]
    assert len(tables) == 1 and tables[0].reading and tables[0].rows
    assert tables[0].reading == linear_table.linear_reading(result.to_dict())
    assert any(isinstance(b, FigureBlock) for b in report.blocks)


def test_report_section_says_missing_without_a_result(tiny_run, tmp_path):
    from eva_lab.run import RunDir

    report = Report(RunDir(private_copy(tiny_run, tmp_path / "run")))
    linear_section(report)
    assert isinstance(report.blocks[-1], Missing) and "eva-lab probe linear" in report.blocks[-1].command


def test_reading_says_not_distinguishable_exactly_when_the_interval_contains_zero(measured):
    data = measured[1].to_dict()
    ref = "stage2 - raw"
    for low, high, expect in ((-0.1, 0.2, True), (0.05, 0.2, False), (-0.3, -0.01, False)):
        for name in data["differences"][ref]:
            data["differences"][ref][name] = {"mean": (low + high) / 2, "low": low, "high": high, "n": 20}
        assert ("not distinguishable at n = 20" in linear_table.linear_reading(data)) is expect
