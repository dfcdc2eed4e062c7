"""The demo's pipeline in a second: ``demo()`` at the quick scale with a stand-in for the commands
it runs, so the order of the steps, their run directory, the summary file and a failing step are
checked without collecting or training anything (the real quick demo is in the slow tier)."""

from __future__ import annotations

import json

import pytest

import eva_lab.demo as demo_module
from eva_lab.provenance import hardware
from eva_lab.run import RunDir


def run_demo(tmp_path, monkeypatch, failing: tuple[str, str] | None = None) -> tuple[RunDir, list]:
    """Run the quick demo, recording each ``(command, args)``; the step ``failing`` (command, --stage) exits 1."""
    calls = []

    def stand_in(command: str, args: list[str]) -> int:
        calls.append((command, list(args)))
        return 1 if failing is not None and (command, stage(args)) == failing else 0

    monkeypatch.setattr(demo_module, "run_command", stand_in)
    run = RunDir(tmp_path / "run")
    if failing is None:
        assert demo_module.demo(run=run.root, quick=True, workers=1) == 0
    else:
        with pytest.raises(SystemExit, match="failed with exit 1"):
            demo_module.demo(run=run.root, quick=True, workers=1)
    return run, calls


def stage(args: list[str]) -> str | None:
    return args[args.index("--stage") + 1] if "--stage" in args else None


def option(args: list[str], name: str) -> str | None:
    return args[args.index(name) + 1] if name in args else None


def test_the_quick_demo_runs_every_step_once_in_order_on_its_run(tmp_path, monkeypatch):
    run, calls = run_demo(tmp_path, monkeypatch)
    commands = [command for command, _ in calls]
    assert commands[:3] == ["collect", "collect", "encode"] and commands[-1] == "report"
    assert "--held-out" in calls[1][1] and "--held-out" not in calls[0][1]
    assert [stage(args) for command, args in calls if command == "train"] == ["1", "2", "3"]
    assert [option(args, "--mode") for command, args in calls if command == "eval"] == ["proposal", "refined"]
    last_train = max(i for i, command in enumerate(commands) if command == "train")
    assert all(i > last_train for i, command in enumerate(commands) if command in ("eval", "probe", "report"))
    assert all(option(args, "--run") == str(run.root) for _, args in calls)
    assert option(calls[0][1], "--episodes-per-task") == str(demo_module.QUICK.episodes_per_task)
    summary = json.loads(run.demo_summary.read_text())
    assert [step["status"] for step in summary["steps"]] == ["ok"] * len(calls)
    assert run.config().name == demo_module.QUICK.preset


def test_a_task_with_its_own_demonstration_count_is_collected_to_it_and_the_held_out_set_is_not(tmp_path, monkeypatch):
    import dataclasses

    more = dataclasses.replace(demo_module.QUICK, task_episodes=("reach-v3=5",))
    monkeypatch.setattr(demo_module, "QUICK", more)
    _, calls = run_demo(tmp_path, monkeypatch)
    (training, _), (held_out, _) = [(args, i) for i, (command, args) in enumerate(calls) if command == "collect"]
    assert training[training.index("--task-episodes") + 1 :][:1] == ["reach-v3=5"]
    assert "--task-episodes" not in held_out and "--held-out" in held_out


def test_a_failed_step_stops_the_demo_and_the_summary_keeps_what_ran(tmp_path, monkeypatch):
    run, calls = run_demo(tmp_path, monkeypatch, failing=("train", "2"))
    assert calls[-1][0] == "train" and stage(calls[-1][1]) == "2"  # nothing after the failed step
    steps = json.loads(run.demo_summary.read_text())["steps"]
    assert [step["status"] for step in steps] == ["ok"] * (len(calls) - 1) + ["exit 1"]
    assert steps[-1]["name"] == "train stage 2"


def test_the_summary_names_its_machine_and_a_rerun_keeps_the_earlier_demos_times(tmp_path, monkeypatch, capsys):
    run, _ = run_demo(tmp_path, monkeypatch)
    first = json.loads(run.demo_summary.read_text())
    assert first["machine"] == hardware() and first["commit"] and first["started"] and first["earlier"] == []
    run_demo(tmp_path, monkeypatch)
    second = json.loads(run.demo_summary.read_text())
    assert second["earlier"] == [{k: v for k, v in first.items() if k != "earlier"}]
    run.demo_summary.write_text("{not json")
    capsys.readouterr()
    run_demo(tmp_path, monkeypatch)
    assert json.loads(run.demo_summary.read_text())["earlier"] == []
    said = "".join(capsys.readouterr().out.split())  # the console wraps long paths anywhere
    assert "couldnotberead" in said and "keptitas" in said and "demo.json.damaged" in said
    assert (run.root / "demo.json.damaged").read_text() == "{not json"  # kept, not overwritten
