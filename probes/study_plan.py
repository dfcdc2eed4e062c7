"""The study's plan: its settings, its units of work in order, their estimates and the training budget.

:func:`plan_study` checks everything and runs nothing: the scale of the evaluations
(:func:`probes.study_scale.resolve_scale`), the cost rates (:func:`probes.study_scale.measure_costs`),
every unit in order (:func:`outline`: per table the trainings, evaluations and timings; then the
causal probes, :mod:`probes.study_causal`), the
training fraction (:func:`choose_training`: given, kept from an earlier call of the same settings, or
the largest that fits ``budget_minutes``) and which units are already done on disk (a finished
checkpoint with the planned steps, an up-to-date evaluation, a timing of the same checkpoint save on
the same hardware recorded in ``probes/study.json``, a causal probe's result of the same settings and
checkpoint saves). :mod:`probes.study` executes the plan.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import plan_evaluation, result_name
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, json_text
from eva_lab.train.load import stale_inputs
from eva_lab.train.replicate import MAX_SEEDS, current_checkpoint
from eva_lab.train.variants import parse_variant
from eva_lab.validate import device, finite_number, int_in_range, is_number, optional_positive_int, positive_int
from probes import engine
from probes.ablate import (
    MAIN_CHECKPOINTS,
    TABLES,
    Cell,
    EvalSettings,
    check_arguments,
    checkpoint_sidecar,
    scaled_steps,
    table_specs,
)
from probes.common import open_run
from probes.engine import Status
from probes.study_causal import CausalUnit, causal_estimate, causal_status, causal_units
from probes.study_scale import Costs, Scale, demo_tasks, measure_costs, resolve_scale
from probes.study_seeds import SeedCell, seed_cells

STUDY = "study"
"""The study's record: ``probes/study.json``."""

KINDS = ("train", "eval", "timing")
"""The kinds of unit, in the order a table's units run."""

TIMING_WARMUP = 5
"""Decisions discarded before the timed ones (:func:`probes.ablate.decision_timing`'s default)."""

TRAIN_START_S = 10.0
"""Assumed seconds to start a training (episodes and earlier checkpoints loaded); not in any log."""

LOAD_S = 2.0
"""Assumed seconds to load a checkpoint and a frame before timing decisions."""

FRACTION_STEP = 0.01
"""The grain of a training fraction chosen to fit the budget."""

PROBES = ("robustness", "drift", "verify", "dream", "linear", "exposure")
"""The probes the study runs after the tables (module docstring, "Robustness")."""


@dataclass(frozen=True)
class StudySettings:
    """What to study and at what scale; ``None`` values are taken from the run (see :func:`resolve_scale`).

    ``episodes_per_task``, ``execute``, ``max_steps`` and ``workers`` default to the run's demo
    evaluation (``eval/stage3_refined_*.json``, else ``demo.json``), so the cells pair with it.
    ``training_fraction`` in (0, 1] scales every variant's training steps (1: as many as the main
    checkpoint of its stage); ``None`` means 1, or, when ``budget_minutes`` is given, the largest
    fraction whose estimated study time fits it. ``timing_repeats`` decisions are timed per row of the steps table.
    ``seeds`` training seeds of every variant (:mod:`probes.study_seeds`; 1: the study's own checkpoints only).
    ``causal``: run the causal probes after the tables (:mod:`probes.study_causal`).
    """

    tables: tuple[str, ...] = TABLES
    episodes_per_task: int | None = None
    execute: int | None = None
    max_steps: int | None = None
    workers: int | None = None
    device: str = "cpu"
    training_fraction: float | None = None
    budget_minutes: float | None = None
    timing_repeats: int = 30
    probes: tuple[str, ...] = PROBES
    seeds: int = 1
    causal: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.tables, str) or not self.tables:
            raise ValueError(f"tables must name at least one of {list(TABLES)}, got {self.tables!r}")
        unknown = [t for t in self.tables if t not in TABLES]
        if unknown:
            raise ValueError(f"unknown ablation table(s) {unknown}; expected some of {list(TABLES)}")
        if len(set(self.tables)) != len(self.tables):
            raise ValueError(f"tables must name each table once, got {list(self.tables)}")
        object.__setattr__(self, "tables", tuple(self.tables))
        for name in ("episodes_per_task", "execute", "max_steps", "workers"):
            optional_positive_int(name, getattr(self, name), "the run's demo evaluation's")
        device("device", self.device)
        fraction = self.training_fraction
        if fraction is not None and not (is_number(fraction) and 0.0 < fraction <= 1.0):
            raise ValueError(
                f"training_fraction must be a number in (0, 1] (1 = the main checkpoints' steps), got {fraction!r}"
            )
        if self.budget_minutes is not None:
            finite_number("budget_minutes", self.budget_minutes, low=0.0, strict=True)
        positive_int("timing_repeats", self.timing_repeats)
        if isinstance(self.probes, str) or any(p not in PROBES for p in self.probes):
            raise ValueError(f"probes must be some of {list(PROBES)} (or none), got {self.probes!r}")
        object.__setattr__(self, "probes", tuple(dict.fromkeys(self.probes)))
        int_in_range("seeds", self.seeds, 1, MAX_SEEDS, "training seeds of every variant, seed 0 included")
        if not isinstance(self.causal, bool):
            raise ValueError(f"causal must be True or False (run the causal probes), got {self.causal!r}")

    def to_dict(self) -> dict[str, Any]:
        """The settings as ``study.json`` records them; ``seeds`` only when more than one (one seed: as always),
        ``causal`` only when the causal probes are left out."""
        data = json.loads(json_text(asdict(self)))
        if self.seeds == 1:
            del data["seeds"]
        if self.causal:
            del data["causal"]
        return data


# -- the plan ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unit:
    """One unit of work: ``kind`` on ``cell`` for ``table`` (the first table that needs it).

    ``steps`` is the training steps (``train``) or the Euler steps (``eval``, ``timing``);
    ``done`` whether it was already done on disk when planned; ``note`` anything a reader should know;
    ``seed`` the training seed of the cell's checkpoint (:mod:`probes.study_seeds`).
    """

    id: str
    kind: str
    table: str
    cell: Cell
    steps: int
    estimate_s: float = 0.0
    done: bool = False
    note: str = ""
    seed: int = 0

    @property
    def after(self) -> tuple[str, ...]:
        """A variant's evaluation and timing read its training."""
        return (f"train {self.cell.checkpoint}",) if self.kind != "train" and self.cell.variant else ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "table": self.table,
            "label": self.cell.label,
            "checkpoint": self.cell.checkpoint,
            "mode": self.cell.mode,
            "imagine_with": self.cell.imagine_with,
            "steps": self.steps,
            "estimate_s": self.estimate_s,
            "done_when_planned": self.done,
            "note": self.note,
        } | ({"seed": self.seed} if self.seed else {})


@dataclass(frozen=True)
class Training:
    """How long the variants train: one ``fraction`` of the main checkpoints' steps, and why that one."""

    fraction: float
    chosen: str
    shortened: bool
    fits_budget: bool
    budget_s: float | None
    estimate_s: float
    main_steps: dict[str, int]
    variants: dict[str, int]

    def table_settings(self) -> dict[str, Any]:
        """What every table of ``ablate.json`` records about its variants' training."""
        return {
            "training_fraction": self.fraction,
            "training_shortened": self.shortened,
            "training_chosen": self.chosen,
            "main_training_steps": self.main_steps,
        }


@dataclass(frozen=True)
class StudyPlan:
    """Every unit of work of a study, in execution order, with the scale, the costs and the training budget."""

    run: RunDir
    config: EvaConfig
    settings: StudySettings
    scale: Scale
    costs: Costs
    training: Training
    units: tuple[Unit | CausalUnit, ...]
    sidecars: dict[str, dict[str, Any]]
    """The main checkpoints' verified sidecars."""
    cells: dict[str, tuple[SeedCell, ...]]
    """Every table's cells at every training seed (:func:`probes.study_seeds.seed_cells`)."""

    @property
    def causal(self) -> list[CausalUnit]:
        return [unit for unit in self.units if isinstance(unit, CausalUnit)]

    @property
    def pending(self) -> list[Unit | CausalUnit]:
        return [unit for unit in self.units if not unit.done]

    def of_table(self, table: str) -> list[Unit | CausalUnit]:
        return [unit for unit in self.units if unit.table == table]

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": self.settings.to_dict(),
            "evaluation": {**self.scale.settings.to_dict(), "chosen": self.scale.source},
            "costs": asdict(self.costs),
            "training": asdict(self.training),
            "plan": [unit.to_dict() for unit in self.units],
            "estimate_s": {
                "all": sum(u.estimate_s for u in self.units),
                "pending": sum(u.estimate_s for u in self.pending),
            },
        }


def euler_steps(cell: Cell, config: EvaConfig) -> int:
    """S of the cell: its own, else that of its checkpoint's configuration (``steps-N`` variants: N)."""
    return (
        cell.steps
        if cell.steps is not None
        else parse_variant(cell.stage, cell.variant).apply(config).policy.euler_steps
    )


def unit_id(kind: str, cell: Cell, steps: int, settings: EvalSettings) -> str:
    if kind == "train":
        return f"train {cell.checkpoint}"
    if kind == "eval":
        name = result_name(
            cell.checkpoint,
            cell.mode,
            steps,
            settings.execute,
            1,
            settings.max_steps,
            cell.imagine_with,
            settings.split,
            episodes_per_task=settings.episodes_per_task,
        )
        return f"eval {name}"
    return f"timing {cell.checkpoint} {cell.mode} S={steps}" + (f" wm-{cell.imagine_with}" if cell.imagine_with else "")


def outline(
    config: EvaConfig,
    settings: StudySettings,
    scale: Scale,
    main_steps: dict[str, int],
    cells: dict[str, tuple[SeedCell, ...]] | None = None,
) -> list[Unit]:
    """Every unit in order (per table and seed: trainings, evaluations, timings), each once; trainings at the main
    steps. ``cells``: each table's cells at every seed (default: seed 0's, the table's own); only seed 0 is timed
    (a decision's time does not depend on the training seed)."""
    specs, units, seen = table_specs(config), [], set()
    for table in settings.tables:
        spec = specs[table]
        seeded = cells[table] if cells is not None else tuple(SeedCell(0, c, bool(c.variant)) for c in spec.cells)
        for seed in dict.fromkeys(s.seed for s in seeded):
            kinds = [kind for kind in KINDS if kind != "timing" or (spec.timing and not seed)]
            for kind, s in ((kind, s) for kind in kinds for s in seeded if s.seed == seed):
                if kind == "train" and not s.trains:
                    continue
                steps = main_steps[f"stage{s.cell.stage}"] if kind == "train" else euler_steps(s.cell, config)
                unit = Unit(unit_id(kind, s.cell, steps, scale.settings), kind, table, s.cell, steps, seed=seed)
                if unit.id not in seen:
                    seen.add(unit.id)
                    units.append(unit)
    return units


def _estimate(unit: Unit, costs: Costs, settings: StudySettings, scale: Scale, tasks: int) -> float:
    if unit.kind == "causal":
        return unit.estimate_s
    if unit.kind == "train":
        return TRAIN_START_S + costs.step_s[unit.cell.stage] * unit.steps
    if unit.kind == "eval":
        s = scale.settings
        return costs.episode_s[unit.cell.mode] * s.episodes_per_task * tasks / s.workers
    return LOAD_S + costs.decision_s * (settings.timing_repeats + TIMING_WARMUP)


def choose_training(
    units: Sequence[Unit],
    settings: StudySettings,
    estimate: Callable[[Unit], float],
    main_steps: dict[str, int],
    kept: float | None = None,
) -> Training:
    """The given fraction, else ``kept`` (an earlier call's), else the largest multiple of 0.01 that fits the budget.

    ``estimate(unit)`` prices a unit; the whole study is priced, done or not, with each training at
    the fraction's share of its main checkpoint's steps (``units`` hold trainings at the main steps).
    """
    fixed = sum(estimate(u) for u in units if u.kind != "train")
    trainings = [u for u in units if u.kind == "train"]

    def sized(fraction: float) -> list[Unit]:
        return [replace(u, steps=scaled_steps(u.steps, fraction)) for u in trainings]

    def total(fraction: float) -> float:
        return fixed + sum(estimate(u) for u in sized(fraction))

    budget = None if settings.budget_minutes is None else 60.0 * settings.budget_minutes
    if settings.training_fraction is not None:
        fraction, chosen = float(settings.training_fraction), "given (--training-fraction)"
    elif budget is None:
        fraction, chosen = 1.0, "the main checkpoints' steps (no --budget-minutes given)"
    elif kept is not None:
        fraction, chosen = kept, "chosen from the budget by an earlier call of this study, kept so it resumes"
    else:
        grid = [round(k * FRACTION_STEP, 2) for k in range(round(1 / FRACTION_STEP), 0, -1)]
        fraction = next((f for f in grid if total(f) <= budget), grid[-1])
        chosen = f"the largest multiple of {FRACTION_STEP:g} whose estimated study fits {settings.budget_minutes:g} min"
    return Training(
        fraction=fraction,
        chosen=chosen,
        shortened=fraction < 1.0,
        fits_budget=budget is None or total(fraction) <= budget,
        budget_s=budget,
        estimate_s=total(fraction),
        main_steps=main_steps,
        variants={u.cell.checkpoint: u.steps for u in sized(fraction)},
    )


def training_done(run: RunDir, unit: Unit) -> tuple[bool, str]:
    """Whether the variant is trained to the planned steps; otherwise what training it will do."""
    sidecar = valid_sidecar(run.checkpoint(unit.cell.checkpoint)) or {}
    meta = sidecar.get("metadata", {})
    finished = meta.get("step") is not None and meta.get("step") == meta.get("steps")
    stale = stale_inputs(run, parse_variant(unit.cell.stage, unit.cell.variant), sidecar) if finished else ""
    if stale:
        return False, f"retrained: {stale}"
    if finished and meta["steps"] == unit.steps:
        return True, "trained"
    if finished:
        return False, f"replaces the finished checkpoint trained for {meta['steps']} steps"
    if run.resume_state(unit.cell.checkpoint).is_file():
        return False, "continues an interrupted training"
    return False, ""


def _timing_done(run: RunDir, unit: Unit, settings: StudySettings, before: dict[str, Any] | None) -> bool:
    """A timing recorded by an earlier study of this very checkpoint save, with these repeats, on this hardware."""
    timing = (before or {}).get("result") or {}
    sidecar = valid_sidecar(run.checkpoint(unit.cell.checkpoint)) or {}
    return (
        timing.get("checkpoint_id") is not None
        and timing.get("checkpoint_id") == sidecar.get("checkpoint_id")
        and timing.get("repeats") == settings.timing_repeats
        and timing.get("hardware") == hardware()
    )


def _status(run: RunDir, unit: Unit, settings: StudySettings, scale: Scale, before: dict[str, Any]) -> Status:
    """Whether the unit's work is on disk: a trained variant, an up-to-date evaluation, a timing of this save,
    a causal probe's result of these settings and checkpoint saves."""
    if isinstance(unit, CausalUnit):
        return causal_status(run, unit)
    if unit.kind == "train":
        return Status(*training_done(run, unit))
    if unit.kind == "eval":
        evaluation = plan_evaluation(run, scale.settings.request(unit.cell, unit.steps))
        done = evaluation.existing is not None
        resumes = f"resumes {evaluation.resumed_episodes} finished episodes" if evaluation.finished else ""
        return Status(done, "reused" if done else resumes)
    done = _timing_done(run, unit, settings, before.get(unit.id))
    return Status(done, "measured by an earlier study" if done else "")


def stored_study(run: RunDir) -> dict[str, Any]:
    """``probes/study.json`` of an earlier call (empty if absent); a ``ValueError`` naming it if it is broken."""
    return engine.stored_study(run, STUDY, "a study record", "eva-lab study")


def _kept_fraction(settings: StudySettings, before: dict[str, Any]) -> float | None:
    """The fraction an earlier call with these very settings chose from the budget (a resumed study keeps it)."""
    if settings.training_fraction is not None or before.get("settings") != settings.to_dict():
        return None
    fraction = before.get("training", {}).get("fraction")
    return float(fraction) if is_number(fraction) and 0.0 < fraction <= 1.0 else None


def plan_study(run_dir: str | Path, settings: StudySettings = StudySettings()) -> StudyPlan:
    """Every unit of work of the study and which are already done on disk; checks everything, runs nothing."""
    run, config = open_run(run_dir)
    if not isinstance(settings, StudySettings):
        raise ValueError(f"settings must be a StudySettings, got {type(settings).__name__}")
    sidecars = {name: checkpoint_sidecar(run, name) for name in MAIN_CHECKPOINTS}
    scale = resolve_scale(run, settings, sidecars["stage3"])
    check_arguments(run, settings.tables, scale.settings, None, settings.timing_repeats)
    before = stored_study(run)
    costs = measure_costs(run, sidecars, scale)
    main_steps = {name: int(sidecars[name]["metadata"]["steps"]) for name in ("stage2", "stage3")}
    specs = table_specs(config)
    cells = {
        t: seed_cells(specs[t], settings.seeds, lambda name: current_checkpoint(run, name)) for t in settings.tables
    }
    units = outline(config, settings, scale, main_steps, cells)
    if settings.causal:
        units += [replace(u, estimate_s=causal_estimate(u, costs, sidecars["stage3"])) for u in causal_units()]
    tasks = len(demo_tasks(run))

    def price(unit: Unit) -> float:
        return _estimate(unit, costs, settings, scale, tasks)

    training = choose_training(units, settings, price, main_steps, _kept_fraction(settings, before))
    sized = [
        replace(unit, steps=training.variants[unit.cell.checkpoint]) if unit.kind == "train" else unit for unit in units
    ]
    sized = [replace(unit, estimate_s=price(unit)) for unit in sized]
    recorded = before.get("units", {})
    marked, _ = engine.mark(sized, lambda unit: _status(run, unit, settings, scale, recorded))
    return StudyPlan(run, config, settings, scale, costs, training, tuple(marked), sidecars, cells)
