"""The Actions tab: each action dimension of the decision's chunks over the horizon (proposal, refined, expert)."""

from __future__ import annotations

import numpy as np
import viser

from dashboards.display import css_rgb
from dashboards.episodes import DecisionRecord
from dashboards.redraw import Sent


def action_series(show_refined: bool, show_expert: bool) -> tuple[dict, ...]:
    """The uPlot series of an action plot: the horizon step, then proposal, refined and expert."""
    return (
        {"label": "horizon step"},
        {"label": "proposal", "stroke": css_rgb("proposal"), "width": 2},
        {"label": "refined", "stroke": css_rgb("refined"), "width": 2, "show": show_refined},
        {"label": "expert", "stroke": css_rgb("expert"), "width": 2, "show": show_expert},
    )


class ActionsTab:
    """One plot per action dimension (``plots``)."""

    def __init__(self, gui: viser.GuiApi, panel, config, can_refine: bool, sent: Sent) -> None:
        self.sent = sent
        with panel.add_tab("Actions", viser.Icon.CHART_LINE):
            horizon = np.arange(config.action.horizon, dtype=np.float64)
            zeros = np.zeros_like(horizon)
            self.plots = [
                gui.add_uplot(
                    (horizon, zeros, zeros, zeros),
                    action_series(show_refined=can_refine, show_expert=False),
                    title=f"action dim {dim}",
                    scales={"x": {"time": False}},
                    aspect=2.6,
                )
                for dim in range(config.action.dim)
            ]

    def draw(self, record: DecisionRecord | None) -> None:
        if record is None:
            return
        proposal = record.chunks["proposal"]
        zeros = np.zeros_like(proposal)
        refined = record.chunks.get("refined", zeros)
        expert = record.chunks.get("expert", zeros)
        horizon = np.arange(len(proposal), dtype=np.float64)
        series = action_series("refined" in record.chunks, "expert" in record.chunks)
        for dim, plot in enumerate(self.plots):
            self.sent.set(plot, "data", (horizon, proposal[:, dim], refined[:, dim], expert[:, dim]))
            self.sent.set(plot, "series", series)
