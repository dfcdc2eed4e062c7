"""Ridge regression with its penalty cross-validated over episodes, and its scores over episodes.

The fit of the linear probes (:mod:`probes.linear`) and of the steering directions
(:mod:`probes.steering`): closed-form ridge on standardised inputs and targets for every alpha at
once, alpha chosen by K-fold cross-validation with folds split by episode, and R^2 / RMSE with
their percentile bootstrap over held-out episodes (every resample as episode counts, so the
scores of several representations share their resamples).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from eva_lab.stats.resampling import cluster_counts, resampled_interval

DEFAULT_ALPHAS: tuple[float, ...] = tuple(float(a) for a in np.logspace(-2, 6, 17))


def check_alphas(alphas: Sequence[float]) -> list[float]:
    """``alphas`` as a non-empty list of positive finite numbers, checked before any work."""
    values = np.asarray(alphas, dtype=np.float64) if not isinstance(alphas, str) else np.array([])
    if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"alphas must be a non-empty sequence of positive finite numbers, got {alphas!r}")
    return [float(a) for a in values]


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
    episodes of ``frames`` frames, :func:`eva_lab.stats.resampling.resampled_interval`); None when row 0 is
    undefined."""
    if not np.isfinite(values[0]):
        return None
    rest = values[1:][np.isfinite(values[1:])]
    return resampled_interval(float(values[0]), rest if rest.size else values[:1], frames, episodes).to_dict()
