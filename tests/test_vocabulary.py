"""One name per concept across every command, one default per name, and the old names as working aliases."""

from __future__ import annotations

import inspect
import io
import typing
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
