"""``eva-lab plan``: how many test starts and training seeds a target difference needs (docs/architecture.md,
"Training seeds as replicates").

The headline comparison (Stage 3 refined against Stage 2 proposal, paired) is planned from what the
run measured:

* the **discordance** d (discordant pairs per start): from ``probes/replicate.json`` (pooled over the
  seeds of its Stage 3 vs Stage 2 comparison) when present, else from the demo's paired evaluation
  (``eval/stage3_refined_*.json`` and its proposal twin, :func:`probes.study.demo_evaluations`);
* the **seed variance** s^2 (the between-seed variance of the true difference): from the variance
  decomposition of ``probes/replicate.json``; without replicates it is unknown, and the plan says so
  and which command measures it.

With one seed (or s^2 = 0) the starts are exactly :func:`eva_lab.stats.power.required_starts` (the exact
McNemar test's power). With S seeds pooled, the seed term takes z^2 s^2 / S of the budget mde^2
(z = z_{1-alpha/2} + z_power, the normal approximation of the pooled mean), so the starts of all
seeds together are ``required_starts`` of the rest, sqrt(mde^2 - z^2 s^2 / S), shared over the S
seeds; no number of starts suffices below S_min = the fewest seeds with z^2 s^2 / S < mde^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any

from eva_lab.eval.compare import paired_outcomes
from eva_lab.eval.evaluate import EvalRequest, check_request
from eva_lab.stats.interval import ALPHA
from eva_lab.stats.power import required_starts
from eva_lab.validate import finite_number, int_in_range
from probes.ablate import checkpoint_sidecar
from probes.common import open_run

POWER = 0.8
"""The power every plan is for."""

HEADLINE = "Stage 3 vs Stage 2 (no refiner)"
"""The comparison of ``probes/replicate.json`` a plan reads."""


@dataclass(frozen=True)
class SeedOption:
    """S seeds with ``starts_per_seed`` paired starts each (``per_task`` of them per task) detect the target."""

    seeds: int
    starts_per_seed: int
    per_task: int

    @property
    def episodes(self) -> int:
        """Evaluated episodes per compared model: seeds x starts."""
        return self.seeds * self.starts_per_seed


@dataclass(frozen=True)
class PlanResult:
    """The plan: the measured inputs, their sources, and the seed options (``seed_variance`` None: unknown)."""

    mde: float
    discordance: float
    discordance_source: str
    seed_variance: float | None
    seed_source: str
    tasks: int
    options: tuple[SeedOption, ...]


def _z() -> float:
    return NormalDist().inv_cdf(1.0 - ALPHA / 2.0) + NormalDist().inv_cdf(POWER)


def _from_replicates(run: Any) -> tuple[float, float, int, str] | None:
    """Discordance, seed variance and tasks of ``probes/replicate.json``'s headline comparison (None: absent)."""
    from reports.inputs import load_probe

    data = load_probe(run, "replicate")
    if data is None or HEADLINE not in data["comparisons"]:
        return None
    comparison = data["comparisons"][HEADLINE]
    rows = [row["overall"] for row in comparison["seeds"]]
    discordance = sum(r["only_a"] + r["only_b"] for r in rows) / sum(r["n"] for r in rows)
    variance = comparison["variance"]
    tasks = len(comparison["seeds"][0]["per_task"])
    seeds = f"{len(rows)} training seeds"
    return discordance, (None if variance is None else variance["seed_variance"]), tasks, seeds


def _from_demo(run: Any) -> tuple[float, int, str]:
    """Discordance and tasks of the demo's paired evaluation; ``ValueError`` saying what to run without one."""
    from probes.study import demo_evaluations

    tasks = check_request(run, EvalRequest(episodes_per_task=1, execute=1))
    found = demo_evaluations(run, checkpoint_sidecar(run, "stage3"), tasks)
    if "proposal" not in found:
        raise ValueError(
            f"run {run.root} has no paired evaluation of stage3 (refined and proposal on the same starts) to measure "
            f"the discordance from; run `eva-lab demo` (or `eva-lab replicate --run {run.root}`) first"
        )
    a, b, shared = paired_outcomes(found["proposal"], found["refined"])
    discordant = sum(a[k] != b[k] for k in shared)
    return discordant / len(shared), len(tasks), f"the demo's evaluation ({len(shared)} starts)"


def _option(mde: float, discordance: float, seed_variance: float, seeds: int, tasks: int) -> SeedOption | None:
    """The starts ``seeds`` seeds need, or None when the seed term alone exceeds the budget."""
    rest = mde * mde - _z() ** 2 * seed_variance / seeds
    if rest <= 0:
        return None
    total = required_starts(math.sqrt(rest), discordance, alpha=ALPHA, power=POWER)
    per_seed = math.ceil(total / seeds)
    per_task = math.ceil(per_seed / tasks)
    return SeedOption(seeds, per_task * tasks, per_task)


def plan_comparison(run_dir: str | Path, mde: float = 0.05, max_seeds: int = 5) -> PlanResult:
    """The starts and seeds detecting a difference of ``mde`` with 80% power at level 0.05 (module docstring)."""
    finite_number("mde", mde, low=0.0, strict=True)
    int_in_range("max_seeds", max_seeds, 1, 1000, "seeds listed")
    run, _ = open_run(run_dir)
    replicated = _from_replicates(run)
    if replicated is not None:
        discordance, seed_variance, tasks, source = replicated
        seed_source = f"variance decomposition over {source}" if seed_variance is not None else ""
    else:
        (discordance, tasks, source), seed_variance, seed_source = _from_demo(run), None, ""
    if discordance <= 0:
        raise ValueError(
            f"no start where Stage 2 and Stage 3 differ was measured ({source}), so the discordance the plan needs "
            f"is unknown; evaluate more starts (`eva-lab replicate --run {run.root} --episodes-per-task N`)"
        )
    if mde > discordance:
        raise ValueError(
            f"mde {mde} is not a difference the measured discordance {discordance:.3f} ({source}) allows: a paired "
            "difference cannot exceed the share of discordant starts; expected 0 < mde <= the discordance"
        )
    variance = 0.0 if seed_variance is None else seed_variance
    options = tuple(o for s in range(1, max_seeds + 1) if (o := _option(mde, discordance, variance, s, tasks)))
    if seed_variance is None:
        options = options[:1]
        seed_source = f"unknown: one seed's episodes only; measure it with `eva-lab replicate --run {run.root}`"
    return PlanResult(mde, discordance, source, seed_variance, seed_source, tasks, options)


def plan(run: Path, mde: float = 0.05, max_seeds: int = 5) -> int:
    """How many test starts and training seeds detect a Stage 3 - Stage 2 difference of MDE (80% power, p < 0.05).

    Reads the discordance and the seed variance the run measured (probes/replicate.json, else the demo's
    evaluation); without replicates it says that the seed variance is unknown and how to measure it.

    Args:
        run: The run directory (runs/NAME), after `eva-lab demo`.
        mde: The smallest difference in success rate to detect (e.g. 0.05 = 5 points).
        max_seeds: The most training seeds listed (1 .. 1000).
    """
    from rich.console import Console
    from rich.table import Table

    result = plan_comparison(run, mde, max_seeds)
    console = Console()
    table = Table(title=f"detecting {100 * mde:.1f} points (80% power, exact test at 0.05)")
    for column in ("seeds", "starts per seed", "per task", "episodes per model"):
        table.add_column(column, justify="right")
    for option in result.options:
        table.add_row(str(option.seeds), str(option.starts_per_seed), str(option.per_task), str(option.episodes))
    console.print(table)
    variance = result.seed_source
    if result.seed_variance is not None:
        variance = f"{result.seed_variance:.5f} ({result.seed_source})"
    console.print(f"plan: discordance {result.discordance:.3f} ({result.discordance_source}); seed variance {variance}")
    return 0
