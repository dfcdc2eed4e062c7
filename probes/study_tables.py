"""The study's tables from its finished units (paper Sec. 4.3 and App. A; :mod:`probes.study`).

Every cell's evaluation is on disk once its unit finished (an up-to-date result is reused, never
rerun), so a table is assembled from the evaluations and, for a timed table, the timings recorded in
``probes/study.json``, through :func:`probes.ablate.build_table`. A study of several training seeds adds to every table
its rows at every seed and the comparisons with the reference pooled over the seeds
(``table["seeds"]``, :func:`probes.study_seeds.seeds_record`); a study of one seed writes the table
as it always was.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from probes.ablate import CellResult, build_table, checkpoint_sidecar, evaluate_cell, table_specs
from probes.study_plan import StudyPlan, euler_steps, unit_id
from probes.study_seeds import SeedRow, seeds_record


def assemble_table(plan: StudyPlan, name: str, results: Mapping[str, Any]) -> dict[str, Any]:
    """The table ``name`` from its finished units: every cell's (reused) evaluation and, when timed, its timing."""
    spec, run, settings = table_specs(plan.config)[name], plan.run, plan.scale.settings
    cells = []
    for cell in spec.cells:
        sidecar = checkpoint_sidecar(run, cell.checkpoint)
        timing = results.get(unit_id("timing", cell, euler_steps(cell, plan.config), settings)) if spec.timing else None
        cells.append(CellResult(cell, sidecar, evaluate_cell(run, cell, sidecar, settings), timing))
    table = build_table(run, spec, settings, cells, plan.training.table_settings())
    if plan.settings.seeds > 1:
        table["seeds"] = seeds_record(seed_rows(plan, name), spec.reference, plan.settings.seeds, run.root)
    return table


def seed_rows(plan: StudyPlan, name: str) -> list[SeedRow]:
    """Every cell of table ``name`` at every training seed, from its (reused) evaluation."""
    rows = []
    for seeded in plan.cells[name]:
        sidecar = checkpoint_sidecar(plan.run, seeded.cell.checkpoint)
        evaluation = evaluate_cell(plan.run, seeded.cell, sidecar, plan.scale.settings)
        success = evaluation.data["overall"]["success"]
        rows.append(SeedRow(seeded, evaluation.path, int(sidecar["metadata"]["steps"]), success))
    return rows
