"""``eva-lab study``: every ablation table of the paper, trained and evaluated end to end on one run.

The four tables of :mod:`probes.ablate` (paper Sec. 4.3 and App. A: representation, input
branches, proposal denoising steps with their decision time, world-model source and
proposal-budget mismatch) become one plan of units of work (:func:`plan_study`), each a step
that :mod:`probes.ablate` implements once:

* ``train``  -- one variant checkpoint (:func:`probes.ablate.ensure_trained`), for the main
  checkpoint's steps of its stage times ``training_fraction``;
* ``eval``   -- one cell's evaluation (:func:`probes.ablate.evaluate_cell`) on the seeded test
  starts, with the demo's episodes per task, K, time limit and workers, so every cell pairs start
  by start (and flow noise by flow noise) with the demo's own evaluation, which is reused;
* ``timing`` -- the decision time of a row of the steps table (:func:`probes.ablate.decision_timing`),
  measured in this study, on this machine.

:func:`run_study` executes the plan table by table through the study engine (:mod:`probes.engine`;
in this process in plan order, or on Ray with ``--ray``): a unit already done on disk is
skipped (a finished checkpoint with the planned steps, an up-to-date evaluation, a timing of the
same checkpoint save on the same hardware recorded in ``probes/study.json``); an interrupted one
resumes (training from its saved state, an evaluation from its partial file). After every unit
``probes/study.json`` is rewritten atomically (settings, plan, per-unit wall seconds, skipped
units, training steps per variant against the main checkpoints, provenance), so a kill loses at
most the units in progress; after every table ``probes/ablate.json`` (:func:`probes.ablate.write_tables`);
at the end the report (``reports.build.write_report``).

Budget. The study is meant to fit 75 minutes on a 2-core CPU after ``make demo``. Each unit's cost is
estimated from the run itself (:class:`Costs`: seconds per training step from the main
checkpoints' train logs, seconds per episode from the demo's evaluation files, seconds per
decision from their latencies). By default every variant trains as long as the main checkpoint
of its stage (on the demo run the whole study fits the budget that way; the README has the
measured time). With ``budget_minutes`` and no ``training_fraction`` the study takes the largest
fraction (in steps of 0.01) whose estimate for the whole study fits the budget, so every variant
is shortened by the same factor and no row is dropped. Estimates come from the run's own logs, so
a run trained on a busy machine overestimates: the chosen fraction is a plan, not a measurement.
``study.json`` and every table's settings in ``ablate.json`` record the fraction, the steps
against the main checkpoint's and whether training was shortened. A resumed study with the same
settings keeps the fraction recorded in ``study.json`` (its own evaluations would otherwise change
the estimate).

Training seeds. With ``seeds`` S > 1 every variant is also trained at seeds 1 ... S-1 (``seed-k``, the
same steps as seed 0's) and every table gains its rows at every seed and, per row, the difference to
the reference row of the same seed pooled over the seeds with a hierarchical interval, Holm-adjusted
per-seed p-values over the table and a variance decomposition (:mod:`probes.study_seeds`). A main
checkpoint of seed k is the replicate ``eva-lab replicate`` trained (``stage3-seed-k``,
``stage2-seed-k``); without one, seed 0's stands in and the table says so. The extra units are
units of the plan like any other: they count in the budget and the outline, and resume after a kill.
One seed (the default) plans, trains and writes exactly what a study without seeds did.

Robustness and diagnostics. After the tables the study runs the probes of ``probes`` (``probes``
setting; default all of :data:`PROBES`): :mod:`probes.robustness` (paper Sec. 4.2's perturbation
table, Stage 2 vs Stage 3 per category, on the same scale as the tables; it reuses every evaluation
it finds, so a rerun costs seconds), :mod:`probes.verify` (the Verify step's interventions on the
same scale; it resumes part by part), and :mod:`probes.drift`, :mod:`probes.dream`,
:mod:`probes.linear` and :mod:`probes.exposure` (each skipped when its result was made from the very
checkpoint saves on disk). Each probe's wall time is recorded in ``study.json`` (``probes``).

Causal probes. After the tables' units the study runs activation patching, steering, the sanity check
and gradient attribution (:mod:`probes.study_causal`), each a unit of the plan of kind ``causal``, with
settings sized so the four fit 10 minutes on the demo run and an estimate from the run's own rates:
skipped when their result of the same settings was made from the checkpoint saves on disk, redone
when killed in flight, counted in the budget; ``causal=False`` (``--no-causal``) leaves them out. So
``make demo && make study`` leaves no section of the report missing.

This module also holds the ``eva-lab study`` command (:func:`study`, a thin wrapper that prints a
summary per table), and is the one place in ``probes`` that calls up into ``reports``.

The plan (settings, scale, costs, units, training budget) is :mod:`probes.study_plan` (with
:mod:`probes.study_scale`), the tables' data from finished units :mod:`probes.study_tables`; this module
executes the plan and holds the command. Its public names stay importable from here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.run import RunDir
from probes import engine
from probes.ablate import TABLES, checkpoint_sidecar, decision_timing, ensure_trained, evaluate_cell, write_tables
from probes.common import provenance
from probes.engine import clock
from probes.study_causal import CausalUnit, made_from_these_checkpoints, run_causal
from probes.study_plan import (
    KINDS,
    PROBES,
    STUDY,
    TIMING_WARMUP,
    StudyPlan,
    StudySettings,
    Unit,
    plan_study,
    stored_study,
    training_done,
)
from probes.study_scale import Costs, Scale, demo_evaluations, measure_costs, resolve_scale, seconds_per_step
from probes.study_tables import assemble_table

__all__ = [
    "ALONE",
    "PROBES",
    "SKIPPED_WHEN_CURRENT",
    "Costs",
    "Scale",
    "StudyPlan",
    "StudyResult",
    "StudySettings",
    "Unit",
    "demo_evaluations",
    "measure_costs",
    "plan_study",
    "resolve_scale",
    "run_study",
    "run_unit",
    "seconds_per_step",
    "stored_study",
    "study",
    "training_done",
]

ALONE = ("timing",)
"""Kinds that run with no other unit in flight on Ray (a decision time measured on a busy machine is not one)."""

DEFAULTS = StudySettings()
"""The settings of a study given none."""

SKIPPED_WHEN_CURRENT = ("drift", "dream", "linear", "exposure")
"""Probes skipped when their result was made from the very checkpoint saves on disk (the others resume)."""


# -- execution --------------------------------------------------------------------------------------
def run_unit(plan: StudyPlan, unit: Unit | CausalUnit) -> dict[str, Any] | None:
    """Do one unit through the ablation library (a causal probe: through its own); a timing returns its
    measurement, a causal probe where it wrote, the others nothing."""
    if isinstance(unit, CausalUnit):
        return run_causal(plan.run, unit)
    run, cell = plan.run, unit.cell
    if unit.kind == "train":
        ensure_trained(run, cell, unit.steps)
    elif unit.kind == "eval":
        evaluate_cell(run, cell, checkpoint_sidecar(run, cell.checkpoint), plan.scale.settings)
    else:
        return decision_timing(run, cell, repeats=plan.settings.timing_repeats, warmup=TIMING_WARMUP)
    return None


class StudyLog(engine.StudyLog):
    """``probes/study.json`` while the study runs: the plan and each unit's status and seconds, rewritten atomically."""

    def __init__(self, plan: StudyPlan, before: dict[str, Any]):
        super().__init__(plan.run, STUDY)
        self.plan = plan
        self.tables: list[str] = []
        self.probes: dict[str, dict[str, Any]] = {}
        self.report: Path | None = None
        for unit in plan.units:
            earlier = before.get(unit.id, {}) if unit.done else {}
            record = {"status": "skipped" if unit.done else "pending", "wall_s": 0.0, "estimate_s": unit.estimate_s}
            record["work_s"] = earlier.get("work_s")  # seconds of the call that did it (None: before any study)
            if "result" in earlier:
                record["result"] = earlier["result"]
            self.units[unit.id] = record

    def result(self, unit_id: str) -> dict[str, Any] | None:
        return self.units[unit_id].get("result")

    def wall_s(self) -> dict[str, Any]:
        known = [r["work_s"] for r in self.units.values() if r["work_s"] is not None]
        return {
            "total": time.perf_counter() - self.started,
            "units": sum(r["wall_s"] for r in self.units.values()),
            "work": sum(known),
            "work_units_unknown": len(self.units) - len(known),
        }

    def content(self, complete: bool) -> dict[str, Any]:
        plan = self.plan
        return {
            **plan.to_dict(),
            "units": self.units,
            "skipped": [unit.id for unit in plan.units if unit.done],
            "wall_s": self.wall_s(),
            "tables_written": self.tables,
            "probes": self.probes,
            "complete": complete,
            "report": str(self.report) if self.report else None,
            "provenance": {
                **provenance(plan.run, plan.config, plan.sidecars, plan.config.train.seed),
                "machine": engine.machine(),
            },
        }


@dataclass(frozen=True)
class StudyResult:
    """A finished study: its plan, the tables it wrote, each unit's record, its wall time and where it wrote."""

    plan: StudyPlan
    tables: dict[str, Any]
    units: dict[str, dict[str, Any]]
    probes: dict[str, dict[str, Any]]
    wall_s: float
    ablate: Path
    study: Path
    report: Path

    @property
    def ran(self) -> list[str]:
        return [uid for uid, record in self.units.items() if record["status"] == "ran"]

    @property
    def skipped(self) -> list[str]:
        return [uid for uid, record in self.units.items() if record["status"] == "skipped"]


def run_robustness_probe(plan: StudyPlan, name: str) -> dict[str, Any]:
    """Run probe ``name`` (one of :data:`PROBES`) through its library on the study's scale; its record."""
    if name in SKIPPED_WHEN_CURRENT and made_from_these_checkpoints(plan.run, name):
        return {"status": "skipped", "wall_s": 0.0, "result": str(plan.run.probe_result(name))}
    started = time.perf_counter()
    s = plan.scale.settings
    scale = dict(episodes_per_task=s.episodes_per_task, execute=s.execute, max_steps=s.max_steps)
    if name == "robustness":
        from probes.robustness import RobustnessSettings
        from probes.robustness import run_probe as robustness

        _, path = robustness(plan.run.root, RobustnessSettings(**scale, workers=s.workers, device=s.device))
    elif name == "verify":
        from probes.verify import VerifySettings
        from probes.verify import run_probe as verify

        _, path = verify(plan.run.root, VerifySettings(**scale, workers=s.workers, device=s.device))
    else:
        from probes import dream, drift, exposure, linear

        modules = {"drift": drift, "dream": dream, "linear": linear, "exposure": exposure}
        _, path = modules[name].run_probe(plan.run.root)
    return {"status": "ran", "wall_s": time.perf_counter() - started, "result": str(path)}


def _write_report(run: RunDir) -> Path:
    """Rebuild the report. The one import from ``reports`` (above ``probes``): the study ends the pipeline."""
    from reports.build import write_report

    return write_report(run.root).markdown


def run_study(
    run_dir: str | Path,
    settings: StudySettings = DEFAULTS,
    progress: bool = True,
    runner: engine.Executor | None = None,
) -> StudyResult:
    """Plan the study, execute every pending unit table by table, write each table and finally the report.

    ``probes/study.json`` is rewritten after every unit and ``probes/ablate.json`` after every
    table, so a kill loses at most the units in flight. ``progress`` shows a bar with an ETA on stderr;
    ``runner`` runs the units (:mod:`probes.engine`; default in-process, in plan order).
    """
    plan = plan_study(run_dir, settings)
    run, log = plan.run, StudyLog(plan, stored_study(plan.run).get("units", {}))
    study_path = log.write()
    tables: dict[str, Any] = {}
    ablate_settings = {**plan.scale.settings.to_dict(), **plan.training.table_settings()}
    note = f" (training x{plan.training.fraction:g})"
    with engine.Progress(plan.pending, (*KINDS, "causal"), progress, note=note) as bar:
        for table in plan.settings.tables:
            pending = [unit for unit in plan.of_table(table) if not unit.done]
            engine.execute(pending, lambda unit, restart: run_unit(plan, unit), log, bar, runner)
            tables[table] = assemble_table(plan, table, log.results())
            _, ablate_path = write_tables(run, plan.config, {table: tables[table]}, ablate_settings)
            log.tables.append(table)
            log.write()
        causal = [unit for unit in plan.causal if not unit.done]
        engine.execute(causal, lambda unit, restart: run_unit(plan, unit), log, bar, runner)
    for name in plan.settings.probes:
        log.probes[name] = run_robustness_probe(plan, name)
        log.write()
    log.report = _write_report(run)
    log.write(complete=True)
    return StudyResult(plan, tables, log.units, log.probes, log.wall_s()["total"], ablate_path, study_path, log.report)


# -- the command ------------------------------------------------------------------------------------
def _summary_table(name: str, table: dict[str, Any]) -> Any:
    """One table's rows: success [95% CI], paired difference vs the reference with McNemar p, decision ms."""
    from rich.table import Table

    timed = any("timing" in row for row in table["rows"])
    out = Table(title=f"{name}: {table['title']}")
    columns = ["variant", "S", "trained steps", "success [95% CI]", "vs reference (points, McNemar p)"]
    for column in columns + (["decision (ms)"] if timed else []):
        out.add_column(column, justify="left" if column == "variant" else "right")
    for row in table["rows"]:
        o = row["success"]["overall"]
        paired = row.get("vs_reference", {}).get("overall")
        versus = "reference" if paired is None else f"{100 * paired['difference']:+.1f} (p={paired['mcnemar_p']:.2g})"
        cells = [row["label"], str(row["steps"]), str(row["training_steps"])]
        cells += [f"{o['rate']:.1%} [{o['low']:.0%}, {o['high']:.0%}] n={o['n']}", versus]
        if timed:
            cells.append(f"{row['timing']['median_ms']['total']:.1f}")
        out.add_row(*cells)
    return out


def _seeds_table(name: str, seeds: dict[str, Any]) -> Any:
    """A table's comparisons across seeds: counted seeds, pooled difference [hierarchical 95% CI], seed share."""
    from rich.table import Table

    out = Table(title=f"{name} across {seeds['count']} training seeds (hierarchical bootstrap: seeds, then starts)")
    for column in ("comparison", "seeds", "B - A [95% CI]", "seed share", "per-seed Holm p"):
        out.add_column(column, justify="left" if column == "comparison" else "right")
    for comparison, c in seeds["comparisons"].items():
        pooled = c["pooled"]
        share = "-" if c["variance"] is None else f"{c['variance']['seed_share']:.0%}"
        out.add_row(
            comparison,
            str(len(c["counted_seeds"])),
            f"{100 * pooled['mean']:+.1f} [{100 * pooled['low']:+.1f}, {100 * pooled['high']:+.1f}]",
            share,
            ", ".join(f"{row['p_holm']:.2g}" for row in c["seeds"]),
        )
    return out


def study(
    run: Path,
    tables: tuple[str, ...] = TABLES,
    episodes_per_task: int | None = None,
    execute: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    device: str = "cpu",
    training_fraction: float | None = None,
    budget_minutes: float | None = None,
    timing_repeats: int = 30,
    probes: tuple[str, ...] = PROBES,
    seeds: int = 1,
    causal: bool = True,
    ray: str | None = None,
) -> int:
    """Train and evaluate every variant of the paper's ablation tables, then rebuild the report.

    Representation, input branches, proposal denoising steps (with decision time) and world-model
    source, every cell on the demo's paired test starts. Skips what exists and resumes after a
    kill. Writes probes/ablate.json, probes/study.json and report/.

    Args:
        run: The run directory (runs/NAME), after `eva-lab demo`.
        tables: Tables to build: branches, steps, wm_source, representation.
        episodes_per_task: Seeded test starts per task and cell (>= 1); default: the demo evaluation's.
        execute: K, actions executed per decision (1 <= K <= H); default: the demo evaluation's.
        max_steps: Episode time limit (>= 1); default: the demo evaluation's.
        workers: Rollout processes per evaluation (1 .. a cell's episodes); default: the demo evaluation's.
        device: Torch device of the evaluations (one this machine has).
        training_fraction: Share of the main checkpoints' training steps every variant trains for, in (0, 1];
            default: 1, or with --budget-minutes the largest that fits it.
        budget_minutes: A wall-time budget (> 0): without --training-fraction, every variant's training is
            shortened by the same factor until the study's estimate (from this run's logs) fits it.
        timing_repeats: Decisions timed per row of the steps table, after 5 warm-up decisions (>= 1).
        probes: Probes run after the tables (robustness, drift, verify, dream, linear, exposure; none with
            --probes).
        seeds: Training seeds of every variant, seed 0 (the study's own checkpoints) included: seed k trains each
            variant with seed-k and pairs it with the main checkpoint of seed k where `eva-lab replicate` trained
            it (else seed 0's, said in the table); the tables add the pooled differences across seeds.
        causal: Run the causal probes after the tables (patching, steering, sanity, gradients; about 10 minutes on
            the demo run); --no-causal leaves them out.
        ray: Run the units as tasks on this Ray cluster (auto: the running one; local: a new one on this
            machine; or host:port) instead of one after the other in this process (needs the ray extra).
    """
    from rich.console import Console

    settings = StudySettings(
        tables=tables,
        episodes_per_task=episodes_per_task,
        execute=execute,
        max_steps=max_steps,
        workers=workers,
        device=device,
        training_fraction=training_fraction,
        budget_minutes=budget_minutes,
        timing_repeats=timing_repeats,
        probes=probes,
        seeds=seeds,
        causal=causal,
    )
    console = Console()
    if training_fraction is not None and budget_minutes is not None:
        console.print(
            f"study: --budget-minutes {budget_minutes:g} is ignored: --training-fraction {training_fraction:g} sets "
            "every variant's training (leave it out to fit the budget)",
            highlight=False,
        )
    result = run_study(run, settings, runner=engine.executor(ray, alone=ALONE))
    for name, table in result.tables.items():
        console.print(_summary_table(name, table))
        if "seeds" in table:
            console.print(_seeds_table(name, table["seeds"]))
    training = result.plan.training
    console.print(
        f"study: {len(result.ran)} units ran, {len(result.skipped)} skipped (done before) in {clock(result.wall_s)}; "
        f"variants trained for {training.fraction:g} x the main checkpoints' steps, {training.chosen}"
        + ("" if training.fits_budget else " (the estimate exceeds the budget even so)")
        + "".join(
            f"; probe {name} {entry['status']} ({clock(entry['wall_s'])})" for name, entry in result.probes.items()
        )
        + "".join(
            f"; probe {unit.probe} {result.units[unit.id]['status']} ({clock(result.units[unit.id]['wall_s'])})"
            for unit in result.plan.causal
        )
        + f"; wrote {result.ablate} and {result.study}; report: {result.report}"
    )
    return 0
