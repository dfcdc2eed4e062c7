"""Spatial activation of the current representation (paper Sec. 4.3, Figure "Spatial activation").

For a patch token z_p the activation is s_p = ||z_p||_2. Each view's scores are reshaped to its
patch grid (tokens are view-major and row-major within a view, as the encoders emit them),
upsampled to the image and overlaid on the same observation, each map min-max normalised on its
own -- so the figure compares *where* each representation concentrates, not magnitudes -- for
three representations: the raw encoder features I_c, the Stage 1 c_t and the Stage 2
(co-trained) c_t.

The paper only promised a number for this; the probe measures it. The frame is re-rendered
from its stored MuJoCo state with segmentation at the same camera and resolution (rotated like
the stored image), and every pixel is classed as robot, task object or scene:

* robot -- geoms of the kinematic tree with the most joints (the arm and gripper);
* task objects -- geoms of every other tree that has a joint (the puck, drawer, door, button
  with their fixed casings) and visible sites off the robot (goal markers);
* scene -- the world body's and jointless trees' geoms (table, floor, walls) and the background.

Per (frame, view) and representation: the share of activation mass sum_p s_p c_p / sum_p s_p on
the robot and on the objects (c_p: the fraction of patch p's pixels in the class), the share of
the image area they cover (what a uniform map would score -- "more than chance" means mass >
area), and the top-10% patch precision (mean coverage of the 10% most active patches). Raw s_p
are used for the shares, so the min-max normalisation of the figure does not change them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before mujoco is imported)
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from eva_lab.config import EvaConfig  # noqa: E402
from eva_lab.data.demos import DemoFile  # noqa: E402
from eva_lab.envs import Env, make_env  # noqa: E402
from probes.common import (
    FrameSource,
    evaluation_episodes,
    load_world_models,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)  # noqa: E402

SCENE, ROBOT, OBJECT = 0, 1, 2
CLASSES = {"robot": ROBOT, "objects": OBJECT}
REPRESENTATIONS: tuple[str, ...] = ("raw", "stage1", "stage2")
"""Keys of the three representations: encoder features, Stage 1 c_t, Stage 2 co-trained c_t."""
TOP_FRACTION = 0.1


# -- activations -------------------------------------------------------------------------------
def patch_activation(tokens: torch.Tensor, views: int, grid: int) -> np.ndarray:
    """``(N, d)`` tokens -> ``(views, grid, grid)`` float64 L2 norms s_p (view-major, row-major)."""
    if tokens.ndim != 2 or tokens.shape[0] != views * grid * grid:
        raise ValueError(
            f"tokens must have shape ({views * grid * grid}, d) for {views} views of {grid}x{grid} patches, got {tuple(tokens.shape)}"
        )
    return tokens.double().norm(dim=-1).reshape(views, grid, grid).numpy()


def normalised(scores: np.ndarray) -> np.ndarray:
    """Min-max normalise one map to [0, 1] (a constant map becomes zeros)."""
    low, span = scores.min(), scores.max() - scores.min()
    return (scores - low) / span if span > 0 else np.zeros_like(scores)


def upsample(scores: np.ndarray, size: int) -> np.ndarray:
    """A ``(g, g)`` map bilinearly upsampled to ``(size, size)``."""
    x = torch.from_numpy(np.ascontiguousarray(scores, dtype=np.float32))[None, None]
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)[0, 0].numpy()


# -- segmentation ------------------------------------------------------------------------------
def body_classes(model: mujoco.MjModel) -> np.ndarray:
    """Robot / object / scene class of every body (see module docstring)."""
    roots = np.asarray(model.body_rootid)
    joints = (
        np.bincount(roots[np.asarray(model.jnt_bodyid)], minlength=model.nbody)
        if model.njnt
        else np.zeros(model.nbody, int)
    )
    joints[0] = 0
    robot_root = int(np.argmax(joints))
    if joints[robot_root] == 0:
        raise ValueError("the model has no jointed body tree, so no robot can be told apart from the scene")
    classes = np.full(model.nbody, SCENE, dtype=np.int8)
    classes[(roots != 0) & (joints[roots] > 0)] = OBJECT
    classes[roots == robot_root] = ROBOT
    return classes


class Segmenter:
    """Per-pixel robot / object / scene classes of an env's current state, per view (:meth:`Env.segment`)."""

    def __init__(self, env: Env, resolution: int):
        self.env = env
        self.resolution = resolution
        model = env.model
        bodies = body_classes(model)
        self.geom_class = bodies[np.asarray(model.geom_bodyid)]
        self.site_class = np.where(bodies[np.asarray(model.site_bodyid)] == ROBOT, ROBOT, OBJECT).astype(np.int8)

    def classes(self, view: str) -> np.ndarray:
        """``(R, R)`` int8 class map of ``view`` for the env's current state, upright like its images."""
        seg = self.env.segment([view], self.resolution)[view]
        ids, types = seg[..., 0], seg[..., 1]
        out = np.full(ids.shape, SCENE, dtype=np.int8)
        geoms = types == int(mujoco.mjtObj.mjOBJ_GEOM)
        sites = types == int(mujoco.mjtObj.mjOBJ_SITE)
        out[geoms] = self.geom_class[ids[geoms]]
        out[sites] = self.site_class[ids[sites]]
        return out


# -- shares ------------------------------------------------------------------------------------
def shares(scores: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    """Activation mass, area and top-10% precision on robot, objects and both, for one view."""
    grid = scores.shape[0]
    weights = scores / scores.sum()
    top = np.argsort(scores.ravel())[::-1][: max(1, math.ceil(TOP_FRACTION * scores.size))]
    out: dict[str, float] = {}
    masks = {name: classes == value for name, value in CLASSES.items()}
    masks["interaction"] = masks["robot"] | masks["objects"]
    for name, mask in masks.items():
        coverage = F.adaptive_avg_pool2d(torch.from_numpy(mask.astype(np.float64))[None, None], (grid, grid))[
            0, 0
        ].numpy()
        out[f"{name}_mass"] = float((weights * coverage).sum())
        out[f"{name}_area"] = float(mask.mean())
        out[f"{name}_top10_precision"] = float(coverage.ravel()[top].mean())
    return out


# -- the probe ---------------------------------------------------------------------------------
@dataclass
class FrameRef:
    demo_key: str
    task: str
    t: int


@dataclass
class RepresentationShares:
    """Mean shares of one representation over all measured (frame, view) images, and per view."""

    representation: str
    label: str
    overall: dict[str, float]
    per_view: dict[str, dict[str, float]]


@dataclass
class HeatmapResult:
    frames: dict[str, Any]
    measured: list[FrameRef]
    representations: list[RepresentationShares]
    missing_checkpoints: list[str]
    render_check: dict[str, float]
    figure: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def pick_frames(lengths: Sequence[int], count: int) -> list[tuple[int, int]]:
    """``count`` (episode, t) evenly spaced over all frames of episodes with these lengths."""
    flat = [(e, t) for e, length in enumerate(lengths) for t in range(length)]
    if count <= 0:
        raise ValueError(f"frames must be a positive count, got {count!r}")
    positions = np.linspace(0, len(flat) - 1, min(count, len(flat))).round().astype(int)
    return [flat[p] for p in dict.fromkeys(positions.tolist())]


def _labels(config: EvaConfig) -> dict[str, str]:
    return {"raw": f"{config.vision.encoder} features", "stage1": "Stage 1 c_t", "stage2": "Stage 2 co-trained c_t"}


def _overlay(image: np.ndarray, scores: np.ndarray, cmap: Any, alpha: float = 0.5) -> np.ndarray:
    heat = cmap(np.clip(upsample(normalised(scores), image.shape[0]), 0, 1))[..., :3]
    return np.clip((1 - alpha) * image / 255.0 + alpha * heat, 0, 1)


def _mask_overlay(image: np.ndarray, classes: np.ndarray) -> np.ndarray:
    colours = np.zeros((*classes.shape, 3))
    colours[classes == ROBOT] = (1.0, 0.2, 0.2)
    colours[classes == OBJECT] = (0.2, 0.5, 1.0)
    shown = (classes != SCENE)[..., None]
    return np.where(shown, 0.4 * image / 255.0 + 0.6 * colours, 0.35 * image / 255.0)


def draw_figure(panels: list[dict[str, Any]], names: Sequence[str], labels: dict[str, str], title: str) -> Any:
    """Rows of (observation, robot/object mask, one overlay per representation), like the paper's Figure 3."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    cmap = colormaps["inferno"]
    columns = 2 + len(names)
    figure = Figure(figsize=(2.1 * columns, 2.25 * len(panels) + 0.4))
    axes = figure.subplots(len(panels), columns, squeeze=False)
    for row, panel in zip(axes, panels):
        row[0].imshow(panel["image"])
        row[0].set_title(f"{panel['demo_key']} t={panel['t']}\n{panel['view']}", fontsize=7)
        row[1].imshow(_mask_overlay(panel["image"], panel["classes"]))
        row[1].set_title(f"robot (red) + objects (blue)\narea {panel['area']:.0%}", fontsize=7)
        for ax, name in zip(row[2:], names):
            ax.imshow(_overlay(panel["image"], panel["scores"][name], cmap))
            ax.set_title(f"{labels[name]}\nmass {panel['mass'][name]:.0%}", fontsize=7)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    figure.suptitle(title, fontsize=8)
    return figure


@torch.no_grad()
def run_probe(
    run_dir: Path, frames: int = 24, figure_frames: int = 2, stage1: str = "stage1", stage2: str = "stage2"
) -> tuple[HeatmapResult, Path]:
    """Heatmaps and activation-mass shares of the run's evaluation frames; writes ``probes/heatmap.json`` + ``heatmap.png``."""
    run, config = open_run(run_dir)
    vision = config.vision
    if vision.grid_size == 0:
        raise ValueError(
            f"vision.patches_per_view={vision.patches_per_view} is not a square grid; heatmaps need square patch grids"
        )
    if figure_frames < 1:
        raise ValueError(f"figure_frames must be at least 1 (rows of the figure), got {figure_frames!r}")
    models, sidecars, missing = load_world_models(run, [stage1, stage2])
    names = ["raw"] + [key for key, name in (("stage1", stage1), ("stage2", stage2)) if name in models]
    encoders = {"stage1": models.get(stage1), "stage2": models.get(stage2)}
    episodes, source = evaluation_episodes(run, config)
    chosen = pick_frames([e.length for e in episodes], frames)
    figure_rows = set(
        chosen[i] for i in np.linspace(0, len(chosen) - 1, min(figure_frames, len(chosen))).round().astype(int).tolist()
    )

    samples: dict[tuple[str, str], list[dict[str, float]]] = {(n, v): [] for n in names for v in vision.views}
    render_diffs: list[float] = []
    panels: list[dict[str, Any]] = []
    measured: list[FrameRef] = []
    envs: dict[str, tuple[Env, Segmenter]] = {}
    try:
        with DemoFile(run.demos) as demos:
            for e, t in chosen:
                episode = episodes[e]
                demo = demos.read(episode.key, images=False)
                if demo.states is None:
                    raise ValueError(
                        f"demo {episode.key!r} stores no MuJoCo states, so its frames cannot be re-rendered with segmentation"
                    )
                images = {view: demos.read_images(episode.key, view, t) for view in vision.views}
                resolution = images[vision.views[0]].shape[0]
                if demo.task not in envs:
                    env = make_env(demo.task, resolution=resolution)
                    envs[demo.task] = (env, Segmenter(env, resolution))
                env, segmenter = envs[demo.task]
                rendered = env.set_state(demo.states[t]).images
                tokens = {"raw": episode.features[t].float()}
                for key in names[1:]:
                    tokens[key] = encoders[key].encode_current(episode.features[t : t + 1].float()).c_t[0]
                scores = {key: patch_activation(tokens[key], len(vision.views), vision.grid_size) for key in names}
                measured.append(FrameRef(episode.key, demo.task, t))
                for v, view in enumerate(vision.views):
                    render_diffs.append(float(np.abs(rendered[view].astype(np.float64) - images[view]).mean()))
                    classes = segmenter.classes(view)
                    view_shares = {key: shares(scores[key][v], classes) for key in names}
                    for key in names:
                        samples[(key, view)].append(view_shares[key])
                    if (e, t) in figure_rows:
                        panels.append(
                            {
                                "demo_key": episode.key,
                                "t": t,
                                "view": view,
                                "image": images[view],
                                "classes": classes,
                                "scores": {key: scores[key][v] for key in names},
                                "mass": {key: view_shares[key]["interaction_mass"] for key in names},
                                "area": view_shares["raw"]["interaction_area"],
                            }
                        )
    finally:
        for env, _ in envs.values():
            env.close()

    labels = _labels(config)
    representations = [
        RepresentationShares(
            key,
            labels[key],
            _mean([s for view in vision.views for s in samples[(key, view)]]),
            {view: _mean(samples[(key, view)]) for view in vision.views},
        )
        for key in names
    ]
    made_by = provenance(run, config, sidecars, None)
    figure_path = run.probes / "heatmap.png"
    title = f"run {run.name} | preset {config.name} | {vision.encoder} | {len(measured)} frames | commit {short_commit(made_by['commit'])}"
    save_figure(draw_figure(panels, names, labels, title), figure_path)
    result = HeatmapResult(
        frames=FrameSource(
            source + f"; {len(measured)} frames evenly spaced", tuple(e.key for e in episodes), len(measured)
        ).to_dict(),
        measured=measured,
        representations=representations,
        missing_checkpoints=missing,
        render_check={
            "mean_abs_pixel_diff_max": max(render_diffs),
            "mean_abs_pixel_diff_mean": float(np.mean(render_diffs)),
        },
        figure=figure_path.name,
        settings={
            "activation": "s_p = ||z_p||_2 per patch token; shares use raw s_p, the figure min-max normalises each map",
            "classes": "robot = jointed tree with most joints; objects = other jointed trees + off-robot sites; scene = the rest",
            "top_fraction": TOP_FRACTION,
            "images": len(measured) * len(vision.views),
            "grid": vision.grid_size,
        },
        provenance=made_by,
    )
    return result, write_result(run, "heatmap", result)


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(np.mean([row[key] for row in rows])) for key in rows[0]} if rows else {}
