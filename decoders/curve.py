"""The decoder's ceiling against width and training steps (what limits it).

For every (width, steps) pair a fresh decoder is trained for that many steps (one session, warm-up
then cosine decay) on the cached decoder's training frames, and measured on the decoder's own
held-out frames (:mod:`decoders.frames`: held-out seeds, never training data): the held-out
ceiling SSIM (torchmetrics, data_range 1.0) per view, with the wall time per step on this machine.
Each finished point is written at once to ``points.json`` in the output folder and reused by a
later call with the same settings, so an interrupted curve resumes and a later call with other widths or
steps adds to it (a wide decoder's costly long points can be left out, or added later). :func:`run_curve`
writes ``curve.json`` (every stored point of these settings, the key, the settings, the machine) and
``curve.png`` (SSIM against steps and against training seconds, one line per width, one panel per view)
and prints nothing but tqdm bars.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from decoders.cache import CacheEntry, DecoderKey
from decoders.fit import FitPlan, fit
from decoders.frames import FrameSettings, load_frame_set
from decoders.measure import evaluate_decoder
from decoders.model import DEFAULT_DEPTH, FeatureDecoder, check_depth
from decoders.sessions import render_frames, resolve_target, usable_cache
from eva_lab.model.checkpoint import count_parameters
from eva_lab.provenance import git_commit, hardware
from eva_lab.run import atomic_path, atomic_write_json, read_json
from eva_lab.validate import finite_number, positive_int


@dataclass(frozen=True)
class CurveRequest:
    """Which decoders the curve trains (every width for every step count) and how."""

    widths: tuple[int, ...] = (64, 128, 256)
    steps: tuple[int, ...] = (100, 200, 400)
    frames: int = 4500
    batch_size: int = 16
    depth: int | None = None
    ssim_weight: float = 1.0
    lr: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("widths", "steps"):
            values = getattr(self, name)
            if not values:
                raise ValueError(f"{name} must name at least one value, got {values!r}")
            for value in values:
                positive_int(name, value)
        positive_int("frames", self.frames)
        positive_int("batch_size", self.batch_size)
        check_depth(DEFAULT_DEPTH if self.depth is None else self.depth)
        finite_number("ssim_weight", self.ssim_weight, low=0.0)
        finite_number("lr", self.lr, low=0.0, strict=True)

    def settings(self) -> dict[str, Any]:
        """What a point depends on besides its width and steps (a stored point is reused only for the same)."""
        record = asdict(self)
        del record["widths"], record["steps"]
        record["depth"] = DEFAULT_DEPTH if self.depth is None else self.depth
        return record


@dataclass(frozen=True)
class CurveResult:
    """The files :func:`run_curve` wrote and its points (dicts: width, steps, ssim, ssim_per_view, ...)."""

    json_path: Path
    figure_path: Path
    points: list[dict[str, Any]]


def _stored_points(path: Path, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The points of an earlier call with the same settings (none when the file is absent or from other settings)."""
    if not path.is_file():
        return []
    stored = read_json(path, "decoder curve points")
    return stored["points"] if stored.get("settings") == settings else []


def _train_point(vision, frames, eval_frames, width: int, steps: int, settings: dict[str, Any]) -> dict[str, Any]:
    """One fresh decoder of ``width`` trained ``steps`` steps, measured on the held-out frames."""
    torch.manual_seed(settings["seed"])
    decoder = FeatureDecoder(vision, width=width, depth=settings["depth"])
    batch, lr, weight, seed = (settings[k] for k in ("batch_size", "lr", "ssim_weight", "seed"))
    plan = FitPlan(steps, None, batch, lr, weight, False, seed)
    start = time.perf_counter()
    state = fit(decoder, frames, plan)
    seconds = time.perf_counter() - start
    metrics = evaluate_decoder(decoder, eval_frames, vision.views)
    return {
        "width": width,
        "steps": steps,
        "parameters": count_parameters(decoder),
        "seconds": seconds,
        "seconds_per_step": seconds / max(state.step, 1),
        **metrics,
    }


CURVE_AXES = (("steps", "training steps"), ("seconds", "training wall seconds (this machine)"))
"""The two rows of the figure: the ceiling against steps, and against the wall time those steps took."""


def draw_curve(points: list[dict[str, Any]], views: tuple[str, ...], title: str) -> Any:
    """SSIM against steps (top row) and against training seconds (bottom row), one line per width, one panel
    per view: the bottom row is what a time budget buys, where a wider decoder's costlier steps count."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.2 * len(views), 3.2 * len(CURVE_AXES)), layout="constrained")
    grid = figure.subplots(len(CURVE_AXES), len(views), squeeze=False)
    widths = sorted({p["width"] for p in points})
    for row, (field_name, label) in zip(grid, CURVE_AXES):
        for ax, view in zip(row, views):
            for width in widths:
                line = sorted((p[field_name], p["ssim_per_view"][view]) for p in points if p["width"] == width)
                ax.plot([x for x, _ in line], [v for _, v in line], marker="o", label=f"width {width}")
            ax.set_xscale("log")
            ax.set_xlabel(label, fontsize=8)
            ax.set_ylabel("held-out ceiling SSIM", fontsize=8)
            ax.set_title(view, fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    figure.suptitle(title, fontsize=8)
    return figure


def run_curve(
    run: Path | None,
    key: DecoderKey | None,
    request: CurveRequest,
    cache_dir: Path | None = None,
    settings: FrameSettings | None = None,
    out: Path | None = None,
) -> CurveResult:
    """Train every point of ``request`` that is not stored yet and write ``curve.json`` and ``curve.png``."""
    target = resolve_target(run, key)
    entry = CacheEntry(usable_cache(cache_dir), target.key)
    frame_settings = settings or FrameSettings()
    render_frames(entry, target, frame_settings, request.frames)
    frames = load_frame_set(entry.frames, "train", limit=request.frames)
    eval_frames = load_frame_set(entry.frames, "eval")
    folder = Path(out) if out is not None else entry.curve
    points_path = folder / "points.json"
    point_settings = request.settings()
    points = _stored_points(points_path, point_settings)
    for width in request.widths:
        FeatureDecoder.plan(target.vision, width)
        for steps in request.steps:
            if any(p["width"] == width and p["steps"] == steps for p in points):
                continue
            points.append(_train_point(target.vision, frames, eval_frames, width, steps, point_settings))
            atomic_write_json(points_path, {"settings": point_settings, "points": points})
    every_point = sorted(points, key=lambda p: (p["width"], p["steps"]))
    commit = git_commit()
    record = {
        "key": target.key.to_dict(),
        "settings": point_settings,
        "frame_settings": frame_settings.to_dict(),
        "train_frames": len(frames),
        "held_out_frames": len(eval_frames),
        "hardware": hardware(),
        "torch_threads": torch.get_num_threads(),
        "commit": commit,
        "points": every_point,
    }
    json_path, figure_path = folder / "curve.json", folder / "curve.png"
    atomic_write_json(json_path, record)
    title = f"decoder ceiling | {target.key} | {len(frames)} training frames | {hardware()} | commit {commit[:12]}"
    figure = draw_curve(every_point, target.vision.views, title)
    with atomic_path(figure_path) as tmp:
        figure.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    return CurveResult(json_path, figure_path, every_point)
