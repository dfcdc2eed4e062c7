"""The robustness study: every cell an evaluation, paired with clean, resumed cell by cell, reported."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from eva_lab.run import RunDir  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

STUDY = dict(categories=("camera", "noise"))
"""The tiny study: two categories at level 1 (the scale comes from the clean evaluation made first)."""


def _rollouts(monkeypatch, fail_after: int | None = None) -> list[tuple[str, str]]:
    """Record each cell that rolls out (its mode and perturbation); Ctrl-C before rollout ``fail_after + 1``."""
    import eva_lab.eval.evaluate as library

    real, cells = library.execute_plan, []

    def recording(plan):
        if plan.existing is None:
            if fail_after is not None and len(cells) >= fail_after:
                raise KeyboardInterrupt
            cells.append((plan.request.mode, plan.request.perturbation))
        return real(plan)

    monkeypatch.setattr("probes.robustness.execute_plan", recording)
    return cells


def _clean_evaluations(run: RunDir) -> None:
    """The demo's clean Stage 2 / Stage 3 evaluations at the tiny scale (1 start, K=4, T=8)."""
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation

    for mode in ("proposal", "refined"):
        run_evaluation(run, EvalRequest(mode=mode, episodes_per_task=1, execute=4, max_steps=8))


def test_a_robustness_study_reuses_the_clean_cells_resumes_and_is_reported(tiny_run, tmp_path, monkeypatch, capsys):
    from eva_lab.cli import main
    from eva_lab.envs.perturb import Perturbation, describe
    from eva_lab.stats.rates import wilson_interval
    from probes.robustness import RobustnessSettings, run_probe
    from reports.build import write_report

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    _clean_evaluations(run)
    settings = RobustnessSettings(**STUDY)

    ran = _rollouts(monkeypatch, fail_after=2)
    with pytest.raises(KeyboardInterrupt):
        run_probe(run.root, settings, progress=False)
    assert ran == [("proposal", "camera:1"), ("refined", "camera:1")]  # the clean cells were reused
    assert not run.probe_result("robustness").exists()  # nothing a later step could take for a finished study

    ran = _rollouts(monkeypatch)
    result, path = run_probe(run.root, settings, progress=False)
    assert ran == [("proposal", "noise:1"), ("refined", "noise:1")]  # only the cells the interruption lost
    assert result.cells == {"total": 6, "reused": 4, "evaluated": 2}
    data = json.loads(path.read_text())
    assert path == run.probe_result("robustness") and (data["format"], data["probe"]) == (
        "eva-lab/probe/v1",
        "robustness",
    )
    s = data["settings"]
    assert (s["episodes_per_task"], s["execute"], s["max_steps"], s["tasks"]) == (1, 4, 8, ["reach-v3"])
    assert "clean evaluation" in s["chosen"] and s["stages"] == {"stage2": "proposal", "stage3": "refined"}
    assert data["clean"]["files"] == {
        "stage2": "eval/stage3_proposal_s3_k4_t8_e1.json",
        "stage3": "eval/stage3_refined_s3_k4_t8_e1.json",
    }
    assert [row["label"] for row in data["perturbed"]] == ["camera:1", "noise:1"]
    for row in [data["clean"], *data["perturbed"]]:
        for stage in ("stage2", "stage3"):
            rate = row[stage]["overall"]
            assert rate["n"] == 1 and (rate["low"], rate["high"]) == pytest.approx(
                wilson_interval(rate["successes"], 1)
            )
            assert row[stage]["per_task"]["reach-v3"] == rate
        assert row["difference"]["overall"]["n"] == 1 and row["difference"]["unpaired"] == 0
    camera = data["perturbed"][0]
    assert camera["files"]["stage3"] == "eval/stage3_refined_s3_k4_t8_e1_p-camera1.json" and camera["kind"] == "visual"
    for stage in ("stage2", "stage3"):
        change = camera["change"][stage]
        assert change["unpaired"] == 0 and change["overall"]["a"] == data["clean"][stage]["overall"]
        assert change["overall"]["b"] == camera[stage]["overall"]
    assert data["clean"]["change"] == {} and data["provenance"]["commit"] and data["provenance"]["eval_hardware"]

    ran = _rollouts(monkeypatch)
    capsys.readouterr()
    monkeypatch.setenv("COLUMNS", "250")  # one table row per line
    argv = ["probe", "robustness", "--run", str(run.root), "--categories", "camera", "noise"]
    assert main(argv) == 0 and ran == []  # everything up to date: nothing rolls out
    out = capsys.readouterr().out
    assert "0 of 6 cells evaluated, 6 reused" in out and "camera:1" in out and "Stage 3 - Stage 2" in out
    assert json.loads(path.read_text())["perturbed"] == data["perturbed"]

    md = write_report(run.root).markdown.read_text()
    section = md.split("## Robustness under perturbations", 1)[1].split("\n## ", 1)[0]
    assert "| clean |" in section and "| camera:1 |" in section and "| noise:1 |" in section
    assert f"Perturbations: {describe(Perturbation('camera'))}; {describe(Perturbation('noise'))}." in section
    assert "Reading: clean Stage 3 - Stage 2 = " in section and "under camera:1 Stage 3 - Stage 2 = " in section
    assert "n = 1 paired episodes per cell" in section and "Evaluated on " in section
    assert "robustness table" not in md.split("## Missing results", 1)[1].split("\n## ", 1)[0]
    success = md.split("## Closed-loop success", 1)[1].split("\n## ", 1)[0]
    assert "eval/stage3_refined_s3_k4_t8_e1.json" in success and "_p-" not in success  # clean pairs only


def test_without_a_clean_evaluation_the_scale_is_the_demos(tiny_run, tmp_path):
    from eva_lab.demo import FULL
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation
    from probes.robustness import RobustnessSettings, choose_scale

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    plan = plan_evaluation(run, EvalRequest(episodes_per_task=1))
    steps = plan.settings.steps
    scale = choose_scale(run, RobustnessSettings(), plan.sidecar, steps)
    assert (scale.episodes_per_task, scale.execute, scale.max_steps) == (
        FULL.eval_episodes_per_task,
        FULL.execute,
        FULL.eval_max_steps,
    )
    assert scale.tasks == () and "demo's evaluation scale" in scale.chosen
    _clean_evaluations(run)
    found = choose_scale(run, RobustnessSettings(), plan.sidecar, steps)
    assert (found.episodes_per_task, found.execute, found.max_steps, found.tasks) == (1, 4, 8, ("reach-v3",))
    given = choose_scale(run, RobustnessSettings(execute=2), plan.sidecar, steps)  # no clean result with K=2
    assert (given.episodes_per_task, given.execute, given.max_steps) == (FULL.eval_episodes_per_task, 2, 200)
    assert given.chosen.startswith("execute=2 as given, the rest from the demo's evaluation scale")
    every = choose_scale(run, RobustnessSettings(episodes_per_task=3, execute=2, max_steps=9), plan.sidecar, steps)
    assert (every.episodes_per_task, every.execute, every.max_steps) == (3, 2, 9)
    assert every.chosen.startswith("episodes_per_task=3; execute=2; max_steps=9 as given: no clean evaluation")


def _row(label, stage2, stage3, difference, drop2=0.0, drop3=0.0, p=0.5):
    def paired(d, low, high, p=0.5):
        return {"overall": {"difference": d, "low": low, "high": high, "mcnemar_p": p}}

    category = None if label == "clean" else label.split(":")[0]
    return {
        "label": label,
        "category": category,
        "difference": paired(difference, difference - 0.1, difference + 0.1, p),
        "change": {} if category is None else {"stage2": paired(drop2, -0.5, 0.2), "stage3": paired(drop3, -0.4, 0.3)},
    }


def test_the_reading_line_is_computed_from_the_table():
    from reports.robustness import robustness_reading

    one = {"clean": _row("clean", 0, 0, 0.25), "perturbed": [_row("camera:1", 0, 0, 0.05, -0.1, -0.3)]}
    assert robustness_reading(one) == (
        "clean Stage 3 - Stage 2 = +25.0 points [+15.0, +35.0], p = 0.5, Holm p = 1; "
        "under camera:1 Stage 3 - Stage 2 = +5.0 points [-5.0, +15.0], p = 0.5, Holm p = 1; "
        "largest drop: camera (Stage 3 -30.0 points [-40.0, +30.0], p = 0.5 against clean)."
    )
    many = {
        "clean": _row("clean", 0, 0, 0.2),
        "perturbed": [
            _row("camera:1", 0, 0, 0.3, -0.1, -0.05, p=0.004),
            _row("light:1", 0, 0, -0.05, -0.45, 0.0),
            _row("noise:1", 0, 0, 0.05),
        ],
    }
    reading = robustness_reading(many)
    assert "ranges from -5.0 points [-15.0, +5.0], p = 0.5 (light:1) to +30.0 points" in reading
    # camera:1 is the finding of the four conditions: 0.004 x 4 = 0.016 after Holm
    assert "(camera:1); it is distinguishable (Holm-adjusted over 4 conditions) under camera:1;" in reading
    assert reading.endswith("largest drop: light (Stage 2 -45.0 points [-50.0, +20.0], p = 0.5 against clean).")
    steady = {"clean": _row("clean", 0, 0, 0.0), "perturbed": [_row("noise:1", 0, 0, 0.0)]}
    assert robustness_reading(steady).endswith("no perturbation lowers either stage's success against clean.")


def test_the_drift_command_prints_its_table_and_the_report_shows_its_section(tiny_run, tmp_path, monkeypatch, capsys):
    from eva_lab.cli import main
    from reports.build import write_report

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    monkeypatch.setenv("COLUMNS", "250")
    assert main(["probe", "drift", "--run", str(run.root), "--categories", "noise", "--frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "representation drift, level 1 (2 frames)" in out and "noise:1" in out
    assert f"probe drift: wrote {run.probe_result('drift')} and {run.probe_figure('drift')}" in out
    md = write_report(run.root).markdown.read_text()
    assert "## Representation drift under perturbations" in md
    assert "drift probe" not in md.split("## Missing results", 1)[1].split("\n## ", 1)[0]
