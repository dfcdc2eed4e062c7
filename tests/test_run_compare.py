"""Runs trained on other demonstrations against a baseline run: the evaluation files each seed reads, the
pairing by seed, the pooled statistics, the refusals and the document block (``probes.run_compare``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eva_lab.eval.results import FORMAT
from eva_lab.eval.seeds import compare_seeds
from eva_lab.run import RunDir
from probes import run_compare

TASKS = ("reach-v3", "door-open-v3")


def _run(root: Path, demos: dict[str, int], outcomes: dict[int, dict[str, list[int]]], split: str) -> Path:
    """A run with ``collect.json`` (``demos`` episodes per task) and one ``stage2`` evaluation per seed."""
    run = RunDir(root)
    run.eval.mkdir(parents=True)
    run.collect_summary.write_text(json.dumps({"per_task": {t: {"episodes": n} for t, n in demos.items()}}))
    for seed, per_task in outcomes.items():
        checkpoint = run_compare.checkpoint_of("stage2", seed)
        settings = {"format": FORMAT, "checkpoint": checkpoint, "mode": "proposal", "steps": 5, "execute": 8}
        episodes = [
            {"task": task, "seed": 1_000_000 + i, "success": bool(o)}
            for task, values in per_task.items()
            for i, o in enumerate(values)
        ]
        name = run_compare.result_name(checkpoint, split=split, **run_compare.EVALUATION)
        run.eval_result(name).write_text(json.dumps({"settings": {**settings, "rounds": 1}, "episodes": episodes}))
    return root


def _outcomes(rng: np.random.Generator, rates: dict[str, float], seeds: int) -> dict[int, dict[str, list[int]]]:
    return {s: {t: (rng.random(30) < r).astype(int).tolist() for t, r in rates.items()} for s in range(seeds)}


@pytest.fixture
def runs(tmp_path):
    rng = np.random.default_rng(0)
    demos = dict.fromkeys(TASKS, 25)
    base = _run(tmp_path / "demo", demos, _outcomes(rng, {"reach-v3": 0.3, "door-open-v3": 0.9}, 2), "validation")
    more = {**demos, "reach-v3": 100}
    better = _run(tmp_path / "more", more, _outcomes(rng, {"reach-v3": 0.9, "door-open-v3": 0.9}, 2), "validation")
    return base, better


def test_each_run_is_paired_with_the_baseline_seed_by_seed_as_compare_seeds_pools_them(runs):
    base, better = runs
    result = run_compare.compare_runs(base, {"reach x4": (better, None)}, "stage2", [0, 1], "validation", n_boot=2_000)
    row = result["runs"]["reach x4"]
    files = [
        (
            run_compare.evaluation_file(base, "stage2", s, "validation"),
            run_compare.evaluation_file(better, "stage2", s, "validation"),
        )
        for s in (0, 1)
    ]
    assert files[1][0].name == "stage2-seed-1_proposal_s5_k8_t200_validation.json"
    expected = compare_seeds(files, ["seed 0", "seed 1"], n_boot=2_000).to_dict()
    assert {key: row[key] for key in expected} == expected
    assert row["per_task"]["reach-v3"]["pooled"]["low"] > 0  # reach gained, beyond the interval
    assert row["demonstrations"]["reach-v3"] == 100 and result["baseline"]["demonstrations"]["reach-v3"] == 25
    table = run_compare.markdown_table(result)
    assert "| reach x4 | `stage2` | reach 100 | 2 | 60 |" in table


def test_a_missing_evaluation_names_the_command_that_writes_it(runs, tmp_path):
    base, better = runs
    with pytest.raises(ValueError, match=r"stage2-seed-2_proposal.*eva-lab eval --run .* --checkpoint stage2-seed-2"):
        run_compare.compare_runs(base, {"more": (better, None)}, "stage2", [0, 2], "validation")
    with pytest.raises(ValueError, match=r"_t200\.json does not exist"):  # the test split: none evaluated
        run_compare.compare_runs(base, {"more": (better, None)}, "stage2", [0], "test")
    with pytest.raises(ValueError, match=r"is not LABEL=RUN or LABEL=RUN@CHECKPOINT"):
        run_compare.parse_runs(["runs/more"])
    with pytest.raises(ValueError, match=r"names the label 'a' twice"):
        run_compare.parse_runs(["a=x", "a=y"])
    with pytest.raises(ValueError, match=r"'a=x@' is not LABEL=RUN or LABEL=RUN@CHECKPOINT"):
        run_compare.parse_runs(["a=x@"])
    assert run_compare.parse_runs(["raw=runs/demo@stage2-raw-features", "more=runs/m"]) == {
        "raw": (Path("runs/demo"), "stage2-raw-features"),
        "more": (Path("runs/m"), None),
    }


def test_a_run_named_with_its_own_checkpoint_is_read_from_that_checkpoints_evaluations(runs):
    base, _ = runs
    (base / "eval" / "stage2_proposal_s5_k8_t200_validation.json").replace(
        base / "eval" / "stage2-raw-features_proposal_s5_k8_t200_validation.json"
    )
    with pytest.raises(ValueError, match=r"stage2_proposal_s5_k8_t200_validation\.json does not exist"):
        run_compare.compare_runs(base, {"raw": (base, "stage2-raw-features")}, "stage2", [0], "validation")


def test_the_command_writes_the_result_figure_and_block_and_refuses_without_touching_the_document(runs, tmp_path):
    base, better = runs
    document = tmp_path / "doc.md"
    document.write_text("# x\n<!-- generated by docs/case-study.sh: data -->\nold\n<!-- end of generated: data -->\n")
    args = ["--baseline", str(base), "--run", f"more={better}", "--seeds", "0", "1", "--n-boot", "500"]
    out = tmp_path / "out"
    assert run_compare.main([*args, "--out", str(out), "--document", str(document)]) == 0
    stored = json.loads((out / "run-compare.json").read_text())
    assert stored["runs"]["more"]["starts"] == 60 and stored["provenance"]["commit"]
    text = document.read_text()
    assert "old" not in text and "| more | `stage2` | reach 100 | 2 | 60 |" in text and "](out/run-compare.png)" in text
    assert (out / "run-compare.png").stat().st_size > 0
    before = document.read_text()
    assert run_compare.main([*args[:4], "--run", f"other={tmp_path / 'none'}", "--out", str(out)]) == 2
    assert run_compare.main([*args, "--out", str(out), "--document", str(document), "--block", "nope"]) == 2
    assert document.read_text() == before
