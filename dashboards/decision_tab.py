"""The Per decision tab: the consequence and oracle switches, the per-decision plot and the decision's timings.

Per decision: the refinement size, the consequence error of the executed prefix (with its
no-change baseline) and the oracle error of the proposal's t+H imagination against its true
consequence (with its no-change baseline). Both errors cost work no decision needs, and viser does
not tell the server which tab a browser shows, so each has a switch, off by default: the
*Consequence error* switch has the session measure each decision's executed prefix (one world-model
pass, :class:`dashboards.consequence.Consequence`; switched on later, the decisions already made
are measured then, to the same values), the *Oracle consequence* switch has it take the proposal's
true consequence (H simulator steps, their renders and an encoding per decision; a refiner reading
the oracle future pays for it anyway). A switched-off series is drawn as zeros.
"""

from __future__ import annotations

import numpy as np
import viser

from dashboards.display import css_rgb
from dashboards.redraw import Screen, Sent

DECISION_SERIES = (
    {"label": "decision"},
    {"label": "||a_ref - a_prop||", "stroke": css_rgb("refined"), "width": 2, "scale": "size"},
    {"label": "consequence error", "stroke": css_rgb("proposal"), "width": 2, "scale": "err"},
    {"label": "no-change baseline", "stroke": css_rgb("path"), "width": 1, "dash": [4, 4], "scale": "err"},
    {"label": "oracle error (t+H)", "stroke": css_rgb("expert"), "width": 2, "scale": "err"},
    {"label": "oracle no-change", "stroke": css_rgb("expert"), "width": 1, "dash": [4, 4], "scale": "err"},
)
"""The per-decision plot's series: refinement size on its own scale, the feature errors on another."""


def or_zero(value: float | None) -> float:
    """A per-decision measurement for a plot (0 where it was not measured)."""
    return 0.0 if value is None else float(value)


def session_switch(gui: viser.GuiApi, session, attribute: str, label: str, hint: str) -> viser.GuiCheckboxHandle:
    """A checkbox, off at start, that sets the session's boolean ``attribute`` whenever it changes."""
    box = gui.add_checkbox(label, initial_value=False, hint=hint)
    setattr(session, attribute, box.value)
    box.on_update(lambda _: setattr(session, attribute, bool(box.value)))
    return box


class DecisionTab:
    """The switches ``consequence`` and ``oracle`` (they set ``session.measure_consequence`` and
    ``session.query_oracle``), the plot and the timings line."""

    def __init__(self, gui: viser.GuiApi, panel, session, sent: Sent, euler_default: int) -> None:
        self.session, self.sent, self.euler_default = session, sent, euler_default
        with panel.add_tab("Per decision", viser.Icon.TIMELINE):
            self.consequence = session_switch(
                gui,
                session,
                "measure_consequence",
                "Consequence error",
                "each decision's executed prefix imagined by the world model and compared with the frame it "
                "led to (one world-model pass per decision)",
            )
            self.oracle = session_switch(
                gui,
                session,
                "query_oracle",
                "Oracle consequence",
                "each decision also runs its proposal in a branch of the simulator (H steps, rendered and "
                "encoded) for the oracle error; off, only a refiner reading the oracle future pays for it",
            )
            self.plot = gui.add_uplot(
                tuple(np.zeros(1) for _ in range(6)),
                DECISION_SERIES,
                title="per decision",
                scales={"x": {"time": False}, "size": {"auto": True}, "err": {"auto": True}},
                axes=(
                    {},
                    {"scale": "size", "label": "refinement size"},
                    {"scale": "err", "side": 1, "label": "feature MSE", "grid": {"show": False}},
                ),
                aspect=1.4,
            )
            self.timings = gui.add_markdown("")

    def draw(self, screen: Screen) -> None:
        record = screen.record
        shown = [d for d in screen.episode.decisions if record is not None and d.step <= record.step]
        if not shown:
            return
        measured = self.session.measure_consequence
        data = (
            np.arange(len(shown), dtype=np.float64),
            np.array([or_zero(d.refinement_size) for d in shown]),
            np.array([or_zero(d.consequence_error if measured else None) for d in shown]),
            np.array([or_zero(d.persistence_error if measured else None) for d in shown]),
            np.array([or_zero(d.oracle_error) for d in shown]),
            np.array([or_zero(d.oracle_persistence) for d in shown]),
        )
        self.sent.set(self.plot, "data", data)
        timings = " · ".join(f"{name} {ms:.1f}" for name, ms in record.timings_ms.items())
        steps = self.euler_default if record.settings.steps is None else record.settings.steps
        self.sent.set(
            self.timings,
            "content",
            f"Decision {record.index} (K={record.executed_steps}, S={steps}, rounds {record.settings.rounds}, "
            f"refiner read the {record.settings.future} future) timings (ms): {timings}",
        )
