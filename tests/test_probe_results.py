"""Probe results are never replaced silently: a result of other settings is kept beside the new one."""

from __future__ import annotations

import inspect
import json
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from eva_lab.run import RunDir
from probes.common import FORMAT, write_result
from probes.front_door import front_door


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


# -- a probe command's request: reused on a match, its own file otherwise, --overwrite keeps the old ----------------


def _fake_probe(calls: list):
    """A probe command that counts its measurements, prints a table line and writes its result."""

    def command(run: Path, frames: int = 2, seed: int = 0, workers: int = 1) -> int:
        """A fake probe.

        Args:
            run: The run directory.
            frames: Frames measured.
            seed: Seed.
            workers: Processes.
        """
        calls.append(frames)
        RunDir(run).probes.mkdir(exist_ok=True)
        RunDir(run).probe_figure("linear").write_text(f"figure of {frames} frames")
        result = {"settings": {"frames": frames}, "value": len(calls), "figure": "linear.png"}
        path = write_result(RunDir(run), "linear", result)
        print(f"| frames {frames} | value {len(calls)} |")
        print(f"probe linear: wrote {path}")
        print("\rlinear:   0%|\rlinear: 100%|", file=sys.stderr)  # a progress bar: not kept
        if seed:
            print(f"violated at seed {seed}", file=sys.stderr)
        return 1 if seed else 0

    return front_door("linear", command)


def _run(tmp_path) -> RunDir:
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.normalization.write_text('{"mean": 0}')
    return run


def _stored(run: RunDir) -> dict[str, dict]:
    return {path.name: json.loads(path.read_text()) for path in run.probes.glob("linear*.json")}


def test_a_matching_request_is_reused_without_measuring(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    assert probe(run=run.root, seed=1) == 1
    first = capsys.readouterr().out
    assert probe(run=run.root, seed=1, workers=2) == 1  # workers do not change a result; the exit status is kept
    again, errors = capsys.readouterr()
    assert calls == [2] and errors == "violated at seed 1\n"
    assert again.startswith(first) and "probe linear: reused" in again and "--overwrite" in again
    (record,) = _stored(run).values()
    assert record["request"]["settings"] == {"frames": 2, "seed": 1} and record["exit_status"] == 1


def test_a_differing_request_writes_its_own_file_and_keeps_the_first(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    probe(run=run.root, frames=5)
    stored = _stored(run)
    assert calls == [2, 5] and len(stored) == 2 and stored["linear.json"]["settings"] == {"frames": 2}
    (other,) = (name for name in stored if name != "linear.json")
    assert re.fullmatch(r"linear-[0-9a-f]{10}\.json", other) and stored[other]["settings"] == {"frames": 5}
    figure = stored[other]["figure"]  # its figure is its own: the report's is not drawn over
    assert figure == other.replace(".json", ".png") and stored["linear.json"]["figure"] == "linear.png"
    assert (run.probes / figure).read_text() == "figure of 5 frames"
    assert run.probe_figure("linear").read_text() == "figure of 2 frames"
    assert run.probe_results("linear") == [run.probe_result("linear"), run.probes / other]
    probe(run=run.root)
    probe(run=run.root, frames=5)
    assert calls == [2, 5] and capsys.readouterr().out.count("reused") == 2


def test_the_default_request_takes_the_reports_file_and_moves_another_to_its_own(tmp_path):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root, frames=5)  # while there is none, the first result is the one the report reads
    assert _stored(run)["linear.json"]["settings"] == {"frames": 5}
    probe(run=run.root)
    stored = _stored(run)
    assert stored["linear.json"]["settings"] == {"frames": 2} and len(stored) == 2
    (moved,) = (record for name, record in stored.items() if name != "linear.json")
    assert (run.probes / moved["figure"]).read_text() == "figure of 5 frames"  # its figure moved with it
    assert run.probe_figure("linear").read_text() == "figure of 2 frames"
    probe(run=run.root, frames=5)
    assert calls == [5, 2] and not list(run.probes.glob("*.replaced-*"))


def test_overwrite_measures_again_and_keeps_the_old_file_beside(tmp_path):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    probe(run=run.root, overwrite=True)
    (kept,) = run.probes.glob("linear.json.replaced-*")
    assert calls == [2, 2] and json.loads(kept.read_text())["value"] == 1 and _stored(run)["linear.json"]["value"] == 2


def test_a_result_whose_inputs_changed_is_measured_again(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    run.normalization.write_text('{"mean": 1}')
    probe(run=run.root)
    (kept,) = run.probes.glob("linear.json.replaced-*")
    assert calls == [2, 2] and "normalization.json" in capsys.readouterr().out
    assert json.loads(kept.read_text())["request"]["inputs"] != _stored(run)["linear.json"]["request"]["inputs"]


def test_a_request_that_fails_before_writing_moves_nothing(tmp_path):
    run, calls = _run(tmp_path), []
    _fake_probe(calls)(run=run.root, frames=5)

    def failing(run: Path, frames: int = 2) -> int:
        raise ValueError("bad input")

    with pytest.raises(ValueError, match="bad input"):
        front_door("linear", failing)(run=run.root)
    assert list(_stored(run)) == ["linear.json"] and _stored(run)["linear.json"]["settings"] == {"frames": 5}


def test_every_probe_command_takes_overwrite_and_keeps_its_flags():
    from eva_lab.cli import member
    from probes.cli import COMMANDS, invariance

    for name, target in COMMANDS.items():
        parameters = inspect.signature(member("probe", name, target)).parameters
        assert parameters["overwrite"].default is False and "run" in parameters, name
    door = inspect.signature(COMMANDS["invariance"]).parameters
    assert list(door) == [*inspect.signature(invariance).parameters, "overwrite"]


def test_the_probe_command_reuses_through_the_dispatcher_and_recomputes_with_overwrite(tmp_path, monkeypatch, capsys):
    import probes.heatmap
    from eva_lab.cli import main

    run, calls = _run(tmp_path), []

    def measure(run_dir, **settings):
        calls.append(settings)
        result = SimpleNamespace(settings={"images": settings["frames"]}, representations=[])
        return result, write_result(RunDir(run_dir), "heatmap", {"settings": settings})

    monkeypatch.setattr(probes.heatmap, "run_probe", measure)
    argv = ["probe", "heatmap", "--run", str(run.root), "--frames", "3"]
    assert main(argv) == 0 and main(argv) == 0
    out = capsys.readouterr().out
    assert len(calls) == 1 and out.count("probe heatmap: reused") == 1
    assert out.count("activation mass on robot + objects (3 images)") == 2  # the table, and again when reused
    assert main([*argv, "--overwrite"]) == 0 and len(calls) == 2
    assert len(list(run.probes.glob("heatmap.json.replaced-*"))) == 1
