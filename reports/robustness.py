"""The report's robustness section: Stage 2 vs Stage 3 under each perturbation (paper Sec. 4.3 / App. A).

From ``probes/robustness.json``: a row per condition (clean, then each perturbation) with both
stages' success, each stage's change against clean on the same starts and Stage 3 - Stage 2, every
p Holm-adjusted within its family; and a per-task table. Readings compute the verdicts from the
stored paired intervals and exact McNemar tests.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.multiplicity import holm_family
from eva_lab.stats.paired import PAIRED
from reports.blocks import (
    Heading,
    Missing,
    Report,
    TableBlock,
    found,
    made_by,
    mde_text,
    n_text,
    paired_cell,
    pct,
    points_text,
    rate_cell,
)
from reports.inputs import _probe_command, load_probe, reading

ROBUSTNESS_HEADERS = [
    "condition",
    "Stage 2 (%)",
    "Stage 3 (%)",
    "Stage 2 vs clean (points)",
    "Stage 3 vs clean (points)",
    "Stage 3 - Stage 2 (points)",
]


STAGE_KEYS = ("stage2", "stage3")
"""The two stages of a robustness row (``probes/robustness.json``)."""


def _robustness_families(data: dict[str, Any]) -> dict[str, list[float | None]]:
    """Holm-adjusted p of each family of the table: per stage, the perturbations against clean (``stage2``,
    ``stage3``); and Stage 3 - Stage 2 over the clean and every perturbed condition (``difference``)."""
    conditions = [data["clean"], *data["perturbed"]]
    families = {stage: holm_family([r["change"][stage]["overall"] for r in data["perturbed"]]) for stage in STAGE_KEYS}
    return families | {"difference": holm_family([r["difference"]["overall"] for r in conditions])}


def _robustness_rows(data: dict[str, Any]) -> list[list[str]]:
    """The clean row, then one per perturbation (Holm-adjusted p beside each raw one)."""
    rows, families = [], _robustness_families(data)
    for i, row in enumerate([data["clean"], *data["perturbed"]]):
        change = [
            paired_cell(row["change"][stage]["overall"], families[stage][i - 1]) if row["change"] else "-"
            for stage in STAGE_KEYS
        ]
        rows.append(
            [
                row["label"],
                rate_cell(row["stage2"]["overall"]),
                rate_cell(row["stage3"]["overall"]),
                *change,
                paired_cell(row["difference"]["overall"], families["difference"][i]),
            ]
        )
    return rows


def _stage3_minus_stage2(rows: list[dict[str, Any]], adjusted: list[float | None]) -> list[str]:
    """Each perturbation's Stage 3 - Stage 2 (up to two), else its range and where it is distinguishable
    (``adjusted``: each row's Holm-adjusted p over the table's conditions)."""
    family = f"Holm-adjusted over {len(adjusted) + 1} conditions"
    if len(rows) <= 2:
        return [
            f"under {r['label']} Stage 3 - Stage 2 = {points_text(r['difference']['overall'], p_holm=q)}"
            for r, q in zip(rows, adjusted)
        ]
    ordered = sorted(rows, key=lambda r: r["difference"]["overall"]["difference"])
    low, high = ordered[0], ordered[-1]
    clear = [r["label"] for r, q in zip(rows, adjusted) if found(r["difference"]["overall"], q)]
    return [
        f"under perturbation Stage 3 - Stage 2 ranges from {points_text(low['difference']['overall'])} "
        f"({low['label']}) to {points_text(high['difference']['overall'])} ({high['label']})",
        f"it is distinguishable ({family}) under {', '.join(clear) or 'none'}",
    ]


def robustness_reading(data: dict[str, Any]) -> str:
    """One line computed from the table: Stage 3 - Stage 2 clean and under perturbation, and the largest drop."""
    rows = data["perturbed"]
    drops = [(r["change"][stage]["overall"], r["category"], stage) for r in rows for stage in STAGE_KEYS]
    drop, category, stage = min(drops, key=lambda d: d[0]["difference"])
    largest = (
        f"largest drop: {category} ({'Stage 2' if stage == 'stage2' else 'Stage 3'} {points_text(drop)} against clean)"
        if drop["difference"] < 0
        else "no perturbation lowers either stage's success against clean"
    )
    adjusted = _robustness_families(data)["difference"]
    clean = f"clean Stage 3 - Stage 2 = {points_text(data['clean']['difference']['overall'], p_holm=adjusted[0])}"
    return "; ".join([clean, *_stage3_minus_stage2(rows, adjusted[1:]), largest]) + "."


def _robustness_caption(data: dict[str, Any]) -> str:
    s, p = data["settings"], data["provenance"]
    n = data["clean"]["stage3"]["overall"]["n"]
    machines = ", ".join(p.get("eval_hardware") or [p.get("hardware", "?")])
    return (
        f"Checkpoint {s['checkpoint']}: Stage 2 = its proposal, Stage 3 = its refinement, every perturbation at "
        f"level {s['level']}. Success in percent (successes/n) [95% Wilson interval]; vs clean = perturbed - clean "
        f"on the same starts, Stage 3 - Stage 2 under the same perturbation, both in points [paired 95% interval: "
        f"{PAIRED}], exact McNemar p and Holm-adjusted p (families: each stage's perturbations against clean; "
        f"Stage 3 - Stage 2 over the conditions). {s['episodes_per_task']} starts per task x {len(s['tasks'])} task(s) "
        f"({', '.join(s['tasks'])}), K={s['execute']}, S={s['steps']}"
        + (f", time limit {s['max_steps']}" if s["max_steps"] else "")
        + f"; scale: {s['chosen']}. Evaluated on {machines}. "
        + mde_text([data["clean"]["difference"]["overall"]])
        + " "
        + made_by(p, f"n = {n} paired episodes per cell", p.get("seeds"))
        + ". Perturbations: "
        + "; ".join(row["description"] for row in data["perturbed"])
        + "."
    )


def _robustness_tasks(data: dict[str, Any]) -> TableBlock:
    """Per task and condition: Stage 2 -> Stage 3 success, and the paired difference."""
    tasks = data["settings"]["tasks"]
    rows = [
        [row["label"]]
        + [
            f"{pct(row['stage2']['per_task'][task]['rate'])} -> {pct(row['stage3']['per_task'][task]['rate'])} "
            f"({100 * row['difference']['per_task'][task]['difference']:+.1f})"
            for task in tasks
        ]
        for row in [data["clean"], *data["perturbed"]]
    ]
    n = data["settings"]["episodes_per_task"]
    caption = f"Per task: Stage 2 -> Stage 3 success in percent (Stage 3 - Stage 2 in points), n = {n} starts each."
    return TableBlock(["condition", *tasks], rows, caption, robustness_tasks_reading(data))


def robustness_tasks_reading(data: dict[str, Any]) -> str:
    """The task x condition cells whose Stage 3 - Stage 2 is distinguishable (exact p Holm-adjusted over every
    cell), the count of the others at their n, and the largest per-task change."""
    cells = [
        (f"{task} under {row['label']}", row["difference"]["per_task"][task])
        for row in [data["clean"], *data["perturbed"]]
        for task in data["settings"]["tasks"]
    ]
    adjusted = holm_family([c for _, c in cells])
    family = f"Holm-adjusted over {len(cells)} cells"
    clear = [f"{name} {points_text(c, p_holm=q)}" for (name, c), q in zip(cells, adjusted) if found(c, q)]
    rest = [c["n"] for (_, c), q in zip(cells, adjusted) if not found(c, q)]
    parts = [f"per task, Stage 3 - Stage 2 is distinguishable ({family}) in {', '.join(clear)}"] if clear else []
    if rest:
        others = "the other" if clear else "all"
        parts.append(
            f"{others} {len(rest)} task x condition cells are not distinguishable at {n_text(rest)}"
            + ("" if clear else f" ({family})")
        )
    name, largest = max(cells, key=lambda cell: abs(cell[1]["difference"]))
    parts.append(f"largest per-task change: {name} {points_text(largest)}")
    return "; ".join(parts) + "."


def robustness_section(report: Report) -> None:
    report.add(Heading("Robustness under perturbations: Stage 2 vs Stage 3"))
    data, command = load_probe(report.run, "robustness"), _probe_command(report.run, "robustness")
    if data is None:
        report.add(Missing("robustness table", command))
        return
    with reading([report.run.probe_result("robustness")], "robustness probe result", command):
        report.add(
            TableBlock(ROBUSTNESS_HEADERS, _robustness_rows(data), _robustness_caption(data), robustness_reading(data)),
            _robustness_tasks(data),
        )
