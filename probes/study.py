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

Robustness and diagnostics. After the tables the study runs the probes of ``probes`` (``probes``
setting; default all of :data:`PROBES`): :mod:`probes.robustness` (paper Sec. 4.2's perturbation
table, Stage 2 vs Stage 3 per category, on the same scale as the tables; it reuses every evaluation
it finds, so a rerun costs seconds), :mod:`probes.verify` (the Verify step's interventions on the
same scale; it resumes part by part), and :mod:`probes.drift`, :mod:`probes.dream`,
:mod:`probes.linear` and :mod:`probes.exposure` (each skipped when its result was made from the very
checkpoint saves on disk). So ``make demo && make study`` leaves no section of the report missing. Each probe's wall
time is recorded in ``study.json`` (``probes``).

This module also holds the ``eva-lab study`` command (:func:`study`, a thin wrapper that prints a
summary per table), and is the one place in ``probes`` that calls up into ``reports``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import EvalRequest, check_request, plan_evaluation, result_name, stored_results
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, json_text, read_json
from eva_lab.train.load import stale_inputs
from eva_lab.train.stages import parse_variant
from eva_lab.validate import device, finite_number, is_number, optional_positive_int, positive_int
from probes import engine
from probes.ablate import (
    MAIN_CHECKPOINTS,
    TABLES,
    Cell,
    CellResult,
    EvalSettings,
    build_table,
    check_arguments,
    checkpoint_sidecar,
    decision_timing,
    ensure_trained,
    evaluate_cell,
    scaled_steps,
    table_specs,
    write_tables,
)
from probes.common import open_run, provenance
from probes.engine import Status, clock

STUDY = "study"
"""The study's record: ``probes/study.json``."""

KINDS = ("train", "eval", "timing")
"""The kinds of unit, in the order a table's units run."""

TIMING_WARMUP = 5
"""Decisions discarded before the timed ones (:func:`probes.ablate.decision_timing`'s default)."""

TRAIN_START_S = 10.0
"""Assumed seconds to start a training (episodes and earlier checkpoints loaded); not in any log."""

EPISODE_S = 1.0
"""Assumed seconds per episode per worker when the run has no evaluation to measure it from."""

DECISION_S = 0.05
"""Assumed seconds per decision when the run has no evaluation to measure it from."""

LOAD_S = 2.0
"""Assumed seconds to load a checkpoint and a frame before timing decisions."""

FRACTION_STEP = 0.01
"""The grain of a training fraction chosen to fit the budget."""

PROBES = ("robustness", "drift", "verify", "dream", "linear", "exposure")
"""The probes the study runs after the tables (module docstring, "Robustness")."""

ALONE = ("timing",)
"""Kinds that run with no other unit in flight on Ray (a decision time measured on a busy machine is not one)."""

SKIPPED_WHEN_CURRENT = ("drift", "dream", "linear", "exposure")
"""Probes skipped when their result was made from the very checkpoint saves on disk (the others resume)."""


@dataclass(frozen=True)
class StudySettings:
    """What to study and at what scale; ``None`` values are taken from the run (see :func:`resolve_scale`).

    ``episodes_per_task``, ``execute``, ``max_steps`` and ``workers`` default to the run's demo
    evaluation (``eval/stage3_refined_*.json``, else ``demo.json``), so the cells pair with it.
    ``training_fraction`` in (0, 1] scales every variant's training steps (1: as many as the main
    checkpoint of its stage); ``None`` means 1, or, when ``budget_minutes`` is given, the largest
    fraction whose estimated study time fits it. ``timing_repeats`` decisions are timed per row of the steps table.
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


# -- the scale of the evaluations ------------------------------------------------------------------
@dataclass(frozen=True)
class Scale:
    """The evaluations' shared settings, where they came from, and the demo's evaluation files (by mode)."""

    settings: EvalSettings
    source: str
    reference: dict[str, dict[str, Any]] = field(default_factory=dict)


SCALE_FIELDS = ("episodes_per_task", "execute", "max_steps", "workers")


def _demo_tasks(run: RunDir) -> list[str]:
    return check_request(run, EvalRequest(episodes_per_task=1, execute=1))


def _is_demo_evaluation(data: dict[str, Any], sidecar: dict[str, Any], steps: int, tasks: list[str]) -> bool:
    """A clean test evaluation of this ``stage3`` save with its own Euler steps on the run's tasks."""
    s = data["settings"]
    return (
        s["checkpoint"] == "stage3"
        and s.get("checkpoint_id") == sidecar.get("checkpoint_id")
        and s["rounds"] == 1
        and not s.get("imagine_with")
        and s.get("split", "test") == "test"
        and "perturbation" not in s
        and "future" not in s
        and s["steps"] == steps
        and s.get("tasks") == tasks
    )


def demo_evaluations(run: RunDir, sidecar: dict[str, Any], tasks: list[str]) -> dict[str, dict[str, Any]]:
    """The demo's evaluation of ``stage3`` by mode: the largest clean refined one, and its proposal twin if present."""
    steps = EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    results = stored_results(run)  # a damaged file is never a reference
    found = [
        (data["settings"]["episodes_per_task"], path.name, data)
        for path, data in results
        if data["settings"]["checkpoint"] == "stage3" and _is_demo_evaluation(data, sidecar, steps, tasks)
    ]
    if not found:
        return {}
    refined = max(found)[2]
    references = {"refined": refined}
    for _, proposal in results:
        twin = {**proposal["settings"], "mode": "refined"} == refined["settings"]
        if twin and proposal["settings"]["mode"] == "proposal":
            references["proposal"] = proposal
    return references


def _result_file(s: dict[str, Any]) -> str:
    """The file name of the demo's clean evaluation with settings ``s`` (of the run's own tasks)."""
    names = ("checkpoint", "mode", "steps", "execute", "max_steps", "episodes_per_task")
    return result_name(**{k: s[k] for k in names}, device_type=s.get("device", "cpu"))


def _demo_json_scale(run: RunDir) -> dict[str, Any] | None:
    """``episodes_per_task``, ``execute``, ``max_steps`` of ``demo.json``'s evaluation step, or None without one."""
    if not run.demo_summary.is_file():
        return None
    scale = read_json(run.demo_summary, "summary of `eva-lab demo`").get("scale", {})
    keys = {"episodes_per_task": "eval_episodes_per_task", "execute": "execute", "max_steps": "eval_max_steps"}
    if not all(key in scale for key in keys.values()):
        raise ValueError(
            f"{run.demo_summary} has no evaluation scale ({', '.join(keys.values())}); rerun `eva-lab demo`"
        )
    return {name: scale[key] for name, key in keys.items()}


def _found_scale(run: RunDir, references: dict[str, dict[str, Any]]) -> tuple[dict[str, Any] | None, str]:
    """The demo evaluation's scale (with its workers) and its file, else ``demo.json``'s, else None."""
    if "refined" in references:
        data = references["refined"]
        s = data["settings"]
        found = {key: s[key] for key in SCALE_FIELDS[:3]} | {"workers": data["provenance"].get("workers", 1)}
        return found, f"eval/{_result_file(s)}"
    demo = _demo_json_scale(run)
    if demo is None:
        return None, ""
    workers = min(2, os.cpu_count() or 1)
    return demo | {"workers": workers}, f"demo.json (workers {workers}, the demo's default on this machine)"


def resolve_scale(run: RunDir, settings: StudySettings, stage3: dict[str, Any]) -> Scale:
    """The given scale flags, the rest from the demo's evaluation of ``stage3``, else from ``demo.json``.

    ``ValueError`` naming the missing flags when one is not given and the run has neither (workers
    then default to 1). Default workers never exceed a cell's episodes.
    """
    tasks = _demo_tasks(run)
    references = demo_evaluations(run, stage3, tasks)
    given = {name: getattr(settings, name) for name in SCALE_FIELDS if getattr(settings, name) is not None}
    found, source = _found_scale(run, references)
    if found is None:
        missing = [f"--{name.replace('_', '-')}" for name in SCALE_FIELDS[:3] if name not in given]
        if missing:
            raise ValueError(
                f"run {run.root} has no demo evaluation (eval/stage3_refined_*.json) and no demo.json to take "
                f"{', '.join(missing)} from; pass them, or run `eva-lab demo` first"
            )
        found, source = {"workers": 1}, "workers 1 (the run has no demo evaluation)"
    chosen = found | given
    if "workers" not in given:
        chosen["workers"] = max(1, min(chosen["workers"], chosen["episodes_per_task"] * len(tasks)))
    named = ", ".join(f"{k}={v}" for k, v in given.items())
    rest = f"the rest from {source}" if found.keys() - given.keys() else ""
    described = f"{named} as given" + (f"; {rest}" if rest else "") if given else f"from {source}"
    return Scale(EvalSettings(**chosen, device=settings.device), described, references)


# -- what each unit costs ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Costs:
    """Estimated seconds per training step of each stage, per episode and worker of each mode, per decision."""

    step_s: dict[int, float]
    episode_s: dict[str, float]
    decision_s: float
    sources: dict[str, str]


def seconds_per_step(run: RunDir, stage: int, sidecar: dict[str, Any]) -> tuple[float, str]:
    """From the last record of ``train_stage<N>.jsonl`` (``elapsed_s / step``), else the sidecar's wall time."""
    log = run.train_log(f"stage{stage}")
    lines = log.read_text().splitlines() if log.is_file() else []
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("step", 0) > 0 and record.get("elapsed_s", 0) > 0:
            return record["elapsed_s"] / record["step"], f"{log.name} (step {record['step']})"
    meta = sidecar["metadata"]
    return meta["wall_time_s"] / max(1, meta["steps"]), f"checkpoints/stage{stage}.json (wall_time_s)"


def _seconds_per_episode(reference: dict[str, Any] | None) -> tuple[float, str]:
    if reference is None:
        return EPISODE_S, f"assumed {EPISODE_S} s (no demo evaluation)"
    episodes = len(reference["episodes"])
    wall, workers = reference["provenance"]["wall_s"], reference["provenance"].get("workers", 1)
    name = _result_file(reference["settings"])
    return wall * workers / max(1, episodes), f"eval/{name} ({episodes} episodes in {wall:.0f} s)"


def measure_costs(run: RunDir, sidecars: dict[str, dict[str, Any]], scale: Scale) -> Costs:
    """Per-unit cost rates from the main checkpoints' train logs and the demo's evaluation files."""
    step_s, episode_s, sources = {}, {}, {}
    for stage in (2, 3):
        step_s[stage], sources[f"train stage {stage}"] = seconds_per_step(run, stage, sidecars[f"stage{stage}"])
    for mode in ("proposal", "refined"):
        reference = scale.reference.get(mode, scale.reference.get("refined"))
        episode_s[mode], sources[f"eval {mode}"] = _seconds_per_episode(reference)
    refined = scale.reference.get("refined")
    latency = refined["overall"].get("median_latency_ms") if refined else None
    decision_s = latency / 1000 if latency else DECISION_S
    sources["decision"] = "median decision latency of the demo evaluation" if latency else f"assumed {DECISION_S} s"
    return Costs(step_s, episode_s, decision_s, sources)


# -- the plan ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unit:
    """One unit of work: ``kind`` on ``cell`` for ``table`` (the first table that needs it).

    ``steps`` is the training steps (``train``) or the Euler steps (``eval``, ``timing``);
    ``done`` whether it was already done on disk when planned; ``note`` anything a reader should know.
    """

    id: str
    kind: str
    table: str
    cell: Cell
    steps: int
    estimate_s: float = 0.0
    done: bool = False
    note: str = ""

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
        }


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
    units: tuple[Unit, ...]
    sidecars: dict[str, dict[str, Any]]
    """The main checkpoints' verified sidecars."""

    @property
    def pending(self) -> list[Unit]:
        return [unit for unit in self.units if not unit.done]

    def of_table(self, table: str) -> list[Unit]:
        return [unit for unit in self.units if unit.table == table]

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": asdict(self.settings),
            "evaluation": {**self.scale.settings.to_dict(), "chosen": self.scale.source},
            "costs": asdict(self.costs),
            "training": asdict(self.training),
            "plan": [unit.to_dict() for unit in self.units],
            "estimate_s": {
                "all": sum(u.estimate_s for u in self.units),
                "pending": sum(u.estimate_s for u in self.pending),
            },
        }


def _euler_steps(cell: Cell, config: EvaConfig) -> int:
    """S of the cell: its own, else that of its checkpoint's configuration (``steps-N`` variants: N)."""
    return (
        cell.steps
        if cell.steps is not None
        else parse_variant(cell.stage, cell.variant).apply(config).policy.euler_steps
    )


def _unit_id(kind: str, cell: Cell, steps: int, settings: EvalSettings) -> str:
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


def outline(config: EvaConfig, settings: StudySettings, scale: Scale, main_steps: dict[str, int]) -> list[Unit]:
    """Every unit in order (per table: trainings, evaluations, timings), each once; trainings at the main steps."""
    specs, units, seen = table_specs(config), [], set()
    for table in settings.tables:
        spec = specs[table]
        for kind in KINDS:
            for cell in spec.cells:
                if (kind == "train" and not cell.variant) or (kind == "timing" and not spec.timing):
                    continue
                steps = main_steps[f"stage{cell.stage}"] if kind == "train" else _euler_steps(cell, config)
                unit = Unit(_unit_id(kind, cell, steps, scale.settings), kind, table, cell, steps)
                if unit.id not in seen:
                    seen.add(unit.id)
                    units.append(unit)
    return units


def _estimate(unit: Unit, costs: Costs, settings: StudySettings, scale: Scale, tasks: int) -> float:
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
    """Whether the unit's work is on disk: a trained variant, an up-to-date evaluation, a timing of this save."""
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
    if settings.training_fraction is not None or before.get("settings") != json.loads(json_text(asdict(settings))):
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
    units = outline(config, settings, scale, main_steps)
    tasks = len(_demo_tasks(run))

    def price(unit: Unit) -> float:
        return _estimate(unit, costs, settings, scale, tasks)

    training = choose_training(units, settings, price, main_steps, _kept_fraction(settings, before))
    sized = [
        replace(unit, steps=training.variants[unit.cell.checkpoint]) if unit.kind == "train" else unit for unit in units
    ]
    sized = [replace(unit, estimate_s=price(unit)) for unit in sized]
    recorded = before.get("units", {})
    marked, _ = engine.mark(sized, lambda unit: _status(run, unit, settings, scale, recorded))
    return StudyPlan(run, config, settings, scale, costs, training, tuple(marked), sidecars)


# -- execution --------------------------------------------------------------------------------------
def run_unit(plan: StudyPlan, unit: Unit) -> dict[str, Any] | None:
    """Do one unit through the ablation library; a timing returns its measurement, the others nothing."""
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


def assemble_table(plan: StudyPlan, name: str, log: StudyLog) -> dict[str, Any]:
    """The table ``name`` from its finished units: every cell's (reused) evaluation and, when timed, its timing."""
    spec, run, settings = table_specs(plan.config)[name], plan.run, plan.scale.settings
    results = []
    for cell in spec.cells:
        sidecar = checkpoint_sidecar(run, cell.checkpoint)
        timing = (
            log.result(_unit_id("timing", cell, _euler_steps(cell, plan.config), settings)) if spec.timing else None
        )
        results.append(CellResult(cell, sidecar, evaluate_cell(run, cell, sidecar, settings), timing))
    return build_table(run, spec, settings, results, plan.training.table_settings())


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


def _made_from_these_checkpoints(plan: StudyPlan, name: str) -> bool:
    """Whether ``probes/<name>.json`` records exactly the checkpoint saves now on disk (by ``checkpoint_id``)."""
    path = plan.run.probe_result(name)
    try:
        recorded = read_json(path, f"result of `eva-lab probe {name}`")["provenance"]["checkpoints"]
    except (ValueError, OSError, KeyError, TypeError):
        return False
    return bool(recorded) and all(
        isinstance(entry, dict)
        and entry.get("checkpoint_id") is not None
        and entry.get("checkpoint_id") == (valid_sidecar(plan.run.checkpoint(checkpoint)) or {}).get("checkpoint_id")
        for checkpoint, entry in recorded.items()
    )


def run_robustness_probe(plan: StudyPlan, name: str) -> dict[str, Any]:
    """Run probe ``name`` (one of :data:`PROBES`) through its library on the study's scale; its record."""
    if name in SKIPPED_WHEN_CURRENT and _made_from_these_checkpoints(plan, name):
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
    settings: StudySettings = StudySettings(),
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
    with engine.Progress(plan.pending, KINDS, progress, note=note) as bar:
        for table in plan.settings.tables:
            pending = [unit for unit in plan.of_table(table) if not unit.done]
            engine.execute(pending, lambda unit, restart: run_unit(plan, unit), log, bar, runner)
            tables[table] = assemble_table(plan, table, log)
            _, ablate_path = write_tables(run, plan.config, {table: tables[table]}, ablate_settings)
            log.tables.append(table)
            log.write()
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
    training = result.plan.training
    console.print(
        f"study: {len(result.ran)} units ran, {len(result.skipped)} skipped (done before) in {clock(result.wall_s)}; "
        f"variants trained for {training.fraction:g} x the main checkpoints' steps, {training.chosen}"
        + ("" if training.fits_budget else " (the estimate exceeds the budget even so)")
        + "".join(
            f"; probe {name} {entry['status']} ({clock(entry['wall_s'])})" for name, entry in result.probes.items()
        )
        + f"; wrote {result.ablate} and {result.study}; report: {result.report}"
    )
    return 0
