"""The batch report: a run's probe and evaluation results -> ``report/report.md`` and ``report.html``.

The report only reads what the pipeline wrote (``runs/NAME/eval/*.json``, ``runs/NAME/probes/*.json``
and their PNGs) and reproduces the paper's Sec. 4.3 / App. A tables and figures for this run:
Stage 2 vs Stage 3 success (paired), action invariance, latent future fidelity, the Stage 3
branch ablation, proposal denoising steps with decision time, world-model source, current
representation, the heatmap grid, the decoded-future grid and the robustness table (Stage 2 vs
Stage 3 under each perturbation, paired with the clean evaluation) and the representation drift
under the same perturbations (``reports.drift``), chained imagination (``reports.dream``), the linear
probes of c_t (``reports.linear``), the Verify step's causal diagnostics (``reports.verify``), the
exposure gap (``reports.exposure``) and the on-policy study of the refiner's training distribution
(``reports.onpolicy``).
Every table and figure says which run, config preset, encoder, seeds, sample counts and git commit
made it, and every table ends with a one-line reading computed from its own numbers by a pure
``*_reading`` function next to the code that builds the table (a paired difference is called "not
distinguishable at n = ..." exactly when its interval contains 0; a result stored without an
interval is read as values, never as a verdict). The header names where the frame probes measured,
as their results record it (``frames.source``). A result that is not on disk is listed as missing
with the command that makes it -- never filled in.

Each section is a module ``reports.<name>`` that appends its blocks (``reports.blocks``) to the
:class:`Report`; :data:`SECTIONS` lists them in the report's order: success, invariance, fidelity,
dream, linear, ablation, heatmap, robustness, drift, verify, exposure, onpolicy, replicate, causal,
watch, and last the run's other stored probe results (``reports.stored``: each result of other
settings, with the settings that differ from the one shown). The report reads only the run's own
files, each checked before it is read (``reports.inputs``): a file that is not what it should be --
not JSON, another kind of result, a field missing, a figure named outside ``probes/`` or not a PNG
-- stops the report with one line naming the file and the command that remakes it, instead of a
traceback or a silently wrong table.

The blocks are rendered twice (``reports.render``): as Markdown (figures linked relative to
``report/``) and as a self-contained HTML page (figures embedded as base64 PNG, no external
resource). :func:`build` returns the blocks and :func:`write_report` writes both files
(``RunDir.report_markdown`` / ``report_html``) and returns a :class:`ReportFiles`; neither prints
(``reports.cli`` does).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from eva_lab.provenance import git_commit
from eva_lab.run import RunDir, atomic_write_text
from probes.common import open_run, short_commit
from reports.ablation import ablation_sections
from reports.blocks import Heading, Missing, Paragraph, Report
from reports.causal import causal_sections
from reports.dream import dream_section
from reports.drift import drift_section
from reports.exposure import exposure_section
from reports.fidelity import fidelity_section
from reports.heatmap import heatmap_section
from reports.inputs import _probe_command, load_probe, reading
from reports.invariance import invariance_section
from reports.linear import linear_section
from reports.onpolicy import onpolicy_section
from reports.render import to_html, to_markdown
from reports.replicate import replicate_section
from reports.robustness import robustness_section
from reports.stored import stored_section
from reports.success import success_section
from reports.verify import verify_section
from reports.watch import watch_section

PROBE_SECTIONS = ("invariance", "fidelity", "heatmap")
"""The frame probes whose ``frames.source`` the header names (:func:`measured_on`)."""
SECTIONS: tuple[Callable[[Report], None], ...] = (
    success_section,
    invariance_section,
    fidelity_section,
    dream_section,
    linear_section,
    ablation_sections,
    heatmap_section,
    robustness_section,
    drift_section,
    verify_section,
    exposure_section,
    onpolicy_section,
    replicate_section,
    causal_sections,
    watch_section,
    stored_section,
)
"""The report's sections in order, each appending its blocks to the report."""


def measured_on(run: RunDir) -> str:
    """Where the frame probes (invariance, fidelity, heatmap) measured, as each result records it (``frames.source``).

    Probes that share a source are named together (sources are separated by `` | ``, since a source
    may itself contain ``;``); a probe that is not on disk is left out, and with none on disk the
    text is empty, so the header never claims what no result says.
    """
    sources: dict[str, list[str]] = {}
    for name in PROBE_SECTIONS:
        data = load_probe(run, name)
        if data is not None:
            with reading([run.probe_result(name)], f"{name} probe result", _probe_command(run, name)):
                sources.setdefault(str(data["frames"]["source"]), []).append(name)
    if not sources:
        return ""
    return " Frames: " + " | ".join(f"{', '.join(names)} on {source}" for source, names in sources.items()) + "."


def build(run_dir: Path) -> Report:
    """Every section of the report of ``run_dir``, with missing results recorded as such."""
    run, config = open_run(run_dir)
    report = Report(run)
    report.add(Heading(f"eva-lab report: {run.name}", level=1))
    vision, built = config.vision, datetime.now(timezone.utc).isoformat(timespec="seconds")
    report.add(
        Paragraph(
            f"Run {run.root} | preset {config.name} | vision encoder {vision.encoder} "
            f"({vision.resolution} px, views {', '.join(vision.views)}) | "
            f"text encoder {config.text.encoder} | H={config.action.horizon}, S={config.policy.euler_steps} | "
            f"training seed {config.train.seed} | report built {built} at commit {short_commit(git_commit())}."
            + measured_on(run)
        )
    )
    for section in SECTIONS:
        section(report)
    return report


@dataclass(frozen=True)
class ReportFiles:
    """A written report: its Markdown and HTML files and the blocks they render."""

    markdown: Path
    html: Path
    report: Report

    @property
    def missing(self) -> list[Missing]:
        return self.report.missing


def write_report(run_dir: Path) -> ReportFiles:
    """Build the report of ``run_dir`` and write ``report/report.md`` and ``report/report.html`` atomically."""
    report = build(run_dir)
    markdown, page = report.run.report_markdown, report.run.report_html
    atomic_write_text(markdown, to_markdown(report))
    atomic_write_text(page, to_html(report))
    return ReportFiles(markdown, page, report)
