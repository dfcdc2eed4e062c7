"""What does c_t know? Linear probes from each representation to simulator truth.

The paper (omega-eva.tex, Sec. 3.2 "World model" and Sec. 4.3's heatmaps) argues that predicting
the future makes the current state c_t "dynamics-aware". The simulator knows, for every stored
frame, where the hand, the gripper's claws, the task objects and the goal are, and where the hand
will be H steps later; this probe asks how much of that a linear read-out recovers from

* ``raw`` -- the frozen encoder's patch features I_t (the run's feature cache),
* ``stage1`` / ``stage2`` -- c_t = ``world_model.encode_current(I_t).c_t`` of the Stage 1 and the
  Stage 2 (co-trained) checkpoints,
* ``random`` -- the floor: i.i.d. standard Gaussian features of the same width k, drawn per frame
  from a seeded generator, independent of the frame. A fixed random projection of the features
  would keep their information (Johnson-Lindenstrauss) and so be no floor; features that carry
  nothing score R^2 ~ 0 (slightly below: the held-out mean is not the training mean).

Pooling (the same for every representation). The N x d tokens of a frame (both views) are
flattened, standardised per element on the training frames and reduced to their first k principal
components (a seeded randomised SVD of the training frames). Positions live in *which* patch
responds, so mean pooling over tokens would discard the spatial layout a linear read-out of a
position needs; the same k for every representation gives every probe the same number of inputs
(the comparison is not one of capacity), and keeps the closed-form ridge and its cross-validation
cheap. The PCA sees no target, so fitting it once on all training frames leaks nothing into the CV.

Targets (:func:`simulator_targets`). Each demonstration's environment is reset to its seed (Meta-
World's goal is set there) and every stored MuJoCo state is restored without rendering
(``Env._restore_state``); Meta-World's 39-d goal-observable ``policy_observation``
(``_get_curr_obs_combined_no_goal`` + previous frame + goal) then holds the hand at [0:3], the
claw distance / 0.1 m (clipped to [0, 1]) at [3], object 1 at [4:7], object 2 at [11:14] and the
goal at [36:39]. Positions are reported in cm; the gripper opening as the claw distance in cm
(obs[3] x 10 cm, so 0 to 10 cm). An object slot that is all zeros over a task's frames (in either split)
is skipped for that task's frames (a quantity no task has is not measured). The end-effector
position H steps later is the hand at the demonstration's state t + H, for frames with t + H < T.

Fit. Ridge regression in closed form (one eigendecomposition of X^T X per fit gives every alpha) on inputs and targets
standardised on the fitting frames; alpha from ``alphas`` by K-fold cross-validation over the
training demonstrations (folds split by episode, seeded), minimising the squared error summed
over the quantity's coordinates; refitted on all training frames and scored on the evaluation
demonstrations (:func:`probes.common.evaluation_episodes`: the held-out set when present).

Scores. R^2 = 1 - SSE / SST pooled over the quantity's coordinates (SST about the held-out mean),
R^2 within task (SST about each task's own held-out mean: the tasks occupy different regions of
the table, so this is what a representation knows beyond which task it shows), and RMSE =
sqrt(mean over frames of the squared Euclidean error), in the quantity's unit; 95%
percentile bootstrap over held-out episodes (the frames of resampled episodes pooled), the same
resamples for every representation, so the differences of R^2 between representations are paired.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.table import Table
from tqdm import tqdm

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.envs import make_env
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.stats import cluster_counts, resampled_interval
from eva_lab.validate import int_at_least, non_negative_int, path_component, positive_int
from probes.common import (
    evaluation_demos,
    evaluation_episodes,
    frames_word,
    load_world_models,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)

REPRESENTATIONS: tuple[str, ...] = ("raw", "stage1", "stage2", "random")
LABELS = {"raw": "raw features", "stage1": "Stage 1 c_t", "stage2": "Stage 2 c_t", "random": "random floor"}
QUANTITIES: dict[str, dict[str, Any]] = {
    "ee": {"label": "end-effector position", "slice": (0, 3), "scale": 100.0, "unit": "cm"},
    "gripper": {"label": "gripper opening (claw distance)", "slice": (3, 4), "scale": 10.0, "unit": "cm"},
    "object1": {"label": "object 1 position", "slice": (4, 7), "scale": 100.0, "unit": "cm"},
    "object2": {"label": "object 2 position", "slice": (11, 14), "scale": 100.0, "unit": "cm"},
    "goal": {"label": "goal position", "slice": (36, 39), "scale": 100.0, "unit": "cm"},
    "ee_future": {"label": "end-effector position H steps later", "slice": (0, 3), "scale": 100.0, "unit": "cm"},
}
"""Each quantity: its slice of ``policy_observation`` (of the state H steps on for ``ee_future``) and its unit."""
OPTIONAL_SLOTS = ("object1", "object2")
DEFAULT_ALPHAS: tuple[float, ...] = tuple(float(a) for a in np.logspace(-2, 6, 17))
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


# -- ridge regression with cross-validated alpha -------------------------------------------------
def _standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales of ``x`` (a constant column gets scale 1, so it standardises to 0)."""
    mean, std = x.mean(axis=0), x.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def ridge_path(x_fit: np.ndarray, y_fit: np.ndarray, x_new: np.ndarray, alphas: Sequence[float]) -> np.ndarray:
    """Ridge predictions ``(A, n_new, C)`` for every alpha, inputs and targets standardised on the fitting frames.

    One eigendecomposition X^T X = V diag(l) V^T of the standardised inputs gives every alpha:
    w(a) = V diag(1 / (l + a)) V^T X^T y (a k x k problem, however many frames).
    """
    xm, xs = _standardise(x_fit)
    ym, ys = _standardise(y_fit)
    x = (x_fit - xm) / xs
    eigenvalues, v = np.linalg.eigh(x.T @ x)
    vty = v.T @ (x.T @ ((y_fit - ym) / ys))
    z = ((x_new - xm) / xs) @ v
    shrink = 1.0 / (np.clip(eigenvalues, 0.0, None)[None, :] + np.asarray(alphas, dtype=np.float64)[:, None])
    return np.einsum("nk,ak,kc->anc", z, shrink, vty, optimize=True) * ys + ym


def episode_folds(groups: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """A fold index per frame: the episodes (``groups``) dealt to ``min(folds, episodes)`` folds in a seeded order."""
    episodes = np.unique(groups)
    if episodes.size < 2:
        raise ValueError(f"cross-validation needs at least 2 training episodes, got {episodes.size}")
    order = np.random.default_rng(seed).permutation(episodes)
    fold_of = {int(e): i % min(folds, episodes.size) for i, e in enumerate(order)}
    return np.array([fold_of[int(g)] for g in groups])


@dataclass(frozen=True)
class RidgeProbe:
    """A ridge probe refitted on all training frames at the cross-validated ``alpha``."""

    alpha: float
    cv_error: list[float]
    predict_new: np.ndarray


def fit_probe(
    x: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    x_new: np.ndarray,
    alphas: Sequence[float],
    folds: int = 5,
    seed: int = 0,
) -> RidgeProbe:
    """Choose alpha by K-fold CV over episodes (squared error summed over coordinates), refit, predict ``x_new``."""
    fold = episode_folds(groups, folds, seed)
    error = np.zeros(len(alphas))
    for k in np.unique(fold):
        held = fold == k
        predictions = ridge_path(x[~held], y[~held], x[held], alphas)
        error += ((predictions - y[held][None]) ** 2).sum(axis=(1, 2))
    error /= len(y)
    best = int(np.argmin(error))
    prediction = ridge_path(x, y, x_new, [alphas[best]])[0]
    return RidgeProbe(float(alphas[best]), [float(e) for e in error], prediction)


# -- scores ---------------------------------------------------------------------------------------
def episode_weights(episodes: int, n_boot: int, seed: int) -> np.ndarray:
    """``(1 + n_boot, E)`` resampling counts of the held-out episodes: row 0 the sample itself, then resamples."""
    return np.vstack([np.ones((1, episodes)), cluster_counts(episodes, n_boot, seed)]).astype(np.float64)


def _total_squares(weights: np.ndarray, count: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """Per row of ``weights``: the squares about the weighted mean, summed over coordinates (0 where no frame)."""
    n = weights @ count
    with np.errstate(invalid="ignore", divide="ignore"):
        sst = (weights @ s2 - np.where(n[:, None] > 0, (weights @ s1) ** 2 / n[:, None], 0.0)).sum(axis=1)
    return sst


def episode_scores(
    y: np.ndarray, prediction: np.ndarray, episode: np.ndarray, weights: np.ndarray, task: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """For each row of ``weights`` (counts per episode): R^2 pooled over coordinates (NaN where SST is 0),
    ``r2_task`` with SST about each task's own mean (``task``: the task index of each episode; what is known
    beyond which task it is), and RMSE (root mean squared Euclidean error)."""
    task = np.zeros(weights.shape[1], dtype=int) if task is None else np.asarray(task)
    y, prediction = y - y.mean(axis=0), prediction - y.mean(axis=0)  # centred: no cancellation in SST
    count = np.bincount(episode, minlength=weights.shape[1]).astype(np.float64)
    sse = weights @ np.bincount(episode, ((prediction - y) ** 2).sum(axis=1), minlength=weights.shape[1])
    s1 = np.stack([np.bincount(episode, c, minlength=weights.shape[1]) for c in y.T], axis=1)
    s2 = np.stack([np.bincount(episode, c * c, minlength=weights.shape[1]) for c in y.T], axis=1)
    sst = _total_squares(weights, count, s1, s2)
    sst_task = sum(_total_squares(weights * (task == g), count, s1, s2) for g in np.unique(task))
    floor = 1e-9 * np.maximum(1.0, weights @ s2.sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "r2": np.where(sst > floor, 1.0 - sse / sst, np.nan),
            "r2_task": np.where(sst_task > floor, 1.0 - sse / sst_task, np.nan),
            "rmse": np.sqrt(sse / (weights @ count)),
        }


def interval(values: np.ndarray, frames: int, episodes: int) -> dict[str, float] | None:
    """Row 0 as the estimate with the percentile interval of the other rows (resamples of the ``episodes``
    episodes of ``frames`` frames, :func:`eva_lab.stats.resampled_interval`); None when row 0 is undefined."""
    if not np.isfinite(values[0]):
        return None
    rest = values[1:][np.isfinite(values[1:])]
    return resampled_interval(float(values[0]), rest if rest.size else values[:1], frames, episodes).to_dict()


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


# -- frames and simulator targets ----------------------------------------------------------------
def simulator_targets(
    demos_path: Path, keys: Sequence[str], horizon: int, resolution: int, progress: bool = False
) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """Per demo key: its task, Meta-World's ``policy_observation`` ``(T, 39)`` at every stored state, and the
    hand ``(T, 3)`` at the state t + H (NaN where t + H >= T). The env is reset to the demo's seed (the goal
    is set there), then each state is restored without rendering (``Env._restore_state``)."""
    envs: dict[str, Any] = {}
    out = {}
    try:
        with DemoFile(demos_path) as demos:
            for key in tqdm(keys, desc="simulator targets", disable=not progress):
                demo = demos.read(key, images=False)
                if demo.states is None or demo.seed is None:
                    raise ValueError(f"demo {key!r} of {demos_path} stores no MuJoCo states or seed; recollect it")
                env = envs.get(demo.task) or envs.setdefault(demo.task, make_env(demo.task, resolution=resolution))
                env.reset(demo.seed)
                observations = []
                for state in demo.states:
                    env._restore_state(state)
                    observations.append(np.array(env.policy_observation, dtype=np.float64))
                obs = np.stack(observations)
                future = np.full((len(obs), 3), np.nan)
                future[: max(0, len(obs) - horizon)] = obs[horizon:, 0:3]
                out[key] = (demo.task, obs, future)
    finally:
        for env in envs.values():
            env.close()
    return out


@dataclass
class FrameSet:
    """The frames of one split: per frame its episode (index into ``episodes``), step and every target.

    ``targets[quantity]`` is ``(F, C)`` in the quantity's unit, NaN rows where it is not defined
    (an object slot a task lacks; no state H steps on).
    """

    episodes: list[Episode]
    episode: np.ndarray
    t: np.ndarray
    targets: dict[str, np.ndarray]


def frame_set(
    episodes: Sequence[Episode], truth: dict[str, tuple[str, np.ndarray, np.ndarray]], limit: int | None
) -> FrameSet:
    """Every frame of ``episodes`` (or ``limit`` of them evenly spaced) with its targets from ``truth``."""
    episode = np.concatenate([np.full(e.length, i) for i, e in enumerate(episodes)])
    t = np.concatenate([np.arange(e.length) for e in episodes])
    if limit is not None and limit < len(t):
        keep = np.unique(np.linspace(0, len(t) - 1, limit).round().astype(int))
        episode, t = episode[keep], t[keep]
    tasks = np.array([episodes[i].task for i in episode])
    obs = np.stack([truth[episodes[i].key][1][s] for i, s in zip(episode, t)])
    future = np.stack([truth[episodes[i].key][2][s] for i, s in zip(episode, t)])
    targets = {}
    for name, spec in QUANTITIES.items():
        low, high = spec["slice"]
        values = (future if name == "ee_future" else obs[:, low:high]) * spec["scale"]
        if name in OPTIONAL_SLOTS:
            empty = [task for task in np.unique(tasks) if not np.any(values[tasks == task])]
            values[np.isin(tasks, empty)] = np.nan
        targets[name] = values
    return FrameSet(list(episodes), episode, t, targets)


def split_episodes(run: RunDir, config: EvaConfig) -> tuple[list[Episode], list[Episode], str]:
    """(training, evaluation) episodes and the evaluation source: the training episodes never include an
    evaluation one (without a held-out set the fallback keys are taken out of the training set)."""
    evaluation, source = evaluation_episodes(run, config)
    held = {e.key for e in evaluation} if evaluation_demos(run) == run.demos else set()
    with DemoFile(run.demos) as demos:
        keys = [k for k in demos.keys() if k not in held]
    if not keys:
        raise ValueError(f"{run.demos} has no training demonstration outside the evaluation set")
    return load_episodes(run.root, config, keys), evaluation, source


# -- representations -----------------------------------------------------------------------------
@torch.inference_mode()
def representation_rows(frames: FrameSet, world_model: WorldModel | None, batch: int = 256) -> torch.Tensor:
    """``(F, N * d)`` float32: each frame's raw features (``world_model`` None) or its c_t, flattened."""
    rows = []
    for i, episode in enumerate(frames.episodes):
        steps = torch.from_numpy(frames.t[frames.episode == i])
        for start in range(0, len(steps), batch):
            features = episode.features[steps[start : start + batch]].float()
            value = features if world_model is None else world_model.encode_current(features).c_t.float()
            rows.append(value.flatten(1))
    return torch.cat(rows)


def principal_scores(train: torch.Tensor, new: torch.Tensor, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Both splits' scores on the first ``k`` principal components of the standardised training rows.

    A randomised SVD (10 extra columns, 2 power iterations) from a generator seeded by ``seed``.
    """
    mean, std = train.mean(dim=0), train.std(dim=0)
    std = torch.where(std > 1e-12, std, torch.ones_like(std))
    z = (train - mean) / std
    generator = torch.Generator().manual_seed(seed)
    q = torch.linalg.qr(z @ torch.randn(z.shape[1], k + 10, generator=generator)).Q
    for _ in range(2):
        q = torch.linalg.qr(z @ (z.T @ q)).Q
    basis = torch.linalg.svd(q.T @ z, full_matrices=False).Vh[:k].T
    return (z @ basis).double().numpy(), (((new - mean) / std) @ basis).double().numpy()


# -- the measurement -----------------------------------------------------------------------------
def check_alphas(alphas: Sequence[float]) -> list[float]:
    """``alphas`` as a non-empty list of positive finite numbers, checked before any work."""
    values = np.asarray(alphas, dtype=np.float64) if not isinstance(alphas, str) else np.array([])
    if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"alphas must be a non-empty sequence of positive finite numbers, got {alphas!r}")
    return [float(a) for a in values]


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


# -- table, reading, figure ----------------------------------------------------------------------
def _cell(stats: dict[str, float] | None, digits: int = 3, sign: bool = False) -> str:
    if stats is None:
        return "n/a"
    fmt = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f"{fmt.format(stats['mean'])} [{fmt.format(stats['low'])}, {fmt.format(stats['high'])}]"


def _reference(data: dict[str, Any]) -> str | None:
    """The c_t the reading is about: Stage 2 when measured, else Stage 1."""
    return next((rep for rep in ("stage2", "stage1") if rep in data["scores"]), None)


def _ordered(keys: Any, order: Sequence[str]) -> list[str]:
    """``keys`` in ``order`` (a stored result's JSON has its keys sorted), unknown ones last."""
    return [k for k in order if k in keys] + sorted(k for k in keys if k not in order)


LINEAR_HEADERS = [
    "quantity",
    "representation",
    "R^2 [95%]",
    "R^2 within task [95%]",
    "RMSE [95%]",
    "R^2 - raw [95%]",
    "alpha",
    "frames / episodes",
]


def linear_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Headers and a row per measured quantity x representation (RMSE in the quantity's unit)."""
    rows = []
    for name in _ordered(data["quantities"], tuple(QUANTITIES)):
        quantity = data["quantities"][name]
        if not quantity["measured"]:
            continue
        for rep in _ordered(data["scores"], REPRESENTATIONS):
            score = data["scores"][rep][name]
            diff = data["differences"].get(f"{rep} - raw", {}).get(name) if rep in ("stage1", "stage2") else None
            rows.append(
                [
                    f"{quantity['label']} ({quantity['unit']})",
                    LABELS[rep],
                    _cell(score["r2"]),
                    _cell(score["r2_task"]),
                    _cell(score["rmse"], 2),
                    _cell(diff, sign=True) if diff is not None else "",
                    f"{score['alpha']:.3g}",
                    f"{score['frames']} / {score['episodes']}",
                ]
            )
    return LINEAR_HEADERS, rows


def _versus(diff: dict[str, Any] | None) -> str:
    if diff is None:
        return "difference undefined"
    if diff["low"] <= 0 <= diff["high"]:
        return f"difference {_cell(diff, sign=True)}: not distinguishable at n = {diff['n']} held-out episodes"
    return f"difference {_cell(diff, sign=True)}, n = {diff['n']} held-out episodes"


def linear_reading(data: dict[str, Any]) -> str:
    """Two sentences from the numbers: the chosen c_t against the raw features on the end-effector position
    H steps later (or the first quantity measured), and the tally over every quantity."""
    measured = [n for n in _ordered(data["quantities"], tuple(QUANTITIES)) if data["quantities"][n]["measured"]]
    if not measured:
        return "No quantity could be measured (no held-out frame or fewer than 2 training episodes has one)."
    scores, ref = data["scores"], _reference(data)
    floor = max((scores["random"][n]["r2"] or {"mean": float("nan")})["mean"] for n in measured)
    if ref is None:
        return (
            f"Only the raw features were measured (missing: {', '.join(data['missing_checkpoints'])}); "
            f"their R^2: {', '.join(n + ' ' + _cell(scores['raw'][n]['r2']) for n in measured)}; "
            f"the random floor is at most {floor:.3f}."
        )
    name = "ee_future" if "ee_future" in measured else measured[0]
    diffs = data["differences"][f"{ref} - raw"]
    first = (
        f"{LABELS[ref]} predicts the {data['quantities'][name]['label']} with R^2 {_cell(scores[ref][name]['r2'])} "
        f"against {_cell(scores['raw'][name]['r2'])} for the raw features ({_versus(diffs.get(name))}; about each "
        f"task's own mean {_cell(scores[ref][name]['r2_task'])} against {_cell(scores['raw'][name]['r2_task'])}); "
        f"the random floor reaches at most R^2 {floor:.3f} over all quantities."
    )
    above = [n for n in measured if diffs.get(n) and diffs[n]["low"] > 0]
    below = [n for n in measured if diffs.get(n) and diffs[n]["high"] < 0]
    tied = [n for n in measured if diffs.get(n) and diffs[n]["low"] <= 0 <= diffs[n]["high"]]
    parts = [f"above the raw features for {', '.join(above) or 'none'}", f"below for {', '.join(below) or 'none'}"]
    if tied:
        n_tied = sorted({diffs[n]["n"] for n in tied})
        parts.append(f"not distinguishable at n = {'/'.join(map(str, n_tied))} for {', '.join(tied)}")
    return first + f" Over the {len(measured)} quantities {LABELS[ref]} is " + "; ".join(parts) + "."


def linear_table(result: LinearResult | dict[str, Any]) -> Table:
    """The rows of :func:`linear_rows` as a rich table with the reading as caption."""
    data = result.to_dict() if isinstance(result, LinearResult) else result
    headers, rows = linear_rows(data)
    frames = data["frames"]["eval"]
    table = Table(
        title=f"linear probes ({frames['frames']} {frames_word(frames['source'])} frames)", caption=linear_reading(data)
    )
    for i, column in enumerate(headers):
        table.add_column(column, justify="left" if i < 2 else "right")
    for row in rows:
        table.add_row(*row)
    return table


FIGURE_QUANTITIES = ("ee", "ee_future", "object1", "gripper")
FIGURE_REPRESENTATIONS = ("raw", "stage2", "random")


def draw_linear(
    data: dict[str, Any],
    predictions: dict[str, dict[str, dict[str, np.ndarray]]],
    quantities: Sequence[str] = FIGURE_QUANTITIES,
    representations: Sequence[str] = FIGURE_REPRESENTATIONS,
) -> Any:
    """Predicted against true held-out values (every coordinate, one colour each) per representation x quantity."""
    from matplotlib.figure import Figure

    names = [q for q in quantities if q in predictions]
    reps = [r for r in representations if r in data["scores"]]
    figure = Figure(figsize=(3.0 * max(1, len(names)), 2.9 * max(1, len(reps))))
    axes = figure.subplots(max(1, len(reps)), max(1, len(names)), squeeze=False)
    for i, rep in enumerate(reps):
        for j, name in enumerate(names):
            ax, pair = axes[i][j], predictions[name][rep]
            for c in range(pair["true"].shape[1]):
                ax.scatter(
                    pair["true"][:, c],
                    pair["pred"][:, c],
                    s=3,
                    alpha=0.4,
                    label="xyz"[c] if pair["true"].shape[1] > 1 else None,
                )
            low, high = float(np.min(pair["true"])), float(np.max(pair["true"]))
            ax.plot([low, high], [low, high], color="black", linewidth=0.8)
            r2 = data["scores"][rep][name]["r2"]
            ax.set_title(f"{LABELS[rep]}: {name}, R^2 {'n/a' if r2 is None else format(r2['mean'], '.2f')}", fontsize=8)
            ax.set_xlabel(f"true ({data['quantities'][name]['unit']})", fontsize=7)
            ax.set_ylabel("predicted", fontsize=7)
            ax.tick_params(labelsize=6)
            if i == 0 and j == 0 and pair["true"].shape[1] > 1:
                ax.legend(fontsize=6, markerscale=3)
    p, frames = data["provenance"], data["frames"]["eval"]
    figure.suptitle(
        f"linear probes on {frames_word(frames['source'])} frames | run {p['run']} | preset {p['config']} | "
        f"{p['vision_encoder']} | {frames['frames']} frames | seed {p['seed']} | commit {short_commit(p['commit'])}",
        fontsize=8,
    )
    figure.tight_layout()
    return figure


def run_probe(
    run_dir: str | Path,
    stage1: str = "stage1",
    stage2: str = "stage2",
    folds: int = 5,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    components: int = 256,
    seed: int = 0,
    max_train_frames: int | None = None,
    progress: bool = True,
) -> tuple[LinearResult, Path]:
    """:func:`linear_measurement`, then ``probes/linear.png`` (:func:`draw_linear`) and ``probes/linear.json``."""
    result, predictions = linear_measurement(
        run_dir, stage1, stage2, folds, alphas, components, seed, max_train_frames, progress
    )
    run = RunDir(run_dir)
    save_figure(draw_linear(result.to_dict(), predictions), run.probe_figure("linear"))
    return result, write_result(run, "linear", result)


def command(
    run: Path,
    stage1: str = "stage1",
    stage2: str = "stage2",
    folds: int = 5,
    components: int = 256,
    max_train_frames: int | None = None,
    seed: int = 0,
) -> int:
    """Linear probes: what raw features, Stage 1 and Stage 2 c_t (and a random floor) know of the simulator.

    Ridge regression (alpha by K-fold CV over training demonstrations) from k principal components
    of each representation to the end-effector, gripper opening, objects, goal and the end-effector
    H steps later, scored on the held-out demonstrations (R^2 and RMSE in cm, bootstrap intervals
    over episodes). Writes probes/linear.json and probes/linear.png.

    Args:
        run: The run directory (runs/NAME).
        stage1: Checkpoint of the Stage 1 world model.
        stage2: Checkpoint of the Stage 2 co-trained world model.
        folds: Cross-validation folds over training demonstrations (>= 2).
        components: Principal components k kept of every representation (>= 1).
        max_train_frames: Fit on at most this many training frames, evenly spaced (default: all).
        seed: Seed of the folds, the PCA, the random floor and the bootstrap (>= 0).
    """
    from rich.console import Console

    result, path = run_probe(
        run,
        stage1=stage1,
        stage2=stage2,
        folds=folds,
        components=components,
        seed=seed,
        max_train_frames=max_train_frames,
    )
    console = Console()
    console.print(linear_table(result))
    console.print(f"probe linear: wrote {path} and {path.with_name(result.figure)}")
    return 0
