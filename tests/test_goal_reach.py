"""Where the hand goes against where the goal is (``probes.goal_reach``): the tracking statistics on endpoints
whose answer is known, the expert's endpoints on real reach starts, and the command's refusals."""

from __future__ import annotations

import numpy as np
import pytest

from probes import goal_reach


def _episodes(finals: np.ndarray, goals: np.ndarray, success: bool = False) -> list[dict]:
    return [
        {"seed": i, "goal": g.tolist(), "final": f.tolist(), "success": success}
        for i, (f, g) in enumerate(zip(finals, goals))
    ]


@pytest.fixture
def goals():
    return np.random.default_rng(0).normal([0.0, 0.8, 0.15], 0.05, size=(30, 3))


def test_a_hand_that_ends_at_the_goal_has_slope_one_and_one_that_ignores_it_slope_zero(goals):
    follows = goal_reach.tracking(_episodes(goals, goals, success=True), n_boot=300)
    for axis in goal_reach.AXES:
        assert follows[f"slope {axis}"]["mean"] == pytest.approx(1.0)
    assert follows["final distance to goal cm"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert follows["success"]["mean"] == 1.0 and follows["episodes"] == 30
    fixed = np.tile([0.0, 0.8, 0.15], (30, 1)) + np.random.default_rng(1).normal(0, 1e-3, (30, 3))
    ignores = goal_reach.tracking(_episodes(fixed, goals), n_boot=300)
    for axis in goal_reach.AXES:
        slope = ignores[f"slope {axis}"]
        assert abs(slope["mean"]) < 0.1 and slope["low"] < 0 < slope["high"]
    spread = ignores["goal spread cm"]
    assert ignores["final distance to goal cm"]["mean"] == pytest.approx(spread, rel=0.05)
    half = goal_reach.tracking(_episodes(0.5 * goals + 0.5 * goals.mean(axis=0), goals), n_boot=300)
    assert half["slope x"]["mean"] == pytest.approx(0.5) and half["slope x"]["low"] < 0.5 < half["slope x"]["high"]


def test_an_axis_the_target_never_moves_along_has_no_slope(goals):
    level = goals.copy()
    level[:, 2] = 0.115  # a button always at one height
    result = goal_reach.tracking(_episodes(level, level), n_boot=200)
    assert result["slope z"] is None and result["slope x"]["mean"] == pytest.approx(1.0)
    assert "| — |" in goal_reach.table({"button": result})


def test_tracking_refuses_too_few_episodes(goals):
    with pytest.raises(ValueError, match="at least 3 episodes to fit a slope, got 2"):
        goal_reach.tracking(_episodes(goals[:2], goals[:2]))


def test_a_policy_is_named_by_its_run_checkpoint_and_mode():
    here = goal_reach.Path("runs/demo")
    assert goal_reach.policy_entry("stage2", here) == (here, "stage2", "proposal")
    assert goal_reach.policy_entry("runs/x@stage3:refined", here) == (goal_reach.Path("runs/x"), "stage3", "refined")
    for bad in ("@stage2", "stage2:imagined", "runs/x@"):
        with pytest.raises(ValueError, match=r"is not \[RUN@\]CHECKPOINT\[:MODE\]"):
            goal_reach.policy_entry(bad, here)


def test_the_command_refuses_bad_input_before_any_rollout(tmp_path, capsys):
    assert goal_reach.main(["--run", str(tmp_path), "--starts", "0", "--out", str(tmp_path / "o")]) == 2
    assert "starts must be a positive integer" in capsys.readouterr().err
    document = tmp_path / "doc.md"
    document.write_text("no markers\n")
    args = ["--run", str(tmp_path), "--out", str(tmp_path / "o"), "--document", str(document)]
    assert goal_reach.main(args) == 2 and "must hold the markers" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow(reason="rolls out Meta-World's reach expert")
def test_the_scripted_expert_ends_each_episode_at_its_goal():
    episodes = goal_reach.expert_endpoints(4, "validation", 200)
    assert [e["seed"] for e in episodes] == [goal_reach.eval_seed(i, "validation") for i in range(4)]
    assert len({tuple(e["goal"]) for e in episodes}) == 4  # four starts, four goals
    for e in episodes:
        assert e["success"] and np.linalg.norm(np.subtract(e["final"], e["goal"])) < 0.05


@pytest.mark.slow(reason="rolls out Meta-World's button-press expert")
def test_the_button_is_the_target_of_button_press():
    (episode,) = goal_reach.expert_endpoints(1, "validation", 200, task="button-press-topdown-v3")
    assert episode["success"]
    assert np.linalg.norm(np.subtract(episode["final"][:2], episode["goal"][:2])) < 0.03  # over the button
