"""The Cameras tab: what the agent sees, optionally under the patch-norm heatmap, and the clean view.

Each camera view of the frame on screen, optionally overlaid with the patch-norm heatmap
(``probes.patch_norm``, the heatmap probe's map) of the encoder features or of c_t; under a
visual perturbation, the clean view of the same state next to what the agent sees. The heatmap
and the clean view are display-only: the heatmap of the live frame reads the encoding the next
decision reads anyway (:meth:`dashboards.session.Session.frame_tokens`), the clean view is
rendered only while its checkbox is on, once per frame, and an image equal to the one on screen
is not encoded again.
"""

from __future__ import annotations

import numpy as np
import viser

from dashboards.display import CAMERA_JPEG_QUALITY, enlarge, image_row
from dashboards.redraw import Screen, Sent

OVERLAYS = ("none", "encoder features", "c_t")


class CamerasTab:
    """The Cameras tab's controls (``overlay``, ``show_clean``) and images (``views``) for one session."""

    def __init__(self, gui: viser.GuiApi, panel, session, sent: Sent, blank: np.ndarray) -> None:
        self.session, self.sent = session, sent
        self._clean: tuple[object, dict[str, np.ndarray] | None] | None = None
        with panel.add_tab("Cameras", viser.Icon.CAMERA):
            self.overlay = gui.add_dropdown(
                "Heatmap", OVERLAYS, initial_value="none", hint="||z_p||_2 per patch, each view normalised on its own"
            )
            self.show_clean = gui.add_checkbox(
                "Clean view next to it", True, hint="under a visual perturbation: the same state without it"
            )
            self.caption = gui.add_markdown("")
            self.views = {
                view: gui.add_image(blank, label=view, format="jpeg", jpeg_quality=CAMERA_JPEG_QUALITY)
                for view in session.agent.config.vision.views
            }

    def clean_images(self, frame) -> dict[str, np.ndarray] | None:
        """The clean view of ``frame`` while the checkbox is on (rendered once per frame), else None."""
        if not self.show_clean.value:
            return None
        if self._clean is None or self._clean[0] is not frame:
            self._clean = (frame, self.session.clean_images())
        return self._clean[1]

    def draw(self, screen: Screen) -> None:
        frame = screen.frame
        overlay = frame.images
        if self.overlay.value != "none":
            overlay = self.session.heatmap(frame, "c_t" if self.overlay.value == "c_t" else "features")
        clean = self.clean_images(frame)
        for view, handle in self.views.items():
            shown = [enlarge(overlay[view])] + ([enlarge(clean[view])] if clean is not None else [])
            self.sent.set(handle, "image", image_row(shown) if len(shown) > 1 else shown[0])
        caption = "*what the agent sees | the same state, clean*" if clean is not None else ""
        self.sent.set(self.caption, "content", caption)
