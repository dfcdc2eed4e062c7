"""The linear probes' measurement (:mod:`probes.linear`): every representation against every quantity.

The representations and their labels, the typed result (:class:`LinearResult`), the inputs
(k principal components of each representation, and the random floor), a ridge probe per
representation and quantity (:mod:`probes.ridge`) and its scores on the held-out frames, with
the paired R^2 differences of :data:`COMPARISONS` (:func:`linear_measurement`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from eva_lab.model.world_model import WorldModel
from eva_lab.validate import int_at_least, non_negative_int, path_component, positive_int
from probes.common import evaluation_demos, load_world_models, open_run, provenance
from probes.linear_frames import (
    QUANTITIES,
    FrameSet,
    frame_set,
    principal_scores,
    representation_rows,
    simulator_targets,
    split_episodes,
)
from probes.ridge import DEFAULT_ALPHAS, check_alphas, episode_scores, episode_weights, fit_probe, interval

REPRESENTATIONS: tuple[str, ...] = ("raw", "stage1", "stage2", "random")
LABELS = {"raw": "raw features", "stage1": "Stage 1 c_t", "stage2": "Stage 2 c_t", "random": "random floor"}
COMPARISONS: tuple[tuple[str, str], ...] = (("stage2", "raw"), ("stage1", "raw"), ("stage2", "stage1"))
N_BOOT = 10_000
POOLING = (
    "the N x d tokens of both views flattened, standardised per element on the training frames, reduced to k "
    "principal components fitted on the training frames (seeded randomised SVD): positions live in which patch "
    "responds, which mean pooling would discard; the same k for every representation equalises capacity"
)
FLOOR = (
    "i.i.d. standard Gaussian features of width k per frame (seeded), independent of the frame: a random projection "
    "of the features would keep their information, noise carries none, so it marks R^2 ~ 0"
)


# -- the result ----------------------------------------------------------------------------------
@dataclass
class LinearResult:
    """Per representation x quantity: R^2 and RMSE with 95% intervals, the chosen alpha and the counts.

    ``scores[rep][quantity]`` = ``{"r2": {mean, low, high}, "r2_task": {...}, "rmse": {...}, "alpha", "cv_error",
    "frames", "episodes", "train_frames"}`` (``r2`` None where the held-out values are constant);
    ``differences["stage2 - raw"][quantity]`` the paired bootstrap difference of R^2.
    """

    frames: dict[str, Any]
    representations: dict[str, dict[str, Any]]
    quantities: dict[str, dict[str, Any]]
    scores: dict[str, dict[str, dict[str, Any]]]
    differences: dict[str, dict[str, dict[str, Any]]]
    missing_checkpoints: list[str]
    figure: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def score_quantity(
    y: np.ndarray,
    predictions: dict[str, np.ndarray],
    episode: np.ndarray,
    task: np.ndarray,
    n_boot: int,
    seed: int,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Per representation R^2 and RMSE with intervals, and the paired R^2 differences of :data:`COMPARISONS`.

    ``episode`` is each frame's episode, ``task`` each episode's task index. The held-out episodes
    with frames of this quantity are resampled, the same resamples for every representation (seeded
    by ``seed``), so each difference is paired episode by episode.
    """
    present, index = np.unique(episode, return_inverse=True)
    weights = episode_weights(present.size, n_boot, seed)
    tasks = np.unique(task[present], return_inverse=True)[1]
    raw = {rep: episode_scores(y, p, index, weights, tasks) for rep, p in predictions.items()}
    scores = {rep: {key: interval(values, len(y), present.size) for key, values in s.items()} for rep, s in raw.items()}
    differences = {}
    for a, b in COMPARISONS:
        if a in raw and b in raw:
            diff = interval(raw[a]["r2"] - raw[b]["r2"], len(y), present.size)
            differences[f"{a} - {b}"] = None if diff is None else {**diff, "n": int(present.size)}
    return scores, differences


# -- the measurement -----------------------------------------------------------------------------
@dataclass
class Inputs:
    """The probe's inputs: per representation the k principal-component scores of each split."""

    train: dict[str, np.ndarray]
    new: dict[str, np.ndarray]
    descriptions: dict[str, dict[str, Any]]


def probe_inputs(
    train: FrameSet, new: FrameSet, models: dict[str, WorldModel], components: int, seed: int, progress: bool
) -> Inputs:
    """Raw features and each world model's c_t reduced to k components (module docstring), and the random floor."""
    inputs = Inputs({}, {}, {})
    k = components
    for rep in tqdm(["raw", *models], desc="representations", disable=not progress):
        a = representation_rows(train, models.get(rep))
        b = representation_rows(new, models.get(rep))
        k = min(components, a.shape[0] - 1, a.shape[1])
        inputs.train[rep], inputs.new[rep] = principal_scores(a, b, k, seed)
        inputs.descriptions[rep] = {"label": LABELS[rep], "width": int(a.shape[1]), "components": k}
    rng = np.random.default_rng(seed + 1)
    inputs.train["random"] = rng.standard_normal((len(train.t), k))
    inputs.new["random"] = rng.standard_normal((len(new.t), k))
    inputs.descriptions["random"] = {"label": LABELS["random"], "width": k, "components": k}
    return inputs


def quantity_fit(
    name: str, train: FrameSet, new: FrameSet, inputs: Inputs, settings: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]] | None:
    """One quantity: (its description, scores per representation, R^2 differences, predictions); None when
    fewer than 2 training episodes or no evaluation frame have it."""
    fit_rows = ~np.isnan(train.targets[name]).any(axis=1)
    new_rows = ~np.isnan(new.targets[name]).any(axis=1)
    if np.unique(train.episode[fit_rows]).size < 2 or not new_rows.any():
        return None
    y, y_new = train.targets[name][fit_rows], new.targets[name][new_rows]
    probes = {
        rep: fit_probe(
            x[fit_rows],
            y,
            train.episode[fit_rows],
            inputs.new[rep][new_rows],
            settings["alphas"],
            settings["folds"],
            settings["seed"],
        )
        for rep, x in inputs.train.items()
    }
    predictions = {rep: p.predict_new for rep, p in probes.items()}
    task_index = {task: i for i, task in enumerate(sorted({e.task for e in new.episodes}))}
    task = np.array([task_index[e.task] for e in new.episodes])
    scores, differences = score_quantity(
        y_new, predictions, new.episode[new_rows], task, settings["n_boot"], settings["seed"]
    )
    episodes = int(np.unique(new.episode[new_rows]).size)
    for rep, p in probes.items():
        scores[rep].update(
            alpha=p.alpha,
            cv_error=p.cv_error,
            frames=int(new_rows.sum()),
            episodes=episodes,
            train_frames=int(fit_rows.sum()),
        )
    tasks = sorted({new.episodes[i].task for i in np.unique(new.episode[new_rows])})
    spec = QUANTITIES[name]
    description = {"label": spec["label"], "unit": spec["unit"], "dims": y.shape[1], "tasks": tasks}
    return description, scores, differences, {rep: {"true": y_new, "pred": p} for rep, p in predictions.items()}


def fit_quantities(
    train: FrameSet, new: FrameSet, inputs: Inputs, settings: dict[str, Any], progress: bool
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
    """:func:`quantity_fit` for every quantity: (quantities, scores[rep][q], differences[pair][q], predictions[q])."""
    quantities, scores, differences, predictions = {}, {rep: {} for rep in inputs.train}, {}, {}
    for name in tqdm(QUANTITIES, desc="ridge probes", disable=not progress):
        fitted = quantity_fit(name, train, new, inputs, settings)
        if fitted is None:
            quantities[name] = {"label": QUANTITIES[name]["label"], "unit": QUANTITIES[name]["unit"], "measured": False}
            continue
        quantities[name], per_rep, diffs, predictions[name] = fitted
        quantities[name]["measured"] = True
        for rep in per_rep:
            scores[rep][name] = per_rep[rep]
        for pair, diff in diffs.items():
            differences.setdefault(pair, {})[name] = diff
    return quantities, scores, differences, predictions


def _frames_record(frames: FrameSet, source: str) -> dict[str, Any]:
    return {
        "source": source,
        "episodes": len(frames.episodes),
        "frames": len(frames.t),
        "demo_keys": [e.key for e in frames.episodes],
    }


def linear_measurement(
    run_dir: str | Path,
    stage1: str = "stage1",
    stage2: str = "stage2",
    folds: int = 5,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    components: int = 256,
    seed: int = 0,
    max_train_frames: int | None = None,
    progress: bool = True,
) -> tuple[LinearResult, dict[str, dict[str, dict[str, np.ndarray]]]]:
    """Linear probes from every representation to every simulator quantity (module docstring); prints nothing.

    Returns the result and the held-out predictions ``[quantity][rep] = {"true", "pred"}`` (cm).
    ``folds``: CV folds over training episodes (at most one per episode); ``alphas``: the ridge
    penalties tried; ``components``: k of the PCA; ``seed``: folds, PCA, random floor and bootstrap;
    ``max_train_frames``: fit on at most this many training frames, evenly spaced (all by default).
    """
    settings = {
        "folds": int_at_least("folds", folds, 2, "at least 2 folds"),
        "alphas": check_alphas(alphas),
        "components": positive_int("components", components),
        "seed": non_negative_int("seed", seed),
        "max_train_frames": None if max_train_frames is None else int_at_least("max_train_frames", max_train_frames, 2),
        "n_boot": N_BOOT,
    }
    names = {
        key: path_component(key, name, "a checkpoint name") for key, name in (("stage1", stage1), ("stage2", stage2))
    }
    run, config = open_run(run_dir)
    training, evaluation, source = split_episodes(run, config)
    models, sidecars, missing = load_world_models(run, list(dict.fromkeys(names.values())))
    horizon, resolution = config.action.horizon, config.vision.resolution
    truth = simulator_targets(run.demos, [e.key for e in training], horizon, resolution, progress)
    train = frame_set(training, truth, max_train_frames)
    truth = simulator_targets(evaluation_demos(run), [e.key for e in evaluation], horizon, resolution, progress)
    new = frame_set(evaluation, truth, None)
    world_models = {key: models[name] for key, name in names.items() if name in models}
    inputs = probe_inputs(train, new, world_models, components, seed, progress)
    quantities, scores, differences, predictions = fit_quantities(train, new, inputs, settings, progress)
    settings["folds_used"] = min(folds, len(training))
    frames = {
        "train": _frames_record(train, f"training demonstrations ({run.demos.name})"),
        "eval": _frames_record(new, source),
    }
    result = LinearResult(
        frames=frames,
        representations=inputs.descriptions,
        quantities=quantities,
        scores=scores,
        differences=differences,
        missing_checkpoints=missing,
        figure="linear.png",
        settings={**settings, "pooling": POOLING, "floor": FLOOR, "stage1": stage1, "stage2": stage2},
        provenance=provenance(run, config, sidecars, seed),
    )
    return result, predictions
