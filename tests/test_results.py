"""The results document (``eva-lab report --results PATH``): every section of the report, the step times, origins."""

from __future__ import annotations

import json

from eva_lab.cli import main
from eva_lab.run import RunDir, atomic_write_json
from reports.blocks import FigureBlock, Heading, Missing, Paragraph, Report, TableBlock, VideoBlock
from reports.build import build
from reports.results import results_markdown


def _empty_run(tmp_path) -> RunDir:
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.ensure_config("tiny")
    return run


def test_the_document_has_every_section_of_the_report_in_its_order_and_every_missing_result(tmp_path):
    run = _empty_run(tmp_path)
    report = build(run.root)
    text = results_markdown(report)
    headings = [f"\n{'#' * b.level} {b.text}\n" for b in report.blocks[2:] if isinstance(b, Heading)]
    assert len(headings) >= 15 and all(h in text for h in headings)
    assert [text.index(h) for h in headings] == sorted(text.index(h) for h in headings)
    assert all(f"- {m.what}: run `{m.command}`" in text for m in report.missing)
    assert text.startswith(f"# eva-lab results: {run.name}\n") and "Machines the results record: none recorded" in text


def test_every_kind_of_block_is_rendered_and_a_figure_is_named_by_its_file_in_the_run(tmp_path):
    run = _empty_run(tmp_path)
    report = Report(run)
    report.add(Heading("eva-lab report: run", 1), Paragraph("Run header."), Heading("A section"))
    report.add(TableBlock(["a", "b"], [["1", "x|y"]], "what was measured", "the reading"), Paragraph("prose"))
    report.add(FigureBlock(run.probes / "fig.png", "the figure"), Missing("a probe", "eva-lab probe x"))
    report.add(VideoBlock(run.eval / "videos" / "e_0.mp4", run.eval / "videos" / "e_0.png", "episode 0"))
    text = results_markdown(report)
    for part in ("## A section\n", "| a | b |", "| 1 | x\\|y |", "*what was measured*", "Reading: the reading"):
        assert part in text
    assert "prose\n" in text and "Run header." in text
    assert "*Figure `probes/fig.png` (in the run): the figure*" in text and "![" not in text
    assert "*Video `eval/videos/e_0.mp4` (in the run; poster `eval/videos/e_0.png`): episode 0*" in text
    assert "](" not in text  # no link that would resolve only beside the run's report
    assert "**Missing:** a probe. Run `eva-lab probe x`." in text and "- a probe: run `eva-lab probe x`" in text


def test_the_demos_step_times_and_the_recorded_machines_and_commits_come_from_the_runs_json(tmp_path):
    run = _empty_run(tmp_path)
    steps = [{"name": "collect", "status": "ok", "seconds": 72.4, "detail": ""}]
    steps.append({"name": "train 2", "status": "ok", "seconds": 338.0, "detail": "1500 steps"})
    first = {"started": "2026-12-22T08:54:29+00:00", "machine": "AMD EPYC, 2 CPUs", "commit": "fedcba9876543210fedc"}
    first |= {"total_seconds": 1873.0, "steps": [{"name": "collect", "status": "ok", "seconds": 88.0, "detail": ""}]}
    summary = {"scale": {"preset": "small"}, "total_seconds": 1206.0, "steps": steps, "earlier": [first]}
    atomic_write_json(run.demo_summary, summary | {"machine": "AMD EPYC, 2 CPUs"})
    run.probes.mkdir()
    provenance = {"hardware": "x86_64, 2 CPUs", "commit": "0123456789abcdef0123"}
    (run.probes / "mine.json").write_text(json.dumps({"provenance": provenance}))  # a probe no section reads
    text = results_markdown(build(run.root))
    assert "Scale: preset small.\n" in text
    assert "| collect | ok | 72 s |  |" in text and "| train 2 | ok | 5.6 min | 1500 steps |" in text
    assert "*Total: 20.1 min of wall time.*" in text
    assert "The last demo: started at a time not recorded, on AMD EPYC, 2 CPUs, commit not recorded.\n" in text
    earlier = "- Earlier demo 1 of 1: started 2026-12-22T08:54:29+00:00, on AMD EPYC, 2 CPUs, commit fedcba987654"
    assert earlier + "; 31.2 min in all (collect 88 s)." in text
    assert "Machines the results record: x86_64, 2 CPUs. Commits they record: 0123456789ab." in text


def test_the_report_command_writes_the_document_and_refuses_a_bad_path_before_writing_anything(tmp_path, capsys):
    run = _empty_run(tmp_path)
    target = tmp_path / "docs" / "results.md"
    assert main(["report", "--run", str(run.root), "--results", str(target)]) == 2
    assert capsys.readouterr().err == (
        f"eva-lab report: --results {target}: its folder {target.parent} does not exist; create it or choose another\n"
    )
    assert main(["report", "--run", str(run.root), "--results", str(tmp_path / "results.txt")]) == 2
    assert "must name a Markdown file" in capsys.readouterr().err and not run.report.exists()
    target.parent.mkdir()
    assert main(["report", "--run", str(run.root), "--results", str(target)]) == 0
    assert capsys.readouterr().out.splitlines()[1] == f"report: wrote {target}"
    assert target.read_text().startswith(f"# eva-lab results: {run.name}\n")


def test_on_the_tiny_run_every_table_of_the_report_is_in_the_document(tiny_run, tmp_path):
    from tests.fixtures_tiny_run import private_copy

    run = private_copy(tiny_run, tmp_path / "run")
    assert main(["probe", "invariance", "--run", str(run)]) == 0
    report = build(run)
    text = results_markdown(report)
    tables = [b for b in report.blocks if isinstance(b, TableBlock)]
    assert tables and all(f"*{t.caption}*".replace("\n", " ") in text.replace("\n", " ") for t in tables)
    assert all(t.reading in text for t in tables)
