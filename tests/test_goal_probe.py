"""The goal probe's cross-validated ridge on tiny synthetic episodes, its conditions and its document splice."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from probes.goal_probe import crossvalidated_predictions, parse_condition, scored
from probes.goal_probe_table import markdown_table, markers, splice


def _episodes(seed: int, episodes: int = 12, frames: int = 15, width: int = 40):
    """Per episode a constant 3-d target (like a goal) and features: the target mixed into every column, plus noise."""
    rng = np.random.default_rng(seed)
    goal = rng.normal(size=(episodes, 3))
    episode = np.repeat(np.arange(episodes), frames)
    mixing = rng.normal(size=(3, width))
    x = goal[episode] @ mixing + 0.05 * rng.normal(size=(len(episode), width))
    return torch.from_numpy(x), goal[episode], episode, rng


def test_a_target_written_into_the_features_is_decoded_on_held_out_episodes():
    x, y, episode, _ = _episodes(0)
    (prediction,) = crossvalidated_predictions(x, [y], episode, folds=4, components=10, seed=0)
    score = scored(y, prediction, episode, n_boot=200, seed=0)
    assert score["r2"]["mean"] > 0.95
    assert score["r2"]["low"] <= score["r2"]["mean"] <= score["r2"]["high"]
    assert score["episodes"] == 12 and score["frames"] == len(y)


def test_a_target_independent_of_the_features_is_not():
    x, _, episode, rng = _episodes(1)
    unrelated = rng.normal(size=(12, 3))[episode]
    (prediction,) = crossvalidated_predictions(x, [unrelated], episode, folds=4, components=10, seed=0)
    assert scored(unrelated, prediction, episode, n_boot=200, seed=0)["r2"]["mean"] < 0.2


def test_each_held_out_episode_is_predicted_without_its_own_frames():
    """Changing one episode's targets leaves that episode's predictions unchanged (it never fits its own)."""
    x, y, episode, _ = _episodes(2)
    changed = y.copy()
    changed[episode == 3] += 10.0
    a, b = crossvalidated_predictions(x, [y, changed], episode, folds=4, components=10, seed=0)
    np.testing.assert_allclose(a[episode == 3], b[episode == 3])
    assert not np.allclose(a[episode != 3], b[episode != 3])


def test_conditions_parse_and_bad_ones_are_named():
    assert parse_condition("224").resolution == 224 and parse_condition("224").goal_scale == 1.0
    assert parse_condition("128x3").goal_scale == 3.0
    assert parse_condition("128x0").goal_scale == 0.0
    for bad in ("big", "cache", "128x", "8", "128x-1"):
        with pytest.raises(ValueError, match=repr(bad)):
            parse_condition(bad)


def test_the_splice_replaces_only_the_generated_block(tmp_path):
    document = tmp_path / "doc.md"
    (begin, end), (other, other_end) = markers("a"), markers("b")
    document.write_text(f"intro\n{begin}\nold\n{end}\n{other}\nkept\n{other_end}\n")
    splice(document, "new table", "a")
    assert document.read_text() == f"intro\n{begin}\nnew table\n{end}\n{other}\nkept\n{other_end}\n"
    document.write_text("no markers\n")
    with pytest.raises(ValueError, match="markers"):
        splice(document, "x")
    assert document.read_text() == "no markers\n"


def test_the_table_has_a_row_per_condition_task_and_target():
    cell = {"r2": {"mean": 0.5, "low": 0.4, "high": 0.6}, "rmse": {"mean": 2.0, "low": 1.5, "high": 2.5}}
    reps = {"raw": {**cell, "frames": 10, "episodes": 2}, "random": {**cell, "frames": 10, "episodes": 2}}
    result = {
        "scores": {"cache": {"reach-v3": {"goal position": reps, "end-effector position": reps}}},
        "spread": {"reach-v3": {"goal position": 3.0, "end-effector position": 4.0}},
    }
    lines = markdown_table(result).splitlines()
    assert len(lines) == 4 and "0.50 [0.40, 0.60]" in lines[2] and "| 3.0 |" in lines[2]
