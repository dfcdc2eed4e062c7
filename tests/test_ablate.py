"""The ablation tables: cells, training and evaluation of each variant, resume, decision timing."""

from __future__ import annotations

import json

import pytest

from eva_lab.cli import main
from eva_lab.config import preset
from probes.ablate import TABLES, Cell, decision_timing, table_specs


def test_ablate_builds_one_table_with_n_and_interval_per_cell_and_resumes(tiny_run):
    args = [
        "probe",
        "ablate",
        "--run",
        str(tiny_run),
        "--tables",
        "representation",
        "--episodes-per-task",
        "1",
        "--train-steps",
        "2",
        "--max-steps",
        "8",
    ]
    assert main(args) == 0
    result = json.loads((tiny_run / "probes" / "ablate.json").read_text())
    table = result["tables"]["representation"]
    assert [r["checkpoint"] for r in table["rows"]] == ["stage2-raw-features", "stage2-wm-frozen", "stage2"]
    for row in table["rows"]:
        overall = row["success"]["overall"]
        assert overall["n"] == 1 and 0 <= overall["low"] <= overall["rate"] <= overall["high"] <= 1
        assert row["success"]["per_task"]["reach-v3"]["n"] == 1
        assert row["mode"] == "proposal" and (tiny_run / row["eval_file"]).is_file()
    assert [r["training_steps"] for r in table["rows"][:2]] == [2, 2]
    assert [("vs_reference" in r) for r in table["rows"]] == [True, True, False]
    assert table["rows"][0]["vs_reference"]["overall"]["n"] == 1
    stamps = {
        p: p.stat().st_mtime_ns
        for p in [*(tiny_run / "eval").glob("stage2*.json"), *(tiny_run / "checkpoints").glob("stage2-*.safetensors")]
    }
    assert main(args) == 0  # resumed: nothing retrained, nothing re-evaluated
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert main(["report", "--run", str(tiny_run)]) == 0
    section = (
        (tiny_run / "report" / "report.md")
        .read_text()
        .split("## Current-representation variants", 1)[1]
        .split("\n## ", 1)[0]
    )
    assert (
        "| Raw frozen encoder features | efficientnet-lite0 features | stage2-raw-features | 3 |" in section
        and "Missing" not in section
    )


def test_every_ablation_cell_names_a_trainable_checkpoint_and_its_reference_row():
    from eva_lab.train.variants import parse_variant

    specs = table_specs(preset("tiny"))
    assert tuple(specs) == TABLES
    for spec in specs.values():
        assert spec.reference in [cell.label for cell in spec.cells]
        for cell in spec.cells:
            assert parse_variant(cell.stage, cell.variant).checkpoint_name == cell.checkpoint
            assert set(cell.columns) == set(spec.columns)
    assert [c.steps for c in specs["steps"].cells] == [0, 1, 3, 5]
    assert [c.checkpoint for c in specs["steps"].cells] == [f"stage3-steps-{n}+wm-stage1" for n in (0, 1, 3, 5)]
    assert [(c.checkpoint, c.steps, c.imagine_with) for c in specs["wm_source"].cells] == [
        ("stage3", 3, ""),
        ("stage3", 1, ""),
        ("stage3", 3, "stage1"),
        ("stage3", 1, "stage1"),
    ]


def test_decision_timing_reports_median_milliseconds_per_phase(tiny_run):
    from eva_lab.model.eva import PHASES
    from eva_lab.run import RunDir

    timing = decision_timing(RunDir(tiny_run), Cell("S = 1", "stage3", "refined", 1), repeats=3, warmup=1)
    assert set(timing["median_ms"]) == set(PHASES) and timing["repeats"] == 3 and timing["threads"] == 1
    assert timing["median_ms"]["total"] >= timing["median_ms"]["proposal"] > 0


def test_ablation_cells_are_evaluated_through_the_library_on_the_chosen_split(tiny_run, tmp_path, capsys):
    from eva_lab.eval.evaluate import EvalResult
    from eva_lab.model.checkpoint import read_sidecar
    from eva_lab.run import RunDir
    from probes.ablate import EvalSettings, evaluate_cell
    from tests.fixtures_tiny_run import private_copy

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    cell = Cell("Stage 2 co-trained c_t", "stage2", "proposal")
    sidecar = read_sidecar(run.checkpoint("stage2"))
    settings = EvalSettings(episodes_per_task=1, max_steps=4, split="validation")
    result = evaluate_cell(run, cell, sidecar, settings)
    assert isinstance(result, EvalResult)
    assert result.path == run.eval_result("stage2_proposal_s3_k8_t4_e1_validation.json")
    assert result.settings["split"] == "validation" and result.path.is_file()
    assert capsys.readouterr().out == ""  # the library prints nothing
    assert "split" not in EvalSettings().to_dict()  # test-split tables keep their recorded settings
    assert settings.to_dict()["split"] == "validation"


def test_eval_settings_check_their_values():
    from probes.ablate import EvalSettings

    with pytest.raises(ValueError, match="episodes_per_task must be a positive integer, got 0"):
        EvalSettings(episodes_per_task=0)
    with pytest.raises(ValueError, match="split must be one of"):
        EvalSettings(split="train")


def test_ablate_checks_every_argument_and_its_stored_tables_before_training_anything(tiny_run, tmp_path, monkeypatch):
    import eva_lab.train.pipeline as pipeline
    from eva_lab.run import RunDir
    from probes.ablate import EvalSettings, run_probe
    from tests.fixtures_tiny_run import private_copy

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    monkeypatch.setattr(pipeline, "train_checkpoint", lambda *a, **k: pytest.fail("trained before the checks"))
    bad = [
        (dict(timing_repeats=0), "timing_repeats must be a positive integer, got 0"),
        (dict(steps=-2), "steps must be None .* or a positive integer, got -2"),
        (dict(settings=EvalSettings(execute=9)), "execute K=9 exceeds the chunk horizon H=8"),
        (dict(settings=EvalSettings(episodes_per_task=1, workers=2)), "workers must be at most the 1 episode"),
        (dict(tables=("steps", "bogus")), r"unknown or no ablation table\(s\) \['bogus'\]"),
    ]
    for arguments, message in bad:
        with pytest.raises(ValueError, match=message):
            run_probe(run.root, **{"tables": ("steps",), **arguments})
    run.probes.mkdir(exist_ok=True)
    for content in ('{"format": "eva-lab/probe/v1", "tables": {"bra', '{"format": "eva-lab/probe/v1", "tables": 3}'):
        run.probe_result("ablate").write_text(content)
        with pytest.raises(ValueError, match=rf"{run.probe_result('ablate')} is not .*rerun"):
            run_probe(run.root, tables=("steps",))
        assert run.probe_result("ablate").read_text() == content  # refused, never overwritten
    with pytest.raises(ValueError, match="device must be a torch device"):
        EvalSettings(device="bogus")
