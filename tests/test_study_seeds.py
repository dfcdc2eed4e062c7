"""``eva-lab study --seeds``: each variant at every training seed, paired with the main checkpoint of its seed.

Fast: the seeds' cells and units (which checkpoint each seed's row reads, what the study trains, what
stands in, what the budget counts) and the pooled rows on synthetic evaluation files. Slow: the study
of two seeds end to end on the tiny run, and a killed one resumed to the same results.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from eva_lab.config import preset
from eva_lab.eval.results import FORMAT
from eva_lab.stats.multiplicity import holm
from probes.ablate import EvalSettings, table_specs
from probes.study_plan import StudySettings, choose_training, outline
from probes.study_scale import Scale
from probes.study_seeds import SeedCell, SeedRow, counted_seeds, seed_cells, seed_comparisons

CONFIG = preset("tiny")
SPECS = table_specs(CONFIG)
SCALE = Scale(EvalSettings(episodes_per_task=2, execute=8, max_steps=8), "given")
MAIN_STEPS = {"stage2": 30, "stage3": 30}


def _cells(seeds: int, replicated: set[str]) -> dict[str, tuple[SeedCell, ...]]:
    return {name: seed_cells(spec, seeds, replicated.__contains__) for name, spec in SPECS.items()}


def test_each_seed_reads_its_own_variants_and_the_replicate_of_its_main_checkpoint_or_says_what_stands_in():
    cells = _cells(3, {"stage3-seed-1"})
    branches = {(s.seed, s.cell.label): s for s in cells["branches"]}
    assert branches[1, "w/o imagined future"].cell.checkpoint == "stage3-no-future+seed-1"
    assert branches[2, "w/o action proposal"].cell.checkpoint == "stage3-no-proposal+seed-2"
    assert branches[1, "Stage 3"].cell.checkpoint == "stage3-seed-1" and not branches[1, "Stage 3"].stands_in
    stand_in = branches[2, "Stage 3"]
    assert stand_in.cell.checkpoint == "stage3" and "stands in for stage3-seed-2" in stand_in.stands_in
    assert "eva-lab replicate --stage 3 --seeds 3" in stand_in.stands_in
    assert {branches[k, "Stage 2 (no refiner)"].cell.checkpoint for k in range(3)} == {"stage2"}  # the upstream
    representation = {(s.seed, s.cell.label): s for s in cells["representation"]}
    assert representation[1, "Stage 1 c_t (frozen)"].cell.checkpoint == "stage2-wm-frozen+seed-1"
    assert "stands in for stage2-seed-1" in representation[1, "Stage 2 co-trained c_t"].stands_in
    steps = [s.cell.checkpoint for s in cells["steps"] if s.seed == 2]
    assert steps == [f"stage3-steps-{n}+wm-stage1+seed-2" for n in (0, 1, 3, 5)]
    assert [s.trains for s in cells["branches"] if s.seed == 1] == [False, False, True, True]
    assert [s.cell for s in seed_cells(SPECS["branches"], 1, lambda name: True)] == list(SPECS["branches"].cells)


def test_more_seeds_add_each_variants_training_and_new_evaluations_once_and_time_seed_0_only():
    one = outline(CONFIG, StudySettings(), SCALE, MAIN_STEPS)
    assert outline(CONFIG, StudySettings(), SCALE, MAIN_STEPS, _cells(1, set())) == one  # one seed: as before
    units = outline(CONFIG, StudySettings(seeds=3), SCALE, MAIN_STEPS, _cells(3, {"stage3-seed-1"}))
    assert {u.id for u in one} <= {u.id for u in units}
    trains = [u for u in units if u.kind == "train"]
    variants = [u.cell.checkpoint for u in one if u.kind == "train"]
    assert len(trains) == 3 * len(variants) and len({u.id for u in units}) == len(units)
    assert {u.cell.checkpoint for u in trains if u.seed == 2} == {f"{v}+seed-2" for v in variants}
    evals = {u.cell.checkpoint for u in units if u.kind == "eval"}
    assert "stage3-seed-1" in evals and "stage3-seed-2" not in evals  # seed 2's Stage 3 rows reuse stage3's
    assert "train stage3-seed-1" not in {u.id for u in units}  # the replicate's, never the study's to train
    assert {u.seed for u in units if u.kind == "timing"} == {0}
    seeded = next(u for u in units if u.seed == 2 and u.kind == "eval" and u.cell.variant)
    assert seeded.after == (f"train {seeded.cell.checkpoint}",) and seeded.to_dict()["seed"] == 2
    assert "seed" not in one[0].to_dict()

    def price(unit):
        return unit.steps if unit.kind == "train" else 1.0

    single = choose_training(one, StudySettings(), price, MAIN_STEPS)
    triple = choose_training(units, StudySettings(seeds=3), price, MAIN_STEPS)
    assert triple.estimate_s == len(units) - len(trains) + 30 * len(trains) > single.estimate_s
    assert triple.variants["stage3-no-future+seed-2"] == triple.variants["stage3-no-future"] == 30
    budget = choose_training(units, StudySettings(seeds=3, budget_minutes=single.estimate_s / 60), price, MAIN_STEPS)
    assert budget.fraction < 1 and budget.estimate_s <= single.estimate_s  # the budget counts every seed's units


def test_one_seed_records_the_settings_as_before_and_a_bad_count_is_refused_naming_it():
    assert "seeds" not in StudySettings().to_dict() and StudySettings(seeds=2).to_dict()["seeds"] == 2
    for bad in (0, 101, 1.5, "2"):
        with pytest.raises(ValueError, match="seeds"):
            StudySettings(seeds=bad)


def _result(path: Path, outcomes: np.ndarray, checkpoint: str) -> Path:
    settings = {"format": FORMAT, "checkpoint": checkpoint, "mode": "refined", "steps": 1, "execute": 8, "rounds": 1}
    episodes = [{"task": "reach-v3", "seed": 1_000_000 + i, "success": bool(o)} for i, o in enumerate(outcomes)]
    path.write_text(json.dumps({"settings": settings, "episodes": episodes}))
    return path


def _synthetic_rows(tmp_path: Path) -> tuple[list[SeedRow], dict[str, np.ndarray]]:
    """The branch table at 3 seeds (``stage3-seed-1`` replicated) on synthetic evaluation files of 30 starts."""
    rng = np.random.default_rng(3)
    cells = seed_cells(SPECS["branches"], 3, {"stage3-seed-1"}.__contains__)
    rows, outcomes = [], {}
    for seeded in cells:
        name = f"{seeded.seed}-{seeded.cell.checkpoint}"
        if seeded.cell.checkpoint in {"stage2", "stage3"} and seeded.seed:
            name = f"0-{seeded.cell.checkpoint}"  # seed 0's checkpoint: seed 0's evaluation file
        if name not in outcomes:
            outcomes[name] = rng.random(30) < rng.uniform(0.2, 0.8)
            _result(tmp_path / f"{name}.json", outcomes[name], seeded.cell.checkpoint)
        rows.append(SeedRow(seeded, tmp_path / f"{name}.json", 3, {}))
    return rows, outcomes


def test_the_pooled_rows_count_the_seeds_with_their_own_training_and_holm_adjust_over_the_table(tmp_path):
    rows, outcomes = _synthetic_rows(tmp_path)
    assert counted_seeds(rows, "Stage 3", "Stage 2 (no refiner)") == [0, 1]  # seed 2: only stand-ins, seed 0 again
    assert counted_seeds(rows, "Stage 3", "w/o imagined future") == [0, 1, 2]
    out = seed_comparisons(rows, "Stage 3", n_boot=500)
    assert list(out) == [f"{label} vs Stage 3" for label in ("Stage 2 (no refiner)", "w/o imagined future",
                                                             "w/o action proposal")]  # fmt: skip
    no_future = out["w/o imagined future vs Stage 3"]
    expected = [
        outcomes[f"{k}-stage3-no-future" + (f"+seed-{k}" if k else "")].mean()
        - outcomes["1-stage3-seed-1" if k == 1 else "0-stage3"].mean()
        for k in range(3)
    ]
    assert [row["overall"]["difference"] for row in no_future["seeds"]] == pytest.approx(expected)
    assert no_future["pooled"]["mean"] == pytest.approx(np.mean(expected)) and no_future["variance"] is not None
    assert no_future["seeds"][2]["a"]["file"] == str(tmp_path / "0-stage3.json")  # seed 0's stage3 stood in
    per_seed = [row for c in out.values() for row in c["seeds"]]
    assert [row["p_holm"] for row in per_seed] == holm([row["overall"]["mcnemar_p"] for row in per_seed])
    assert {c["family"] for c in out.values()} == {len(per_seed)} == {2 + 3 + 3}


# -- end to end on the tiny run ---------------------------------------------------------------------
SEEDS_SCALE = dict(episodes_per_task=2, execute=8, max_steps=8, workers=1, timing_repeats=2)
"""Two starts: a variance decomposition needs more starts than one per seed."""


def _seeds_study(tiny_run: Path, root: Path, run_unit=None):
    """A private copy of the tiny run with the replicate ``stage3-seed-1`` trained, and a study of two seeds of
    the branch and representation tables on it (``run_unit``: stands in for the study's own)."""
    import probes.study as study
    from eva_lab.run import RunDir
    from eva_lab.train.replicate import train_replicate_checkpoint
    from tests.test_study import FRACTION, _unevaluated_copy

    run = _unevaluated_copy(tiny_run, root)
    train_replicate_checkpoint(RunDir(run), "stage3-seed-1")
    settings = StudySettings(**SEEDS_SCALE, tables=("branches", "representation"), training_fraction=FRACTION)
    return run, study.run_study(run, replace(settings, probes=(), seeds=2, causal=False), progress=False)


@pytest.fixture(scope="module")
def seeds_studied(tiny_run, tmp_path_factory):
    return _seeds_study(tiny_run, tmp_path_factory.mktemp("seeds") / "run")


def _pooled(seeds: dict) -> dict:
    """What must not change of a table across seeds: its rows and every comparison's numbers (not its file paths)."""
    numbers = {
        name: (c["counted_seeds"], c["pooled"], c["variance"], [(r["overall"], r["p_holm"]) for r in c["seeds"]])
        for name, c in seeds["comparisons"].items()
    }
    return {"rows": seeds["rows"], "stands_in": seeds["stands_in"], "comparisons": numbers}


def test_a_study_of_two_seeds_trains_each_variant_again_and_pools_it_with_its_seeds_main_checkpoint(seeds_studied):
    from eva_lab.run import RunDir
    from eva_lab.train.variants import parse_variant

    run, result = seeds_studied
    base_seed = RunDir(run).config().train.seed
    tables = json.loads((run / "probes" / "ablate.json").read_text())["tables"]
    branches, representation = tables["branches"]["seeds"], tables["representation"]["seeds"]
    assert branches["count"] == representation["count"] == 2 and tables == result.tables
    seed_1 = {row["label"]: row for row in branches["rows"] if row["seed"] == 1}
    assert seed_1["Stage 3"]["checkpoint"] == "stage3-seed-1" and "stands_in" not in seed_1["Stage 3"]
    assert seed_1["w/o imagined future"]["checkpoint"] == "stage3-no-future+seed-1"
    for name in ("stage3-no-future+seed-1", "stage3-no-proposal+seed-1", "stage2-raw-features+seed-1"):
        meta = json.loads((run / "checkpoints" / f"{name}.json").read_text())["metadata"]
        variant = parse_variant(int(name[5]), name.split("-", 1)[1])
        assert meta["replicate"] == 1 and meta["steps"] == 1 and meta["seed"] == variant.training_seed(base_seed)
    assert representation["stands_in"] == [
        "stage2 (seed 0) stands in for stage2-seed-1, which `eva-lab replicate --stage 2 --seeds 2` trains"
    ]
    for seeds in (branches, representation):
        for c in seeds["comparisons"].values():
            assert c["counted_seeds"] == [0, 1] and c["pooled"]["clusters"] == 2 and c["family"] == seeds["family"]
            assert c["starts"] == 2 and c["variance"] is not None
            assert [row["label"] for row in c["seeds"]] == ["seed 0", "seed 1"]
            per_seed = [row["overall"]["difference"] for row in c["seeds"]]
            assert c["pooled"]["mean"] == pytest.approx(np.mean(per_seed))
    headline = branches["comparisons"]["Stage 2 (no refiner) vs Stage 3"]["seeds"]
    assert headline[0]["a"]["file"].endswith("stage3_refined_s3_k8_t8_e2.json")  # seed 0's Stage 3, then seed 1's
    assert "stage3-seed-1" in headline[1]["a"]["file"] and headline[0]["b"]["file"] == headline[1]["b"]["file"]
    report = result.report.read_text()
    assert "Stage 3 input-branch ablation across 2 training seeds" in report
    assert "stands in for stage2-seed-1" in report and "w/o imagined future vs Stage 3: " in report
    record = json.loads((run / "probes" / "study.json").read_text())
    assert record["settings"]["seeds"] == 2 and len(record["training"]["variants"]) == 8
    assert {u["seed"] for u in record["plan"] if "seed" in u} == {1} and len(result.units) == 19


def test_the_command_prints_the_pooled_rows_and_one_seed_on_the_same_run_writes_the_tables_as_before(
    seeds_studied, capsys
):
    from eva_lab.cli import main
    from probes.study import run_study
    from tests.test_study import FRACTION

    run, result = seeds_studied
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in SEEDS_SCALE.items()]
    tables = ["--tables", "branches", "representation", "--training-fraction", str(FRACTION), "--probes", "--no-causal"]
    assert main(["study", "--run", str(run), *flags, *tables, "--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert f"0 units ran, {len(result.units)} skipped" in out and "branches across 2 training seeds" in out
    settings = StudySettings(
        **SEEDS_SCALE, tables=("branches", "representation"), training_fraction=FRACTION, probes=(), causal=False
    )
    one = run_study(run, settings, progress=False)  # all reused, each table as before seeds
    assert not one.ran and one.tables == {
        name: {k: v for k, v in table.items() if k != "seeds"} for name, table in result.tables.items()
    }


def test_a_killed_study_of_two_seeds_resumes_and_ends_with_the_uninterrupted_results(
    seeds_studied, tiny_run, tmp_path, monkeypatch
):
    import probes.study as study
    from tests.test_study import _outcomes

    reference_run, reference = seeds_studied
    done, real = [], study.run_unit

    def killed_in_seed_1(plan, unit):
        if len(done) == 8:  # the branch table's seed-1 trainings done, its evaluations not
            raise KeyboardInterrupt
        done.append(unit.id)
        return real(plan, unit)

    monkeypatch.setattr(study, "run_unit", killed_in_seed_1)
    with pytest.raises(KeyboardInterrupt):
        _seeds_study(tiny_run, tmp_path / "run")
    run = tmp_path / "run"
    record = json.loads((run / "probes" / "study.json").read_text())
    ran = [unit["id"] for unit in record["plan"] if record["units"][unit["id"]]["status"] == "ran"]
    assert not record["complete"] and ran == done
    assert any(unit.startswith("train") and "+seed-1" in unit for unit in done)
    monkeypatch.setattr(study, "run_unit", real)
    resumed = study.run_study(run, reference.plan.settings, progress=False)
    assert resumed.skipped == done and set(resumed.ran) == set(resumed.units) - set(done)
    for name, table in reference.tables.items():
        assert list(map(_outcomes, resumed.tables[name]["rows"])) == list(map(_outcomes, table["rows"]))
        assert _pooled(resumed.tables[name]["seeds"]) == _pooled(table["seeds"])
    for name in resumed.plan.training.variants:  # the same weights as the uninterrupted study's, bitwise
        ours, theirs = (json.loads((r / "checkpoints" / f"{name}.json").read_text()) for r in (run, reference_run))
        assert ours["tensors_sha256"] == theirs["tensors_sha256"]


def test_the_report_follows_a_table_across_seeds_with_its_pooled_rows_reading_and_stand_ins(tmp_path):
    from probes.study_seeds import seeds_record
    from reports.ablation import SEEDS_HEADERS, seeds_table

    rows, _ = _synthetic_rows(tmp_path)
    seeds = seeds_record(rows, "Stage 3", 3, tmp_path)
    assert [row["eval_file"] for row in seeds["rows"][:2]] == ["0-stage2.json", "0-stage3.json"]
    assert seeds["stands_in"] == [rows[9].seeded.stands_in] and "stands_in" in seeds["rows"][9]
    block = seeds_table({"title": "Branches", "reference": "Stage 3", "seeds": seeds}, {"run": "r", "commit": "c"})
    assert block.headers == SEEDS_HEADERS and [r[0] for r in block.rows] == list(seeds["comparisons"])
    no_future = seeds["comparisons"]["w/o imagined future vs Stage 3"]
    row = block.rows[1]
    assert row[1] == "3" and row[4].startswith(f"{100 * no_future['pooled']['mean']:+.1f} [")
    assert row[5] == f"{no_future['variance']['seed_share']:.0%}" and row[6].count("seed ") == 3
    assert block.rows[0][1] == "2"  # Stage 2 vs Stage 3: seed 2 repeats seed 0 and is not counted
    assert "stands in for stage3-seed-2" in block.caption and "Holm-adjusted over the table's 8" in block.caption
    assert block.reading.startswith("Stage 2 (no refiner) vs Stage 3: ") and "across 3 training seeds" in block.reading
