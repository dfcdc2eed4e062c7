"""Expert collection end to end: seeds, success filtering, retries, resume and the summary."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from eva_lab.data import expert_rollout  # noqa: E402
from eva_lab.data.collect import collect, collect_demos  # noqa: E402
from eva_lab.data.collect_summary import CollectSummary, TaskSummary  # noqa: E402
from eva_lab.data.demos import DemoFile  # noqa: E402
from eva_lab.data.expert_rollout import rollout  # noqa: E402
from eva_lab.data.workers import cpu_cores  # noqa: E402
from eva_lab.envs import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET  # noqa: E402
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
    assert stored["this_call"]["steps"] == 0 and stored["calls"] == [stored["this_call"]]  # the library wrote none
    without_call = {k: v for k, v in summary.to_dict().items() if k not in ("this_call", "calls")}
    assert {k: v for k, v in stored.items() if k not in ("this_call", "calls")} == without_call  # the same episodes


def test_failed_attempts_are_dropped_and_replaced_by_the_next_seed(tmp_path, monkeypatch):
    real = expert_rollout.rollout

    def seed_zero_fails(env, policy, seed, action_noise, settle_steps):
        demo = real(env, policy, seed, action_noise, settle_steps)
        demo.success = demo.success and seed != 0
        return demo

    monkeypatch.setattr(expert_rollout, "rollout", seed_zero_fails)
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
    with pytest.raises(ValueError, match="held-out seeds start at HELDOUT_SEED_OFFSET=500000"):
        collect(tmp_path, seed=EVAL_SEED_OFFSET - 5)
    with pytest.raises(ValueError, match="held_out must be true or false, got 1"):
        collect_demos(tmp_path, held_out=1)


def file_contents(path) -> tuple[dict, list[tuple]]:
    """Everything a later step reads from a demos.h5: file attributes and every demo, in key order."""
    with DemoFile(path) as f:
        demos = [
            (
                demo.key,
                demo.task,
                demo.seed,
                demo.instruction,
                demo.success,
                demo.actions.tobytes(),
                demo.states.tobytes(),
                demo.ee_pos.tobytes(),
                demo.dones.tobytes(),
                *(demo.images[view].tobytes() for view in sorted(demo.images)),
            )
            for demo in f
        ]
        return dict(f.attrs), demos


TWO_TASKS = {"tasks": ("reach", "drawer-close"), "episodes_per_task": 2, "resolution": 16, "settle_steps": 0}


def first_reach_seed_fails(real):
    def rollout_(env, policy, seed, action_noise, settle_steps):
        demo = real(env, policy, seed, action_noise, settle_steps)
        demo.success = demo.success and (env.task, seed) != ("reach-v3", 0)
        return demo

    return rollout_


def test_killed_collection_resumes_to_exactly_the_file_of_an_uninterrupted_one(tmp_path, monkeypatch):
    real = expert_rollout.rollout
    monkeypatch.setattr(expert_rollout, "rollout", first_reach_seed_fails(real))
    whole = RunDir(tmp_path / "whole")
    assert collect_demos(whole.root, **TWO_TASKS).complete

    calls = []

    def killed_on_the_fourth_rollout(env, policy, seed, action_noise, settle_steps):
        calls.append(seed)
        if len(calls) == 4:  # reach: seed 0 fails, seeds 1 and 2 kept; killed in drawer-close's first rollout
            raise KeyboardInterrupt
        return first_reach_seed_fails(real)(env, policy, seed, action_noise, settle_steps)

    monkeypatch.setattr(expert_rollout, "rollout", killed_on_the_fourth_rollout)
    resumed = RunDir(tmp_path / "resumed")
    with pytest.raises(KeyboardInterrupt):
        collect_demos(resumed.root, **TWO_TASKS)
    assert not resumed.demos.exists(), "a killed collection publishes no demos.h5 for later steps to accept"
    assert len(list((resumed.root / "demos.h5.parts").glob("*.h5"))) == 2

    monkeypatch.setattr(expert_rollout, "rollout", first_reach_seed_fails(real))
    with pytest.raises(
        ValueError, match=r"demos.h5.parts holds unmerged episodes collected with resolution=16, not 32"
    ):
        collect_demos(resumed.root, **{**TWO_TASKS, "resolution": 32})
    summary = collect_demos(resumed.root, **TWO_TASKS)
    assert summary.complete and summary.this_call.steps < collect_demos(whole.root, **TWO_TASKS).steps
    assert file_contents(resumed.demos) == file_contents(whole.demos)
    assert sorted(p.name for p in resumed.root.iterdir()) == ["demos.h5"]


def test_a_failed_collection_leaves_nothing_behind(tmp_path, monkeypatch):
    def renderer_fails(*args, **kwargs):
        raise ValueError("MuJoCo cannot render 16 px images offscreen on this machine")

    monkeypatch.setattr(expert_rollout, "rollout", renderer_fails)
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="cannot render"):
        collect(run, tasks=("reach",), episodes_per_task=1, resolution=16)
    assert not run.exists(), "no demos.h5 stamped with the failed settings, no collect.json, no empty folder"


def test_bad_numbers_are_refused_before_anything_is_created(tmp_path):
    run = tmp_path / "new"
    cores = cpu_cores()
    for kwargs, message in [
        ({"resolution": 0}, r"resolution must be an image side in pixels from 1 to 2048 .* got 0"),
        ({"resolution": 100_000}, r"from 1 to 2048 \(MAX_RESOLUTION.* got 100000"),
        ({"workers": 0}, "workers must be a positive integer, got 0"),
        ({"workers": cores + 1}, rf"at most the {cores} CPU core\(s\) of this machine .* got {cores + 1}"),
        ({"episodes_per_task": 400_000}, r"episodes_per_task=400000 needs demonstration seeds up to 1200000"),
        # Training seeds stop where the on-policy range starts, not at the held-out or evaluation range.
        (
            {"seed": ONPOLICY_SEED_OFFSET - 2, "episodes_per_task": 1},
            r"needs demonstration seeds up to 400001 .* ONPOLICY_SEED_OFFSET=400000",
        ),
        (
            {"held_out": True, "seed": EVAL_SEED_OFFSET - HELDOUT_SEED_OFFSET - 2, "episodes_per_task": 1},
            r"needs held-out seeds up to 1000001 .* the evaluation seeds start at EVAL_SEED_OFFSET=1000000",
        ),
        ({"action_noise": float("nan")}, r"action_noise must be a standard deviation in \[0, 1\), got nan"),
        ({"seed": -1}, "seed must be an integer >= 0, got -1"),
        ({"tasks": ("fly",)}, "unknown Meta-World task 'fly'"),
        ({"tasks": ("reach", "reach-v3")}, r"tasks names \['reach-v3'\] more than once"),
    ]:
        with pytest.raises(ValueError, match=message):
            collect(run, **kwargs)
    assert not run.exists()


@pytest.mark.parametrize("damage", ["truncated", "random bytes"])
def test_a_damaged_demos_file_is_named_with_the_step_that_rebuilds_it(tmp_path, damage):
    run = RunDir(tmp_path / "run")
    collect_demos(run.root, tasks=("reach",), episodes_per_task=1, resolution=16, settle_steps=0)
    data = run.demos.read_bytes()
    run.demos.write_bytes(data[: len(data) // 2] if damage == "truncated" else os.urandom(len(data)))
    expected = "truncated" if damage == "truncated" else "corrupt or not HDF5"
    with pytest.raises(ValueError, match=rf"demos.h5 is not a readable HDF5 file \({expected}.*eva-lab collect --run"):
        collect(run.root, tasks=("reach",), episodes_per_task=2, resolution=16, settle_steps=0)


def test_the_held_out_set_has_its_own_seeds_and_folder_and_never_touches_the_training_demos(tmp_path, capsys):
    run = RunDir(tmp_path / "run")
    settings = {"tasks": ("reach",), "resolution": 16, "settle_steps": 0}
    assert collect(run.root, episodes_per_task=2, **settings) == 0
    training, training_bytes = file_contents(run.demos), run.demos.read_bytes()
    training_summary = run.collect_summary.read_text()
    capsys.readouterr()

    assert collect(run.root, episodes_per_task=2, held_out=True, **settings) == 0
    assert capsys.readouterr().out.endswith(f"in {run.heldout.demos} (complete)\n")
    assert run.demos.read_bytes() == training_bytes and run.collect_summary.read_text() == training_summary
    assert sorted(p.name for p in run.root.iterdir()) == ["collect.json", "demos.h5", "heldout"]
    assert sorted(p.name for p in run.heldout.root.iterdir()) == ["collect.json", "demos.h5"]
    with DemoFile(run.heldout.demos) as f:
        heldout_seeds = sorted(d.seed for d in f)
        assert f.attrs["split"] == "heldout" and f.attrs["resolution"] == 16
    training_seeds = {seed for _, _, seed, *_ in training[1]}
    assert all(HELDOUT_SEED_OFFSET <= seed < EVAL_SEED_OFFSET for seed in heldout_seeds) and len(heldout_seeds) == 2
    assert training_seeds.isdisjoint(heldout_seeds) and max(training_seeds) < ONPOLICY_SEED_OFFSET
    summary = json.loads(run.heldout.collect_summary.read_text())
    assert summary["complete"] and summary["episodes"] == 2 and summary["settings"]["split"] == "heldout"
    assert f"[{HELDOUT_SEED_OFFSET}, {EVAL_SEED_OFFSET})" in summary["seeds"]
    assert f"[0, {ONPOLICY_SEED_OFFSET})" in json.loads(training_summary)["seeds"]

    # Resumable like the training set: one more episode is one more held-out seed, the rest untouched.
    again = collect_demos(run.root, episodes_per_task=3, held_out=True, **settings)
    with DemoFile(run.heldout.demos) as f:
        assert sorted(d.seed for d in f)[:2] == heldout_seeds and again.episodes == 3
    assert run.demos.read_bytes() == training_bytes


def test_the_held_out_set_is_collected_at_the_training_resolution(tmp_path):
    run = RunDir(tmp_path / "run")
    collect_demos(run.root, tasks=("reach",), episodes_per_task=1, resolution=16, settle_steps=0)
    with pytest.raises(ValueError, match=r"resolution=32 but the training demonstrations in .*demos.h5 .* at 16 px"):
        collect_demos(run.root, tasks=("reach",), episodes_per_task=1, resolution=32, held_out=True)
    assert not run.heldout.root.exists(), "refused before anything is created"
