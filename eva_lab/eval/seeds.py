"""A paired comparison across training seeds (docs/architecture.md, "Training seeds as replicates").

Each training seed (a replicate, :mod:`eva_lab.train.replicate`) gives one pair of evaluations, A and B (e.g.
Stage 2's proposal and Stage 3's refinement of the same replicate), on the same seeded test starts and flow
noise as every other seed. :func:`compare_seeds` returns one row per seed (the paired comparison of
:func:`eva_lab.eval.compare.compare`: counts, both rates, the Newcombe interval and the exact McNemar p) and
the pooled difference B - A: the mean over seeds of the per-seed differences with a hierarchical bootstrap
interval (seeds, then starts; :func:`eva_lab.stats.resampling.hierarchical_bootstrap`) and its p-value
(:func:`~eva_lab.stats.resampling.hierarchical_p`), so the interval holds training noise as well as episode
noise, the same per task, and the variance decomposition of the per-start differences into a training-seed and
an episode share (:func:`eva_lab.stats.resampling.variance_decomposition`).

:func:`holm_over_seeds` adjusts the per-seed exact p-values of several such comparisons as one family
(Holm), as ``eva-lab replicate`` and the study's tables across seeds report them.

Every seed must be evaluated on the same starts: a seed whose starts differ from the first seed's
is a ``ValueError`` (otherwise seeds would differ in their starts as well as their training).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eva_lab.eval.compare import EvalComparison, compare, load_evaluation, paired_outcomes
from eva_lab.stats.interval import Interval
from eva_lab.stats.multiplicity import holm
from eva_lab.stats.resampling import VarianceShare, hierarchical_bootstrap, hierarchical_p, variance_decomposition


@dataclass(frozen=True)
class SeedComparison:
    """A against B for every training seed (``labels``, ``seeds`` in the same order) and pooled over them.

    ``pooled``: the mean per-seed difference B - A with its hierarchical interval, ``p`` its bootstrap p-value;
    ``per_task``: the same per task (its starts only), ``(interval, p)``; ``rate_a`` /
    ``rate_b``: each side's mean success rate over seeds, with the same kind of interval;
    ``variance``: the split of the per-start differences' spread (``None`` with one seed or one start, where no
    split exists).
    """

    labels: tuple[str, ...]
    seeds: tuple[EvalComparison, ...]
    starts: int
    pooled: Interval
    p: float
    per_task: dict[str, tuple[Interval, float]]
    rate_a: Interval
    rate_b: Interval
    variance: VarianceShare | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "starts": self.starts,
            "seeds": [{"label": label, **c.to_dict()} for label, c in zip(self.labels, self.seeds, strict=True)],
            "pooled": self.pooled.to_dict(),
            "p": self.p,
            "per_task": {task: {"pooled": i.to_dict(), "p": p} for task, (i, p) in self.per_task.items()},
            "rate_a": self.rate_a.to_dict(),
            "rate_b": self.rate_b.to_dict(),
            "variance": None if self.variance is None else self.variance.to_dict(),
        }


def _seed_outcomes(a_json: str | Path, b_json: str | Path) -> tuple[list[tuple[str, int]], np.ndarray, np.ndarray]:
    """The shared starts of one seed's pair, in A's order, and both sides' outcomes on them."""
    outcomes_a, outcomes_b, shared = paired_outcomes(load_evaluation(a_json), load_evaluation(b_json), a_json, b_json)
    return shared, np.array([outcomes_a[k] for k in shared]), np.array([outcomes_b[k] for k in shared])


def compare_seeds(
    pairs: Sequence[tuple[str | Path, str | Path]],
    labels: Sequence[str] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
) -> SeedComparison:
    """Per-seed and pooled paired comparison of ``pairs`` = ``[(A file, B file), ...]``, one pair per training seed.

    ``labels`` name the seeds (default ``seed 0``, ``seed 1``, ...); ``n_boot`` resamples drawn with ``seed``.
    """
    if not pairs:
        raise ValueError("compare_seeds needs at least one (A, B) pair of evaluation files, got none")
    names = tuple(labels) if labels is not None else tuple(f"seed {i}" for i in range(len(pairs)))
    if len(names) != len(pairs):
        raise ValueError(f"compare_seeds got {len(names)} labels for {len(pairs)} pairs; expected one per pair")
    outcomes = [_seed_outcomes(a, b) for a, b in pairs]
    first = sorted(outcomes[0][0])
    for (a_json, b_json), (shared, _, _) in zip(pairs, outcomes, strict=True):
        if sorted(shared) != first:
            raise ValueError(
                f"{a_json} and {b_json} share {len(shared)} starts, not the first seed's {len(first)}; "
                "evaluate every seed on the same tasks and seeded starts"
            )
    diffs = [b - a for _, a, b in outcomes]
    bootstrap = {"n_boot": n_boot, "seed": seed}
    tasks = sorted({task for task, _ in first})
    per_task = {}
    for task in tasks:
        own = [d[np.array([t == task for t, _ in shared])] for (shared, _, _), d in zip(outcomes, diffs, strict=True)]
        per_task[task] = (hierarchical_bootstrap(own, **bootstrap), hierarchical_p(own, **bootstrap))
    return SeedComparison(
        labels=names,
        seeds=tuple(compare(a, b) for a, b in pairs),
        starts=len(first),
        pooled=hierarchical_bootstrap(diffs, **bootstrap),
        p=hierarchical_p(diffs, **bootstrap),
        per_task=per_task,
        rate_a=hierarchical_bootstrap([a.astype(float) for _, a, _ in outcomes], **bootstrap),
        rate_b=hierarchical_bootstrap([b.astype(float) for _, _, b in outcomes], **bootstrap),
        variance=variance_decomposition(diffs) if len(diffs) > 1 and len(first) > 1 else None,
    )


def holm_over_seeds(comparisons: dict[str, dict[str, Any]]) -> int:
    """Give every per-seed row of ``comparisons`` (each a :meth:`SeedComparison.to_dict`) its ``p_holm``, the exact
    McNemar p Holm-adjusted over every per-seed row of them all (one family), and each comparison the family's
    size (``family``); returns that size (0 for no comparison)."""
    rows = [row for c in comparisons.values() for row in c["seeds"]]
    if not rows:
        return 0
    for row, adjusted in zip(rows, holm([row["overall"]["mcnemar_p"] for row in rows]), strict=True):
        row["p_holm"] = adjusted
    for c in comparisons.values():
        c["family"] = len(rows)
    return len(rows)
