"""What the linear probes show: the table's rows, the one-line reading, the command's table and the figure.

:func:`linear_rows` and :func:`linear_reading` are the report section's table and reading
(:mod:`reports.linear`) and, as :func:`linear_table`, the ``probe linear`` command's;
:func:`draw_linear` is drawn as the probe writes ``probes/linear.png``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from rich.table import Table

from probes.common import frames_word, short_commit
from probes.linear_frames import QUANTITIES
from probes.linear_measure import LABELS, REPRESENTATIONS, LinearResult


def _cell(stats: dict[str, float] | None, digits: int = 3, sign: bool = False) -> str:
    if stats is None:
        return "n/a"
    fmt = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f"{fmt.format(stats['mean'])} [{fmt.format(stats['low'])}, {fmt.format(stats['high'])}]"


def _reference(data: dict[str, Any]) -> str | None:
    """The c_t the reading is about: Stage 2 when measured, else Stage 1."""
    return next((rep for rep in ("stage2", "stage1") if rep in data["scores"]), None)


def _ordered(keys: Any, order: Sequence[str]) -> list[str]:
    """``keys`` in ``order`` (a stored result's JSON has its keys sorted), unknown ones last."""
    return [k for k in order if k in keys] + sorted(k for k in keys if k not in order)


LINEAR_HEADERS = [
    "quantity",
    "representation",
    "R^2 [95%]",
    "R^2 within task [95%]",
    "RMSE [95%]",
    "R^2 - raw [95%]",
    "alpha",
    "frames / episodes",
]


def linear_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Headers and a row per measured quantity x representation (RMSE in the quantity's unit)."""
    rows = []
    for name in _ordered(data["quantities"], tuple(QUANTITIES)):
        quantity = data["quantities"][name]
        if not quantity["measured"]:
            continue
        for rep in _ordered(data["scores"], REPRESENTATIONS):
            score = data["scores"][rep][name]
            diff = data["differences"].get(f"{rep} - raw", {}).get(name) if rep in ("stage1", "stage2") else None
            rows.append(
                [
                    f"{quantity['label']} ({quantity['unit']})",
                    LABELS[rep],
                    _cell(score["r2"]),
                    _cell(score["r2_task"]),
                    _cell(score["rmse"], 2),
                    _cell(diff, sign=True) if diff is not None else "",
                    f"{score['alpha']:.3g}",
                    f"{score['frames']} / {score['episodes']}",
                ]
            )
    return LINEAR_HEADERS, rows


def _versus(diff: dict[str, Any] | None) -> str:
    if diff is None:
        return "difference undefined"
    if diff["low"] <= 0 <= diff["high"]:
        return f"difference {_cell(diff, sign=True)}: not distinguishable at n = {diff['n']} held-out episodes"
    return f"difference {_cell(diff, sign=True)}, n = {diff['n']} held-out episodes"


def linear_reading(data: dict[str, Any]) -> str:
    """Two sentences from the numbers: the chosen c_t against the raw features on the end-effector position
    H steps later (or the first quantity measured), and the tally over every quantity."""
    measured = [n for n in _ordered(data["quantities"], tuple(QUANTITIES)) if data["quantities"][n]["measured"]]
    if not measured:
        return "No quantity could be measured (no held-out frame or fewer than 2 training episodes has one)."
    scores, ref = data["scores"], _reference(data)
    floor = max((scores["random"][n]["r2"] or {"mean": float("nan")})["mean"] for n in measured)
    if ref is None:
        return (
            f"Only the raw features were measured (missing: {', '.join(data['missing_checkpoints'])}); "
            f"their R^2: {', '.join(n + ' ' + _cell(scores['raw'][n]['r2']) for n in measured)}; "
            f"the random floor is at most {floor:.3f}."
        )
    name = "ee_future" if "ee_future" in measured else measured[0]
    diffs = data["differences"][f"{ref} - raw"]
    first = (
        f"{LABELS[ref]} predicts the {data['quantities'][name]['label']} with R^2 {_cell(scores[ref][name]['r2'])} "
        f"against {_cell(scores['raw'][name]['r2'])} for the raw features ({_versus(diffs.get(name))}; about each "
        f"task's own mean {_cell(scores[ref][name]['r2_task'])} against {_cell(scores['raw'][name]['r2_task'])}); "
        f"the random floor reaches at most R^2 {floor:.3f} over all quantities."
    )
    above = [n for n in measured if diffs.get(n) and diffs[n]["low"] > 0]
    below = [n for n in measured if diffs.get(n) and diffs[n]["high"] < 0]
    tied = [n for n in measured if diffs.get(n) and diffs[n]["low"] <= 0 <= diffs[n]["high"]]
    parts = [f"above the raw features for {', '.join(above) or 'none'}", f"below for {', '.join(below) or 'none'}"]
    if tied:
        n_tied = sorted({diffs[n]["n"] for n in tied})
        parts.append(f"not distinguishable at n = {'/'.join(map(str, n_tied))} for {', '.join(tied)}")
    return first + f" Over the {len(measured)} quantities {LABELS[ref]} is " + "; ".join(parts) + "."


def linear_table(result: LinearResult | dict[str, Any]) -> Table:
    """The rows of :func:`linear_rows` as a rich table with the reading as caption."""
    data = result.to_dict() if isinstance(result, LinearResult) else result
    headers, rows = linear_rows(data)
    frames = data["frames"]["eval"]
    table = Table(
        title=f"linear probes ({frames['frames']} {frames_word(frames['source'])} frames)", caption=linear_reading(data)
    )
    for i, column in enumerate(headers):
        table.add_column(column, justify="left" if i < 2 else "right")
    for row in rows:
        table.add_row(*row)
    return table


FIGURE_QUANTITIES = ("ee", "ee_future", "object1", "gripper")
FIGURE_REPRESENTATIONS = ("raw", "stage2", "random")


def draw_linear(
    data: dict[str, Any],
    predictions: dict[str, dict[str, dict[str, np.ndarray]]],
    quantities: Sequence[str] = FIGURE_QUANTITIES,
    representations: Sequence[str] = FIGURE_REPRESENTATIONS,
) -> Any:
    """Predicted against true held-out values (every coordinate, one colour each) per representation x quantity."""
    from matplotlib.figure import Figure

    names = [q for q in quantities if q in predictions]
    reps = [r for r in representations if r in data["scores"]]
    figure = Figure(figsize=(3.0 * max(1, len(names)), 2.9 * max(1, len(reps))))
    axes = figure.subplots(max(1, len(reps)), max(1, len(names)), squeeze=False)
    for i, rep in enumerate(reps):
        for j, name in enumerate(names):
            ax, pair = axes[i][j], predictions[name][rep]
            for c in range(pair["true"].shape[1]):
                ax.scatter(
                    pair["true"][:, c],
                    pair["pred"][:, c],
                    s=3,
                    alpha=0.4,
                    label="xyz"[c] if pair["true"].shape[1] > 1 else None,
                )
            low, high = float(np.min(pair["true"])), float(np.max(pair["true"]))
            ax.plot([low, high], [low, high], color="black", linewidth=0.8)
            r2 = data["scores"][rep][name]["r2"]
            ax.set_title(f"{LABELS[rep]}: {name}, R^2 {'n/a' if r2 is None else format(r2['mean'], '.2f')}", fontsize=8)
            ax.set_xlabel(f"true ({data['quantities'][name]['unit']})", fontsize=7)
            ax.set_ylabel("predicted", fontsize=7)
            ax.tick_params(labelsize=6)
            if i == 0 and j == 0 and pair["true"].shape[1] > 1:
                ax.legend(fontsize=6, markerscale=3)
    p, frames = data["provenance"], data["frames"]["eval"]
    figure.suptitle(
        f"linear probes on {frames_word(frames['source'])} frames | run {p['run']} | preset {p['config']} | "
        f"{p['vision_encoder']} | {frames['frames']} frames | seed {p['seed']} | commit {short_commit(p['commit'])}",
        fontsize=8,
    )
    figure.tight_layout()
    return figure
