"""Probe results are never replaced silently: a result of other settings is kept beside the new one."""

from __future__ import annotations

import json

from eva_lab.run import RunDir
from probes.common import FORMAT, write_result


def _kept(run: RunDir) -> list:
    return sorted(run.probes.glob("linear.json.replaced-*"))


def test_a_result_of_other_settings_is_kept_beside_and_named_by_the_new_one(tmp_path):
    run = RunDir(tmp_path / "run")
    first = {"settings": {"tasks": ["reach-v3", "push-v3"], "episodes": 2}, "accuracy": 0.5}
    path = write_result(run, "linear", first)
    assert json.loads(path.read_text()) == {"format": FORMAT, "probe": "linear", **first}

    again = {"settings": {"tasks": ["push-v3", "reach-v3"], "episodes": 2}, "accuracy": 0.6}
    write_result(run, "linear", again)  # the same request (tasks a set), measured again: replaced in place
    assert not _kept(run) and json.loads(path.read_text())["accuracy"] == 0.6 and "replaces" not in path.read_text()

    other = {"settings": {"tasks": ["reach-v3"], "episodes": 2, "split": "validation"}, "accuracy": 0.9}
    write_result(run, "linear", other)
    (kept,) = _kept(run)
    assert json.loads(kept.read_text()) == {"format": FORMAT, "probe": "linear", **again}
    stored = json.loads(path.read_text())
    assert stored["accuracy"] == 0.9 and stored["replaces"] == {"file": kept.name, "settings": ["split", "tasks"]}


def test_a_file_that_is_no_probe_result_is_simply_replaced(tmp_path):
    run = RunDir(tmp_path / "run")
    run.probes.mkdir(parents=True)
    run.probe_result("linear").write_text("not json")
    write_result(run, "linear", {"settings": {"episodes": 1}})
    assert not _kept(run) and json.loads(run.probe_result("linear").read_text())["settings"] == {"episodes": 1}
