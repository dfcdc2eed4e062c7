"""What the anatomy probe shows: the tables' rows, their one-line readings and the two figures.

The rows and readings of the "imagination against reality" (:func:`distributions_rows`) and the
failed-episodes (:func:`anatomy_rows`) tables, which the Verify step's report reads through
:mod:`probes.verify_parts`; :func:`draw_traces` (failed episodes decision by decision) and
:func:`draw_worst` (the worst decisions decoded) are drawn as the probe writes its figures.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from probes.anatomy_trace import Traces, worst_decisions

TRACE_SERIES = ("refinement", "consequence_error", "oracle_error")
"""The per-decision series of a failed episode's trace (:func:`draw_traces`)."""

SPLITS = ("all", "moved", "still")
"""Decision groups of the error table: every decision, those that moved the robot, those that did not."""


def _fmt(stat: dict[str, Any], digits: int = 4) -> str:
    if stat["mean"] is None:
        return "-"
    return f"{stat['mean']:.{digits}g} [{stat['low']:.{digits}g}, {stat['high']:.{digits}g}]"


def distributions_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The error table: per decision group, n, imagination error, copy-current error and their difference."""
    headers = ["decisions", "n (episodes)", "imagined vs true", "copy-current vs true", "imagined - copy (95% CI)"]
    rows = []
    labels = {"all": "all", "moved": f"moved > {data['moved_threshold_m'] * 100:g} cm", "still": "did not move"}
    for name in SPLITS:
        split = data["errors"][name]
        if not split["decisions"]:
            rows.append([labels[name], "0", "-", "-", "-"])
            continue
        diff = split["imagined_minus_copy"]
        n = f"{split['decisions']} ({diff['clusters']})"
        rows.append([labels[name], n, _fmt(split["imagined_error"]), _fmt(split["copy_current_error"]), _fmt(diff)])
    f = data["frechet"]
    rows.append(
        [
            "Frechet (pooled tokens)",
            str(data["decisions"]),
            _fmt(f["imagined_vs_true"]),
            _fmt(f["current_vs_true"]),
            "-",
        ]
    )
    return headers, rows


def _compare(stat: dict[str, Any], more: str, less: str) -> str:
    if stat["low"] <= 0.0 <= stat["high"]:
        return f"not distinguishable at n = {stat['n']} ({stat['clusters']} episodes)"
    return more if stat["mean"] > 0 else less


def distributions_reading(data: dict[str, Any]) -> str:
    """One or two sentences read off :func:`distributions`' numbers."""
    parts = []
    for name, label in (("moved", "when the robot moved"), ("still", "when it did not")):
        split = data["errors"][name]
        if not split["decisions"]:
            parts.append("no decision moved the robot" if name == "moved" else "every decision moved the robot")
            continue
        diff = split["imagined_minus_copy"]
        verdict = _compare(diff, "worse than copy-current", "better than copy-current")
        parts.append(f"{label} ({split['decisions']} decisions) the imagination is {verdict} ({_fmt(diff)})")
    channels, f = data["channels"], data["frechet"]
    spread = f"Imagined futures have {channels['std_ratio']['mean']:.3g} times the true channel spread"
    if f["imagined_vs_true"]["mean"] is None:
        return f"On closed-loop decisions, {'; '.join(parts)}. {spread} (a Frechet distance needs two decisions)."
    return (
        f"On closed-loop decisions, {'; '.join(parts)}. {spread} and a Frechet distance of "
        f"{f['imagined_vs_true']['mean']:.4g} to the true ones (copy-current: {f['current_vs_true']['mean']:.4g})."
    )


def anatomy_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per failed episode: task, seed, decisions, mean refinement, mean and max oracle consequence error."""
    headers = ["task", "seed", "decisions", "mean refinement", "mean oracle error", "max oracle error"]
    rows = [
        [
            e["task"],
            str(e["seed"]),
            str(e["decisions"]),
            f"{e['mean_refinement']:.3g}",
            f"{e['mean_oracle_error']:.4g}",
            f"{e['max_oracle_error']:.4g}",
        ]
        for e in data["failed_episodes"]
    ]
    return headers, rows


def anatomy_reading(data: dict[str, Any]) -> str:
    """One or two sentences read off :func:`anatomy`'s numbers."""
    head = f"{data['failed']} of {data['episodes']} traced episodes failed"
    diff, rho = data["failed_minus_succeeded"], data["refinement_vs_error"]
    if diff is None:
        return head + "; there is no failed-vs-successful comparison."
    verdict = _compare(diff, "higher in failed episodes", "lower in failed episodes")
    line = f"{head}; the imagination's oracle error is {verdict} ({_fmt(diff)}, failed minus successful)."
    if rho is not None and np.isfinite(rho["mean"]):
        spans = rho["low"] <= 0.0 <= rho["high"]
        corr = (
            f"not distinguishable from 0 at n = {rho['n']}"
            if spans
            else f"{rho['mean']:+.2f} [{rho['low']:.2f}, {rho['high']:.2f}]"
        )
        line += f" Refinement size vs oracle error, Spearman rho: {corr}."
    return line


def draw_traces(data: dict[str, Any], limit: int = 8) -> Any:
    """One panel per failed episode (up to ``limit``): refinement size (right axis) and the two errors per decision."""
    from matplotlib.figure import Figure

    episodes = data["failed_episodes"][:limit]
    cols = min(4, max(1, len(episodes)))
    rows = max(1, -(-len(episodes) // cols))
    figure = Figure(figsize=(4.0 * cols, 2.8 * rows), layout="constrained")
    for k, episode in enumerate(episodes):
        ax = figure.add_subplot(rows, cols, k + 1)
        t = [d["t"] for d in episode["trace"]]
        ax.plot(t, [d["consequence_error"] for d in episode["trace"]], "o-", ms=3, label="consequence error (t+k)")
        ax.plot(t, [d["oracle_error"] for d in episode["trace"]], "s-", ms=3, label="oracle error (t+H)")
        twin = ax.twinx()
        twin.plot(t, [d["refinement"] for d in episode["trace"]], "^--", ms=3, color="tab:red", label="refinement")
        twin.set_ylabel("||a_ref - a_prop||", fontsize=7)
        ax.set_title(f"{episode['task']} seed {episode['seed']}", fontsize=8)
        ax.set_xlabel("t", fontsize=7)
        ax.set_ylabel("feature MSE", fontsize=7)
        if k == 0:
            lines = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
            ax.legend(lines, [line.get_label() for line in lines], fontsize=6)
    if not episodes:
        figure.add_subplot(1, 1, 1).text(0.5, 0.5, "no failed episode", ha="center", va="center")
    return figure


def draw_worst(traces: Traces, decoder: Any, worst: int = 6) -> Any | None:
    """The worst decisions of failed episodes: o_t, decoded imagined o_{t+H}, true o_{t+H}, decoded true features.

    The last column is the decoder's ceiling. ``None`` when ``decoder`` is None or no failed
    episode has a decision (the result's ``figure`` note says which).
    """
    from matplotlib.figure import Figure

    from decoders import tensor_to_images

    picked = worst_decisions(traces, worst)
    if decoder is None or not picked:
        return None
    with torch.no_grad():
        decoded = decoder(torch.stack([x for d in picked for x in (d.imagined, d.true)]))
    images = tensor_to_images(decoded, tuple(range(decoded.shape[1])))[0]  # first view
    titles = ("o_t (observed)", "imagined o_t+H (decoded)", "true o_t+H (observed)", "true o_t+H (decoded)")
    figure = Figure(figsize=(8.0, 2.2 * len(picked)), layout="constrained")
    for r, d in enumerate(picked):
        row = (d.images["current"], images[2 * r], d.images["true"], images[2 * r + 1])
        for c, image in enumerate(row):
            ax = figure.add_subplot(len(picked), 4, 4 * r + c + 1)
            ax.imshow(image)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{d.task}\nseed {d.seed} t={d.t}\nerr {d.oracle_error:.3g}", fontsize=6)
    return figure
