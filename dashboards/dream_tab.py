"""The Dream tab: the world model run open-loop from the live frame, next to the simulator's branch.

For R chunks under the policy's own proposals (:meth:`dashboards.session.Session.dream`), each
round's decoded dream next to the frame the simulator reached with the same chunks (in a branch:
the live episode stays where it was), the latent error of the dream and of copy-current, and both
against r.
"""

from __future__ import annotations

import numpy as np
import viser

from dashboards.display import DISPLAY_SIZE, css_rgb, enlarge, image_column, image_row
from dashboards.futures import NOT_TRAINED, decode
from dashboards.redraw import Sent
from probes.dream import DreamRollout


def dream_grid(rollout: DreamRollout, decoded: dict, view: str, size: int = DISPLAY_SIZE // 2) -> np.ndarray:
    """One row per round r of ``view``: the decoded dream (``decoded["r<r>"]``, when decoded) next to the
    simulator's frame o(t+rH)."""
    rows = []
    for d in rollout.rounds:
        cells = ([decoded[f"r{d.r}"][view]] if decoded else []) + [d.true_images[view]]
        rows.append(image_row([enlarge(cell, size) for cell in cells]))
    return image_column(rows)


class DreamTab:
    """The Dream tab's caption, images per view (``images``), error table (``errors``) and plot; ``dreamed`` is
    the last dream as (episode name, step, rollout)."""

    def __init__(self, gui: viser.GuiApi, panel, views: tuple[str, ...], sent: Sent, blank: np.ndarray, run) -> None:
        self.views, self.sent, self.run = views, sent, run
        self.dreamed: tuple[str, int, DreamRollout] | None = None
        with panel.add_tab("Dream", viser.Icon.MOON):
            self.caption = gui.add_markdown("No dream yet: press **Dream** in the Dream folder.")
            self.images = {view: gui.add_image(blank, label=view, format="png", visible=False) for view in views}
            self.errors = gui.add_markdown("")
            self.plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    {"label": "chunks r"},
                    {"label": "dream", "stroke": css_rgb("refined"), "width": 2},
                    {"label": "copy-current", "stroke": css_rgb("path"), "width": 2, "dash": [4, 4]},
                ),
                title="latent error (feature MSE) against r",
                scales={"x": {"time": False}},
                aspect=1.6,
            )

    def draw(self, decoder) -> None:
        """Per round r, the decoded dream next to the simulator's frame, the errors and their plot."""
        if self.dreamed is None:
            return
        name, step, rollout = self.dreamed
        rounds = rollout.rounds
        decoded = {}
        if decoder is not None:
            decoded = decode(decoder, {f"r{d.r}": d.dreamed for d in rounds}, self.views)
        columns = "decoded dream | simulator" if decoded else "simulator"
        lines = [
            f"**{columns}**, r = 1..{len(rounds)} top to bottom",
            f"Dreamed from step {step} of {name}: the policy proposes from each dream, the world model "
            f"imagines the chunk (H = {rollout.horizon}); the simulator executed the same chunks in a branch.",
        ]
        if decoder is None:
            lines.append(f"*{NOT_TRAINED.format(run=self.run)}*")
        table = ["| r | steps ahead | dream error | copy-current error |", "|---|---|---|---|"]
        table += [f"| {d.r} | {d.r * rollout.horizon} | {d.latent_error:.4f} | {d.copy_error:.4f} |" for d in rounds]
        self.sent.set(self.caption, "content", "\n\n".join(lines))
        for view, handle in self.images.items():
            self.sent.set(handle, "image", dream_grid(rollout, decoded, view))
            self.sent.set(handle, "visible", True)
        self.sent.set(self.errors, "content", "feature MSE against the simulator's o(t+rH)\n\n" + "\n".join(table))
        self.sent.set(
            self.plot,
            "data",
            (
                np.array([d.r for d in rounds], dtype=np.float64),
                np.array([d.latent_error for d in rounds]),
                np.array([d.copy_error for d in rounds]),
            ),
        )
