"""Is the goal in the frozen features? Within-task linear decodability of each task's target.

The perception question of a policy that fails reach and button-press: does the frozen encoder's
output (the representation the policy reads, paper Sec. 3.2 "Input representation") carry the
position the task must reach -- reach's goal, the button of button-press -- as it carries the
end-effector's? Per task, a ridge probe (:mod:`probes.ridge`) from the k principal components of
the raw features (both views' tokens flattened, as :mod:`probes.linear` pools them) to the target,
scored by episode-level cross-validation: every episode's frames are predicted by a probe whose
principal components, ridge penalty and weights saw none of that episode, and R^2 and RMSE get
percentile intervals over resampled episodes. A random-feature floor marks R^2 ~ 0.

Conditions re-render the run's stored MuJoCo states (the same scenes, frame for frame) at a
resolution, optionally with the goal's site hidden or drawn larger (``model.site_size``: a site has
no physics, so only the picture changes), and encode them with the same frozen encoder; at the
collected resolution the frames equal the stored ones (the result says by how much they differ),
so their features are the feature cache's (before its float16 rounding).
``python -m probes.goal_probe --help``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.data.demos import DemoFile
from eva_lab.encoders.registry import vision_encoder
from eva_lab.encoders.vision import encode_views
from eva_lab.envs import make_env
from eva_lab.run import RunDir
from eva_lab.validate import int_at_least, positive_int
from probes.linear_frames import principal_scores
from probes.ridge import DEFAULT_ALPHAS, episode_folds, episode_scores, episode_weights, fit_probe, interval

TARGETS: dict[str, tuple[str, tuple[int, int]]] = {
    "reach-v3": ("goal position", (36, 39)),
    "button-press-topdown-v3": ("button position", (4, 7)),
}
"""Per task, the position the policy must find and its slice of Meta-World's ``policy_observation`` (metres)."""
CONTROL = ("end-effector position", (0, 3))
GOAL_SITE = "goal"
GOAL_TASKS = ("reach-v3",)
"""The tasks whose target is drawn as the goal site (button-press's button is a body: resizing it is physics)."""
VIEWS = ("agentview", "eye_in_hand")
ENCODER = "efficientnet-lite0"


@dataclass(frozen=True)
class Condition:
    """How the frames are made: the stored states re-rendered at ``resolution`` with the goal site's radius
    times ``goal_scale`` (0: hidden)."""

    name: str
    resolution: int
    goal_scale: float = 1.0


def parse_condition(text: str) -> Condition:
    """``R`` (re-rendered at R px) or ``RxS`` (R px, goal site radius times S; S = 0 hides it)."""
    size, times, scale = text.partition("x")
    try:
        resolution, goal_scale = int(size), float(scale) if times else 1.0
    except ValueError:
        raise ValueError(f"condition {text!r} is not R or RxS (e.g. 224 or 128x3)") from None
    if not (16 <= resolution <= 1024 and 0 <= goal_scale <= 20):
        raise ValueError(f"condition {text!r}: expected 16 <= R <= 1024 px and 0 <= S <= 20 (0 hides the goal)")
    return Condition(text, resolution, goal_scale)


@dataclass
class TaskFrames:
    """One task's probed frames: features ``(F, D)``, simulator state vectors ``(F, 39)``, episode of each."""

    features: torch.Tensor
    observations: np.ndarray
    episode: np.ndarray
    picture: np.ndarray | None = None
    goal_pixels: dict[str, list[int]] = field(default_factory=dict)
    stored_difference: int | None = None
    """The largest pixel difference from the stored images (conditions that re-render them as collected)."""


def draw_goal(env: Any, size: np.ndarray, scale: float) -> None:
    """The goal site drawn ``scale`` times its original ``size`` (radius), or hidden at 0 (after each reset);
    sites take no part in the physics."""
    site = env.model.site(GOAL_SITE).id
    env.model.site_size[site] = size * max(scale, 1e-6)
    if scale == 0.0:
        env.model.site_rgba[site, 3] = 0.0


def goal_pixels(env: Any, state: np.ndarray, resolution: int) -> dict[str, int]:
    """Per view, the pixels of ``state``'s image that change when the goal site is hidden (how large it is drawn)."""
    env._restore_state(state)
    shown = env.render(VIEWS, resolution)
    site = env.model.site(GOAL_SITE).id
    alpha = float(env.model.site_rgba[site, 3])
    env.model.site_rgba[site, 3] = 0.0
    try:
        hidden = env.render(VIEWS, resolution)
    finally:
        env.model.site_rgba[site, 3] = alpha
    return {view: int(np.any(shown[view] != hidden[view], axis=-1).sum()) for view in VIEWS}


def rendered_states(env: Any, states: np.ndarray, resolution: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Both views of every state in ``states`` and the state vectors, the env restored to each in turn."""
    images: dict[str, list[np.ndarray]] = {view: [] for view in VIEWS}
    observations = []
    for state in states:
        env._restore_state(state)
        for view, image in env.render(VIEWS, resolution).items():
            images[view].append(image)
        observations.append(np.array(env.policy_observation, dtype=np.float64))
    return {view: np.stack(frames) for view, frames in images.items()}, np.stack(observations)


def task_frames(run: RunDir, task: str, condition: Condition, stride: int, encoder: Any) -> TaskFrames:
    """Every ``stride``-th stored state of the run's ``task`` demonstrations, as features and state vectors."""
    rows, observations, episode, picture = [], [], [], None
    pixels: dict[str, list[int]] = {view: [] for view in VIEWS}
    difference = None
    as_stored = condition.goal_scale == 1.0 and condition.resolution == _stored_resolution(run)
    env = make_env(task, resolution=condition.resolution)
    size = env.model.site_size[env.model.site(GOAL_SITE).id].copy() if task in GOAL_TASKS else None
    try:
        with DemoFile(run.demos) as demos:
            keys = [k for k in demos.keys() if demos.read(k, images=False).task == task]
            if len(keys) < 4:
                raise ValueError(f"{run.demos} holds {len(keys)} {task} demonstrations; expected at least 4")
            for i, key in enumerate(keys):
                demo = demos.read(key, images=False)
                steps = np.arange(0, len(demo.states), stride)
                env.reset(demo.seed)
                if condition.goal_scale != 1.0:
                    draw_goal(env, size, condition.goal_scale)
                images, obs = rendered_states(env, demo.states[steps], condition.resolution)
                features = encode_views(encoder, images, VIEWS)
                observations.append(obs)
                picture = images["agentview"][0] if picture is None else picture
                if as_stored:
                    difference = max(difference or 0, _difference(demos, key, images, stride))
                if task in GOAL_TASKS:
                    for view, count in goal_pixels(env, demo.states[0], condition.resolution).items():
                        pixels[view].append(count)
                rows.append(features.flatten(1))
                episode.append(np.full(len(steps), i))
    finally:
        env.close()
    return TaskFrames(
        torch.cat(rows), np.concatenate(observations), np.concatenate(episode), picture, pixels, difference
    )


def _difference(demos: DemoFile, key: str, images: dict[str, np.ndarray], stride: int) -> int:
    """The largest absolute pixel difference of re-rendered ``images`` from demo ``key``'s stored frames."""
    frames = slice(0, None, stride)
    return max(int(np.abs(images[v].astype(int) - demos.read_images(key, v, frames)).max()) for v in VIEWS)


def _stored_resolution(run: RunDir) -> int:
    with DemoFile(run.demos) as demos:
        first = demos.keys()[0]
        return int(demos.read_images(first, VIEWS[0], slice(0, 1)).shape[1])


# -- the probe ------------------------------------------------------------------------------------
def crossvalidated_predictions(
    x: torch.Tensor,
    targets: Sequence[np.ndarray],
    episode: np.ndarray,
    folds: int,
    components: int,
    seed: int,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
) -> list[np.ndarray]:
    """Out-of-fold ridge predictions of each target from ``x``: outer folds by episode; in each, the principal
    components (shared by the targets), the penalty (inner CV over the remaining episodes) and the weights are
    fitted without the held-out episodes."""
    x = x.float()
    outer = episode_folds(episode, folds, seed)
    predictions = [np.zeros_like(y, dtype=np.float64) for y in targets]
    for k in np.unique(outer):
        held = outer == k
        fit = torch.from_numpy(~held)
        width = min(components, int(fit.sum()) - 1, x.shape[1])
        a, b = principal_scores(x[fit], x[torch.from_numpy(held)], width, seed)
        for y, prediction in zip(targets, predictions):
            prediction[held] = fit_probe(a, y[~held], episode[~held], b, alphas, folds, seed).predict_new
    return predictions


def scored(y: np.ndarray, prediction: np.ndarray, episode: np.ndarray, n_boot: int, seed: int) -> dict[str, Any]:
    """R^2 and RMSE (the unit of ``y``) with 95% intervals over resampled episodes, and the counts."""
    present, index = np.unique(episode, return_inverse=True)
    scores = episode_scores(y, prediction, index, episode_weights(present.size, n_boot, seed))
    return {
        "r2": interval(scores["r2"], len(y), present.size),
        "rmse": interval(scores["rmse"], len(y), present.size),
        "frames": len(y),
        "episodes": int(present.size),
    }


@dataclass
class GoalProbeResult:
    """``scores[condition][task][quantity][representation]`` = :func:`scored` (cm); ``spread`` per task and
    quantity the RMS distance (cm) of the target from its mean (the RMSE of R^2 = 0); ``goal_pixels[condition][view]``
    the mean pixel count of reach's goal in the episodes' first frames (re-rendered conditions);
    ``stored_difference[condition]`` the largest pixel difference from the stored frames (re-rendered as collected)."""

    conditions: list[dict[str, Any]]
    scores: dict[str, dict[str, dict[str, dict[str, Any]]]]
    spread: dict[str, dict[str, float]]
    goal_pixels: dict[str, dict[str, float]]
    stored_difference: dict[str, int]
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def random_floor(frames: int, components: int, seed: int) -> torch.Tensor:
    """Gaussian features independent of every frame, ``(frames, components)``: the probe's R^2 ~ 0 reference."""
    return torch.from_numpy(np.random.default_rng(seed + 1).standard_normal((frames, components)))


def probe_task(frames: TaskFrames, task: str, settings: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
    """The task's target and the end-effector control from raw features and from the random floor."""
    floor = random_floor(len(frames.episode), settings["components"], settings["seed"])
    quantities = dict((TARGETS[task], CONTROL))
    ys = [frames.observations[:, low:high] * 100.0 for low, high in quantities.values()]
    spread = {label: float(np.sqrt(((y - y.mean(axis=0)) ** 2).sum(axis=1).mean())) for label, y in zip(quantities, ys)}
    out: dict[str, Any] = {label: {} for label in quantities}
    for rep, x in (("raw", frames.features), ("random", floor)):
        args = (settings["folds"], settings["components"], settings["seed"])
        predictions = crossvalidated_predictions(x, ys, frames.episode, *args)
        for label, y, prediction in zip(quantities, ys, predictions):
            out[label][rep] = scored(y, prediction, frames.episode, settings["n_boot"], settings["seed"])
    return out, spread


def goal_probe(
    run_dir: str | Path,
    conditions: Sequence[Condition],
    stride: int = 4,
    folds: int = 5,
    components: int = 128,
    seed: int = 0,
    n_boot: int = 2000,
) -> tuple[GoalProbeResult, dict[str, np.ndarray]]:
    """Every condition x task of :data:`TARGETS` the run holds; the result and each condition's first reach
    picture (agentview)."""
    run = RunDir(run_dir)
    if not run.demos.is_file():
        raise ValueError(f"{run.demos} does not exist; collect the run first (eva-lab collect --run {run.root})")
    settings = {
        "stride": positive_int("stride", stride),
        "folds": int_at_least("folds", folds, 2, "at least 2 folds"),
        "components": positive_int("components", components),
        "seed": seed,
        "n_boot": positive_int("n_boot", n_boot),
    }
    with DemoFile(run.demos) as demos:
        tasks = [t for t in TARGETS if any(demos.read(k, images=False).task == t for k in demos.keys())]
    if not tasks:
        raise ValueError(f"{run.demos} holds none of the tasks {sorted(TARGETS)}")
    encoder = vision_encoder(ENCODER)
    scores: dict[str, Any] = {}
    spread: dict[str, Any] = {}
    pictures, pixels, differences = {}, {}, {}
    for condition in conditions:
        scores[condition.name] = {}
        for task in tasks if condition.goal_scale == 1.0 else [t for t in tasks if t in GOAL_TASKS]:
            frames = task_frames(run, task, condition, stride, encoder)
            scores[condition.name][task], spread[task] = probe_task(frames, task, settings)
            if frames.stored_difference is not None:
                differences[condition.name] = max(differences.get(condition.name, 0), frames.stored_difference)
            if frames.picture is not None and task == "reach-v3":
                pictures[condition.name] = frames.picture
                pixels[condition.name] = {view: float(np.mean(c)) for view, c in frames.goal_pixels.items()}
    return GoalProbeResult([asdict(c) for c in conditions], scores, spread, pixels, differences, settings), pictures


# -- the command ----------------------------------------------------------------------------------
def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m probes.goal_probe",
        description="Within-task linear decodability of each task's target (reach: goal; button-press: button) "
        "and of the end-effector from the frozen encoder's raw features, with episode-level cross-validation.",
    )
    parser.add_argument("--run", type=Path, required=True, help="run directory with demos.h5 (MuJoCo states)")
    parser.add_argument("--out", type=Path, required=True, help="folder for goal-probe.json and the two PNGs")
    parser.add_argument(
        "--conditions", nargs="+", default=["128"], help="R (px) or RxS (goal site radius times S, 0 hides it)"
    )
    parser.add_argument("--stride", type=int, default=4, help="probe every STRIDE-th stored state")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--components", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-boot", type=int, default=2000)
    parser.add_argument("--document", type=Path, help="Markdown file whose generated block gets the table")
    parser.add_argument("--block", default="perception", help="name of the document's generated block to fill")
    parser.add_argument("--started", type=float, help="the calling script's start (epoch seconds), for its wall time")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run :func:`goal_probe`, write ``OUT/goal-probe.json``, its figures and (``--document``) the table block."""
    import time

    from eva_lab.provenance import git_commit, hardware
    from probes.common import save_figure
    from probes.goal_probe_table import draw_pictures, draw_scores, settings_text, splice

    args = _arguments(argv)
    start = time.time()
    try:
        conditions = [parse_condition(c) for c in args.conditions]
        if args.document is not None and not args.document.is_file():
            raise ValueError(f"--document {args.document} does not exist; expected the Markdown file to fill")
        result, pictures = goal_probe(
            args.run, conditions, args.stride, args.folds, args.components, args.seed, args.n_boot
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    figures = [save_figure(draw_scores(result.to_dict()), args.out / "goal-probe.png")]
    if pictures:
        figures.append(save_figure(draw_pictures(pictures), args.out / "reach-frames.png"))
    now = time.time()
    provenance = {
        "commit": git_commit(),
        "machine": hardware(),
        "probe_minutes": (now - start) / 60,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(now)),
    }
    if args.started is not None:
        provenance["script_minutes"] = (now - args.started) / 60
    (args.out / "goal-probe.json").write_text(json.dumps({**result.to_dict(), "provenance": provenance}, indent=1))
    if args.document is not None:
        relative = [str(f.resolve().relative_to(args.document.resolve().parent)) for f in figures]
        splice(args.document, settings_text(result.to_dict(), provenance, relative), args.block)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
