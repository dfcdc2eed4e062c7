"""Imagination versus reality on closed-loop decisions, and the anatomy of failed episodes.

The refiner R(c_t, I_f_hat, a^0) (paper Sec. 3.5) learns on the world model's imagination I_f_hat
of the proposal a^0 and is asked, under the ``oracle`` intervention (``eva_lab.futures``), to read
the real consequence instead. This probe looks at both on the decisions the policy actually makes.

:func:`trace_rollouts` drives the one decision loop (``eva_lab.loop``, docs/architecture.md "The
decision loop") over the same seeded starts, flow noise and settings as the run's stored default
evaluation (``eval/<checkpoint>_refined_s<S>_k<K>[_t<T>].json``), with the oracle queried at every
decision (the proposal's whole chunk executed in a branch of the simulator, ``Env.branch``), and
keeps one :class:`DecisionTrace` per decision: the t+H imagination of the proposal, its true
consequence E(o_{t+H}), the current features, the refinement size, the consequence error of the
executed prefix (imagined o_{t+k} against the observed one, as the dashboard measures it) and the
end effector's true displacement over the H steps. It checks that every episode ends as in the
stored evaluation (the oracle's branches must not disturb the episode).

:func:`distributions` compares imagined and true t+H features as distributions (per-channel means
and spreads, per-token norms, a Frechet distance of token-pooled features) and the imagination's
error against copy-current, per decision and split by whether the robot moved (true displacement
> :data:`MOVED_M`). :func:`anatomy` traces failed episodes decision by decision and picks the
worst decisions (largest oracle consequence error), which :func:`draw_worst` shows decoded next to
the observed frames. Every interval is a 95% percentile bootstrap over episodes (decisions of one
episode are resampled together); every result names its seeds.

Layers: the traces (:mod:`probes.anatomy_trace`), the statistics and the failure anatomy (here),
the tables' rows, readings and figures (:mod:`probes.anatomy_table`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from eva_lab.stats.resampling import cluster_bootstrap, cluster_indices, resampled_interval, two_sample_bootstrap
from eva_lab.validate import positive_int
from probes.anatomy_table import anatomy_reading as anatomy_reading  # probes.verify_parts reads these from here
from probes.anatomy_table import anatomy_rows as anatomy_rows
from probes.anatomy_table import distributions_reading as distributions_reading
from probes.anatomy_table import distributions_rows as distributions_rows
from probes.anatomy_table import draw_traces as draw_traces
from probes.anatomy_table import draw_worst as draw_worst
from probes.anatomy_trace import BOOT_SEED, MOVED_M, DecisionTrace, Traces, worst_decisions
from probes.anatomy_trace import trace_rollouts as trace_rollouts

N_BOOT = 2000
"""Bootstrap resamples (over episodes) of every mean's interval."""

N_BOOT_FRECHET = 200
"""Bootstrap resamples of a Frechet distance's interval (each one fits two Gaussians)."""


# -- statistics over episodes --------------------------------------------------------------------
def episode_interval(values: Sequence[float], keys: Sequence[Any], n_boot: int = N_BOOT) -> dict[str, Any]:
    """Mean of per-decision ``values`` and its 95% bootstrap interval over episodes (``keys``: each one's episode;
    :func:`eva_lab.stats.resampling.cluster_bootstrap`)."""
    return cluster_bootstrap(values, keys, n_boot, BOOT_SEED).to_dict()


def _keys(decisions: Sequence[DecisionTrace]) -> list[tuple[str, int]]:
    return [(d.task, d.episode) for d in decisions]


# -- imagination vs reality ----------------------------------------------------------------------
def _channel_summary(im_sum, im_sq, true_sum, true_sq, count) -> tuple[float, float]:
    """Mean |channel mean difference| and mean channel std ratio (imagined / true) from summed moments."""
    im_mean, true_mean = im_sum / count, true_sum / count
    im_std = np.sqrt(np.maximum(im_sq / count - im_mean**2, 0.0))
    true_std = np.sqrt(np.maximum(true_sq / count - true_mean**2, 0.0))
    ratio = im_std / np.maximum(true_std, 1e-12)
    return float(np.abs(im_mean - true_mean).mean()), float(ratio.mean())


def channel_statistics(decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    """Per-channel mean and spread of imagined vs true t+H features over every token of every decision."""
    imagined = torch.stack([d.imagined for d in decisions]).double()
    true = torch.stack([d.true for d in decisions]).double()
    moments = [x.sum(dim=1).numpy() for x in (imagined, imagined**2, true, true**2)]
    count = imagined.shape[1]
    keys = _keys(decisions)

    def summary(index: np.ndarray) -> tuple[float, float]:
        return _channel_summary(*(m[index].sum(axis=0) for m in moments), count * len(index))

    point = summary(np.arange(len(decisions)))
    boot = [summary(i) for i in cluster_indices(keys, N_BOOT_FRECHET, BOOT_SEED)]
    episodes = len(set(keys))
    return {
        "mean_abs_difference": resampled_interval(point[0], [b[0] for b in boot], len(decisions), episodes).to_dict(),
        "std_ratio": resampled_interval(point[1], [b[1] for b in boot], len(decisions), episodes).to_dict(),
        "channels": int(imagined.shape[-1]),
        "tokens_per_decision": int(count),
    }


def frechet(a: torch.Tensor, b: torch.Tensor, keys: Sequence[Any], n_boot: int = N_BOOT_FRECHET) -> dict[str, Any]:
    """Frechet distance of Gaussians fitted to paired rows ``a`` and ``b`` ``(D, d)``, bootstrapped over episodes.

    Resampling repeats decisions, which shrinks the fitted covariances' effective sample and biases
    the distance upward (a percentile interval can miss the point estimate), so the interval is
    the basic (reflected) bootstrap interval [2 F - q_97.5, 2 F - q_2.5], floored at 0.
    """
    from probes.fidelity_metrics import frechet_distance

    if a.shape[0] < 2:  # a Gaussian needs two decisions
        return {"mean": None, "low": None, "high": None, "n": int(a.shape[0]), "clusters": len(set(keys))}
    point = frechet_distance(a, b)
    boot = [frechet_distance(a[i], b[i]) for i in cluster_indices(keys, n_boot, BOOT_SEED)]
    stats = resampled_interval(point, boot, a.shape[0], len(set(keys)), basic=True).to_dict()
    return stats | {"low": max(0.0, stats["low"]), "high": max(0.0, stats["high"])}


def _error_split(decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    """Imagination error, copy-current error and their paired difference on ``decisions``."""
    keys = _keys(decisions)
    imagined = [d.oracle_error for d in decisions]
    copy = [d.copy_error for d in decisions]
    return {
        "decisions": len(decisions),
        "imagined_error": episode_interval(imagined, keys),
        "copy_current_error": episode_interval(copy, keys),
        "imagined_minus_copy": episode_interval(np.subtract(imagined, copy), keys),
    }


def distributions(traces: Traces) -> dict[str, Any]:
    """Imagined vs true t+H features on the traced decisions (module docstring; intervals over episodes)."""
    decisions = traces.decisions
    if not decisions:
        raise ValueError("the traces hold no decision to compare imagined and true futures on")
    keys = _keys(decisions)
    pooled = {name: torch.stack([getattr(d, name).mean(dim=0) for d in decisions]) for name in ("imagined", "true")}
    current = torch.stack([d.current_pooled for d in decisions])
    norms = {name: [getattr(d, f"{name}_norm") for d in decisions] for name in ("imagined", "true", "current")}
    groups = {
        "all": decisions,
        "moved": [d for d in decisions if d.moved],
        "still": [d for d in decisions if not d.moved],
    }
    return {
        "decisions": len(decisions),
        "episodes": len(set(keys)),
        "moved_threshold_m": MOVED_M,
        "channels": channel_statistics(decisions),
        "token_norms": {name: episode_interval(v, keys) for name, v in norms.items()}
        | {"imagined_minus_true": episode_interval(np.subtract(norms["imagined"], norms["true"]), keys)},
        "frechet": {
            "imagined_vs_true": frechet(pooled["true"], pooled["imagined"], keys),
            "current_vs_true": frechet(pooled["true"], current, keys),
        },
        "errors": {name: _error_split(group) if group else {"decisions": 0} for name, group in groups.items()},
        "seeds": traces.settings.get("seeds"),
    }


# -- failure anatomy -----------------------------------------------------------------------------
@dataclass
class AnatomyResult:
    """Failed episodes decision by decision, the worst decisions, and how failures differ (JSON: :meth:`to_dict`).

    ``failed_episodes``: one dict per failed episode (task, episode, seed, decisions, mean refinement,
    mean and max oracle error, and its per-decision scalar ``trace``); ``failed_minus_succeeded``:
    the mean oracle error of failed minus successful episodes' decisions (bootstrap over episodes
    within each group); ``refinement_vs_error``: Spearman's rho between refinement size and oracle
    error over all decisions; ``worst``: the decisions :func:`draw_worst` shows; ``figure``: a note.
    """

    episodes: int
    failed: int
    success_check: dict[str, Any]
    failed_episodes: list[dict[str, Any]]
    failed_minus_succeeded: dict[str, Any] | None
    refinement_vs_error: dict[str, Any] | None
    worst: list[dict[str, Any]]
    figure: str
    settings: dict[str, Any]
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _failed_episode(episode: dict[str, Any], decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    errors = [d.oracle_error for d in decisions]
    return {
        **{k: episode[k] for k in ("task", "episode", "seed", "steps")},
        "decisions": len(decisions),
        "mean_refinement": float(np.mean([d.refinement for d in decisions])),
        "mean_oracle_error": float(np.mean(errors)),
        "max_oracle_error": float(np.max(errors)),
        "trace": [d.scalars() for d in decisions],
    }


def _group_difference(failed: Sequence[DecisionTrace], succeeded: Sequence[DecisionTrace]) -> dict[str, Any] | None:
    """Mean oracle error of ``failed`` minus ``succeeded`` decisions, resampling episodes within each group."""
    if not failed or not succeeded:
        return None
    a, b = np.array([d.oracle_error for d in failed]), np.array([d.oracle_error for d in succeeded])
    stat = two_sample_bootstrap(b, _keys(succeeded), a, _keys(failed), N_BOOT, BOOT_SEED).to_dict()
    return stat | {"failed_decisions": len(a), "succeeded_decisions": len(b)}


def _rank_correlation(decisions: Sequence[DecisionTrace]) -> dict[str, Any] | None:
    """Spearman's rho between refinement size and oracle error, bootstrapped over episodes."""
    if len(decisions) < 3:
        return None
    x, y = np.array([d.refinement for d in decisions]), np.array([d.oracle_error for d in decisions])
    keys = _keys(decisions)
    from probes.consequence import spearman

    boot = [spearman(x[i], y[i]) for i in cluster_indices(keys, N_BOOT_FRECHET, BOOT_SEED)]
    boot = [b for b in boot if np.isfinite(b)] or [float("nan")]
    return resampled_interval(spearman(x, y), boot, len(x), len(set(keys))).to_dict()


def anatomy(traces: Traces, worst: int = 6) -> AnatomyResult:
    """The failure anatomy of ``traces``: failed episodes' traces, the ``worst`` decisions, failed vs successful."""
    positive_int("worst", worst)
    failed_keys = {(e["task"], e["episode"]) for e in traces.episodes if not e["success"]}
    failed = [d for d in traces.decisions if (d.task, d.episode) in failed_keys]
    succeeded = [d for d in traces.decisions if (d.task, d.episode) not in failed_keys]
    rows = [
        _failed_episode(e, [d for d in failed if (d.task, d.episode) == (e["task"], e["episode"])])
        for e in traces.episodes
        if (e["task"], e["episode"]) in failed_keys and e["decisions"]
    ]
    picked = worst_decisions(traces, worst)
    if not picked:
        note = "no failed episode, so no worst decision to show"
    elif traces.decoder:
        note = f"the {len(picked)} decisions of failed episodes with the largest oracle error, decoded"
    else:
        note = "skipped: the run has no diagnostic decoder (`eva-lab decoder train --run RUN`)"
    return AnatomyResult(
        episodes=len(traces.episodes),
        failed=len(failed_keys),
        success_check=traces.success_check,
        failed_episodes=rows,
        failed_minus_succeeded=_group_difference(failed, succeeded),
        refinement_vs_error=_rank_correlation(traces.decisions),
        worst=[{"task": d.task, "episode": d.episode, "seed": d.seed} | d.scalars() for d in picked],
        figure=note,
        settings=traces.settings,
        wall_s=traces.wall_s,
    )
