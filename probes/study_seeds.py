"""The study's ablation tables across training seeds (docs/architecture.md, "Training seeds as replicates").

``eva-lab study --seeds S`` trains every variant of a table at training seeds 0 ... S-1 (seed 0 is
the study's own checkpoint, ``stage3-no-future``; seed k the same variant with ``seed-k``,
``stage3-no-future+seed-k``, trained on the run's ``stage2`` like every Stage 3 seed of ``eva-lab
replicate --stage 3``) and pairs each seed's rows with the reference row of the same seed.
:func:`seed_cells` names each cell's checkpoint at each seed:

* a variant: the variant with ``seed-k`` (the study trains it);
* the main checkpoint of the table's stage (``stage3`` in the branch and world-model tables,
  ``stage2`` in the representation table): the replicate of the same seed (``stage3-seed-k``,
  ``stage2-seed-k``) where ``eva-lab replicate`` has trained it (finished and current), else seed 0's
  checkpoint stands in and the cell says so;
* a main checkpoint of a lower stage (the branch table's Stage 2 row): the run's own, which every
  Stage 3 seed trains on.

:func:`seed_comparisons` compares every row with the reference across the seeds
(:func:`eva_lab.eval.seeds.compare_seeds`: per-seed paired rows, the pooled difference with its
hierarchical interval, seeds then starts, and the variance decomposition), with the per-seed exact
p-values Holm-adjusted over every per-seed comparison of the table (one family per table, as the
report adjusts a table's seed-0 comparisons). A seed whose two checkpoints are both seed 0's (only
stand-ins) repeats seed 0's comparison and is not counted (it would narrow the interval with no
new training). With one seed nothing here is used and every table is as it was.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from eva_lab.eval.seeds import compare_seeds, holm_over_seeds
from eva_lab.train.variants import Variant, parse_variant
from probes.ablate import Cell, TableSpec

N_BOOT = 10_000
"""Bootstrap resamples of every pooled interval (as ``eva-lab replicate``'s default)."""


@dataclass(frozen=True)
class SeedCell:
    """A cell of a table at training seed ``seed``: its checkpoint at that seed, whether the study trains it (a
    variant's), and why seed 0's checkpoint stands in ('' when it does not)."""

    seed: int
    cell: Cell
    trains: bool = False
    stands_in: str = ""


def table_stage(spec: TableSpec) -> int:
    """The stage a table compares (its highest): 3 for branches, steps and world-model source, 2 for representation."""
    return max(cell.stage for cell in spec.cells)


def seed_cell(cell: Cell, seed: int, stage: int, replicated: Callable[[str], bool], seeds: int) -> SeedCell:
    """``cell`` at training seed ``seed`` in a table of ``stage`` (module docstring); ``replicated(name)``: whether
    replicate checkpoint ``name`` is finished and current; ``seeds`` names the replicate command of a stand-in."""
    if seed == 0 or (not cell.variant and cell.stage < stage):
        return SeedCell(seed, cell, trains=bool(cell.variant))
    if cell.variant:
        name = parse_variant(cell.stage, f"{cell.variant}+seed-{seed}").checkpoint_name
        return SeedCell(seed, replace(cell, checkpoint=name), trains=True)
    name = Variant(stage=cell.stage, seed=seed).checkpoint_name
    if replicated(name):
        return SeedCell(seed, replace(cell, checkpoint=name))
    command = f"eva-lab replicate --stage {cell.stage} --seeds {seeds}"
    return SeedCell(seed, cell, stands_in=f"{cell.checkpoint} (seed 0) stands in for {name}, which `{command}` trains")


def seed_cells(spec: TableSpec, seeds: int, replicated: Callable[[str], bool]) -> tuple[SeedCell, ...]:
    """Every cell of ``spec`` at every seed 0 ... ``seeds`` - 1, seed by seed in the table's row order."""
    stage = table_stage(spec)
    return tuple(seed_cell(cell, seed, stage, replicated, seeds) for seed in range(seeds) for cell in spec.cells)


@dataclass(frozen=True)
class SeedRow:
    """One row of a table at one seed: its cell, its evaluation file and result, its training steps."""

    seeded: SeedCell
    eval_file: Path
    training_steps: int
    success: dict[str, Any]

    def to_dict(self, root: Path) -> dict[str, Any]:
        row = {
            "seed": self.seeded.seed,
            "label": self.seeded.cell.label,
            "checkpoint": self.seeded.cell.checkpoint,
            "eval_file": str(self.eval_file.relative_to(root)),
            "training_steps": self.training_steps,
            "success": self.success,
        }
        return row | ({"stands_in": self.seeded.stands_in} if self.seeded.stands_in else {})


def counted_seeds(rows: Sequence[SeedRow], reference: str, label: str) -> list[int]:
    """The seeds whose pair (reference, ``label``) is not seed 0's pair again: seed 0, and every seed with a
    checkpoint of its own on either side."""
    pairs = {}
    for row in rows:
        pairs.setdefault(row.seeded.seed, {})[row.seeded.cell.label] = row.seeded.cell.checkpoint
    first = (pairs[0][reference], pairs[0][label])
    return [seed for seed, cells in pairs.items() if seed == 0 or (cells[reference], cells[label]) != first]


def seed_comparisons(rows: Sequence[SeedRow], reference: str, n_boot: int = N_BOOT) -> dict[str, Any]:
    """Every row's label against ``reference`` across its counted seeds (``compare_seeds``), Holm over the table."""
    files = {(row.seeded.seed, row.seeded.cell.label): row.eval_file for row in rows}
    labels = list(dict.fromkeys(row.seeded.cell.label for row in rows if row.seeded.cell.label != reference))
    comparisons = {}
    for label in labels:
        seeds = counted_seeds(rows, reference, label)
        pairs = [(files[seed, reference], files[seed, label]) for seed in seeds]
        compared = compare_seeds(pairs, [f"seed {seed}" for seed in seeds], n_boot=n_boot).to_dict()
        comparisons[f"{label} vs {reference}"] = {"a": reference, "b": label, "counted_seeds": seeds, **compared}
    holm_over_seeds(comparisons)
    return comparisons


def seeds_record(rows: Sequence[SeedRow], reference: str, seeds: int, root: Path) -> dict[str, Any]:
    """What a table records across seeds (``table["seeds"]``): the seed count, every per-seed row, the stand-ins
    and the comparisons with the reference (:func:`seed_comparisons`)."""
    comparisons = seed_comparisons(rows, reference)
    return {
        "count": seeds,
        "rows": [row.to_dict(root) for row in rows],
        "stands_in": list(dict.fromkeys(row.seeded.stands_in for row in rows if row.seeded.stands_in)),
        "comparisons": comparisons,
        "family": next(iter(comparisons.values()), {}).get("family", 0),
        "seeds": "every seed on the same starts and flow noise; the pooled difference is the mean of the counted "
        "seeds' differences, its interval a hierarchical bootstrap (seeds, then starts)",
    }
