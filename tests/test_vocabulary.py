"""One name per concept across every command, one default per name, and the old names as working aliases."""

from __future__ import annotations

import inspect
import io
import typing
from pathlib import Path
from types import SimpleNamespace

import pytest

from eva_lab.cli import commands, main, member
from eva_lab.envs.base import EVAL_SEED_OFFSET
from eva_lab.futures import Future
from eva_lab.vocabulary import DEPRECATED, translate

AMBIGUOUS = {"steps", "k"}
"""Names that meant different things in different commands (Euler, training or integration steps; K)."""

DEFAULTS = {
    "device": {"cpu"},
    "seed": {0, None},
    "start_seed": {EVAL_SEED_OFFSET},
    "euler_steps": {None},
    "train_steps": {None, (100, 200, 400)},
    "execute": {8, None},
    "chunk": {"refined"},
    "future": {"imagined"},
}
"""Every default each concept's name may have (``None``: the configured one, e.g. the stored clean evaluation's K or
the run's training seed; the decoder curve's training steps are its list of lengths)."""


def _functions() -> dict[str, object]:
    found = {}
    for name, entry in sorted(commands().items()):
        target = entry.load()
        if callable(target):
            found[name] = target
        else:
            found.update({f"{name} {sub}": member(name, sub, value) for sub, value in target.items()})
    return found


COMMANDS = _functions()


def _parameters(command: str) -> dict[str, inspect.Parameter]:
    return dict(inspect.signature(COMMANDS[command], eval_str=True).parameters)


def test_every_command_is_walked():
    assert {"eval", "record", "dashboard", "train", "bench", "decoder train", "probe ablate"} <= set(COMMANDS)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_concept_has_one_name_and_one_default(command):
    parameters = _parameters(command)
    assert not AMBIGUOUS & set(parameters), f"{command} still names {AMBIGUOUS & set(parameters)}"
    for name, parameter in parameters.items():
        if name in DEFAULTS:
            assert parameter.default in DEFAULTS[name], f"{command} --{name} defaults to {parameter.default!r}"
    if "execute" in parameters:
        assert typing.get_args(parameters["execute"].annotation) in ((), (int, type(None))), command
    if "future" in parameters:
        assert parameters["future"].annotation == Future, f"{command} --future is not eva_lab.futures.Future"
    if "futures" in parameters:
        assert parameters["futures"].annotation == tuple[Future, ...], f"{command} --futures"


@pytest.mark.parametrize("command", sorted(DEPRECATED))
def test_old_names_are_aliases_of_flags_the_command_has(command):
    parameters = {"--" + name.replace("_", "-") for name in _parameters(command)}
    for alias in DEPRECATED[command]:
        assert alias.new in parameters, f"{command}: {alias.new} is not one of its flags"
        assert alias.old not in parameters or alias.values, f"{command}: {alias.old} is still its own flag"


def test_record_old_flags_reach_the_recorder_as_the_new_ones(monkeypatch, capsys, tmp_path):
    import dashboards.recorder

    calls = []

    def fake_record(run, out, episodes, task, start_seed, checkpoint, settings, *rest):
        calls.append((start_seed, settings.execute, settings.mode, settings.steps))
        return SimpleNamespace(episodes=1, perturbation=None, decisions=1, successes=0, future="imagined", videos=())

    monkeypatch.setattr(dashboards.recorder, "record_rollouts", fake_record)
    old = ["--run", str(tmp_path), "--k", "4", "--execute", "proposal", "--steps=2", "--seed", "7"]
    new = ["--run", str(tmp_path), "--execute", "4", "--chunk", "proposal", "--euler-steps=2", "--start-seed", "7"]
    assert main(["record", *new]) == 0
    assert capsys.readouterr().err == ""
    assert main(["record", *old]) == 0
    assert calls == [(7, 4, "proposal", 2)] * 2
    assert capsys.readouterr().err.splitlines() == [
        "eva-lab record: --k is deprecated; use --execute",
        "eva-lab record: --execute is deprecated; use --chunk",
        "eva-lab record: --steps is deprecated; use --euler-steps",
        "eva-lab record: --seed is deprecated; use --start-seed",
    ]


def test_the_new_execute_is_not_taken_for_the_old_one():
    stderr = io.StringIO()
    assert translate("record", ["--execute", "3", "--execute=refined"], stderr) == ["--execute", "3", "--chunk=refined"]
    assert stderr.getvalue().splitlines() == ["eva-lab record: --execute is deprecated; use --chunk"]


def test_a_command_without_old_names_is_left_alone():
    stderr = io.StringIO()
    args = ["--run", "r", "--steps", "3"]
    assert translate("collect", args, stderr) == args
    assert stderr.getvalue() == ""


def test_an_old_name_is_said_once():
    stderr = io.StringIO()
    translated = translate("decoder curve", ["--steps", "1", "--steps", "2"], stderr)
    assert translated == ["--train-steps", "1", "--train-steps", "2"]
    assert stderr.getvalue().count("deprecated") == 1


def test_eval_flags_are_the_requests_fields_under_the_vocabularys_names():
    import dataclasses

    from eva_lab.eval.evaluate import EvalRequest

    names = {"steps": "euler_steps", "perturbation": "perturb"}
    parameters = _parameters("eval")
    assert list(parameters) == ["run", *(names.get(f.name, f.name) for f in dataclasses.fields(EvalRequest))]
    for field in dataclasses.fields(EvalRequest):
        assert parameters[names.get(field.name, field.name)].default == field.default, field.name


def test_eval_and_train_pass_their_settings_dataclass_built_from_the_flags(monkeypatch, tmp_path, capsys):
    import eva_lab.eval.cli
    import eva_lab.train.cli
    from eva_lab.train.pipeline import train_checkpoint

    seen = []

    def stop(*args, **kwargs):
        seen.append((args, kwargs))
        raise ValueError("stopped before any work")

    monkeypatch.setattr(eva_lab.eval.cli, "plan_evaluation", stop)
    monkeypatch.setattr(eva_lab.train.cli, "train_checkpoint", stop)
    run = str(tmp_path / "run")
    assert main(["eval", "--run", run, "--steps", "3", "--perturb", "camera", "--tasks", "a", "b"]) == 2
    assert main(["train", "--run", run, "--stage", "2", "--steps", "5", "--no-bf16"]) == 2
    assert "stopped before any work" in capsys.readouterr().err
    (_, request), _ = seen[0]
    assert (request.steps, request.perturbation, request.tasks, request.execute) == (3, "camera:1", ("a", "b"), 8)
    args, kwargs = seen[1]
    assert args == (Path(run),) and set(kwargs) < set(inspect.signature(train_checkpoint).parameters)
    assert (kwargs["stage"], kwargs["steps"], kwargs["bf16"], kwargs["device"]) == (2, 5, False, "cpu")


def test_a_bad_setting_is_refused_by_the_settings_dataclass_itself(tmp_path, capsys):
    assert main(["eval", "--run", str(tmp_path / "run"), "--execute", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eva-lab eval: ") and "execute" in err and err.count("\n") == 1
