"""``eva-lab study`` end to end on the tiny run: every table, skip, resume after a kill, budget, defaults, ETA."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from eva_lab.cli import main
from eva_lab.run import RunDir, json_text
from probes.ablate import TABLES, table_specs
from probes.engine import eta_s
from probes.study import PROBES, SKIPPED_WHEN_CURRENT, StudySettings, plan_study, run_study
from probes.study_causal import CAUSAL
from tests.fixtures_tiny_run import STAGE_STEPS, private_copy

SCALE = dict(episodes_per_task=1, execute=8, max_steps=8, workers=1)
TINY = dict(**SCALE, timing_repeats=2)
FRACTION = 0.34
"""One training step of the tiny run's three per variant."""


def _unevaluated_copy(tiny_run: Path, destination: Path) -> Path:
    """A private copy of the shared tiny run without the evaluations, studies and causal results other tests left."""
    run = private_copy(tiny_run, destination)
    shutil.rmtree(run / "eval", ignore_errors=True)
    for name in ("ablate", "study", *CAUSAL):
        (run / "probes" / f"{name}.json").unlink(missing_ok=True)
    return run


@pytest.fixture(scope="module")
def studied(tiny_run, tmp_path_factory):
    """A private copy of the tiny run after one whole study, and its result (one torch thread)."""
    from probes import fidelity, heatmap, invariance

    run = _unevaluated_copy(tiny_run, tmp_path_factory.mktemp("study") / "run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for probe in (invariance, heatmap, fidelity):  # what the demo measures besides the study
            probe.run_probe(run, **({"max_frames": 8} if probe is fidelity else {}))
        result = run_study(run, StudySettings(**TINY, training_fraction=FRACTION), progress=False)
    finally:
        torch.set_num_threads(before)
    return run, result


def _episodes(run: Path, eval_file: str) -> list[tuple[str, int]]:
    return [(e["task"], e["seed"]) for e in json.loads((run / eval_file).read_text())["episodes"]]


def _outcomes(row: dict) -> dict:
    """A row without what is timed (decision timing, the evaluation's median latency): what must not change."""
    success = {k: v for k, v in row["success"].items() if k != "median_latency_ms"}
    return {**{k: v for k, v in row.items() if k != "timing"}, "success": success}


def _stamps(run: Path) -> dict[Path, int]:
    files = [*(run / "eval").glob("*.json"), *(run / "checkpoints").glob("*.safetensors")]
    return {path: path.stat().st_mtime_ns for path in files}


def test_the_whole_study_fills_every_table_with_rows_paired_with_their_reference(studied):
    run, result = studied
    ablate = json.loads((run / "probes" / "ablate.json").read_text())
    specs = table_specs(RunDir(run).config())
    assert set(ablate["tables"]) == set(TABLES) == set(result.tables)
    for name, spec in specs.items():
        table = ablate["tables"][name]
        assert [row["label"] for row in table["rows"]] == [cell.label for cell in spec.cells]
        reference = next(row for row in table["rows"] if row["label"] == spec.reference)
        for row in table["rows"]:
            assert (
                _episodes(run, row["eval_file"]) == _episodes(run, reference["eval_file"]) == [("reach-v3", 1_000_000)]
            )
            if row is not reference:
                assert row["vs_reference"]["overall"]["n"] == 1
            assert ("timing" in row) == spec.timing
            if spec.timing:
                assert row["timing"]["repeats"] == 2 and row["timing"]["median_ms"]["total"] > 0
    report = (run / "report" / "report.md").read_text()
    assert all(spec.title in report for spec in specs.values())
    assert "**Missing:**" not in report  # demo + study: every section of the report has its results
    assert " yet: `eva-lab study" not in report  # the causal sections too: patching, steering, sanity, gradients
    record = json.loads((run / "probes" / "study.json").read_text())
    assert record["complete"] and [unit["id"] for unit in record["plan"]] == list(result.units)
    assert result.ran == list(result.units) and not result.skipped
    assert all(unit["wall_s"] > 0 and unit["work_s"] == unit["wall_s"] for unit in result.units.values())
    assert {unit["kind"] for unit in record["plan"]} == {"train", "eval", "timing", "causal"}
    causal = [f"causal {probe}" for probe in CAUSAL]
    assert [unit["id"] for unit in record["plan"]][-len(CAUSAL) :] == causal  # after every table's units
    for unit in record["plan"][-len(CAUSAL) :]:
        stored = json.loads((run / "probes" / f"{unit['probe']}.json").read_text())
        assert record["units"][unit["id"]]["result"]["result"] == str(run / "probes" / f"{unit['probe']}.json")
        assert stored["settings"]["max_frames"] == unit["settings"]["max_frames"] and unit["estimate_s"] > 0
    assert not plan_study(run, StudySettings(**TINY, training_fraction=FRACTION, causal=False)).causal
    assert record["provenance"]["commit"] and record["provenance"]["machine"]
    assert {name: entry["status"] for name, entry in record["probes"].items()} == dict.fromkeys(PROBES, "ran")
    robustness = json.loads((run / "probes" / "robustness.json").read_text())
    assert robustness["settings"]["episodes_per_task"] == SCALE["episodes_per_task"]  # the study's scale


def test_shortened_training_is_recorded_with_the_steps_of_every_variant(studied):
    run, _ = studied
    record = json.loads((run / "probes" / "study.json").read_text())
    training = record["training"]
    assert training["fraction"] == FRACTION and training["shortened"] and training["chosen"].startswith("given")
    assert training["main_steps"] == {"stage2": STAGE_STEPS, "stage3": STAGE_STEPS}
    assert len(training["variants"]) == 8 and set(training["variants"].values()) == {1}
    for name in training["variants"]:
        assert json.loads((run / "checkpoints" / f"{name}.json").read_text())["metadata"]["steps"] == 1
    for table in json.loads((run / "probes" / "ablate.json").read_text())["tables"].values():
        assert table["settings"]["training_fraction"] == FRACTION and table["settings"]["training_shortened"]
        for row in table["rows"]:
            assert row["training_steps"] == (1 if row["checkpoint"] in training["variants"] else STAGE_STEPS)


def test_a_second_study_skips_every_unit_and_prints_the_summary(studied, monkeypatch, capsys):
    import probes.study as study

    run, first = studied
    stamps, tables = _stamps(run), json.loads((run / "probes" / "ablate.json").read_text())["tables"]
    monkeypatch.setattr(study, "run_unit", lambda *a: pytest.fail("a unit ran although everything was done"))
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    assert main(["study", "--run", str(run), *flags, f"--training-fraction={FRACTION}"]) == 0
    out = capsys.readouterr().out
    assert f"0 units ran, {len(first.units)} skipped" in out and "Proposal denoising steps" in out
    assert _stamps(run) == stamps  # nothing trained, nothing evaluated
    assert json.loads((run / "probes" / "ablate.json").read_text())["tables"] == tables  # timings reused too
    record = json.loads((run / "probes" / "study.json").read_text())
    assert record["skipped"] == list(first.units) and record["wall_s"]["units"] == 0
    assert {f"causal {probe}" for probe in CAUSAL} <= set(record["skipped"])  # the causal probes' results reused
    for name in SKIPPED_WHEN_CURRENT:  # made from these very checkpoint saves
        assert record["probes"][name]["status"] == "skipped"
    assert all(unit["status"] == "skipped" and unit["wall_s"] == 0 for unit in record["units"].values())
    assert record["wall_s"]["work"] == pytest.approx(sum(unit["wall_s"] for unit in first.units.values()))


def test_a_killed_study_resumes_and_ends_with_the_uninterrupted_results(studied, tiny_run, tmp_path, monkeypatch):
    import probes.study as study

    reference_run, _ = studied
    run = _unevaluated_copy(tiny_run, tmp_path / "run")
    settings = StudySettings(
        **TINY, tables=("steps", "representation"), training_fraction=FRACTION, probes=(), causal=False
    )
    done, real = [], study.run_unit

    def killed_after_seven(plan, unit):
        if len(done) == 7:
            raise KeyboardInterrupt
        done.append(unit.id)
        return real(plan, unit)

    monkeypatch.setattr(study, "run_unit", killed_after_seven)
    with pytest.raises(KeyboardInterrupt):
        run_study(run, settings, progress=False)
    record = json.loads((run / "probes" / "study.json").read_text())
    ran = [unit["id"] for unit in record["plan"] if record["units"][unit["id"]]["status"] == "ran"]
    assert not record["complete"] and ran == done
    monkeypatch.setattr(study, "run_unit", real)
    resumed = run_study(run, settings, progress=False)
    assert resumed.skipped == done and set(resumed.ran) == set(resumed.units) - set(done)
    expected = json.loads((reference_run / "probes" / "ablate.json").read_text())["tables"]
    for name in settings.tables:
        assert list(map(_outcomes, resumed.tables[name]["rows"])) == list(map(_outcomes, expected[name]["rows"]))
    for name in resumed.plan.training.variants:  # the same weights as the uninterrupted study's, bitwise
        ours, theirs = (json.loads((r / "checkpoints" / f"{name}.json").read_text()) for r in (run, reference_run))
        assert ours["tensors_sha256"] == theirs["tensors_sha256"]


def test_the_training_fraction_sets_every_variants_steps_and_the_budget_chooses_it(studied):
    run, _ = studied
    plan = plan_study(run, StudySettings(**TINY, training_fraction=2 / 3))
    assert set(plan.training.variants.values()) == {2} and plan.training.shortened
    trainings = [unit for unit in plan.units if unit.kind == "train"]
    assert all(not u.done and u.note == "replaces the finished checkpoint trained for 1 steps" for u in trainings)
    variants = set(plan.training.variants)
    cells = [u for u in plan.units if u.kind != "causal"]  # the causal probes read the main checkpoints only
    assert all(not u.done for u in cells if u.cell.checkpoint in variants)
    assert all(u.done for u in cells if u.cell.checkpoint not in variants)  # main checkpoints' cells: reused
    full = plan_study(run, StudySettings(**TINY, training_fraction=1.0)).training
    assert set(full.variants.values()) == {STAGE_STEPS} and not full.shortened
    default = plan_study(run, StudySettings(**TINY)).training  # no fraction, no budget: full training
    assert default.fraction == 1.0 and not default.shortened and default.budget_s is None
    least = plan_study(run, StudySettings(**TINY, training_fraction=0.01)).training
    # between two of the estimates the training's steps allow (the midpoint can equal one up to rounding)
    budget_s = least.estimate_s + 0.6 * (full.estimate_s - least.estimate_s)
    chosen = plan_study(run, StudySettings(**TINY, budget_minutes=budget_s / 60)).training
    assert 0.01 <= chosen.fraction < 1 and chosen.shortened and chosen.fits_budget and "fits" in chosen.chosen
    assert (
        chosen.estimate_s
        <= budget_s
        < plan_study(run, StudySettings(**TINY, training_fraction=chosen.fraction + 0.01)).training.estimate_s
    )
    assert plan_study(run, StudySettings(**TINY, budget_minutes=1e6)).training.fraction == 1.0
    tight = plan_study(run, StudySettings(**TINY, budget_minutes=1e-6)).training
    assert tight.fraction == 0.01 and not tight.fits_budget


def test_costs_come_from_the_main_checkpoints_train_logs_and_the_demo_evaluation(studied):
    run, _ = studied
    plan = plan_study(run, StudySettings(**TINY, training_fraction=FRACTION))
    for stage in (2, 3):
        last = json.loads((run / f"train_stage{stage}.jsonl").read_text().splitlines()[-1])
        assert plan.costs.step_s[stage] == pytest.approx(last["elapsed_s"] / last["step"])
    demo = json.loads((run / "eval" / "stage3_refined_s3_k8_t8_e1.json").read_text())
    assert plan.costs.episode_s["refined"] == pytest.approx(demo["provenance"]["wall_s"] / len(demo["episodes"]))
    train = next(unit for unit in plan.units if unit.kind == "train")
    assert train.estimate_s > plan.costs.step_s[train.cell.stage] * train.steps


def test_the_scale_defaults_to_the_demo_evaluation_then_demo_json(studied, tiny_run, tmp_path):
    run, first = studied
    plan = plan_study(run, StudySettings(training_fraction=FRACTION, timing_repeats=2))
    assert asdict(plan.scale.settings) == {**SCALE, "device": "cpu", "split": "test"}
    assert "eval/stage3_refined_s3_k8_t8_e1.json" in plan.scale.source
    assert [unit.id for unit in plan.units] == list(first.units) and not plan.pending  # the same, paired cells
    fresh = RunDir(_unevaluated_copy(tiny_run, tmp_path / "fresh"))
    fresh.demo_summary.write_text(
        json.dumps({"scale": {"eval_episodes_per_task": 2, "execute": 4, "eval_max_steps": 6}})
    )
    scale = plan_study(fresh.root, StudySettings(training_fraction=FRACTION)).scale
    assert (scale.settings.episodes_per_task, scale.settings.execute, scale.settings.max_steps) == (2, 4, 6)
    assert scale.source.startswith("from demo.json")
    given = plan_study(fresh.root, StudySettings(episodes_per_task=1, training_fraction=FRACTION)).scale
    assert given.settings.episodes_per_task == 1 and given.settings.workers == 1  # never more workers than episodes
    assert given.source.startswith("episodes_per_task=1 as given; the rest from demo.json")


def test_a_resumed_study_keeps_the_fraction_its_budget_chose():
    from probes.study_plan import _kept_fraction

    settings = StudySettings()
    recorded = json.loads(json_text(asdict(settings)))
    del recorded["seeds"], recorded["causal"]  # as a study before training seeds and causal probes recorded them
    before = {"settings": recorded, "training": {"fraction": 0.42}}
    assert _kept_fraction(settings, before) == 0.42
    assert _kept_fraction(StudySettings(causal=False), before) is None  # without the causal probes: chosen again
    assert _kept_fraction(StudySettings(seeds=2), before) is None  # more seeds: another study, chosen again
    assert _kept_fraction(StudySettings(budget_minutes=30), before) is None  # another budget: chosen again
    assert _kept_fraction(StudySettings(training_fraction=0.5), before) is None


def test_the_eta_corrects_each_kinds_estimate_by_its_observed_ratio():
    assert eta_s({"train": 100.0}, {}, {}) == 100.0  # nothing finished: the estimate itself
    assert eta_s({"train": 100.0, "eval": 50.0}, {"train": 10.0}, {"train": 20.0}) == 300.0
    assert eta_s({"train": 100.0, "eval": 50.0}, {"train": 10.0, "eval": 10.0}, {"train": 20.0, "eval": 5.0}) == 225.0


@pytest.mark.slow
def test_the_study_on_a_local_ray_instance_ends_with_the_in_process_results_and_resumes(studied, tiny_run, tmp_path):
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'eva-lab[ray]')")
    from probes.engine import OnRay

    reference_run, _ = studied
    run = _unevaluated_copy(tiny_run, tmp_path / "run")
    settings = StudySettings(
        **TINY, tables=("steps", "representation"), training_fraction=FRACTION, probes=(), causal=False
    )
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_study(run, settings, progress=False, runner=OnRay(alone=("timing",)))
        again = run_study(run, settings, progress=False, runner=OnRay(alone=("timing",)))
    finally:
        ray.shutdown()
    assert set(result.ran) == set(result.units) and not again.ran and again.skipped == list(result.units)
    expected = json.loads((reference_run / "probes" / "ablate.json").read_text())["tables"]
    for name in settings.tables:  # the same successes, start by start, as the in-process study's
        assert list(map(_outcomes, result.tables[name]["rows"])) == list(map(_outcomes, expected[name]["rows"]))
    for name in result.plan.training.variants:  # and the same weights, bitwise
        ours, theirs = (json.loads((r / "checkpoints" / f"{name}.json").read_text()) for r in (run, reference_run))
        assert ours["tensors_sha256"] == theirs["tensors_sha256"]


def test_a_budget_beside_a_given_fraction_is_said_to_be_ignored_before_any_work(tmp_path, capsys):
    missing = tmp_path / "missing"
    assert main(["study", "--run", str(missing), "--training-fraction", "0.5", "--budget-minutes", "10"]) == 2
    printed = capsys.readouterr()
    assert printed.out.startswith("study: --budget-minutes 10 is ignored: --training-fraction 0.5 sets")
    assert str(missing) in printed.err and not missing.exists()
    assert main(["study", "--run", str(missing), "--budget-minutes", "10"]) == 2
    assert "is ignored" not in capsys.readouterr().out
