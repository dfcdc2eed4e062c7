"""The distinct-goal tests of the goal probe on tiny synthetic data and a fake environment: the goal sampler, the
shared episode plan, the noisy rollout, the held-out-goal split and what it tells apart from held-out episodes, and
the generated block the command fills."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

from eva_lab.envs.base import demo_seed
from probes.goal_count import (
    GoalFrames,
    count_study,
    episode_plan,
    noisy_rollout,
    repeated_goals,
    split_predictions,
    split_scores,
    starts_study,
)
from probes.goal_count_table import count_table, starts_table

SETTINGS = {"folds": 4, "components": 12, "seed": 0, "n_boot": 200}


@pytest.mark.parametrize("distinct", [1, 3, 10, 20, 80])
def test_the_sampler_uses_exactly_the_requested_goals_each_as_often_as_the_others_within_one(distinct):
    goals = repeated_goals(distinct, 80)
    counts = Counter(goals.tolist())
    assert len(goals) == 80 and sorted(counts) == list(range(distinct))
    assert max(counts.values()) - min(counts.values()) <= 1


def test_the_sampler_refuses_more_goals_than_episodes_and_non_positive_counts():
    with pytest.raises(ValueError, match="11 distinct goals need at least as many episodes, got 10"):
        repeated_goals(11, 10)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="distinct goals"):
            repeated_goals(bad, 10)


def test_the_plan_holds_every_counts_episodes_once_and_nothing_else():
    counts, episodes = (10, 20, 40, 80), 80
    plan = episode_plan(counts, episodes)
    assert len(plan) == len(set(plan)) == 10 * 8 + 10 * 4 + 20 * 2 + 40  # the counts share their episodes
    for count in counts:
        wanted = {(int(g), i // count) for i, g in enumerate(repeated_goals(count, episodes))}
        assert len(wanted) == episodes and wanted <= set(plan)
        assert {g for g, _ in wanted} == set(range(count))
    assert {g for g, _ in plan} == set(range(80))


class _FakeEnv:
    """A point that moves by its actions towards a goal drawn from the reset seed; succeeds within 0.05."""

    task = "reach-v3"
    max_steps = 40
    action_bounds = (-np.ones(4, dtype=np.float32), np.ones(4, dtype=np.float32))

    def reset(self, seed: int) -> None:
        self.seed, self.position = seed, np.zeros(3)
        self.goal = np.random.default_rng(seed).uniform(-1, 1, size=3)

    def get_state(self) -> np.ndarray:
        return np.r_[self.position, self.goal]

    @property
    def policy_observation(self) -> np.ndarray:
        return np.r_[self.position, np.zeros(33), self.goal]

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[None, bool, bool]:
        assert not observe  # nothing is rendered during the rollout
        self.position = self.position + 0.2 * action[:3]
        return None, bool(np.linalg.norm(self.position - self.goal) < 0.05), False


def _towards(env: _FakeEnv) -> np.ndarray:
    return np.r_[np.clip(5 * (env.goal - env.position), -1, 1), 0.0]


def test_a_repeat_of_a_goal_starts_from_its_seed_and_takes_its_own_noisy_path():
    env = _FakeEnv()
    first, observed, _ = noisy_rollout(env, _towards, goal=3, repeat=0, noise=0.3)
    assert env.seed == demo_seed(3)
    again, _, _ = noisy_rollout(env, _towards, goal=3, repeat=0, noise=0.3)
    other, _, _ = noisy_rollout(env, _towards, goal=3, repeat=1, noise=0.3)
    np.testing.assert_array_equal(first, again)  # a (goal, repeat) is reproducible
    np.testing.assert_array_equal(first[0], other[0])  # the same start, goal included
    assert first.shape != other.shape or not np.allclose(first, other)  # another path
    np.testing.assert_array_equal(observed[:, 36:39], first[:, 3:])  # the goal observed at every state
    np.testing.assert_array_equal(first[0, :3], np.zeros(3))  # the first state is the start, before any step


def test_without_noise_a_repeat_is_the_same_path():
    env = _FakeEnv()
    a, _, success = noisy_rollout(env, _towards, goal=5, repeat=0, noise=0.0)
    b, _, _ = noisy_rollout(env, _towards, goal=5, repeat=4, noise=0.0)
    np.testing.assert_array_equal(a, b)
    assert success and len(a) < env.max_steps


def _frames(code: str, distinct: int = 12, repeats: int = 3, per_episode: int = 5, seed: int = 0) -> GoalFrames:
    """Episodes of ``distinct`` goals, each repeated; features linear in the goal (``code="position"``) or a random
    code of the goal's identity that says nothing of where it is (``code="identity"``), plus per-frame noise."""
    rng = np.random.default_rng(seed)
    goals = rng.normal(size=(distinct, 3)) * 10
    episode_goal = np.repeat(np.arange(distinct), repeats)
    episode = np.repeat(np.arange(len(episode_goal)), per_episode)
    goal = episode_goal[episode]
    width = 30
    if code == "position":
        x = goals[goal] @ rng.normal(size=(3, width))
    else:
        x = rng.normal(size=(distinct, width))[goal] * 10
    x = x + 0.1 * rng.normal(size=(len(goal), width))
    ee = rng.normal(size=(len(goal), 3))
    return GoalFrames({"128": torch.from_numpy(x)}, goals[goal], ee, episode, goal)


def test_held_out_goals_never_predict_a_goal_from_its_own_frames_held_out_episodes_do():
    """Changing every frame's target of goal 2 (all its repeats) leaves goal 2's held-out-goal predictions
    unchanged, but changes its held-out-episode predictions (its other repeats are in their fits)."""
    frames = _frames("identity")
    changed = frames.goal_cm.copy()
    changed[frames.goal == 2] += 50.0
    x = frames.features["128"]
    (a, b), groups = split_predictions(x, [frames.goal_cm, changed], frames, "goals", SETTINGS)
    np.testing.assert_array_equal(groups, frames.goal)
    np.testing.assert_allclose(a[frames.goal == 2], b[frames.goal == 2])
    (a, b), groups = split_predictions(x, [frames.goal_cm, changed], frames, "episodes", SETTINGS)
    np.testing.assert_array_equal(groups, frames.episode)
    assert not np.allclose(a[frames.goal == 2], b[frames.goal == 2])
    with pytest.raises(ValueError, match="'frames'"):
        split_predictions(x, [frames.goal_cm], frames, "frames", SETTINGS)


def test_a_code_of_goal_identity_is_read_on_held_out_episodes_but_not_on_held_out_goals():
    memorised = split_scores(_frames("identity"), "128", "episodes", SETTINGS)["goal"]["raw"]["r2"]["mean"]
    unseen = split_scores(_frames("identity"), "128", "goals", SETTINGS)["goal"]["raw"]["r2"]["mean"]
    assert memorised > 0.9 and unseen < 0.2


def test_a_goal_linear_in_the_features_is_read_on_held_out_goals_too():
    scores = split_scores(_frames("position"), "128", "goals", SETTINGS)
    assert scores["goal"]["raw"]["r2"]["mean"] > 0.95
    assert scores["goal"]["random"]["r2"]["mean"] < 0.2
    assert scores["goal"]["raw"]["episodes"] == 12  # the interval resamples goals


def test_bad_settings_are_refused_before_any_rollout():
    probe = dict(SETTINGS)
    with pytest.raises(ValueError, match="noise -1"):
        count_study(8, [4, 8], [], stride=10, noise=-1.0, **probe)
    with pytest.raises(ValueError, match="9 distinct goals need at least as many episodes, got 8"):
        count_study(8, [4, 9], [], stride=10, noise=0.1, **probe)
    with pytest.raises(ValueError, match="2 distinct goals are too few for 4-fold"):
        count_study(8, [2, 8], [], stride=10, noise=0.1, **probe)
    with pytest.raises(ValueError, match="stride"):
        count_study(8, [8], [], stride=0, noise=0.1, **probe)
    with pytest.raises(ValueError, match="2 starts are too few"):
        starts_study([2, 50], [], **probe)


def test_the_table_has_a_row_per_condition_and_count_with_the_episodes_not_the_goals():
    cell = {"r2": {"mean": 0.5, "low": 0.4, "high": 0.6}, "rmse": {"mean": 2.0, "low": 1.5, "high": 2.5}}

    def scores(episodes: int) -> dict:
        rep = {**cell, "frames": 100, "episodes": episodes}
        return {"goal": {"raw": rep, "random": rep}, "end-effector": {"raw": rep, "random": rep}}

    counts = {"10": {"episodes": scores(80), "goals": scores(10)}, "80": {"episodes": scores(80), "goals": scores(80)}}
    result = {"scores": {"128": counts}, "spread": {"10": 9.0, "80": 9.5}, "settings": {"episodes": 80}}
    lines = count_table(result).splitlines()
    assert len(lines) == 4
    assert lines[2].startswith("| `128` | 10 | 8 | 0.50 [0.40, 0.60]") and lines[2].endswith("| 9.0 | 100 / 80 |")


def test_the_starts_rows_go_by_count_even_from_a_file_that_sorted_the_counts_as_text():
    cell = {"r2": {"mean": 0.5, "low": 0.4, "high": 0.6}, "rmse": {"mean": 2.0, "low": 1.5, "high": 2.5}}
    rep = {**cell, "frames": 10, "episodes": 10}
    result = {"scores": {"128": {"100": {"raw": rep, "random": rep}, "50": {"raw": rep, "random": rep}}}}
    result["spread"] = {"100": 1.0, "50": 2.0}
    rows = starts_table(result).splitlines()[2:]
    assert [row.split(" | ")[1] for row in rows] == ["50", "100"]


class _FakeRenderEnv(_FakeEnv):
    """:class:`_FakeEnv` that renders its state (each view's image is the state, so features show what was drawn)."""

    def __init__(self, *args, **kwargs) -> None:
        self.reset(0)

    def _restore_state(self, state: np.ndarray) -> None:
        self.position, self.goal = state[:3].copy(), state[3:].copy()

    def render(self, views, resolution):
        return {view: self.get_state()[None, :].copy() for view in views}

    def close(self) -> None:
        pass


@pytest.fixture
def fake_scene(monkeypatch):
    """probes.goal_count on the fake environment and expert, with the views' images as their features."""
    import probes.goal_count as goal_count

    monkeypatch.setattr(goal_count, "make_env", _FakeRenderEnv)
    monkeypatch.setattr(goal_count, "expert", lambda task: _towards)
    monkeypatch.setattr(goal_count, "vision_encoder", lambda name: None)
    monkeypatch.setattr(goal_count, "encode_views", lambda _, images, views: torch.from_numpy(images[views[0]]))
    return goal_count


def test_the_starts_are_each_seeds_first_frame_before_any_step(fake_scene):
    from probes.goal_probe import Condition

    frames = fake_scene.start_frames(5, [Condition("128", 128)])
    env = _FakeEnv()
    np.testing.assert_array_equal(frames.goal, np.arange(5))
    np.testing.assert_array_equal(frames.episode, np.arange(5))
    for goal in range(5):
        env.reset(demo_seed(goal))
        np.testing.assert_array_equal(frames.features["128"][goal].numpy(), env.get_state())
        np.testing.assert_allclose(frames.goal_cm[goal], env.goal * 100.0)
    np.testing.assert_array_equal(frames.ee_cm, np.zeros((5, 3)))  # the hand where every start puts it


def test_the_episodes_frames_are_every_strideth_state_from_the_first(fake_scene):
    from probes.goal_probe import Condition

    plan = [(0, 0), (0, 1), (1, 0)]
    frames = fake_scene.episode_frames(plan, [Condition("128", 128)], stride=3, noise=0.3)
    env = _FakeEnv()
    for i, (goal, repeat) in enumerate(plan):
        states, _, _ = noisy_rollout(env, _towards, goal, repeat, 0.3)
        mine = frames.episode == i
        np.testing.assert_array_equal(frames.features["128"][torch.from_numpy(mine)].numpy(), states[::3])
        assert set(frames.goal[mine]) == {goal}
    assert frames.succeeded == 3


def _document(tmp_path, *blocks: str):
    from probes.goal_probe_table import markers

    document = tmp_path / "doc.md"
    document.write_text("".join(f"{begin}\nold {name}\n{end}\n" for name in blocks for begin, end in [markers(name)]))
    return document


@pytest.mark.parametrize("block", [None, "goal-count-160"])
def test_the_episodes_table_fills_the_named_block_and_leaves_the_others_as_they_were(fake_scene, tmp_path, block):
    document = _document(tmp_path, "goal-count", "goal-count-160")
    args = ["episodes", "--episodes", "8", "--distinct", "4", "8", "--conditions", "128", "--stride", "5"]
    args += ["--folds", "2", "--components", "3", "--n-boot", "20", "--out", str(tmp_path / "out")]
    args += ["--document", str(document)] + (["--block", block] if block else [])
    assert fake_scene.main(args) == 0
    filled, kept = (block, "goal-count") if block else ("goal-count", "goal-count-160")
    text = document.read_text()
    assert f"old {kept}\n" in text and f"old {filled}\n" not in text
    assert "| `128` | 8 | 1 |" in text and "8 reach episodes per row" in text
    assert (tmp_path / "out" / "goal-count.json").is_file()


def test_a_block_the_document_lacks_is_refused_before_any_rollout(fake_scene, tmp_path, capsys, monkeypatch):
    document = _document(tmp_path, "goal-count")
    before = document.read_text()
    monkeypatch.setattr(fake_scene, "episode_frames", lambda *a: pytest.fail("rolled out before checking --block"))
    args = ["episodes", "--episodes", "8", "--distinct", "4", "8", "--out", str(tmp_path / "out")]
    assert fake_scene.main(args + ["--document", str(document), "--block", "goal-count-160"]) == 2
    assert "--block goal-count-160" in capsys.readouterr().err
    assert document.read_text() == before and not (tmp_path / "out").exists()
