"""Spatial activation of the current representation (paper Sec. 4.3, Figure "Spatial activation").

For a patch token z_p the activation is s_p = ||z_p||_2. Each view's scores are reshaped to its
patch grid (tokens are view-major and row-major within a view, as the encoders emit them),
upsampled to the image and overlaid on the same observation, each map min-max normalised on its
own -- so the figure compares *where* each representation concentrates, not magnitudes -- for
three representations: the raw encoder features I_c, the Stage 1 c_t and the Stage 2
(co-trained) c_t.

The paper only promised a number for this; the probe measures it. Frames come from the run's
evaluation demonstrations (:func:`probes.common.evaluation_episodes`: the held-out set
``heldout/`` that no model trained on, when collected), and each is read back from the same file
(:func:`probes.common.evaluation_demos`) and re-rendered from its stored MuJoCo state with
segmentation at the same camera and resolution (rotated like the stored image); every pixel is
classed as robot, task object or scene:

* robot -- geoms of the kinematic tree with the most joints (the arm and gripper);
* task objects -- geoms of every other tree that has a joint (the puck, drawer, door, button
  with their fixed casings) and visible sites off the robot (goal markers);
* scene -- the world body's and jointless trees' geoms (table, floor, walls) and the background.

Per (frame, view) and representation: the share of activation mass sum_p s_p c_p / sum_p s_p on
the robot and on the objects (c_p: the fraction of patch p's pixels in the class), the share of
the image area they cover (what a uniform map would score -- "more than chance" means mass >
area), and the top-10% patch precision (mean coverage of the 10% most active patches). Raw s_p
are used for the shares, so the min-max normalisation of the figure does not change them.
The maps (s_p, normalisation, upsampling, overlay) come from :mod:`probes.patch_norm`, the
implementation the dashboard draws too.

The probe runs in three steps: plan (:func:`plan_probe`: arguments, world models, frames),
compute (:func:`measure`: one re-rendered frame at a time) and write (:func:`write_probe`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
import torch.nn.functional as F

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode
from eva_lab.envs import Env, make_env
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.validate import path_component, positive_int
from probes.common import (
    FrameSource,
    evaluation_demos,
    evaluation_episodes,
    load_world_models,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)
from probes.patch_norm import overlay, patch_activation

SCENE, ROBOT, OBJECT = 0, 1, 2
CLASSES = {"robot": ROBOT, "objects": OBJECT}
REPRESENTATIONS: tuple[str, ...] = ("raw", "stage1", "stage2")
"""Keys of the three representations: encoder features, Stage 1 c_t, Stage 2 co-trained c_t."""
TOP_FRACTION = 0.1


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
        pixels = torch.from_numpy(mask.astype(np.float64))[None, None]
        # torch, not skimage.measure.block_reduce: adaptive pooling also covers grids that do not divide the image
        coverage = F.adaptive_avg_pool2d(pixels, (grid, grid))[0, 0].numpy()
        out[f"{name}_mass"] = float((weights * coverage).sum())
        out[f"{name}_area"] = float(mask.mean())
        out[f"{name}_top10_precision"] = float(coverage.ravel()[top].mean())
    return out


# -- the result --------------------------------------------------------------------------------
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


# -- plan: the run, its world models and the frames --------------------------------------------
@dataclass
class HeatmapPlan:
    """What the probe measures: the run, the representations (``names``, raw first) and the frames."""

    run: RunDir
    config: EvaConfig
    names: list[str]
    world_models: dict[str, WorldModel]
    sidecars: dict[str, dict[str, Any]]
    missing: list[str]
    episodes: list[Episode]
    source: str
    chosen: list[tuple[int, int]]
    figure_rows: set[tuple[int, int]]


def pick_frames(lengths: Sequence[int], count: int) -> list[tuple[int, int]]:
    """``count`` (episode, t) evenly spaced over all frames of episodes with these lengths."""
    flat = [(e, t) for e, length in enumerate(lengths) for t in range(length)]
    positive_int("frames", count)
    positions = np.linspace(0, len(flat) - 1, min(count, len(flat))).round().astype(int)
    return [flat[p] for p in dict.fromkeys(positions.tolist())]


def figure_rows(chosen: Sequence[tuple[int, int]], count: int) -> set[tuple[int, int]]:
    """``count`` of the chosen frames, evenly spaced: the rows of the figure."""
    positions = np.linspace(0, len(chosen) - 1, min(count, len(chosen))).round().astype(int)
    return {chosen[i] for i in positions.tolist()}


def plan_probe(run_dir: Path, frames: int, figure_frames: int, stage1: str, stage2: str) -> HeatmapPlan:
    """Check the arguments, load the run's world models and choose the frames."""
    positive_int("frames", frames)
    positive_int("figure_frames", figure_frames)
    path_component("stage1", stage1, "a checkpoint name")
    path_component("stage2", stage2, "a checkpoint name")
    run, config = open_run(run_dir)
    if config.vision.grid_size == 0:
        raise ValueError(
            f"vision.patches_per_view={config.vision.patches_per_view} is not a square grid; "
            "heatmaps need square patch grids"
        )
    episodes, source = evaluation_episodes(run, config)
    available = sum(e.length for e in episodes)
    if frames > available:
        raise ValueError(f"frames must be at most the {available} evaluation frames of {run.root}, got {frames}")
    models, sidecars, missing = load_world_models(run, [stage1, stage2])
    world_models = {key: models[name] for key, name in (("stage1", stage1), ("stage2", stage2)) if name in models}
    chosen = pick_frames([e.length for e in episodes], frames)
    return HeatmapPlan(
        run=run,
        config=config,
        names=["raw", *world_models],
        world_models=world_models,
        sidecars=sidecars,
        missing=missing,
        episodes=episodes,
        source=source,
        chosen=chosen,
        figure_rows=figure_rows(chosen, figure_frames),
    )


# -- compute: scores, segmentation and shares per frame ----------------------------------------
@dataclass
class Panel:
    """One row of the figure: a (frame, view), its class map and every representation's map."""

    demo_key: str
    t: int
    view: str
    image: np.ndarray
    classes: np.ndarray
    scores: dict[str, np.ndarray]
    mass: dict[str, float]
    area: float


@dataclass
class Measurements:
    """Per (representation, view) shares of every image, the re-render check and the figure's panels."""

    samples: dict[tuple[str, str], list[dict[str, float]]]
    render_diffs: list[float] = field(default_factory=list)
    panels: list[Panel] = field(default_factory=list)
    measured: list[FrameRef] = field(default_factory=list)


def frame_scores(plan: HeatmapPlan, features: torch.Tensor, t: int) -> dict[str, np.ndarray]:
    """``{representation: (views, g, g) s_p}`` of frame ``t``: raw features and each world model's c_t."""
    tokens = {"raw": features[t].float()}
    for key, model in plan.world_models.items():
        tokens[key] = model.encode_current(features[t : t + 1].float()).c_t[0]
    vision = plan.config.vision
    return {key: patch_activation(tokens[key], len(vision.views), vision.grid_size) for key in plan.names}


def _scene(envs: dict[str, tuple[Env, Segmenter]], task: str, resolution: int) -> tuple[Env, Segmenter]:
    """The env and segmenter of ``task``, made on first use."""
    if task not in envs:
        env = make_env(task, resolution=resolution)
        envs[task] = (env, Segmenter(env, resolution))
    return envs[task]


def measure_frame(
    plan: HeatmapPlan,
    demos: DemoFile,
    envs: dict[str, tuple[Env, Segmenter]],
    frame: tuple[int, int],
    out: Measurements,
) -> None:
    """Re-render one chosen (episode, t) with segmentation and add its shares (and panels) to ``out``."""
    e, t = frame
    episode, views = plan.episodes[e], plan.config.vision.views
    demo = demos.read(episode.key, images=False)
    if demo.states is None:
        raise ValueError(
            f"demo {episode.key!r} stores no MuJoCo states, so its frames cannot be re-rendered with segmentation"
        )
    images = {view: demos.read_images(episode.key, view, t) for view in views}
    env, segmenter = _scene(envs, demo.task, images[views[0]].shape[0])
    rendered = env.set_state(demo.states[t]).images
    scores = frame_scores(plan, episode.features, t)
    out.measured.append(FrameRef(episode.key, demo.task, t))
    for v, view in enumerate(views):
        out.render_diffs.append(float(np.abs(rendered[view].astype(np.float64) - images[view]).mean()))
        classes = segmenter.classes(view)
        view_shares = {key: shares(scores[key][v], classes) for key in plan.names}
        for key in plan.names:
            out.samples[(key, view)].append(view_shares[key])
        if frame in plan.figure_rows:
            out.panels.append(
                Panel(
                    demo_key=episode.key,
                    t=t,
                    view=view,
                    image=images[view],
                    classes=classes,
                    scores={key: scores[key][v] for key in plan.names},
                    mass={key: view_shares[key]["interaction_mass"] for key in plan.names},
                    area=view_shares["raw"]["interaction_area"],
                )
            )


def measure(plan: HeatmapPlan) -> Measurements:
    """The shares of every chosen frame, in the plan's frame order (one env per task, closed at the end)."""
    views = plan.config.vision.views
    out = Measurements(samples={(n, v): [] for n in plan.names for v in views})
    envs: dict[str, tuple[Env, Segmenter]] = {}
    try:
        with DemoFile(evaluation_demos(plan.run)) as demos:
            for frame in plan.chosen:
                measure_frame(plan, demos, envs, frame, out)
    finally:
        for env, _ in envs.values():
            env.close()
    return out


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(np.mean([row[key] for row in rows])) for key in rows[0]} if rows else {}


def summarise(plan: HeatmapPlan, measured: Measurements, labels: dict[str, str]) -> list[RepresentationShares]:
    """Mean shares per representation, over all images and per view."""
    views = plan.config.vision.views
    return [
        RepresentationShares(
            key,
            labels[key],
            _mean([s for view in views for s in measured.samples[(key, view)]]),
            {view: _mean(measured.samples[(key, view)]) for view in views},
        )
        for key in plan.names
    ]


# -- write: the figure and the result ----------------------------------------------------------
def _labels(config: EvaConfig) -> dict[str, str]:
    return {"raw": f"{config.vision.encoder} features", "stage1": "Stage 1 c_t", "stage2": "Stage 2 co-trained c_t"}


def _mask_overlay(image: np.ndarray, classes: np.ndarray) -> np.ndarray:
    # numpy, not OpenCV: a per-class colour and a masked blend in float, as matplotlib's imshow takes it
    colours = np.zeros((*classes.shape, 3))
    colours[classes == ROBOT] = (1.0, 0.2, 0.2)
    colours[classes == OBJECT] = (0.2, 0.5, 1.0)
    shown = (classes != SCENE)[..., None]
    return np.where(shown, 0.4 * image / 255.0 + 0.6 * colours, 0.35 * image / 255.0)


def draw_figure(panels: list[Panel], names: Sequence[str], labels: dict[str, str], title: str) -> Any:
    """Rows of (observation, robot/object mask, one overlay per representation), like the paper's Figure 3."""
    from matplotlib.figure import Figure

    columns = 2 + len(names)
    figure = Figure(figsize=(2.1 * columns, 2.25 * len(panels) + 0.4))
    axes = figure.subplots(len(panels), columns, squeeze=False)
    for row, panel in zip(axes, panels):
        row[0].imshow(panel.image)
        row[0].set_title(f"{panel.demo_key} t={panel.t}\n{panel.view}", fontsize=7)
        row[1].imshow(_mask_overlay(panel.image, panel.classes))
        row[1].set_title(f"robot (red) + objects (blue)\narea {panel.area:.0%}", fontsize=7)
        for ax, name in zip(row[2:], names):
            ax.imshow(overlay(panel.image, panel.scores[name]))
            ax.set_title(f"{labels[name]}\nmass {panel.mass[name]:.0%}", fontsize=7)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    figure.suptitle(title, fontsize=8)
    return figure


SETTINGS_TEXT = {
    "activation": "s_p = ||z_p||_2 per patch token; shares use raw s_p, the figure min-max normalises each map",
    "classes": "robot = jointed tree with most joints; objects = other jointed trees + off-robot sites; "
    "scene = the rest",
}


def write_probe(plan: HeatmapPlan, measured: Measurements) -> tuple[HeatmapResult, Path]:
    """Draw ``probes/heatmap.png`` and write ``probes/heatmap.json``; returns the result and the JSON path."""
    run, config, count = plan.run, plan.config, len(measured.measured)
    labels = _labels(config)
    representations = summarise(plan, measured, labels)
    made_by = provenance(run, config, plan.sidecars, None)
    figure_path = run.probe_figure("heatmap")
    title = (
        f"run {run.name} | preset {config.name} | {config.vision.encoder} | {count} frames "
        f"| commit {short_commit(made_by['commit'])}"
    )
    save_figure(draw_figure(measured.panels, plan.names, labels, title), figure_path)
    result = HeatmapResult(
        frames=FrameSource(
            plan.source + f"; {count} frames evenly spaced", tuple(e.key for e in plan.episodes), count
        ).to_dict(),
        measured=measured.measured,
        representations=representations,
        missing_checkpoints=plan.missing,
        render_check={
            "mean_abs_pixel_diff_max": max(measured.render_diffs),
            "mean_abs_pixel_diff_mean": float(np.mean(measured.render_diffs)),
        },
        figure=figure_path.name,
        settings={
            **SETTINGS_TEXT,
            "top_fraction": TOP_FRACTION,
            "images": count * len(config.vision.views),
            "grid": config.vision.grid_size,
        },
        provenance=made_by,
    )
    return result, write_result(run, "heatmap", result)


@torch.no_grad()
def run_probe(
    run_dir: Path, frames: int = 24, figure_frames: int = 2, stage1: str = "stage1", stage2: str = "stage2"
) -> tuple[HeatmapResult, Path]:
    """Heatmaps and activation-mass shares of the run's evaluation frames; writes ``heatmap.json`` + ``heatmap.png``.

    Plan (:func:`plan_probe`), compute (:func:`measure`), write (:func:`write_probe`); prints nothing.
    """
    plan = plan_probe(run_dir, frames, figure_frames, stage1, stage2)
    return write_probe(plan, measure(plan))
