"""Every bad input gets a clear error: exit status 2, one line naming the value, no traceback.

The cases live in ``tests/bad_inputs/<area>.py``; this module runs them all.
"""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import tests.bad_inputs as tables
from eva_lab.cli import main
from tests.bad_inputs import Case, Paths

CASES: list[Case] = [
    case
    for info in pkgutil.iter_modules(tables.__path__)
    for case in importlib.import_module(f"tests.bad_inputs.{info.name}").CASES
]


def test_the_tables_hold_at_least_sixty_distinct_cases():
    ids = [case.id for case in CASES]
    assert len(ids) >= 60 and len(set(ids)) == len(ids)


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in CASES])
def test_bad_input_is_refused_clearly(case: Case, tiny_run, tmp_path, capsys):
    paths = Paths(tmp=tmp_path, run=tiny_run)
    if case.call is not None:
        with pytest.raises(ValueError) as err:
            case.call(paths)
        message = str(err.value)
    else:
        try:
            code = main(case.argv(paths))
        except SystemExit as exit_:  # tyro rejects a malformed flag itself
            code = exit_.code
        out = capsys.readouterr()
        message = out.err
        assert code == case.code, f"exit {code}, expected {case.code}; stderr: {out.err!r}"
        assert "Traceback" not in out.err + out.out
        if case.one_line:
            assert len(message.strip().splitlines()) == 1, f"expected one line, got {message!r}"
    for name in case.expected(paths):
        assert name in message, f"{name!r} not named in {message!r}"


@pytest.mark.parametrize("folder", ["checkpoints", "features", "heldout", "onpolicy", "grounded"])
def test_a_run_folder_linked_outside_the_run_is_refused_where_its_path_is_resolved(tmp_path, folder):
    import os

    from eva_lab.run import RunDir

    run, elsewhere = RunDir(tmp_path / "run"), tmp_path / "elsewhere"
    run.root.mkdir()
    elsewhere.mkdir()
    resolve = {
        "checkpoints": lambda: run.checkpoint("stage3"),
        "features": lambda: run.vision_features("efficientnet-lite0", 64),
        "heldout": lambda: run.heldout.demos,
        "onpolicy": lambda: run.onpolicy.features,
        "grounded": lambda: run.grounded("abc"),
    }[folder]
    assert resolve().is_relative_to(run.root)  # absent: where it will be made
    os.symlink(elsewhere, run.root / folder)
    with pytest.raises(ValueError, match=f"{folder} resolves to {elsewhere}, outside the run"):
        resolve()
    (run.root / folder).unlink()
    (run.root / folder).mkdir()
    assert resolve().is_relative_to(run.root)
