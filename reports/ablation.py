"""The study's ablation tables of ``probes/ablate.json`` (paper App. A): one section per table.

Each table has a row per variant with its success [95% Wilson interval] and its paired difference
to the table's reference row (exact McNemar p, Holm-adjusted over the table's comparisons), the
decision time of a timed table, and a reading that also says which variants trained for fewer
steps than their stage's main checkpoint. A table of a study across training seeds (``eva-lab study
--seeds S``, ``table["seeds"]``, :mod:`probes.study_seeds`) is followed by a second table: per row
against the reference, the seeds counted, both mean success rates, the pooled difference with its
hierarchical interval (seeds, then starts), the training seed's share of the spread and every seed's
difference with its Holm-adjusted p; its reading says whether each difference holds across seeds
(:func:`reports.replicate.replicate_reading`) and its caption which checkpoints stood in for a seed's own.
"""

from __future__ import annotations

from typing import Any

from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from eva_lab.stats.multiplicity import holm_family
from eva_lab.stats.paired import PAIRED
from reports.blocks import (
    Heading,
    Missing,
    Report,
    TableBlock,
    made_by,
    mde_text,
    paired_cell,
    pct,
    rate_cell,
    versus_text,
)
from reports.inputs import _probe_command, load_probe, reading
from reports.replicate import replicate_reading

ABLATIONS = ("branches", "steps", "wm_source", "representation")


ABLATION_HEADINGS = {
    "branches": "Stage 3 input-branch ablation",
    "steps": "Proposal denoising steps and decision time",
    "wm_source": "World-model source and proposal-budget mismatch",
    "representation": "Current-representation variants (Stage 2)",
}
TIMED_PHASES = ("total", "proposal")
"""The decision-time columns of a timed ablation table (``decision (ms)``, ``proposal (ms)``)."""


def _ablation_family(table: dict[str, Any]) -> dict[str, float | None]:
    """Each non-reference row's Holm-adjusted p over the table's comparisons against its reference, by label."""
    rows = [row for row in table["rows"] if "vs_reference" in row]
    return dict(zip((r["label"] for r in rows), holm_family([r["vs_reference"]["overall"] for r in rows])))


def _ablation_rows(table: dict[str, Any], timing: bool) -> list[list[str]]:
    rows, adjusted = [], _ablation_family(table)
    for row in table["rows"]:
        versus = (
            "reference"
            if "vs_reference" not in row
            else paired_cell(row["vs_reference"]["overall"], adjusted[row["label"]])
        )
        time_ms = [f"{row['timing']['median_ms'][phase]:.1f}" for phase in TIMED_PHASES] if timing else []
        rows.append(
            [
                row["label"],
                *(row["columns"].get(c, "") for c in table["columns"]),
                row["checkpoint"],
                str(row["steps"]),
                *time_ms,
                rate_cell(row["success"]["overall"]),
                versus,
            ]
        )
    return rows


def _ablation_caption(table: dict[str, Any], timing: bool, provenance: dict[str, Any]) -> str:
    s, first = table["settings"], table["rows"][0]
    trained = ", ".join(sorted({f"{r['checkpoint']}: {r['training_steps']}" for r in table["rows"]}))
    time_note = ""
    if timing:
        t = first["timing"]
        time_note = f"Time: median of {t['repeats']} decisions, {t['what']}, on {t['hardware']}. "
    return (
        f"{table['title']}. Success in percent (successes/n) [95% Wilson interval]; "
        f"vs reference = paired difference to '{table['reference']}' "
        f"[95% interval: {PAIRED}], exact McNemar p"
        + (", Holm-adjusted p over the table's comparisons beside it" if len(_ablation_family(table)) > 1 else "")
        + f". Episodes per task: {s['episodes_per_task']}, K={s['execute']}"
        + (f", time limit {s['max_steps']}" if s["max_steps"] else "")
        + f". Training steps: {trained}. "
        + (mde_text([r["vs_reference"]["overall"] for r in table["rows"] if "vs_reference" in r]) + " ")
        + (f"{table['note']}. " if table["note"] else "")
        + time_note
        + made_by(provenance, f"n = {first['success']['overall']['n']} episodes per cell", s["seeds"])
    )


def _stage_of(checkpoint: str) -> str:
    """The main checkpoint of a row's stage: ``stage3-no-future`` -> ``stage3``."""
    return checkpoint.split("-", 1)[0]


def _shortened_clause(rows: list[dict[str, Any]], main_steps: dict[str, int]) -> str:
    """Which variants trained for fewer steps than their stage's main checkpoint (empty if none did)."""
    short: dict[tuple[str, int], list[str]] = {}
    for row in rows:
        stage = _stage_of(row["checkpoint"])
        if row["checkpoint"] != stage and stage in main_steps and row["training_steps"] < main_steps[stage]:
            short.setdefault((stage, row["training_steps"]), []).append(row["checkpoint"])
    groups = [
        f"{', '.join(dict.fromkeys(names))} trained {steps} steps against {main_steps[stage]} for the main {stage}"
        for (stage, steps), names in short.items()
    ]
    unknown = sorted({_stage_of(r["checkpoint"]) for r in rows} - set(main_steps))
    return (f"; shortened training: {'; '.join(groups)}" if groups else "") + (
        f"; no {', '.join(unknown)} checkpoint to compare training steps with" if unknown else ""
    )


def ablation_reading(table: dict[str, Any], main_steps: dict[str, int]) -> str:
    """Each row against the reference (points [interval], paired p, the verdict at its n), the decision time of
    every row of a timed table, and whether variants trained for fewer steps than ``main_steps`` (per stage)."""
    rows, reference = table["rows"], table["reference"]
    timed = any("timing" in row for row in rows)

    def decision(row: dict[str, Any]) -> str:
        return f", decision {row['timing']['median_ms']['total']:.1f} ms" if timed else ""

    ref = {row["label"]: row for row in rows}[reference]
    success = ref["success"]["overall"]
    head = f"{reference}: {pct(success['rate'])}% ({success['successes']}/{success['n']}){decision(ref)}"
    adjusted = _ablation_family(table)
    others = [
        f"{row['label']}: "
        f"{versus_text(row['vs_reference']['overall'], reference, adjusted[row['label']], len(adjusted))}"
        f"{decision(row)}"
        for row in rows
        if row["label"] in adjusted
    ]
    return "; ".join([head, *others]) + _shortened_clause(rows, main_steps) + "."


def main_training_steps(run: RunDir, table: dict[str, Any]) -> dict[str, int]:
    """Training steps of each stage's main checkpoint: the table's own row for it, else its sidecar on disk."""
    steps = {row["checkpoint"]: row["training_steps"] for row in table["rows"] if "-" not in row["checkpoint"]}
    for stage in {_stage_of(row["checkpoint"]) for row in table["rows"]} - set(steps):
        sidecar = valid_sidecar(run.checkpoint(stage))
        if sidecar is not None:
            steps[stage] = int(sidecar["metadata"]["steps"])
    return steps


def ablation_table(table: dict[str, Any], provenance: dict[str, Any], main_steps: dict[str, int]) -> TableBlock:
    """One ablation table of ``probes/ablate.json``: a row per cell, each against the reference row."""
    timing = any("timing" in row for row in table["rows"])
    times = ["decision (ms)", "proposal (ms)"] if timing else []
    headers = ["variant", *table["columns"], "checkpoint", "S", *times, "success (%)", "vs reference (points)"]
    caption = _ablation_caption(table, timing, provenance)
    return TableBlock(headers, _ablation_rows(table, timing), caption, ablation_reading(table, main_steps))


SEEDS_HEADERS = [
    "B vs A",
    "seeds",
    "A (%)",
    "B (%)",
    "B - A (points) [95% CI], hierarchical",
    "seed share",
    "per seed: B - A (Holm p)",
]


def _seeds_row(name: str, comparison: dict[str, Any]) -> list[str]:
    pooled, variance = comparison["pooled"], comparison["variance"]
    per_seed = "; ".join(
        f"{row['label']}: {100 * row['overall']['difference']:+.1f} ({row['p_holm']:.3g})"
        for row in comparison["seeds"]
    )
    return [
        name,
        str(len(comparison["seeds"])),
        pct(comparison["rate_a"]["mean"]),
        pct(comparison["rate_b"]["mean"]),
        f"{100 * pooled['mean']:+.1f} [{100 * pooled['low']:+.1f}, {100 * pooled['high']:+.1f}]",
        "-" if variance is None else f"{variance['seed_share']:.0%}",
        per_seed,
    ]


def seeds_table(table: dict[str, Any], provenance: dict[str, Any]) -> TableBlock:
    """A table's comparisons with its reference across training seeds (``table["seeds"]``), pooled."""
    seeds = table["seeds"]
    comparisons = seeds["comparisons"]
    starts = next(iter(comparisons.values()))["starts"]
    stood_in = "; ".join(seeds["stands_in"])
    caption = (
        f"{table['title']} across {seeds['count']} training seeds (seed k: every variant trained with seed-k). "
        f"B = the row, A = '{table['reference']}' of the same seed, on the same {starts} seeded starts and flow noise. "
        "Pooled: mean of the counted seeds' differences, 95% percentile bootstrap over seeds, then starts within each "
        f"seed; per seed: exact McNemar p Holm-adjusted over the table's {seeds['family']} per-seed comparisons; "
        "a seed whose two checkpoints are both seed 0's is not counted. "
        + (f"Stand-ins: {stood_in}. " if stood_in else "")
        + made_by(provenance, f"n = {starts} starts per seed", f"{seeds['count']} training (seed 0: the table above)")
    )
    rows = [_seeds_row(name, c) for name, c in comparisons.items()]
    return TableBlock(SEEDS_HEADERS, rows, caption, " ".join(replicate_reading(n, c) for n, c in comparisons.items()))


def ablation_sections(report: Report) -> None:
    data = load_probe(report.run, "ablate")
    path = report.run.probe_result("ablate")
    for name in ABLATIONS:
        report.add(Heading(ABLATION_HEADINGS[name]))
        command = f"{_probe_command(report.run, 'ablate')} --tables {name}"
        with reading([path], "ablation result", command):
            table = (data or {}).get("tables", {}).get(name)
            if table is None:
                report.add(Missing(f"ablation table {name!r}", command))
                continue
            report.add(ablation_table(table, data["provenance"], main_training_steps(report.run, table)))
            if "seeds" in table:
                report.add(seeds_table(table, data["provenance"]))
