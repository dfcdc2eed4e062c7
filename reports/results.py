"""A run's results as a document to publish (e.g. ``docs/results.md``), generated from its JSON files.

``eva-lab report --run R --results PATH`` writes it next to the report: the report's own sections
(:func:`reports.build.build`), in the same order and with the same tables and readings, preceded
by what produced them -- the run's scale and every step's wall time (``demo.json``), the machines
and commits its results record. Figures and videos stay in the run (each is named by its path there), so
the document is one self-contained Markdown file; no number in it is typed by hand.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from eva_lab.run import RunDir, atomic_write_text, read_json
from probes.common import short_commit
from reports.blocks import FigureBlock, Report, VideoBlock
from reports.render import markdown_block


def check_results_path(path: Path) -> Path:
    """``path`` as the results document's file: a ``.md`` file name in a folder that exists."""
    path = Path(path)
    if path.suffix != ".md" or path.is_dir():
        raise ValueError(f"--results {path} must name a Markdown file (e.g. docs/results.md)")
    if not path.parent.is_dir():
        raise ValueError(f"--results {path}: its folder {path.parent} does not exist; create it or choose another")
    return path


def _results_files(run: RunDir) -> Iterator[tuple[str, dict[str, Any]]]:
    """(folder/name, data) of every evaluation and probe result of the run that is a JSON object."""
    for folder in (run.eval, run.probes):
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else ():
            data = read_json(path, "result file")
            if isinstance(data, dict):
                yield f"{folder.name}/{path.name}", data


def recorded_origins(run: RunDir) -> tuple[list[str], list[str]]:
    """The machines and commits (short) that the run's results record, each once, sorted."""
    machines, commits = set(), set()
    for _, data in _results_files(run):
        provenance = data.get("provenance") if isinstance(data.get("provenance"), dict) else {}
        if provenance.get("hardware"):
            machines.add(str(provenance["hardware"]))
        for key in ("commit", "model_commit"):
            if provenance.get(key):
                commits.add(short_commit(str(provenance[key])))
    return sorted(machines), sorted(commits)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _origin(summary: dict[str, Any]) -> str:
    """When, on which machine and at which commit a demo ran, as far as its summary records it."""
    return (
        f"started {summary.get('started', 'at a time not recorded')}, "
        f"on {summary.get('machine', 'a machine not recorded')}, "
        f"commit {short_commit(str(summary['commit'])) if summary.get('commit') else 'not recorded'}"
    )


def demo_lines(run: RunDir) -> list[str]:
    """The demo's scale, origin and each step's status and wall time (``demo.json``), then its earlier demos."""
    if not run.demo_summary.is_file():
        return [f"No `demo.json`: the run was not made by `eva-lab demo --run {run.root}`, so no step times.\n"]
    summary = read_json(run.demo_summary, "demo summary (demo.json)")
    scale = ", ".join(f"{key} {value}" for key, value in summary.get("scale", {}).items())
    lines = [f"Scale: {scale}.\n", f"The last demo: {_origin(summary)}.\n"]
    lines += ["| step | status | wall time | detail |", "|---|---|---|---|"]
    for step in summary.get("steps", []):
        detail = str(step.get("detail", "")).replace("|", "\\|")
        lines.append(f"| {step['name']} | {step['status']} | {_duration(float(step['seconds']))} | {detail} |")
    lines.append(f"\n*Total: {_duration(float(summary.get('total_seconds', 0.0)))} of wall time.*\n")
    earlier = [e for e in summary.get("earlier", []) if isinstance(e, dict)]
    for number, demo in enumerate(earlier, 1):
        steps = ", ".join(f"{s['name']} {_duration(float(s['seconds']))}" for s in demo.get("steps", []))
        total = _duration(float(demo.get("total_seconds", 0.0)))
        lines.append(f"- Earlier demo {number} of {len(earlier)}: {_origin(demo)}; {total} in all ({steps}).")
    return lines + ([""] if earlier else [])


def _block_lines(block: Any, report: Report) -> list[str]:
    """A block as in the report, except a figure or a video, which is named by its file in the run."""
    if isinstance(block, FigureBlock):
        return [f"*Figure `{block.path.relative_to(report.run.root)}` (in the run): {block.caption}*\n"]
    if isinstance(block, VideoBlock):
        video, poster = (p.relative_to(report.run.root) for p in block.files)
        return [f"*Video `{video}` (in the run; poster `{poster}`): {block.caption}*\n"]
    return markdown_block(block, report)


def results_markdown(report: Report) -> str:
    """The results document of ``report``'s run: its origin, the step times, then every section."""
    run = report.run
    machines, commits = recorded_origins(run)
    out = [
        f"# eva-lab results: {run.name}\n",
        f"Generated by `eva-lab report --run {run.root} --results PATH` from the run's JSON files. "
        + report.blocks[1].text
        + "\n",
        f"Machines the results record: {'; '.join(machines) or 'none recorded'}. "
        f"Commits they record: {', '.join(commits) or 'none recorded'}.\n",
        "## How long each step took\n",
        *demo_lines(run),
        "## Missing results\n",
        "\n".join(f"- {m.what}: run `{m.command}`" for m in report.missing) + "\n" if report.missing else "None.\n",
    ]
    for block in report.blocks[2:]:
        out += _block_lines(block, report)
    return "\n".join(out)


def write_results(report: Report, path: Path) -> Path:
    """Write the results document of ``report`` to ``path`` atomically and return ``path``."""
    atomic_write_text(check_results_path(path), results_markdown(report))
    return Path(path)
