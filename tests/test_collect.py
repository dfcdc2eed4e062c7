"""Expert collection end to end: seeds, success filtering, retries, resume and the summary."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from eva_lab.data import collect as collect_module  # noqa: E402
from eva_lab.data.collect import CollectSummary, TaskSummary, collect, collect_demos, rollout  # noqa: E402
from eva_lab.data.demos import DemoFile  # noqa: E402
from eva_lab.envs import EVAL_SEED_OFFSET  # noqa: E402
from eva_lab.envs.instructions import INSTRUCTIONS  # noqa: E402
from eva_lab.envs.metaworld_env import MetaWorldEnv, expert  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402


def test_collect_two_reach_episodes_then_resume(tmp_path):
    run = tmp_path / "run"
    assert collect(run, tasks=("reach",), episodes_per_task=2, resolution=32, settle_steps=3) == 0
    with DemoFile(run / "demos.h5") as f:
        assert f.attrs["images_upright"] and f.attrs["resolution"] == 32
        demos = list(f)
        assert sorted(d.seed for d in demos) == [0, 1]
        first_actions = f.read("demo_0", images=False).actions
    for demo in demos:
        assert demo.success and demo.task == "reach-v3" and demo.instruction == INSTRUCTIONS["reach-v3"]
        assert demo.images["agentview"].shape == (demo.length, 32, 32, 3) and demo.images["agentview"].dtype == np.uint8
        assert demo.actions.shape == (demo.length, 4) and np.all(np.abs(demo.actions) <= 1)
        assert demo.states.shape[0] == demo.ee_pos.shape[0] == demo.length
        assert demo.dones[-1] and not demo.dones[:-1].any()
    summary = json.loads((run / "collect.json").read_text())
    assert summary["complete"] and summary["per_task"]["reach-v3"]["episodes"] == 2
    assert summary["per_task"]["reach-v3"]["expert_success_rate"] == 1.0
    assert summary["steps"] == sum(d.length for d in demos) == summary["this_call"]["steps"]
    assert summary["file_size_bytes"] == (run / "demos.h5").stat().st_size
    assert summary["this_call"]["steps_per_min_per_core"] > 0

    # Asking for one more episode collects only seed 2 and leaves the first two untouched.
    assert collect(run, tasks=("reach",), episodes_per_task=3, resolution=32, settle_steps=3) == 0
    with DemoFile(run / "demos.h5") as f:
        assert sorted(d.seed for d in f) == [0, 1, 2]
        np.testing.assert_array_equal(f.read("demo_0", images=False).actions, first_actions)
    assert json.loads((run / "collect.json").read_text())["this_call"]["steps"] < summary["steps"]
    with pytest.raises(ValueError, match="resolution"):
        collect(run, tasks=("reach",), episodes_per_task=3, resolution=64)


def test_library_returns_the_summary_and_the_command_writes_and_prints_it(tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    summary = collect_demos(run.root, tasks=("reach",), episodes_per_task=1, resolution=16, settle_steps=0)
    assert isinstance(summary, CollectSummary) and isinstance(summary.per_task["reach-v3"], TaskSummary)
    assert summary.complete and summary.episodes == 1 and summary.steps == summary.this_call.steps > 0
    assert summary.file_size_bytes == run.demos.stat().st_size
    assert capsys.readouterr().out == "", "the library function prints nothing"
    assert not run.collect_summary.exists(), "the library function writes only demos.h5"
    assert sorted(p.name for p in run.root.iterdir()) == ["demos.h5"]  # no temporary left behind

    # The command over it: nothing left to collect, so this call rolls out nothing.
    assert collect(run.root, tasks=("reach",), episodes_per_task=1, resolution=16, settle_steps=0) == 0
    assert capsys.readouterr().out == f"collect: 1 episodes, {summary.steps} steps in {run.demos} (complete)\n"
    stored = json.loads(run.collect_summary.read_text())
    assert stored["this_call"]["steps"] == 0
    without_call = {k: v for k, v in summary.to_dict().items() if k != "this_call"}
    assert {k: v for k, v in stored.items() if k != "this_call"} == without_call  # the same stored episodes


def test_failed_attempts_are_dropped_and_replaced_by_the_next_seed(tmp_path, monkeypatch):
    real = collect_module.rollout

    def seed_zero_fails(env, policy, seed, action_noise, settle_steps):
        demo = real(env, policy, seed, action_noise, settle_steps)
        demo.success = demo.success and seed != 0
        return demo

    monkeypatch.setattr(collect_module, "rollout", seed_zero_fails)
    run = tmp_path / "run"
    assert collect(run, tasks=("reach-v3",), episodes_per_task=2, resolution=32) == 0
    with DemoFile(run / "demos.h5") as f:
        assert sorted(d.seed for d in f) == [1, 2]
        assert json.loads(f.attrs["failed_episodes"])[0][:2] == ["reach-v3", 0]
    stats = json.loads((run / "collect.json").read_text())["per_task"]["reach-v3"]
    assert (stats["episodes"], stats["failures"], stats["attempts"]) == (2, 1, 3)
    assert stats["expert_success_rate"] == pytest.approx(2 / 3, abs=1e-4)


def test_rollout_is_reproducible_and_noise_is_seeded():
    with MetaWorldEnv("reach-v3", resolution=16) as env:
        policy = expert("reach-v3")
        clean = rollout(env, policy, 4, settle_steps=0)
        noisy = rollout(env, policy, 4, action_noise=0.2, settle_steps=0)
        again = rollout(env, policy, 4, action_noise=0.2, settle_steps=0)
    assert clean.success and noisy.success
    np.testing.assert_array_equal(noisy.actions, again.actions)
    n = min(clean.length, noisy.length)
    assert not np.array_equal(noisy.actions[:n], clean.actions[:n])
    assert np.all(np.abs(noisy.actions) <= 1)


def test_collect_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="episodes_per_task must be a positive integer, got 0"):
        collect(tmp_path, episodes_per_task=0)
    with pytest.raises(ValueError, match="workers must be a positive integer, got True"):
        collect(tmp_path, workers=True)
    with pytest.raises(ValueError, match="unknown suite"):
        collect(tmp_path, suite="mt11")
    with pytest.raises(ValueError, match="action_noise"):
        collect(tmp_path, action_noise=-0.1)
    with pytest.raises(ValueError, match="evaluation seeds"):
        collect(tmp_path, seed=EVAL_SEED_OFFSET - 5)
