"""Which findings of one training seed hold across seeds (docs/architecture.md, "Training seeds as replicates").

A run's own report reads each comparison (Stage 3 against Stage 2, a variant against Stage 3) on one
training seed: overall, and per task with the exact McNemar p Holm-adjusted over the tasks.
:func:`seed_findings` restates every one of those readings from the replicates' comparisons
(:func:`eva_lab.eval.seeds.compare_seeds`, as ``probes/replicate.json`` stores them): the run's own
seed (seed 0, the first row) beside the pooled difference over every seed, whose hierarchical
bootstrap p-values are Holm-adjusted over the same family (the overall difference alone; the tasks
together), so the two columns differ only in the seeds they rest on. Each finding gets a verdict:

* ``holds``: distinguishable on the run's seed and across seeds, in the same direction;
* ``does not hold``: distinguishable on the run's seed, not across seeds (or the other way round in sign);
* ``only across seeds``: not distinguishable on one seed, distinguishable across seeds;
* ``neither``: distinguishable on neither.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.interval import ALPHA
from eva_lab.stats.multiplicity import holm

VERDICTS = ("holds", "does not hold", "only across seeds", "neither")


def _side(difference: float, low: float, high: float, p: float, adjusted: float) -> dict[str, Any]:
    return {"difference": difference, "low": low, "high": high, "p": p, "p_holm": adjusted}


def _verdict(one: dict[str, Any], across: dict[str, Any]) -> str:
    found_one, found_across = one["p_holm"] < ALPHA, across["p_holm"] < ALPHA
    same_sign = (one["difference"] > 0) == (across["difference"] > 0)
    if found_one:
        return "holds" if found_across and same_sign else "does not hold"
    return "only across seeds" if found_across else "neither"


def _family(name: str, comparison: dict[str, Any], tasks: list[str | None]) -> list[dict[str, Any]]:
    """The findings of ``comparison`` for ``tasks`` (None: overall), Holm-adjusted together on each side."""
    if not tasks:
        return []
    own, seeds = comparison["seeds"][0], comparison["seeds"]
    one = [own["overall"] if task is None else own["per_task"][task] for task in tasks]
    pooled = [
        {"pooled": comparison["pooled"], "p": comparison["p"]} if task is None else comparison["per_task"][task]
        for task in tasks
    ]
    one_holm, across_holm = holm([o["mcnemar_p"] for o in one]), holm([p["p"] for p in pooled])
    rows = []
    for task, o, p, o_adj, p_adj in zip(tasks, one, pooled, one_holm, across_holm, strict=True):
        differences = [(s["overall"] if task is None else s["per_task"][task])["difference"] for s in seeds]
        row = {
            "comparison": name,
            "a": comparison["a"],
            "b": comparison["b"],
            "task": task,
            "family": len(tasks),
            "one_seed": {"label": own["label"], **_side(o["difference"], o["low"], o["high"], o["mcnemar_p"], o_adj)},
            "across": {
                "seeds": len(seeds),
                **_side(p["pooled"]["mean"], p["pooled"]["low"], p["pooled"]["high"], p["p"], p_adj),
                "same_sign": sum((d > 0) == (o["difference"] > 0) and d != 0 for d in differences),
            },
        }
        row["verdict"] = _verdict(row["one_seed"], row["across"])
        rows.append(row)
    return rows


def seed_findings(comparisons: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Every comparison's overall finding and its per-task findings, on the run's seed and across seeds.

    ``comparisons``: name -> a stored :meth:`~eva_lab.eval.seeds.SeedComparison.to_dict` with ``a`` and ``b``
    (``probes/replicate.json``'s ``comparisons``). ``same_sign`` counts the seeds whose difference has the run's
    seed's sign (none when the run's seed saw no difference).
    """
    rows = []
    for name, comparison in comparisons.items():
        if "per_task" not in comparison or "p" not in comparison:
            raise ValueError(
                f"comparison {name!r} has no pooled per-task differences (written by an older eva-lab); "
                "run `eva-lab replicate` again to recompute them from the stored evaluations"
            )
        rows += _family(name, comparison, [None])
        rows += _family(name, comparison, sorted(comparison["per_task"]))
    return rows
