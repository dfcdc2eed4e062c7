"""The Patch/Steer tab: the decision on screen re-run steered along a probe direction or with one activation patched.

*Steer* moves c_t by an amount in cm along a linear probe's direction (fitted once per session
on the run's training frames, :func:`dashboards.steering_view.fit_directions`, when the tab is
first asked to steer) and draws the steered proposal and refined chunk as end-effector paths in
the 3D scene beside the decision's own, with how far the first action moved along the steered
axis and how far the proposal's imagined future moved. *Patch* takes one hook point's activation
from an earlier decision of the episode and draws the patched refined chunk beside the current
one, with the size of the change. The computation is :mod:`dashboards.steering_view`; the tab
re-runs a decision only when its controls or the decision on screen change.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import viser

from dashboards.episodes import DecisionRecord, ee_path
from dashboards.redraw import Screen, Sent
from dashboards.scene import path_segments
from dashboards.steering_view import (
    ReDecision,
    axis_of,
    chunk_change,
    decision_index,
    decision_inputs,
    direction_names,
    patch_points,
    patched_decision,
    steered_decision,
)
from eva_lab.futures import feature_mse

NO_PATCH = "(no patch)"
STEERED_COLORS = {"proposal": (147, 197, 253), "refined": (253, 186, 116)}
PATCHED_COLOR = (168, 85, 247)


class SteerTab:
    """The Steer and Patch controls (``controls``), their text lines and their paths in the 3D scene.

    ``directions`` returns the steering offsets per cm by direction name (called once, on first use).
    """

    def __init__(self, gui: viser.GuiApi, panel, session, scene: viser.SceneApi, sent: Sent, directions) -> None:
        self.session, self.scene, self.sent = session, scene, sent
        self._fit: Callable[[], dict[str, np.ndarray]] = directions
        self._directions: dict[str, np.ndarray] | None = None
        self._direction_error = ""
        self._shown: tuple | None = None
        self._base: tuple[DecisionRecord, ReDecision] | None = None
        self.nodes: dict[str, viser.SceneNodeHandle] = {}
        with panel.add_tab("Patch/Steer", viser.Icon.ADJUSTMENTS):
            with gui.add_folder("Steer"):
                names = direction_names()
                self.direction = gui.add_dropdown("Probe direction", names, initial_value=names[0])
                self.amount = gui.add_slider("Amount (cm)", -4.0, 4.0, 0.5, 0.0)
                self.steer_line = gui.add_markdown("")
            with gui.add_folder("Patch"):
                hooks = (NO_PATCH, *patch_points(session.agent.model))
                self.hook = gui.add_dropdown("Hook point", hooks, initial_value=NO_PATCH)
                self.donor = gui.add_number("Donor decision", 0, min=0, step=1)
                self.patch_line = gui.add_markdown("")
        self.controls = (self.direction, self.amount, self.hook, self.donor)

    def draw(self, screen: Screen) -> None:
        """Re-run and draw the decision on screen when it or a control changed since the last draw."""
        record = screen.record
        settings = (self.direction.value, float(self.amount.value), self.hook.value, int(self.donor.value))
        if self._shown is not None and self._shown[0] is record and self._shown[1] == settings:
            return
        self._shown = (record, settings)
        if record is None:
            self._clear("/steer")
            self._clear("/patch")
            return
        agent = self.session.agent
        config = agent.config.action
        inputs = decision_inputs(screen.episode, record, config.horizon, config.dim)
        self._draw_steer(screen, record, inputs, agent)
        self._draw_patch(screen, record, inputs, agent)

    def directions(self) -> dict[str, np.ndarray]:
        """The steering offsets per cm, fitted on first use (empty, with the reason noted, where they cannot be)."""
        if self._directions is None:
            try:
                self._directions = self._fit()
            except (ValueError, OSError) as err:
                self._directions, self._direction_error = {}, f"{err}"
        return self._directions

    def _draw_steer(self, screen: Screen, record: DecisionRecord, inputs, agent) -> None:
        name, amount = self.direction.value, float(self.amount.value)
        if amount == 0.0:
            self._clear("/steer")
            self.sent.set(self.steer_line, "content", "Amount 0 cm: the decision as it was made.")
            return
        direction = self.directions().get(name)
        if direction is None:
            self._clear("/steer")
            reason = self._direction_error or "the run's training frames do not have this quantity"
            self.sent.set(self.steer_line, "content", f"**no probe direction** {name}: {reason}")
            return
        base = self._unsteered(record, inputs, agent, np.zeros_like(direction))
        steered = steered_decision(agent, inputs, amount * direction)
        for chunk, color in STEERED_COLORS.items():
            if chunk in steered.chunks:
                self._path(
                    f"/steer/{chunk}",
                    ee_path(record.ee_start, steered.chunks[chunk], screen.episode.action_scale),
                    color,
                )
        self.sent.set(self.steer_line, "content", steer_text(name, amount, base, steered))

    def _unsteered(self, record: DecisionRecord, inputs, agent, zero: np.ndarray) -> ReDecision:
        """The decision re-run with c_t as it was (for its imagined future; kept while the decision is on screen)."""
        if self._base is None or self._base[0] is not record:
            self._base = (record, steered_decision(agent, inputs, zero))
        return self._base[1]

    def _draw_patch(self, screen: Screen, record: DecisionRecord, inputs, agent) -> None:
        hook, donor = self.hook.value, int(self.donor.value)
        decisions = screen.episode.decisions
        current = decision_index(screen.episode, record)
        if hook == NO_PATCH:
            self._clear("/patch")
            self.sent.set(self.patch_line, "content", "Pick a hook point to patch from a donor decision.")
            return
        if donor > current:
            self._clear("/patch")
            self.sent.set(self.patch_line, "content", f"**refused** donor decision {donor}: expected 0..{current}")
            return
        config = agent.config.action
        donated = decision_inputs(screen.episode, decisions[donor], config.horizon, config.dim)
        try:
            patched = patched_decision(agent, inputs, donated, hook)
        except ValueError as err:  # the donor's activation does not fit this decision (another shape or call count)
            self._clear("/patch")
            self.sent.set(self.patch_line, "content", f"**refused** {err}")
            return
        chunk = "refined" if "refined" in patched.chunks else "proposal"
        self._path(
            "/patch/chunk", ee_path(record.ee_start, patched.chunks[chunk], screen.episode.action_scale), PATCHED_COLOR
        )
        change = chunk_change(record.chunks, patched.chunks)
        sizes = ", ".join(f"{name} {size:.4g}" for name, size in change.items())
        self.sent.set(
            self.patch_line, "content", f"{hook} from decision {donor} into decision {current}: ||change|| {sizes}"
        )

    def _path(self, name: str, points: np.ndarray, color: tuple[int, int, int]) -> None:
        segments = path_segments(points).astype(np.float32)
        if self.sent.changed(self, name, segments):
            self.nodes[name] = self.scene.add_line_segments(name, segments, color, thickness=0.004)

    def _clear(self, prefix: str) -> None:
        for name in [n for n in self.nodes if n.startswith(prefix)]:
            self.nodes.pop(name).remove()
            self.sent.forget(self, name)


def steer_text(name: str, amount: float, base: ReDecision, steered: ReDecision) -> str:
    """How far the first actions moved along the steered axis, and the imagined future's feature MSE."""
    axis = axis_of(name)
    moved = [
        f"{chunk} {steered.chunks[chunk][0, axis] - base.chunks[chunk][0, axis]:+.4g}"
        for chunk in ("proposal", "refined")
        if chunk in steered.chunks and chunk in base.chunks
    ]
    text = f"{name} {amount:+g} cm: first action moved along {name[-1]} by {', '.join(moved)} (raw units)"
    if steered.imagined is not None and base.imagined is not None:
        text += f"; imagined future moved by feature MSE {float(feature_mse(steered.imagined, base.imagined)):.4g}"
    return text + "."
