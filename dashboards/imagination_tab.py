"""The Imagination tab: the executed prefix's imagined futures, decoded, and two amplified differences.

The imagined futures of the executed prefix decoded next to the frame actually observed, the
refined chunk's decoded future minus the proposal's, and the observed frame minus the executed
chunk's imagination (both decoded, so the decoder's own blur cancels), each amplified around grey
by a gain slider (:func:`dashboards.futures.amplified_difference`), with its largest absolute value.
"""

from __future__ import annotations

import numpy as np
import viser

from dashboards.display import CAMERA_JPEG_QUALITY, DISPLAY_SIZE, enlarge, image_row
from dashboards.futures import NOT_TRAINED, amplified_difference
from dashboards.redraw import Screen, Sent

DIFFERENCE_GAIN = 8.0
"""Default gain of the Imagination tab's refined - proposal difference image."""


class ImaginationTab:
    """The Imagination tab's images (``imagination``, ``differences``, ``observed_differences``) and gain."""

    def __init__(self, gui: viser.GuiApi, panel, views: tuple[str, ...], sent: Sent, blank: np.ndarray, run) -> None:
        self.sent, self.run = sent, run
        with panel.add_tab("Imagination", viser.Icon.BULB):
            self.caption = gui.add_markdown("")
            self.imagination = {
                view: gui.add_image(image_row([blank] * 3), label=view, format="jpeg", jpeg_quality=CAMERA_JPEG_QUALITY)
                for view in views
            }
            self.gain = gui.add_slider(
                "Difference gain", 0.0, 64.0, 1.0, DIFFERENCE_GAIN, hint="0.5 + gain * (b - a), clipped"
            )
            self.difference_caption = gui.add_markdown("")
            self.differences = {
                view: gui.add_image(blank, label=f"{view}: refined - proposal", format="png") for view in views
            }
            self.observed_caption = gui.add_markdown("")
            self.observed_differences = {
                view: gui.add_image(blank, label=f"{view}: observed - imagined", format="png") for view in views
            }

    def draw(self, screen: Screen, decoder_missing: bool) -> None:
        self._draw_imagination(screen, decoder_missing)
        self._draw_difference(screen.imagined)
        self._draw_observed_difference(screen)

    def _draw_imagination(self, screen: Screen, decoder_missing: bool) -> None:
        record, decoded = screen.record, screen.imagined
        if record is None:
            self.sent.set(self.caption, "content", "No decision yet: press **Single step**.")
            return
        k = record.executed_steps
        later = record.step + k
        frames = screen.episode.frames
        observed = frames[later].images if later < len(frames) else None
        columns = [f"imagined · {name}" for name in decoded] + (["observed"] if observed is not None else [])
        lines = [
            f"**{' | '.join(columns)}**",
            f"The world model's o(t+{k}) for the first {k} actions of each chunk (the rest stationary), "
            f"next to the frame observed after executing the {record.executed} prefix.",
        ]
        if decoder_missing:
            lines.append(f"*{NOT_TRAINED.format(run=self.run)}*")
        self.sent.set(self.caption, "content", "\n\n".join(lines))
        for view, handle in self.imagination.items():
            cells = [images[view] for images in decoded.values()] + ([observed[view]] if observed is not None else [])
            self.sent.set(handle, "visible", bool(cells))
            if cells:
                self.sent.set(handle, "image", image_row([enlarge(cell, DISPLAY_SIZE // 2) for cell in cells]))

    def _draw_difference(self, decoded: dict) -> None:
        """The refined chunk's decoded future minus the proposal's, amplified by the gain slider, per view."""
        shown = "proposal" in decoded and "refined" in decoded
        for handle in self.differences.values():
            self.sent.set(handle, "visible", shown)
        if not shown:
            self.sent.set(self.difference_caption, "content", "")
            return
        gain = float(self.gain.value)
        largest = self._show_differences(self.differences, decoded["proposal"], decoded["refined"], gain)
        self.sent.set(
            self.difference_caption,
            "content",
            f"**refined − proposal** (decoded, ×{gain:g} around grey) · max |Δ| {largest}",
        )

    def _draw_observed_difference(self, screen: Screen) -> None:
        """The observed frame minus the executed chunk's imagination, both decoded (the decoder's blur cancels)."""
        record, decoded = screen.record, screen.decoded
        shown = decoded is not None and decoded.observed is not None and record.executed in decoded.imagined
        for handle in self.observed_differences.values():
            self.sent.set(handle, "visible", shown)
        if not shown:
            self.sent.set(self.observed_caption, "content", "")
            return
        gain = float(self.gain.value)
        imagined = decoded.imagined[record.executed]
        largest = self._show_differences(self.observed_differences, imagined, decoded.observed, gain)
        self.sent.set(
            self.observed_caption,
            "content",
            f"**observed − imagined · {record.executed}** (o(t+{record.executed_steps}): both decoded, so the "
            f"decoder's own blur cancels; ×{gain:g} around grey) · max |Δ| {largest}",
        )

    def _show_differences(self, handles: dict, a: dict[str, np.ndarray], b: dict[str, np.ndarray], gain: float) -> str:
        """Draw ``b - a`` amplified by ``gain`` into each view's handle; the largest |b - a| per view, as text."""
        largest = []
        for view, handle in handles.items():
            difference = amplified_difference(a[view], b[view], gain)
            self.sent.set(handle, "image", enlarge(difference.to_uint8(), DISPLAY_SIZE // 2))
            largest.append(f"{view} {difference.max_abs:.4f}")
        return " · ".join(largest)
