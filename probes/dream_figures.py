"""The chained-imagination probe's figures: error against r, and the decoded filmstrip.

:func:`draw_dream` draws ``probes/dream.png`` from the result's rows (``probes/dream.json``);
:func:`draw_filmstrip` draws ``probes/dream_filmstrip.png`` from the decoded chains
(:class:`probes.dream_measure.Strip`). :func:`probes.dream.run_probe` writes both; the report's
section (:mod:`reports.dream`) shows them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from eva_lab.stats.formatting import error_bars
from probes.common import short_commit
from probes.dream_chain import SOURCE_LABELS, SOURCES
from probes.dream_measure import LABELS, PREDICTIONS, SSIM_CONDITIONS, Strip

STYLES = {"dream": "-", "copy_current": "--", "ceiling": ":"}
COLOURS = {"demos": "tab:blue", "rollouts": "tab:orange"}


def _curve(ax: Any, rows: list[dict[str, Any]], metric: str, condition: str, source: str) -> None:
    stats = [row[metric][condition] for row in rows]
    rs = [row["r"] for row in rows]
    means = np.array([s["mean"] for s in stats])
    ax.errorbar(
        rs,
        means,
        yerr=error_bars(stats),
        linestyle=STYLES[condition],
        color=COLOURS[source],
        marker="o",
        capsize=3,
        label=f"{LABELS[condition]} ({SOURCE_LABELS[source]})",
    )


def draw_dream(data: dict[str, Any]) -> Any:
    """Latent L1, cosine and decoded SSIM against r, chained imagination vs copy-current (and the decoder
    ceiling), for demos and rollouts, with 95% bootstrap intervals over episodes."""
    from matplotlib.figure import Figure

    panels = (("latent_l1", "latent L1 to I_t+rH"), ("latent_cosine", "per-token cosine"), ("ssim", "decoded SSIM"))
    figure = Figure(figsize=(13, 3.8))
    axes = figure.subplots(1, len(panels))
    for ax, (metric, title) in zip(axes, panels):
        for source in SOURCES:
            rows = [row for row in data["rows"] if row["source"] == source]
            for condition in SSIM_CONDITIONS if metric == "ssim" else PREDICTIONS:
                if rows:
                    _curve(ax, rows, metric, condition, source)
        ax.set_xlabel(f"chained chunks r (x H = {data['horizon']} steps)")
        ax.set_title(title, fontsize=9)
        ax.xaxis.get_major_locator().set_params(integer=True)
    axes[-1].legend(fontsize=7)
    p = data["provenance"]
    figure.suptitle(
        f"chained imagination | run {p['run']} | preset {p['config']} | {data['settings']['checkpoint']} | "
        f"seed {p['seed']} | commit {short_commit(p['commit'])}",
        fontsize=8,
    )
    return figure


def draw_filmstrip(strips: Sequence[Strip], views: Sequence[str], title: str) -> Any:
    """Per strip and view: decoded imagination above, the real frames below, r = 0 (start) .. R."""
    from matplotlib.figure import Figure

    columns = max((strip.real.shape[0] for strip in strips), default=1)
    rows = [(strip, v, kind) for strip in strips for v in range(len(views)) for kind in ("imagined", "real")]
    figure = Figure(figsize=(1.6 * columns + 0.4, 1.7 * max(len(rows), 1) + 0.5))
    axes = figure.subplots(max(len(rows), 1), columns, squeeze=False, gridspec_kw={"hspace": 0.5})
    for ax in axes.flat:
        ax.set_axis_off()
    for ax_row, (strip, v, kind) in zip(axes, rows):
        images = strip.imagined if kind == "imagined" else strip.real
        for r in range(images.shape[0]):
            ax_row[r].imshow(images[r, v].clamp(0, 1).permute(1, 2, 0).numpy())
            label = "D(I_t)" if kind == "imagined" and r == 0 else f"r = {r}"
            if kind == "imagined" and r > 0:
                label += f", SSIM {strip.ssim[r - 1]:.3f}"
            ax_row[r].set_title(label, fontsize=6)
        ax_row[0].text(-0.1, 0.5, f"{kind}\n{views[v]}", transform=ax_row[0].transAxes, ha="right", fontsize=6)
    for strip, ax_row in zip(strips, axes[:: 2 * len(views)]):
        ax_row[0].annotate(strip.label, (0, 1.3), xycoords="axes fraction", fontsize=7, weight="bold")
    figure.suptitle(title, fontsize=8)
    return figure
