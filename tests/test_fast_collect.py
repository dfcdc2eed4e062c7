"""Collection in seconds: the real ``collect_demos`` (seed plan, rollout, failed attempts replaced by
the next seed, the stored demonstrations and the summary) with a stand-in environment and expert in
place of Meta-World, whose episodes succeed or fail by their seed."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import eva_lab.data.collect as collect_module
import eva_lab.data.expert_rollout as expert_rollout
from eva_lab.data.demos import DemoFile
from eva_lab.envs import demo_seed
from eva_lab.run import RunDir
from tests.stand_ins import StandInEnv

STEPS_TO_SUCCESS, MAX_STEPS, SETTLE = 3, 6, 1


def fails(seed: int) -> bool:
    """The starts the stand-in expert never solves."""
    return seed % 3 == 0


@pytest.fixture
def stand_in_collect(monkeypatch):
    """``collect_demos`` with a :class:`StandInEnv` solved after ``STEPS_TO_SUCCESS`` steps unless the
    start :func:`fails`, and a constant expert, in place of Meta-World's."""

    def solved(seed: int, t: int, action) -> bool:
        return t >= STEPS_TO_SUCCESS and not fails(seed)

    def stand_in_env(task: str, resolution: int) -> StandInEnv:
        return StandInEnv(task, solved, resolution, MAX_STEPS)

    monkeypatch.setattr(expert_rollout, "MetaWorldEnv", stand_in_env)
    monkeypatch.setattr(expert_rollout, "expert", lambda task: lambda env: np.full(4, 0.5, np.float32))
    return collect_module.collect_demos


@pytest.fixture
def stand_in_command(stand_in_collect):
    """``eva-lab collect``'s function (it writes ``collect.json``) over the stand-in environment."""
    return collect_module.collect


def test_failed_starts_are_replaced_by_the_next_seed_and_successes_stored(stand_in_collect, tmp_path):
    summary = stand_in_collect(
        tmp_path / "run", tasks=("reach-v3",), episodes_per_task=3, resolution=8, settle_steps=SETTLE
    )
    attempts = [demo_seed(i) for i in range(10)]
    kept = [seed for seed in attempts if not fails(seed)][:3]
    tried = attempts[: attempts.index(kept[-1]) + 1]
    with DemoFile(tmp_path / "run" / "demos.h5") as demos:
        stored = sorted(demos, key=lambda d: d.seed)
        assert [d.seed for d in stored] == kept
        for demo in stored:
            assert demo.success and demo.length == STEPS_TO_SUCCESS + SETTLE
            assert demo.images["agentview"].shape == (demo.length, 8, 8, 3)
            np.testing.assert_array_equal(demo.images["eye_in_hand"][:, 0, 0, 0], np.arange(demo.length))
            np.testing.assert_array_equal(demo.actions, np.full((demo.length, 4), 0.5, np.float32))
    task = summary.per_task["reach-v3"]
    assert (task.episodes, task.failures, task.attempts) == (3, len(tried) - 3, len(tried))
    assert summary.complete and summary.episodes == 3
    assert summary.expert_success_rate == pytest.approx(3 / len(tried), abs=1e-4)


def test_other_tasks_are_refused_and_more_episodes_extend_the_statistics(stand_in_command, tmp_path):
    run = RunDir(tmp_path / "run")
    small = {"resolution": 8, "settle_steps": SETTLE}
    assert stand_in_command(run.root, tasks=("reach",), episodes_per_task=1, **small) == 0
    before = run.demos.read_bytes()
    for tasks, shown in [(("push",), "'push-v3'"), (("reach", "push"), "'push-v3,reach-v3'")]:
        with pytest.raises(ValueError, match=rf"written with tasks='reach-v3', not {shown}; use a new run directory"):
            stand_in_command(run.root, tasks=tasks, episodes_per_task=1, **small)
    assert run.demos.read_bytes() == before and not (run.root / "demos.h5.parts").exists()
    with h5py.File(run.demos, "a") as f:  # a set collected before the file recorded its tasks
        del f["data"].attrs["tasks"]
    refused = r"holds the tasks \['reach-v3'\], not \['push-v3', 'reach-v3'\]; .*--tasks reach-v3"
    with pytest.raises(ValueError, match=refused):
        stand_in_command(run.root, tasks=("reach", "push"), episodes_per_task=1, **small)
    assert stand_in_command(run.root, tasks=("reach",), episodes_per_task=2, **small) == 0
    summary = json.loads(run.collect_summary.read_text())
    assert summary["per_task"]["reach-v3"]["episodes"] == 2 and len(summary["calls"]) == 2
    assert summary["calls"][-1] == summary["this_call"] and summary["calls"][0]["steps"] > 0
    failed_steps = summary["per_task"]["reach-v3"]["failures"] * MAX_STEPS  # a failed start runs to the limit
    assert sum(call["steps"] for call in summary["calls"]) == summary["steps"] + failed_steps


def test_a_damaged_episode_is_refused_before_any_attempt_is_made(stand_in_command, tmp_path, monkeypatch):
    run = RunDir(tmp_path / "run")
    stand_in_command(run.root, tasks=("reach",), episodes_per_task=1, resolution=8, settle_steps=SETTLE)
    with h5py.File(run.demos, "a") as f:
        del f["data/demo_0/actions"]
    before = run.demos.read_bytes()

    def no_rollout(*args, **kwargs):
        raise AssertionError("an attempt was made on a damaged file")

    monkeypatch.setattr(expert_rollout, "rollout", no_rollout)
    with pytest.raises(ValueError, match=r"demos.h5 is damaged: demo 'demo_0' cannot be read .*eva-lab collect"):
        stand_in_command(run.root, tasks=("reach",), episodes_per_task=3, resolution=8, settle_steps=SETTLE)
    assert run.demos.read_bytes() == before and not (run.root / "demos.h5.parts").exists()


def test_a_task_whose_expert_never_succeeds_still_belongs_to_its_set(stand_in_command, tmp_path, monkeypatch):
    def never_push(task: str, resolution: int) -> StandInEnv:
        solved = lambda seed, t, action: task != "push-v3" and t >= STEPS_TO_SUCCESS  # noqa: E731
        return StandInEnv(task, solved, resolution, MAX_STEPS)

    monkeypatch.setattr(expert_rollout, "MetaWorldEnv", never_push)
    run = RunDir(tmp_path / "run")
    flags = {"tasks": ("reach", "push"), "episodes_per_task": 1, "resolution": 8, "settle_steps": SETTLE}
    assert stand_in_command(run.root, **flags) == 1  # push-v3 has no episode, only failed attempts
    assert stand_in_command(run.root, **flags) == 1  # the same set again: accepted, nothing left to try
    with DemoFile(run.demos) as demos:
        assert {demos.read(key, images=False).task for key in demos.keys()} == {"reach-v3"}


def test_a_task_named_with_its_own_count_collects_that_many_and_the_others_theirs(stand_in_command, tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    small = {"resolution": 8, "settle_steps": SETTLE, "tasks": ("reach", "push")}
    assert stand_in_command(run.root, episodes_per_task=2, task_episodes=("reach=4",), **small) == 0
    with DemoFile(run.demos) as demos:
        seeds = {task: sorted(d.seed for d in demos if d.task == task) for task in ("reach-v3", "push-v3")}
    fresh = [demo_seed(i) for i in range(12) if not fails(demo_seed(i))]
    assert seeds == {"reach-v3": fresh[:4], "push-v3": fresh[:2]}  # the same seeds a task collects alone
    summary = json.loads(run.collect_summary.read_text())
    assert summary["complete"] and summary["episodes_per_task"] == 2 and summary["task_episodes"] == {"reach-v3": 4}
    # More of the named task later adds only its episodes; a count the set already holds collects nothing.
    assert stand_in_command(run.root, episodes_per_task=2, task_episodes=("reach-v3=5",), **small) == 0
    with DemoFile(run.demos) as demos:
        assert sorted(d.seed for d in demos if d.task == "reach-v3") == fresh[:5]
        assert len(list(demos)) == 7
    capsys.readouterr()
    assert stand_in_command(run.root, episodes_per_task=3, task_episodes=("reach=5",), **small) == 0
    assert "8 episodes" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("entry", "refused"),
    [
        ("reach", r"'reach' is not TASK=N with N a positive count, e.g. reach-v3=100"),
        ("reach=0", r"'reach=0' is not TASK=N"),
        ("reach=many", r"'reach=many' is not TASK=N"),
        ("drawer-close=3", r"names drawer-close-v3, which is not collected here \(\['reach-v3', 'push-v3'\]\)"),
        ("reach=3,reach-v3=4", r"names reach-v3 more than once"),
    ],
)
def test_a_bad_own_count_is_refused_before_anything_is_created(stand_in_command, tmp_path, entry, refused):
    run = RunDir(tmp_path / "run")
    with pytest.raises(ValueError, match=refused):
        stand_in_command(
            run.root, tasks=("reach", "push"), episodes_per_task=2, task_episodes=tuple(entry.split(",")), resolution=8
        )
    assert not run.root.exists() or not any(run.root.iterdir())


def test_an_own_count_beyond_the_seed_range_is_refused(stand_in_command, tmp_path):
    with pytest.raises(ValueError, match=r"seed=0 with episodes_per_task=200000 needs demonstration seeds"):
        stand_in_command(tmp_path / "run", tasks=("reach",), episodes_per_task=2, task_episodes=("reach=200000",))
