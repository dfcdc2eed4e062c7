"""The case study script's step times: the steps file read, the record merged, the generated block written."""

from __future__ import annotations

import json

import pytest

from probes.case_study_times import main, merged, read_steps, times_text
from probes.goal_probe_table import markers

MACHINE = {"processor": "AMD EPYC", "cores": 2, "commit": "0123456789abcdef+dirty"}


def _steps(tmp_path, *lines):
    path = tmp_path / "steps.tsv"
    path.write_text("".join(line + "\n" for line in lines))
    return path


def test_a_steps_line_gives_its_minutes_loads_and_start(tmp_path):
    (step,) = read_steps(_steps(tmp_path, "collect\t100\t460.5\t2.5\t3.25\tfresh"))
    assert step["name"] == "collect" and step["minutes"] == pytest.approx(6.008333, abs=1e-6)
    assert step["load"] == [2.5, 3.25] and step["began"] == "fresh" and step["date"] == "1970-01-01 00:07 UTC"


@pytest.mark.parametrize(
    "line",
    ["collect\t100\t460", "collect\t100\tlater\t1\t1\tfresh", "collect\t500\t100\t1\t1\tfresh", "x\t1\t2\t1\t1\tnew"],
)
def test_a_bad_steps_line_is_named_with_its_line_number(tmp_path, line):
    with pytest.raises(ValueError, match=r"steps.tsv:2: .*" + repr(line).replace("\\", "\\\\")):
        read_steps(_steps(tmp_path, "ok\t1\t2\t0\t0\tfresh", line))


def test_a_rerun_step_replaces_only_its_own_measurement_and_keeps_the_order():
    first = [{"name": n, "minutes": m, "load": [1, 2], "began": "fresh", "date": "d"} for n, m in (("a", 1), ("b", 2))]
    record = merged({}, first, MACHINE)
    rerun = {**first[0], "minutes": 5.0, "began": "stored"}
    record = merged(record, [rerun, {**first[1], "name": "c"}], {**MACHINE, "commit": "new"})
    assert [s["name"] for s in record["steps"]] == ["a", "b", "c"]
    assert record["steps"][0]["minutes"] == 5.0 and record["steps"][0]["commit"] == "new"
    assert record["steps"][1]["commit"] == MACHINE["commit"]
    reordered = merged(record, [], MACHINE, order=["c", "a"])
    assert [s["name"] for s in reordered["steps"]] == ["c", "a", "b"]  # the script's order, others after


def test_the_block_sums_the_steps_and_says_which_found_stored_demonstrations():
    steps = [
        {"name": "collect", "minutes": 5.0, "load": [2.0, 3.0], "began": "stored", "date": "d"},
        {"name": "probe", "minutes": 2.4, "load": [4.0, 1.5], "began": "fresh", "date": "d"},
    ]
    text = times_text(merged({}, steps, MACHINE))
    assert "| collect | 5.0 | found its output stored | 2.0 / 3.0 | AMD EPYC, 2 cores |" in text
    assert "`0123456789ab+dirty`" in text
    assert "budget: 7 min" in text and "(collect)" in text and "from 1.5 to 4.0" in text


def test_the_command_fills_the_block_and_the_record_and_refuses_a_bad_file_untouched(tmp_path, capsys):
    begin, end = markers("times")
    document, record = tmp_path / "doc.md", tmp_path / "steps.json"
    document.write_text(f"intro\n{begin}\n{end}\nrest\n")
    args = ["--record", str(record), "--document", str(document)]
    assert main(["--steps", str(_steps(tmp_path, "collect\t0\t120\t1\t2\tfresh")), *args]) == 0
    text = document.read_text()
    assert "| collect | 2.0 | all its work |" in text and text.endswith(f"{end}\nrest\n")
    assert [s["name"] for s in json.loads(record.read_text())["steps"]] == ["collect"]
    saved = record.read_text()
    assert main(["--steps", str(_steps(tmp_path, "broken")), *args]) == 2
    assert "steps.tsv:1" in capsys.readouterr().err
    assert document.read_text() == text and record.read_text() == saved
