"""The project speaks only of itself: no work-item references in its sources, docs or reports."""

from __future__ import annotations

import re
from pathlib import Path

from eva_lab.run import RunDir

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("eva_lab", "decoders", "probes", "reports", "dashboards", "tests", "docs")
TOP_FILES = ("README.md", "Makefile", "pyproject.toml")
PROCESS_WORDS = re.compile(r"\bissues? ?#?\d|\bitems? \d", re.IGNORECASE)


def _text_files() -> list[Path]:
    files = [ROOT / name for name in TOP_FILES]
    for package in PACKAGES:
        files += [p for p in (ROOT / package).rglob("*") if p.suffix in (".py", ".md", ".txt") and p.is_file()]
    return files


def _process_words(text: str) -> list[str]:
    return [match.group(0) for match in PROCESS_WORDS.finditer(text)]


def test_the_pattern_finds_work_item_references():
    assert _process_words("see Issue 16, item 6 and issues #3") == ["Issue 1", "item 6", "issues #3"]
    assert _process_words("the issue is the interval; 16 items remain") == []


def test_no_source_or_doc_file_names_a_work_item():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in _text_files()
        if path != Path(__file__).resolve()  # this file spells the pattern's examples
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
        if _process_words(line)
    ]
    assert found == []


def test_a_report_on_a_run_without_results_names_no_work_item(tmp_path):
    from reports.build import build, to_html, to_markdown

    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.ensure_config("tiny")
    report = build(run.root)
    assert report.missing  # every section is listed as missing, with the command that makes it
    assert _process_words(to_markdown(report)) == [] and _process_words(to_html(report)) == []
    assert "issue" not in to_markdown(report).lower()
