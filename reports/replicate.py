"""The report's section across training seeds: ``probes/replicate.json`` (:mod:`probes.replicate`) as blocks.

:func:`replicate_section` appends, per comparison (Stage 3 vs Stage 2, each compared variant vs Stage 3), a
table with one row per replicate (its Stage 2 and Stage 3 seeds, both success rates, the paired difference
with its paired interval, the exact McNemar p and the Holm-adjusted p over every per-seed comparison of the
result) and a pooled row (the mean over seeds with its hierarchical bootstrap interval), and a reading
(:func:`replicate_reading`) that says whether the difference holds across seeds and how much of the spread is
the training seed and how much the episodes; then every reading of the run's own seed restated across seeds,
with its verdict (:func:`findings_block`, from :mod:`eva_lab.eval.findings`). A run without replicates gets a
line naming the command (the section is optional: ``make replicate`` after ``make demo``); a malformed result
stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from eva_lab.eval.findings import VERDICTS
from reports.blocks import Heading, Paragraph, Report, TableBlock, made_by, paired_cell, pct
from reports.inputs import load_probe, reading

HEADERS = ["replicate", "A (%)", "B (%)", "B - A (points) [95% CI], exact p", "Holm p"]


def _seed_row(row: dict[str, Any]) -> list[str]:
    overall = row["overall"]
    rates = [pct(overall[side]["rate"]) for side in ("a", "b")]
    return [row["label"], *rates, paired_cell(overall), f"{row['p_holm']:.3g}"]


def _pooled_row(comparison: dict[str, Any]) -> list[str]:
    pooled = comparison["pooled"]
    interval = f"{100 * pooled['mean']:+.1f} [{100 * pooled['low']:+.1f}, {100 * pooled['high']:+.1f}]"
    return [
        f"pooled over {len(comparison['seeds'])} seeds",
        pct(comparison["rate_a"]["mean"]),
        pct(comparison["rate_b"]["mean"]),
        f"{interval} (hierarchical bootstrap)",
        "-",
    ]


def variance_text(variance: dict[str, Any] | None) -> str:
    """``31% of the spread is the training seed, 69% the episodes`` (or why it is not known)."""
    if variance is None:
        return "the seed's share of the spread needs two or more seeds"
    share = variance["seed_share"]
    return f"{share:.0%} of the spread of the per-start differences is the training seed, {1 - share:.0%} the episodes"


def replicate_reading(name: str, comparison: dict[str, Any]) -> str:
    """Whether ``comparison``'s pooled difference holds across seeds, how many seeds agree, and the variance split."""
    pooled, seeds = comparison["pooled"], comparison["seeds"]
    low, high = pooled["low"], pooled["high"]
    k = len(seeds)
    if low > 0 or high < 0:
        verdict = (
            f"{name}: {100 * pooled['mean']:+.1f} points, distinguishable across {k} training seeds "
            "(the hierarchical interval excludes 0)"
        )
    else:
        verdict = f"{name}: not distinguishable across {k} training seeds (the hierarchical interval covers 0)"
    signs = [s["overall"]["difference"] for s in seeds]
    higher, lower = sum(d > 0 for d in signs), sum(d < 0 for d in signs)
    found = sum(1 for s in seeds if s["p_holm"] < 0.05 and (s["overall"]["low"] > 0 or s["overall"]["high"] < 0))
    return (
        f"{verdict}; per seed B is higher in {higher}, lower in {lower}, equal in {k - higher - lower}; "
        f"{found} alone distinguishable "
        f"(Holm-adjusted over {comparison['family']} per-seed comparisons); {variance_text(comparison['variance'])}."
    )


def _caption(comparison: dict[str, Any], data: dict[str, Any]) -> str:
    scale, starts, seeds = data["scale"], comparison["starts"], len(comparison["seeds"])
    method = comparison["seeds"][0]["overall"]["method"]
    return (
        f"B = {comparison['b']}, A = {comparison['a']}, each replicate on the same {starts} seeded test starts and "
        f"flow noise (K = {scale['execute']}, time limit {scale['max_steps'] or 'the environment'}). Per seed: exact "
        f"McNemar p and the interval ({method}); pooled: mean over seeds, 95% percentile bootstrap over seeds, then "
        "starts within each seed. Stage 3 seeds share the run's Stage 2. "
        + made_by(data["provenance"], f"n = {starts} starts", f"{seeds} training (a row each)")
    )


def calls_text(calls: list[dict[str, Any]]) -> str:
    """``probes/replicate.json records 2 call(s): 61.2 min, 9 trained (AMD EPYC, 2 CPUs; OnRay local); ...``
    (empty: none recorded)."""
    if not calls:
        return ""
    parts = []
    for call in calls:
        minutes = sum(call.get("wall_s", {}).values()) / 60
        trained = len(call.get("trained", []))
        parts.append(f"{minutes:.1f} min, {trained} trained ({call.get('machine')}; {call.get('executor')})")
    return f"probes/replicate.json records {len(calls)} call(s) that trained and evaluated: " + "; ".join(parts) + "."


FINDING_HEADERS = [
    "comparison",
    "task",
    "run's seed: B - A [95% CI], p (Holm)",
    "across seeds: mean [95% CI], p (Holm)",
    "seeds in the same direction",
    "verdict",
]


def _side_cell(side: dict[str, Any], family: int) -> str:
    holm_text = f" (Holm {side['p_holm']:.3g})" if family > 1 else ""
    low, high = 100 * side["low"], 100 * side["high"]
    return f"{100 * side['difference']:+.1f} [{low:+.1f}, {high:+.1f}], p={side['p']:.3g}{holm_text}"


def _finding_row(row: dict[str, Any]) -> list[str]:
    across = row["across"]
    return [
        row["comparison"],
        row["task"] or "overall",
        _side_cell(row["one_seed"], row["family"]),
        _side_cell(across, row["family"]),
        f"{across['same_sign']} of {across['seeds']}" if row["one_seed"]["difference"] else "-",
        row["verdict"],
    ]


def _named(rows: list[dict[str, Any]]) -> str:
    return ", ".join(f"{f['comparison']} {f['task'] or 'overall'}" for f in rows) or "none"


def findings_reading(findings: list[dict[str, Any]]) -> str:
    """How many of the run's own readings hold across seeds, and which findings changed."""
    by = {v: [f for f in findings if f["verdict"] == v] for v in VERDICTS}
    held, lost = by["holds"], by["does not hold"]
    seeds = findings[0]["across"]["seeds"] if findings else 0
    if held or lost:
        first = (
            f"of {len(held) + len(lost)} difference(s) distinguishable on the run's own seed, {len(held)} hold "
            f"across {seeds} training seeds ({_named(held)}) and {len(lost)} do not ({_named(lost)})"
        )
    else:
        first = f"no difference is distinguishable on the run's own seed, and so none to hold across {seeds} seeds"
    return (
        f"{first}; distinguishable only across seeds: {_named(by['only across seeds'])}; {len(by['neither'])} of "
        f"{len(findings)} readings are distinguishable on neither (every verdict at the Holm-adjusted 0.05 level)."
    )


def findings_block(data: dict[str, Any]) -> TableBlock:
    """The run's own readings restated across seeds (``findings`` of ``probes/replicate.json``)."""
    findings = data["findings"]
    seeds, starts = findings[0]["across"]["seeds"], next(iter(data["comparisons"].values()))["starts"]
    caption = (
        "Every reading the run's report makes on its own training seed (seed 0), beside the same comparison pooled "
        "over the training seeds: overall alone, and the tasks of a comparison as one family, Holm-adjusted on both "
        "sides (run's seed: exact McNemar p; across seeds: the hierarchical bootstrap's p, seeds then starts). "
        "Verdicts at the adjusted 0.05 level: holds (both, same direction), does not hold (the run's seed only), "
        "only across seeds, neither. "
        + made_by(data["provenance"], f"n = {starts} starts x {seeds} seeds", f"{seeds} training (the rows above)")
    )
    return TableBlock(FINDING_HEADERS, [_finding_row(f) for f in findings], caption, findings_reading(findings))


def replicate_section(report: Report) -> None:
    """Append the across-seeds section to ``report`` (a line naming the command when the run has no replicates)."""
    report.add(Heading("Across training seeds"))
    command = f"eva-lab replicate --run {report.run.root}"
    data = load_probe(report.run, "replicate")
    if data is None:
        report.add(Paragraph(f"Not replicated across training seeds (optional): run `{command}`."))
        return
    with reading([report.run.probe_result("replicate")], "replicate result", command):
        if data.get("calls"):
            report.add(Paragraph(calls_text(data["calls"])))
        for name, comparison in data["comparisons"].items():
            rows = [_seed_row(row) for row in comparison["seeds"]] + [_pooled_row(comparison)]
            report.add(TableBlock(HEADERS, rows, _caption(comparison, data), replicate_reading(name, comparison)))
        if data.get("findings"):
            report.add(Heading("Which findings of one seed hold across seeds", level=3))
            report.add(findings_block(data))
