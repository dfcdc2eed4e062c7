"""What the drift probe shows: its figure, the command's table and the one-line reading.

:func:`draw_figure` is drawn as the probe writes ``probes/drift.png``; :func:`drift_table` is the
``probe drift`` command's table, captioned by :func:`reading_line`, which the report's section
(:mod:`reports.drift`) reads too. Below :mod:`probes.drift`, so the command and the report take
them without the probe's computation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rich.table import Table

from probes.drift_plan import LABELS, REPRESENTATIONS, CategoryDrift, DriftResult


def bar_values(category: CategoryDrift, names: Sequence[str], metric: str) -> list[tuple[str, float, float, float]]:
    """(representation, value, low, high) bars of one category: 1 - cosine or the relative L1."""
    bars = []
    for key in names:
        stats = category.representations.get(key, {}).get(metric)
        if stats is not None:
            value = (lambda x: 1.0 - x) if metric == "cosine" else (lambda x: x)
            low, high = sorted((value(stats["low"]), value(stats["high"])))
            bars.append((key, value(stats["mean"]), low, high))
    if metric == "cosine" and category.text is not None:
        stats = category.text["cosine"]
        bars.append(("text", 1.0 - stats["mean"], 1.0 - stats["high"], 1.0 - stats["low"]))
    return bars


COLOURS = {"raw": "#64748b", "stage1": "#3b82f6", "stage2": "#ea580c", "text": "#16a34a"}


def draw_figure(categories: Sequence[CategoryDrift], title: str) -> Any:
    """Per category, the drift (1 - cosine; relative L1) of each representation, with bootstrap intervals."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(max(6.0, 1.3 * len(categories) + 2.0), 5.6))
    axes = figure.subplots(2, 1, squeeze=True)
    keys = [*REPRESENTATIONS, "text"]
    width = 0.8 / len(keys)
    for ax, metric, label in zip(axes, ("cosine", "relative_l1"), ("1 - cosine", "relative L1")):
        for c, category in enumerate(categories):
            for key, value, low, high in bar_values(category, REPRESENTATIONS, metric):
                x = c + (keys.index(key) - (len(keys) - 1) / 2) * width
                error = [[max(0.0, value - low)], [max(0.0, high - value)]]
                ax.bar(x, value, width, color=COLOURS[key], yerr=error, capsize=2, label=LABELS[key])
        ax.set_xticks(range(len(categories)), [c.perturbation for c in categories], fontsize=8)
        ax.set_ylabel(label, fontsize=8)
        handles, names = ax.get_legend_handles_labels()
        unique = dict(zip(names, handles))
        if unique:
            ax.legend(unique.values(), unique.keys(), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    figure.suptitle(title, fontsize=8)
    return figure


# -- the command's table --------------------------------------------------------------------------
def _cell(category: CategoryDrift, key: str) -> str:
    stats = category.representations.get(key)
    if stats is None:
        return "-"
    return f"{stats['cosine']['mean']:.4f} / {stats['relative_l1']['mean']:.3f}"


def _imagination_cell(category: CategoryDrift) -> str:
    """The last world model's imagination error, clean -> perturbed."""
    if not category.imagination:
        return "n/a"
    row = list(category.imagination.values())[-1]
    return f"{row['clean']['mean']:.3f} -> {row['perturbed']['mean']:.3f}"


def _localisation_cell(category: CategoryDrift) -> str:
    row = category.localisation.get("raw")
    return "n/a" if row is None else f"{row['clean']['mean']:.1%} -> {row['perturbed']['mean']:.1%}"


def drift_table(result: DriftResult) -> Table:
    """Per category: cosine / relative L1 of each representation, the imagination and localisation changes."""
    table = Table(
        title=f"representation drift, level {result.level} ({result.frames['frames']} frames)",
        caption=reading_line(result.categories),
    )
    world_model = next((c.imagination for c in result.categories if c.imagination), {})
    imagination = f"{LABELS[list(world_model)[-1]]} imagination L1" if world_model else "imagination L1"
    columns = (
        *(f"{LABELS[k]} cos / rel L1" for k in REPRESENTATIONS),
        "text cos",
        imagination,
        "raw mass on robot+obj",
    )
    table.add_column("category")
    for column in columns:
        table.add_column(column, justify="right")
    for category in result.categories:
        text = "-" if category.text is None else f"{category.text['cosine']['mean']:.4f}"
        cells = [_cell(category, key) for key in REPRESENTATIONS]
        table.add_row(category.perturbation, *cells, text, _imagination_cell(category), _localisation_cell(category))
    return table


def _as_dict(category: CategoryDrift | dict[str, Any]) -> dict[str, Any]:
    return category if isinstance(category, dict) else vars(category)


def reading_line(categories: Sequence[CategoryDrift | dict[str, Any]]) -> str:
    """One line read off the numbers: where the raw features move most, whether c_t moves less there,
    and where the imagination error changes most. Accepts the result's categories or their JSON.
    """
    rows = [_as_dict(c) for c in categories if _as_dict(c)["representations"].get("raw")]
    if not rows:
        return "No image representation was measured (only language was asked for)."
    cosine = {r["perturbation"]: {k: v["cosine"]["mean"] for k, v in r["representations"].items()} for r in rows}
    worst = min(cosine, key=lambda name: cosine[name]["raw"])
    raw = cosine[worst]["raw"]
    line = f"The raw features move most under {worst} (cos {raw:.4f})"
    ct = next((key for key in ("stage2", "stage1") if key in cosine[worst]), None)
    if ct is not None:
        cos = cosine[worst][ct]
        verb = "less" if cos > raw else "more" if cos < raw else "as much"
        less = sum(c[ct] > c["raw"] for c in cosine.values() if ct in c)
        line += (
            f"; {LABELS[ct]} moves {verb} than the raw features there (cos {cos:.4f} vs {raw:.4f}) "
            f"and less in {less} of {len(cosine)} image categories"
        )
    return line + _imagination_clause([_as_dict(c) for c in categories]) + "."


def _imagination_clause(rows: list[dict[str, Any]]) -> str:
    changes = {r["perturbation"]: list(r["imagination"].items())[-1] for r in rows if r["imagination"]}
    if not changes:
        return ""
    name = max(changes, key=lambda n: abs(changes[n][1]["change"]["mean"]))
    key, row = changes[name]
    change = row["change"]
    return (
        f"; the {LABELS[key]} imagination error changes most under {name} "
        f"({change['mean']:+.4f} L1 [{change['low']:+.4f}, {change['high']:+.4f}])"
    )
