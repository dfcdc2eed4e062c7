"""Every report table ends with a one-line reading computed from its own numbers.

Reading functions are pure (data -> str), so most tests build the data by hand and check that the
numbers in the line follow the data, that "not distinguishable" appears exactly when an interval
contains 0 and that a shortened training is named exactly when a variant trained fewer steps than
its main checkpoint. One test builds the report of a run with every result present (real probes
and evaluations on the tiny run, a hand-built ablation file) and checks every table has a reading.
"""

from __future__ import annotations

import html
import os
import re
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.model.checkpoint import valid_sidecar  # noqa: E402
from eva_lab.run import RunDir, read_json  # noqa: E402
from eva_lab.stats.rates import SuccessRate  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402


# -- hand-built data ---------------------------------------------------------------------------
def paired(difference: float, low: float, high: float, p: float = 0.5, n: int = 80, only_a: int = 3, only_b: int = 5):
    """A paired comparison as ``compare(...).to_dict()`` stores it (rates in [0, 1])."""
    both = (n - only_a - only_b) // 2
    return {
        "n": n,
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": n - both - only_a - only_b,
        "difference": difference,
        "low": low,
        "high": high,
        "mcnemar_p": p,
    }


def rate(successes: int, n: int = 80) -> dict:
    return SuccessRate.from_counts(successes, n).to_dict()


def ablation_row(label, checkpoint, training_steps, versus=None, ms=None, n=80):
    row = {
        "label": label,
        "checkpoint": checkpoint,
        "mode": "refined",
        "steps": 3,
        "columns": {},
        "eval_file": "eval/cell.json",
        "training_steps": training_steps,
        "success": {"overall": rate(n // 2, n), "per_task": {}},
    }
    if versus is not None:
        row["vs_reference"] = {"overall": versus, "per_task": {}}
    if ms is not None:
        row["timing"] = {
            "median_ms": {"total": ms, "proposal": ms / 2},
            "repeats": 2,
            "what": "Eva.act",
            "hardware": "cpu",
        }
    return row


def ablation_table(reference, rows, title="a table"):
    settings = {"episodes_per_task": 20, "execute": 8, "max_steps": None, "training_steps": None, "seeds": "test"}
    return {"title": title, "columns": [], "reference": reference, "note": "", "rows": rows, "settings": settings}


def branches(no_future=None, steps=(300, 300, 300)):
    no_future = no_future or paired(-0.05, -0.125, 0.025, p=0.34)
    return ablation_table(
        "Stage 3",
        [
            ablation_row("Stage 3", "stage3", steps[0]),
            ablation_row("w/o imagined future", "stage3-no-future", steps[1], no_future),
            ablation_row("w/o action proposal", "stage3-no-proposal", steps[2], paired(0.1, 0.025, 0.175, p=0.02)),
        ],
    )


# -- closed-loop success -----------------------------------------------------------------------
def test_the_success_reading_follows_the_paired_numbers():
    from reports.success import success_reading

    data = {
        "overall": paired(-0.025, -0.1, 0.0375, p=0.727, only_a=5, only_b=3),
        "per_task": {"reach-v3": paired(-0.1, -0.3, 0.1, n=20), "door-open-v3": paired(-0.1, -0.25, 0.0, n=20)},
    }
    line = success_reading(data)
    assert line.startswith("Stage 3 - Stage 2 overall -2.5 points [-10.0, +3.8], McNemar p = 0.73 (5 pairs solved")
    assert "only by Stage 2, 3 only by Stage 3), not distinguishable at n = 80;" in line
    assert line.endswith(
        "every one of the 2 task(s) not distinguishable at n = 20 each (exact p Holm-adjusted over 2 tasks)."
    )
    data["overall"] = paired(0.125, 0.05, 0.2, p=0.004, only_a=1, only_b=11)
    data["per_task"]["door-open-v3"] = paired(-0.3, -0.5, -0.1, p=0.03, n=19)
    line = success_reading(data)
    assert "overall +12.5 points [+5.0, +20.0], McNemar p = 0.004 (1 pairs solved only by Stage 2, 11 only" in line
    assert "only by Stage 3), distinguishable;" in line and "not distinguishable at n = 80" not in line
    # the tasks are a family: p = 0.03 among two tasks is 0.06 after Holm, not a finding
    assert line.endswith(
        "every one of the 2 task(s) not distinguishable at n = 19-20 (exact p Holm-adjusted over 2 tasks)."
    )
    data["per_task"]["door-open-v3"] = paired(-0.3, -0.5, -0.1, p=0.01, n=19)
    line = success_reading(data)
    assert "per task (exact p Holm-adjusted over 2 tasks), distinguishable for door-open-v3 -30.0 points " in line
    assert "[-50.0, -10.0], p = 0.01, Holm p = 0.02;" in line
    assert line.endswith("the other 1 task(s) not distinguishable at n = 20.") and "reach-v3 -10.0" not in line


def test_each_closed_loop_table_states_its_detectable_difference():
    from eva_lab.stats.power import paired_mde, paired_power
    from reports.blocks import mde_text

    mde = paired_mde(80, 0.1)  # 3 + 5 discordant pairs of 80
    assert mde_text([paired(0.0, -0.1, 0.1)]).endswith(
        f"(exact McNemar, n = 80, discordance 0.10): {100 * mde:.1f} points."
    )
    assert paired_power(80, 0.1, mde) >= 0.8
    pooled = mde_text([paired(0.0, -0.1, 0.1), paired(0.0, -0.1, 0.1, only_a=0, only_b=0)])
    assert "n = 80, discordance 0.05" in pooled
    assert "no discordant pair" in mde_text([paired(0.0, 0.0, 0.0, only_a=0, only_b=0)])
    assert "not even every discordant pair one way" in mde_text([paired(0.0, -0.5, 0.5, n=10, only_a=0, only_b=1)])


def test_distinguishable_only_when_the_adjusted_exact_test_rejects():
    from reports.blocks import excludes_zero, versus_text

    for low, high, contains in ((-0.1, 0.1, True), (0.0, 0.2, True), (-0.2, 0.0, True), (0.0, 0.0, True)):
        assert excludes_zero({"low": low, "high": high}) is not contains
    for low, high in ((0.0125, 0.2), (-0.2, -0.0125)):
        text = versus_text(paired(0.1, low, high, p=0.01, n=40), "ref")
        assert text.endswith(", distinguishable (exact McNemar p = 0.01)")
    assert versus_text(paired(0.1, 0.0, 0.2, n=40), "ref").endswith(
        ", not distinguishable at n = 40 (exact McNemar p = 0.5)"
    )
    adjusted = versus_text(paired(0.1, 0.0125, 0.2, p=0.01, n=40), "ref", p_holm=0.06, family=6)
    assert adjusted.endswith("not distinguishable at n = 40 (Holm-adjusted p = 0.06 over 6 comparisons)")


# -- ablation tables ---------------------------------------------------------------------------
def test_each_ablation_row_is_read_against_the_reference():
    from reports.ablation import ablation_reading

    line = ablation_reading(branches(), {"stage3": 300})
    assert line.startswith("Stage 3: 50.0% (40/80); w/o imagined future: -5.0 points [-12.5, +2.5] against Stage 3")
    assert (
        "not distinguishable at n = 80 (Holm-adjusted p = 0.34 over 2 comparisons); "
        "w/o action proposal: +10.0 points [+2.5, +17.5]" in line
    )
    assert line.endswith("against Stage 3, distinguishable (Holm-adjusted p = 0.04 over 2 comparisons).")
    changed = ablation_reading(branches(paired(-0.15, -0.25, -0.05, p=0.01)), {"stage3": 300})
    assert (
        "w/o imagined future: -15.0 points [-25.0, -5.0] against Stage 3, distinguishable "
        "(Holm-adjusted p = 0.02 over 2 comparisons);" in changed
    )
    assert "not distinguishable" not in changed


def test_the_shortened_training_clause_appears_exactly_when_a_variant_trained_fewer_steps():
    from reports.ablation import ablation_reading

    assert "shortened" not in ablation_reading(branches(), {"stage3": 300})
    assert "shortened" not in ablation_reading(branches(steps=(300, 400, 300)), {"stage3": 300})
    line = ablation_reading(branches(steps=(300, 150, 150)), {"stage3": 300})
    assert line.endswith(
        "; shortened training: stage3-no-future, stage3-no-proposal trained 150 steps against 300 for the main stage3."
    )
    line = ablation_reading(branches(steps=(300, 150, 300)), {"stage3": 300})
    assert "shortened training: stage3-no-future trained 150 steps against 300" in line
    assert "stage3-no-proposal trained" not in line
    assert "no stage3 checkpoint to compare" in ablation_reading(branches(), {})


def test_the_steps_reading_gives_every_rows_decision_time():
    from reports.ablation import ablation_reading

    rows = [
        ablation_row("S = 0", "stage3-steps-0+wm-stage1", 90, paired(-0.05, -0.1, 0.0), ms=9.25),
        ablation_row("S = 5", "stage3-steps-5+wm-stage1", 100, ms=14.0),
    ]
    line = ablation_reading(ablation_table("S = 5", rows), {"stage3": 100})
    assert line.startswith("S = 5: 50.0% (40/80), decision 14.0 ms; S = 0: -5.0 points [-10.0, +0.0] against S = 5")
    assert (
        "not distinguishable at n = 80 (exact McNemar p = 0.5), decision 9.2 ms; shortened training: "
        "stage3-steps-0+wm-stage1 trained 90" in (line)
    )


def test_main_training_steps_come_from_the_tables_main_row_else_the_sidecar(tiny_run, tmp_path):
    from reports.ablation import main_training_steps

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    on_disk = int(valid_sidecar(run.checkpoint("stage3"))["metadata"]["steps"])
    steps_table = ablation_table("S = 1", [ablation_row("S = 1", "stage3-steps-1+wm-stage1", 1)])
    assert main_training_steps(run, steps_table) == {"stage3": on_disk}
    assert main_training_steps(run, branches(steps=(7, 7, 7))) == {"stage3": 7}
    run.checkpoint("stage3").with_suffix(".json").unlink()
    assert main_training_steps(run, steps_table) == {}


# -- invariance and heatmap --------------------------------------------------------------------
def invariance_data(differing: int = 0, max_abs: float = 0.0):
    def comparison(name, d=0, m=0.0):
        return {"comparison": name, "frames": 10, "max_abs_diff": m, "differing_frames": d}

    return {
        "frames": {"frames": 10, "source": "held-out"},
        "checkpoints": [
            {"checkpoint": "stage1", "comparisons": [comparison(c) for c in ("dummy", "random")]},
            {"checkpoint": "stage2", "comparisons": [comparison("dummy"), comparison("random", differing, max_abs)]},
        ],
    }


def test_the_invariance_reading_names_the_invariant_checkpoints_and_the_largest_difference():
    from reports.invariance import invariance_reading

    assert invariance_reading(invariance_data()) == (
        "c_t is bitwise action-invariant in stage1, stage2: no frame of 10 changes under expert vs dummy, "
        "random chunks."
    )
    line = invariance_reading(invariance_data(differing=3, max_abs=0.00123))
    assert line.startswith("c_t is bitwise action-invariant in stage1: no frame of 10")
    assert line.endswith(
        "changes with the action input in stage2 (max abs diff 0.00123 under random chunks, 3/10 frames differ)."
    )


def heatmap_data(masses=(0.312, 0.305, 0.299), area=0.274):
    labels = ("raw features", "Stage 1 c_t", "Stage 2 c_t")
    reps = [
        {"label": label, "overall": {"interaction_mass": m, "interaction_area": area}}
        for label, m in zip(labels, masses)
    ]
    return {"representations": reps, "settings": {"images": 48}}


def test_the_heatmap_reading_ranks_the_lifts_and_claims_no_verdict_without_an_interval():
    from reports.heatmap import heatmap_reading

    line = heatmap_reading(heatmap_data())
    assert line.startswith("highest robot+objects lift: raw features 1.14 (31.2% of the activation mass on 27.4%")
    assert ", then Stage 1 c_t 1.11, Stage 2 c_t 1.09; chance (a uniform map) is 1.00; means over 48 images" in line
    assert "not a verdict" in line and "distinguishable" not in line
    line = heatmap_reading(heatmap_data(masses=(0.312, 0.305, 0.411)))
    assert line.startswith("highest robot+objects lift: Stage 2 c_t 1.50 (41.1%") and "then raw features 1.14" in line


# -- robustness and drift ----------------------------------------------------------------------
def robustness_condition(label, per_task):
    return {"label": label, "difference": {"overall": paired(0.0, -0.1, 0.1), "per_task": per_task}}


def test_the_per_task_robustness_reading_names_only_cells_whose_interval_excludes_zero():
    from reports.robustness import robustness_tasks_reading

    quiet = {"a": paired(0.1, -0.1, 0.3, n=20), "b": paired(-0.05, -0.2, 0.1, n=20)}
    data = {
        "settings": {"tasks": ["a", "b"]},
        "clean": robustness_condition("clean", quiet),
        "perturbed": [robustness_condition("noise:1", dict(quiet, b=paired(-0.35, -0.55, -0.15, p=0.01, n=20)))],
    }
    assert robustness_tasks_reading(data) == (
        "per task, Stage 3 - Stage 2 is distinguishable (Holm-adjusted over 4 cells) in b under noise:1 "
        "-35.0 points [-55.0, -15.0], p = 0.01, Holm p = 0.04; "
        "the other 3 task x condition cells are not distinguishable at n = 20 each; "
        "largest per-task change: b under noise:1 -35.0 points [-55.0, -15.0], p = 0.01."
    )
    data["perturbed"][0]["difference"]["per_task"] = quiet
    line = robustness_tasks_reading(data)
    assert line.startswith(
        "all 4 task x condition cells are not distinguishable at n = 20 each (Holm-adjusted over 4 cells);"
    )
    assert line.endswith("largest per-task change: a under clean +10.0 points [-10.0, +30.0], p = 0.5.")


def stats(mean, low, high, n=24):
    return {"mean": mean, "low": low, "high": high, "n": n}


def drift_category(stage2_cosine=None, mass_change=None):
    stage2_cosine = stage2_cosine or stats(0.9759, 0.9692, 0.9819)
    mass_change = mass_change or stats(-0.0016, -0.0022, -0.0011)
    no_change = {"change": stats(0.0, -0.0009, 0.0009)}
    return {
        "perturbation": "light:1",
        "text": None,
        "samples": 24,
        "representations": {"raw": {"cosine": stats(0.9787, 0.9729, 0.9841)}, "stage2": {"cosine": stage2_cosine}},
        "localisation": {"raw": {"change": mass_change}, "stage2": no_change},
        "imagination": {"stage2": {"change": stats(0.0267, 0.0121, 0.0442)}},
    }


def test_a_drift_category_reading_follows_its_rows():
    from reports.drift import category_reading

    assert category_reading(drift_category()) == (
        "light:1: cosine clean vs perturbed: raw features 0.9787 [0.9729, 0.9841], Stage 2 c_t 0.9759 [0.9692, 0.9819] "
        "(against the raw features, by their intervals: Stage 2 c_t not distinguishable at n = 24); "
        "robot+objects mass (points) change excludes 0 for raw features -0.16 [-0.22, -0.11] (not for Stage 2 c_t); "
        "imagination L1 change excludes 0 for Stage 2 c_t +0.0267 [+0.0121, +0.0442]."
    )
    moved = category_reading(drift_category(stats(0.90, 0.88, 0.92), stats(0.001, -0.001, 0.003)))
    assert (
        "Stage 2 c_t 0.9000 [0.8800, 0.9200] (against the raw features, by their intervals: Stage 2 c_t moves more)"
        in (moved)
    )
    assert "; no robot+objects mass (points) change excludes 0;" in moved
    assert "intervals: Stage 2 c_t moves less);" in category_reading(drift_category(stats(0.99, 0.985, 0.995)))


def test_the_language_reading_gives_the_text_drift_and_the_farthest_phrasing():
    from reports.drift import category_reading

    variants = [
        {"task": "reach-v3", "training": "Reach.", "variant": "Go to the goal.", "at_level": True, "cosine": 0.91},
        {"task": "reach-v3", "training": "Reach.", "variant": "Gripper to goal.", "at_level": False, "cosine": 0.62},
    ]
    text = {"variants": variants, "cosine": stats(0.91, 0.91, 0.91, n=1), "cosine_all": stats(0.765, 0.62, 0.91, n=2)}
    category = {"perturbation": "language:1", "text": text, "representations": {}}
    assert category_reading(category) == (
        "language:1: text-token cosine to the training instruction 0.9100 [0.9100, 0.9100] over the 1 phrasings of "
        "this level (0.7650 [0.6200, 0.9100] over all 2); lowest: 'Gripper to goal.' for reach-v3, 0.6200."
    )


# -- the whole report ----------------------------------------------------------------------------
def _ablation_file(run: RunDir) -> None:
    """``probes/ablate.json`` with the four tables, hand-built (training them is the study's test)."""
    from probes.common import write_result

    stage3 = int(valid_sidecar(run.checkpoint("stage3"))["metadata"]["steps"])
    versus = paired(0.0, -0.5, 0.5, n=1, only_a=0, only_b=0)

    def table(title, rows):  # (label, checkpoint, training steps, decision ms); the first row is the reference
        cells = [ablation_row(*row[:3], None if i == 0 else versus, ms=row[3], n=1) for i, row in enumerate(rows)]
        return ablation_table(rows[0][0], cells, title)

    tables = {
        "branches": table(
            "Stage 3 input-branch ablation",
            [("Stage 3", "stage3", stage3, None), ("w/o future", "stage3-no-future", stage3, None)],
        ),
        "steps": table(
            "Proposal denoising steps", [(f"S = {s}", f"stage3-steps-{s}+wm-stage1", 1, 5.0) for s in (1, 0)]
        ),
        "wm_source": table("World-model source", [("A", "stage3", stage3, None), ("B", "stage3", stage3, None)]),
        "representation": table("Representation", [("co", "stage2", 3, None), ("raw", "stage2-raw-features", 3, None)]),
    }
    provenance = read_json(run.probe_result("invariance"), "invariance")["provenance"]
    write_result(run, "ablate", {"tables": tables, "settings": {}, "provenance": provenance})


@pytest.fixture(scope="module")
def full_run(tiny_run, tmp_path_factory):
    """A private tiny run with every result the report reads: evaluations and every probe."""
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation
    from probes import dream, drift, exposure, fidelity, heatmap, invariance, linear, verify
    from probes.robustness import RobustnessSettings
    from probes.robustness import run_probe as robustness

    run = RunDir(private_copy(tiny_run, tmp_path_factory.mktemp("readings") / "run"))
    for folder in (run.probes, run.eval):
        shutil.rmtree(folder, ignore_errors=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for mode in ("proposal", "refined"):
            run_evaluation(run, EvalRequest(mode=mode, episodes_per_task=1, execute=4, max_steps=8))
        invariance.run_probe(run.root)
        heatmap.run_probe(run.root, frames=2, figure_frames=1)
        fidelity.run_probe(run.root, max_frames=4, examples=1, n_boot=200)
        robustness(run.root, RobustnessSettings(categories=("noise",)), progress=False)
        drift.run_probe(run.root, categories=("robot", "noise", "language"), frames=2)
        dream.run_probe(run.root, chains=1, rollouts=1, execute=4, max_steps=16, progress=False)
        linear.run_probe(run.root, folds=2, components=8, progress=False)
        small = dict(max_frames=6, points=2, candidates=4, attention_frames=4)
        verify.run_probe(run.root, verify.VerifySettings(**small), progress=False)
        exposure.run_probe(run.root, frames=4, visited=4, progress=False)
    finally:
        torch.set_num_threads(threads)
    _ablation_file(run)
    return run


def test_every_table_of_a_complete_report_ends_with_its_reading_in_both_renderings(full_run):
    from reports.blocks import TableBlock
    from reports.build import write_report
    from reports.render import to_html, to_markdown

    written = write_report(full_run.root)
    report = written.report
    assert report.missing == []
    tables = [block for block in report.blocks if isinstance(block, TableBlock)]
    assert len(tables) >= 22  # success, invariance, fidelity, 4 ablations, heatmap, 2 robustness, 3 drift, dream,
    # linear, 6 verify, exposure
    empty = [table.caption[:60] for table in tables if not table.reading.strip()]
    assert empty == []
    markdown, page = written.markdown.read_text(), written.html.read_text()
    assert markdown == to_markdown(report) and page == to_html(report)
    for table in tables:
        assert f"*{table.caption}*\n\nReading: {table.reading}\n" in markdown
        assert f"</div><p class='reading'>Reading: {html.escape(table.reading)}</p>" in page
    steps = next(t for t in tables if t.caption.startswith("Proposal denoising steps"))
    stage3 = int(valid_sidecar(full_run.checkpoint("stage3"))["metadata"]["steps"])
    assert f"trained 1 steps against {stage3} for the main stage3" in steps.reading  # the sidecar's steps
    assert "shortened" not in next(t for t in tables if t.caption.startswith("Stage 3 input-branch")).reading


def test_the_header_names_where_each_frame_probe_measured_as_its_result_records_it(full_run, tmp_path):
    from reports.build import build

    header = build(full_run.root).blocks[1].text
    for probe in ("invariance", "fidelity", "heatmap"):
        source = read_json(full_run.probe_result(probe), probe)["frames"]["source"]
        assert re.search(rf"(Frames: | \| )([a-z]+, )*{probe}(, [a-z]+)* on {re.escape(source)}( \| |\.$)", header), (
            probe
        )
    bare = RunDir(private_copy(full_run.root, tmp_path / "bare"))
    shutil.rmtree(bare.probes)
    assert "Frames:" not in build(bare.root).blocks[1].text  # nothing recorded, nothing claimed
