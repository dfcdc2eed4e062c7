"""The fidelity probe's figure (paper Figure 4), drawn as the probe writes ``probes/fidelity.png``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def _to_rgb(image: torch.Tensor) -> np.ndarray:
    return image.clamp(0, 1).permute(1, 2, 0).numpy()


def draw_figure(examples: list[dict[str, Any]], views: tuple[str, ...], horizon: int, title: str) -> Any:
    """The paper's Figure 4 layout per example and view: current, raw future, decoded future, three imaginations."""
    from matplotlib.figure import Figure

    columns = [
        ("current", "current o_t"),
        ("raw", f"raw future o_t+{horizon}"),
        ("ceiling", "decoded future"),
        ("gt_action", "GT-action imagination"),
        ("stage2_proposal", "Stage 2 proposal"),
        ("stage3_refined", "Stage 3 refinement"),
    ]
    rows = [(example, v, view) for example in examples for v, view in enumerate(views)]
    figure = Figure(figsize=(2.0 * len(columns), 2.2 * len(rows) + 0.4))
    axes = figure.subplots(len(rows), len(columns), squeeze=False)
    for ax_row, (example, v, view) in zip(axes, rows):
        for ax, (key, label) in zip(ax_row, columns):
            ax.imshow(_to_rgb(example["images"][key][v]))
            if key in example["ssim"]:
                label += f"\nSSIM {example['ssim'][key][v]:.3f}"
            elif key == "current":
                label += f"\n{example['demo_key']} t={example['t']} {view}"
            ax.set_title(label, fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
    figure.suptitle(title, fontsize=8)
    return figure
