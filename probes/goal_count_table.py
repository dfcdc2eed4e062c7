"""What the distinct-goal tests (:mod:`probes.goal_count`) show: their Markdown tables, their figures and the
generated blocks' text (spliced into a document by :func:`probes.goal_probe_table.splice`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from eva_lab.stats.formatting import error_bars, interval_text

SPLIT_WORDS = {"episodes": "held-out episodes", "goals": "held-out goals"}


def _by_count(counts: dict[str, Any]) -> list[tuple[str, Any]]:
    """A result's cells by their count (JSON keys), smallest first (a JSON file may hold them sorted as text)."""
    return sorted(counts.items(), key=lambda item: int(item[0]))


def _r2(cell: dict[str, Any]) -> str:
    return interval_text(cell["r2"], 2) if cell["r2"] else "—"


def count_table(result: dict[str, Any]) -> str:
    """One row per condition x number of distinct goals: the goal's R^2 on held-out episodes and on held-out goals,
    its RMSE and floor on held-out goals, the end-effector's R^2 on held-out goals, the spread and the counts."""
    episodes = result["settings"]["episodes"]
    lines = [
        "| frames | distinct goals | episodes per goal | goal R² held-out episodes [95%] | goal R² held-out goals "
        "[95%] | goal RMSE cm, held-out goals | R² floor, held-out goals | end-effector R², held-out goals | "
        "spread cm | frames / episodes |",
        "|" + "---|" * 10,
    ]
    for condition, counts in result["scores"].items():
        for count, splits in _by_count(counts):
            goals, ee = splits["goals"]["goal"], splits["goals"]["end-effector"]
            held = splits["episodes"]["goal"]["raw"]
            cells = [
                f"`{condition}`",
                count,
                f"{episodes / int(count):g}",
                _r2(held),
                _r2(goals["raw"]),
                interval_text(goals["raw"]["rmse"], 1),
                _r2(goals["random"]),
                _r2(ee["raw"]),
                f"{result['spread'][count]:.1f}",
                f"{held['frames']} / {held['episodes']}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def starts_table(result: dict[str, Any]) -> str:
    """One row per condition x number of starts: the goal's R^2 and RMSE from first frames, the floor, the spread."""
    lines = [
        "| frames | starts (goals), one first frame each | goal R² held-out goals [95%] | goal RMSE cm [95%] | "
        "R² floor | spread cm |",
        "|" + "---|" * 6,
    ]
    for condition, counts in result["scores"].items():
        for count, cell in _by_count(counts):
            cells = [
                f"`{condition}`",
                count,
                _r2(cell["raw"]),
                interval_text(cell["raw"]["rmse"], 1),
                _r2(cell["random"]),
                f"{result['spread'][count]:.1f}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _curve(axis: Any, xs: list[int], cells: list[dict[str, Any]], label: str, style: str, color: str) -> None:
    """R^2 against ``xs`` with its 95% interval bars (cells without an R^2 left out)."""
    kept = [(x, c) for x, c in zip(xs, cells) if c["r2"]]
    if kept:
        spots, shown = [x for x, _ in kept], [c["r2"] for _, c in kept]
        means = [c["mean"] for c in shown]
        axis.errorbar(spots, means, error_bars(shown), fmt=style, capsize=2, label=label, color=color)


def draw_curves(result: dict[str, Any], splits: Sequence[str]) -> Any:
    """The goal's R^2 against the number of distinct goals (or of starts), a colour per condition and a line style
    per split (``""``: the result's cells are the goal's own), with 95% interval bars; the random floor once; with
    one frame per start, a dotted line where a fit holds as many frames as the probe has principal components."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5.0, 3.0))
    axis = figure.subplots()
    for i, (condition, counts) in enumerate(result["scores"].items()):
        xs = [int(c) for c, _ in _by_count(counts)]
        for split, style in zip(splits, ("-o", "--s")):
            cells = [cell[split]["goal"] if split else cell for _, cell in _by_count(counts)]
            label = f"{condition}, {SPLIT_WORDS[split]}" if split else condition
            _curve(axis, xs, [c["raw"] for c in cells], label, style, f"C{i}")
            if i == 0 and split == splits[-1]:
                _curve(axis, xs, [c["random"] for c in cells], "random floor", "_", "grey")
    if not splits[0]:  # one frame per start: below this many starts a fit holds fewer frames than components
        s = result["settings"]
        axis.axvline(s["components"] * s["folds"] / (s["folds"] - 1), color="grey", linestyle=":", linewidth=0.8)
    axis.set_xscale("log", base=2)
    axis.set_xticks(xs, [str(x) for x in xs])
    axis.set_xlabel("distinct goals" if splits[0] else "starts (one first frame each)")
    axis.set_ylabel("goal R² (95% interval)")
    axis.axhline(0.0, color="black", linewidth=0.6)
    axis.set_ylim(-0.6, 1.05)  # R^2 far below 0 (a probe overfitting too few goals) runs off the bottom
    axis.legend(fontsize=6, loc="lower right")
    figure.tight_layout()
    return figure


def provenance_line(provenance: dict[str, Any]) -> str:
    return (
        f"Commit `{provenance['commit']}`, {provenance['machine']}; wall time {provenance['minutes']:.1f} min; "
        f"generated {provenance['date']}."
    )


def count_text(result: dict[str, Any], provenance: dict[str, Any], figure: str) -> str:
    """The distinct-goal block: the table, how it was measured, the provenance and the figure."""
    s, rolled = result["settings"], result["rollouts"]
    return "\n".join(
        [
            count_table(result),
            "",
            f"{s['episodes']} reach episodes per row, the goals those of demonstration seeds 0 to D - 1 dealt in "
            f"turn; the expert's actions with Gaussian noise (standard deviation {s['noise']:g}) drawn for each "
            f"(goal, repeat). {rolled['episodes']} episodes rolled out in all (the rows share them), "
            f"{rolled['succeeded']} of them reaching the goal within the time limit (every episode is kept: the "
            f"target is the goal, not the success). Every {s['stride']}th state; {s['folds']}-fold cross-validation "
            f"by episode or by goal (principal components k = {s['components']}, ridge penalty by an inner "
            f"{s['folds']}-fold CV of the same unit, both fitted without the held-out frames); 95% percentile "
            f"intervals from {s['n_boot']} resamples of the unit (episodes or goals); seed {s['seed']}.",
            "",
            provenance_line(provenance),
            "",
            f"![goal-count]({figure})",
        ]
    )


def starts_text(result: dict[str, Any], provenance: dict[str, Any], figure: str) -> str:
    """The first-frames block: the table, how it was measured, the provenance and the figure."""
    s = result["settings"]
    return "\n".join(
        [
            starts_table(result),
            "",
            f"The first frame of each start of demonstration seeds 0 to N - 1 (the hand at its start); "
            f"{s['folds']}-fold cross-validation by start (principal components k = {s['components']}, ridge penalty "
            f"by an inner {s['folds']}-fold CV, both fitted without the held-out starts); 95% percentile intervals "
            f"from {s['n_boot']} resamples of starts; seed {s['seed']}.",
            "",
            provenance_line(provenance),
            "",
            f"![first-frames]({figure})",
        ]
    )
