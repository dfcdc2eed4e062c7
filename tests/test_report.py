"""The batch report: missing results are listed as missing; present ones appear with their values."""

from __future__ import annotations

import json
import os
import re
import shutil

import pytest

from eva_lab.cli import main
from eva_lab.run import RunDir, atomic_write_json
from tests.fixtures_tiny_run import private_copy


def _invariance_rows(run) -> list[str]:
    data = json.loads((run / "probes" / "invariance.json").read_text())
    return [
        f"| {ck['checkpoint']} | expert vs {c['comparison']} | {c['mean_abs_diff']:.3g} | {c['max_abs_diff']:.3g} | "
        f"{c['cosine_mean']:.6f} | {c['cosine_min']:.6f} | {c['differing_frames']}/{c['frames']} |"
        for ck in data["checkpoints"]
        for c in ck["comparisons"]
    ]


def test_report_lists_every_result_that_is_not_on_disk_as_missing(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    for folder in ("probes", "eval", "report"):
        shutil.rmtree(run / folder, ignore_errors=True)
    assert main(["probe", "invariance", "--run", str(run)]) == 0
    assert main(["report", "--run", str(run)]) == 0
    md = (run / "report" / "report.md").read_text()
    missing = md.split("## Missing results", 1)[1].split("\n## ", 1)[0]
    for what in (
        "success (Stage 2 vs Stage 3)",
        "fidelity probe",
        "heatmap probe",
        "ablation table 'branches'",
        "ablation table 'steps'",
        "ablation table 'wm_source'",
        "ablation table 'representation'",
        "robustness table",
    ):
        assert what in missing
    assert f"robustness table: run `eva-lab probe robustness --run {run}`" in missing
    assert "invariance" not in missing
    assert all(row in md for row in _invariance_rows(run))
    assert "SSIM" not in md and "![" not in md  # nothing invented for the missing probes
    page = (run / "report" / "report.html").read_text()
    assert "Missing results" in page and "data:image/png" not in page


def test_write_report_returns_the_files_it_wrote_and_prints_nothing(tiny_run, tmp_path, capsys):
    from reports.build import ReportFiles, write_report

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    written = write_report(run.root)
    assert isinstance(written, ReportFiles) and capsys.readouterr().out == ""
    assert (written.markdown, written.html) == (run.report_markdown, run.report_html)
    assert written.markdown.read_text().startswith(f"# eva-lab report: {run.name}\n")
    assert [m.what for m in written.missing] == [m.what for m in written.report.missing] and written.missing


def test_success_pair_pairs_only_evaluations_of_the_same_split(tmp_path):
    from eva_lab.eval.results import FORMAT
    from reports.success import success_pair

    run = RunDir(tmp_path / "run")
    shared = dict(steps=3, execute=8, rounds=1, max_steps=8, tasks=["reach-v3"], episodes_per_task=1, env_resolution=64)

    def write(name, **settings):
        atomic_write_json(run.eval_result(name), {"settings": {"format": FORMAT, **shared, **settings}, "episodes": []})

    write("stage3_refined.json", checkpoint="stage3", mode="refined", split="test")
    write("stage2_proposal_validation.json", checkpoint="stage2", mode="proposal", split="validation")
    assert success_pair(run) is None  # a validation proposal never pairs with a test refinement
    write("stage2_proposal.json", checkpoint="stage2", mode="proposal", split="test")
    assert success_pair(run) == (run.eval_result("stage2_proposal.json"), run.eval_result("stage3_refined.json"))


def test_report_on_the_tiny_run_shows_the_probe_tables_with_provenance_and_embedded_figures(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    shutil.rmtree(run / "probes", ignore_errors=True)  # other tests may have probed the shared run
    assert main(["probe", "invariance", "--run", str(run)]) == 0
    assert main(["probe", "heatmap", "--run", str(run), "--frames", "2", "--figure-frames", "1"]) == 0
    for mode in ("proposal", "refined"):
        assert (
            main(
                [
                    "eval",
                    "--run",
                    str(run),
                    "--checkpoint",
                    "stage3",
                    "--mode",
                    mode,
                    "--episodes-per-task",
                    "1",
                    "--max-steps",
                    "8",
                ]
            )
            == 0
        )
    assert main(["report", "--run", str(run)]) == 0
    md = (run / "report" / "report.md").read_text()
    success = md.split("## Closed-loop success", 1)[1].split("\n## ", 1)[0]
    assert "| reach-v3 |" in success and "| overall |" in success and "p=" in success
    assert "eval/stage3_proposal_s3_k8_t8_e1.json" in success and "n = 1 paired episodes" in success
    assert all(row in md for row in _invariance_rows(run))
    assert "![heatmap](../probes/heatmap.png)" in md
    captions = re.findall(r"^\*(.*)\*$", md, flags=re.M)
    assert captions and all(
        f"run {run.name} | preset tiny | encoder efficientnet-lite0 | seeds " in c and "| commit " in c
        for c in captions
    )
    page = (run / "report" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 1 and "src='http" not in page and "../probes" not in page
    assert "Stale" not in md
    refined = run / "eval" / "stage3_refined_s3_k8_t8_e1.json"
    data = json.loads(refined.read_text())
    data["settings"]["checkpoint_id"] = "an-earlier-save"
    refined.write_text(json.dumps(data))
    assert main(["report", "--run", str(run)]) == 0
    assert "Stale: eval/stage3_refined_s3_k8_t8_e1.json" in (run / "report" / "report.md").read_text()


def _probe_json(run: RunDir, probe: str, **fields) -> None:
    from probes.common import FORMAT

    atomic_write_json(run.probe_result(probe), {"format": FORMAT, "probe": probe, **fields})


def test_report_embeds_only_png_files_of_the_runs_own_probes_folder(tiny_run, tmp_path, capsys):
    from reports.build import write_report

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    shutil.rmtree(run.probes, ignore_errors=True)
    written = write_report(run.root)
    before = written.html.read_bytes()
    for figure in ("/etc/passwd", "../config.json", "../../../etc/passwd.png", "sub/heatmap.png", 7, None):
        _probe_json(run, "heatmap", figure=figure)
        assert main(["report", "--run", str(run.root)]) == 2
        err = capsys.readouterr().err
        assert f"{run.probe_result('heatmap')} names figure {figure!r}" in err and err.count("\n") == 1
        assert written.html.read_bytes() == before  # a refused report leaves the last one as it was
    _probe_json(run, "heatmap", figure="heatmap.png")
    os.symlink("/etc/passwd", run.probe_figure("heatmap"))
    with pytest.raises(ValueError, match="resolves to /etc/passwd, outside"):
        write_report(run.root)
    assert b"root:" not in written.html.read_bytes()


def test_a_figure_that_is_not_on_disk_is_listed_as_missing_with_its_probe_command(tiny_run, tmp_path):
    from reports.blocks import FigureBlock, Report
    from reports.inputs import figure

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    report = Report(run)
    command = "eva-lab probe heatmap --run R"
    figure(report, run.probe_figure("heatmap-gone"), "caption", command)
    assert [(m.what, m.command) for m in report.missing] == [("figure heatmap-gone.png", command)]
    run.probes.mkdir(exist_ok=True)
    png = run.probe_figure("ok")
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 16)
    figure(report, png, "caption", "cmd")
    assert isinstance(report.blocks[-1], FigureBlock) and report.blocks[-1].path == png


def test_markdown_and_html_render_each_tables_reading_right_after_its_caption(tmp_path):
    from reports.blocks import Heading, Paragraph, Report, TableBlock
    from reports.render import to_html, to_markdown

    report = Report(RunDir(tmp_path / "run"))
    read, unread = TableBlock(["a"], [["1"]], "first", "x < y | z"), TableBlock(["b"], [["2"]], "second")
    report.add(Heading("report", 1), Paragraph("header"), read, unread)
    md = to_markdown(report)
    assert "| 1 |\n\n*first*\n\nReading: x < y | z\n\n| b |" in md and md.count("Reading:") == 1
    page = to_html(report)
    assert "<div class='caption'>first</div><p class='reading'>Reading: x &lt; y | z</p>\n<table>" in page
    assert page.count("Reading:") == 1
