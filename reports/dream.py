"""The report's chained-imagination section: ``probes/dream.json`` and its two figures as blocks.

:func:`dream_section` appends to a :class:`reports.blocks.Report` the way :mod:`reports.drift`
does: a heading, the table of :func:`probes.dream_table.dream_rows` (one row per source and chain
length r) with its reading (:func:`probes.dream_table.dream_reading`, computed from the rows), then
the error-vs-r figure and the decoded filmstrip, the provenance under each. A result that is not
on disk is listed as missing with the command that makes it; a malformed one stops the report
with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from probes.dream_table import dream_reading, dream_rows
from reports.blocks import Heading, Missing, Report, TableBlock, made_by
from reports.inputs import figure, load_probe, probe_figure, reading


def _caption(data: dict[str, Any]) -> str:
    rollouts = data["rollouts"]
    seeds = ", ".join(str(s) for s in rollouts["seeds"]) or "none"
    return (
        f"The world model's imagination fed back as the next current features for r = 1..{data['chains']} chunks "
        f"of H = {data['horizon']} executed actions, against the encoded frames that followed (latent L1, "
        "per-token cosine) and the true frame image (decoded SSIM); copy-current predicts I_t itself, the ceiling "
        f"is the decoded true features. Demos: {data['frames']['source']}. Rollouts: "
        f"{len(rollouts['episodes'])} closed-loop episodes of {data['settings']['checkpoint']} "
        f"({rollouts['successes']} successful), test starts {seeds} per task, K = {data['settings']['execute']}. "
        "Intervals: 95% bootstrap over episodes (per-episode means), differences paired by episode. "
        + made_by(data["provenance"], "n per row")
    )


def _dream_blocks(report: Report, data: dict[str, Any], command: str) -> None:
    headers, rows = dream_rows(data)
    report.add(TableBlock(headers, rows, _caption(data), dream_reading(data)))
    samples = f"{sum(row['chains'] for row in data['rows'])} chains"
    figure(
        report,
        probe_figure(report.run, data, "dream"),
        "Latent L1, per-token cosine and decoded SSIM against the number of chained chunks r: chained "
        "imagination (solid), copy-current (dashed), decoder ceiling (dotted), held-out demos and closed-loop "
        "rollouts, with 95% bootstrap intervals over episodes. " + made_by(data["provenance"], samples),
        command,
    )
    strip = probe_figure(report.run, {"figure": data["filmstrip"]}, "dream")
    figure(
        report,
        strip,
        "Decoded filmstrip from t = 0: the chained imagination D(I_hat_t+rH) above, the real frames below, "
        "r = 0..R, one demo and one rollout. " + made_by(data["provenance"], "one chain per source"),
        command,
    )


def dream_section(report: Report) -> None:
    """Append the chained-imagination section (or a missing entry) to ``report``."""
    report.add(Heading("Chained imagination over many chunks"))
    command = f"eva-lab probe dream --run {report.run.root}"
    data = load_probe(report.run, "dream")
    if data is None:
        report.add(Missing("dream probe (and its figures)", command))
        return
    with reading([report.run.probe_result("dream")], "dream probe result", command):
        _dream_blocks(report, data, command)
