"""The robustness table (paper Sec. 4.2, LIBERO-PLUS style): Stage 2 and Stage 3 under perturbations.

One level of each chosen category of ``eva_lab.envs.perturb`` (camera, robot, language, light,
background, noise, layout) against the clean environments. Every cell is one evaluation through
the evaluation library (``eva_lab.eval.evaluate``), so each is cached in ``runs/NAME/eval/`` and
an interrupted study resumes cell by cell (and, inside a cell, episode by episode):

* Stage 2 = checkpoint ``stage3`` executing its proposal (its policy is the frozen Stage 2 one),
  Stage 3 = the same checkpoint executing the refinement;
* clean = ``eva-lab eval`` without ``--perturb`` (the demo's own evaluations, reused when present),
  perturbed = ``eva-lab eval --perturb CATEGORY:LEVEL`` (``..._p-<category><level>.json``).

Every cell starts from the same seeded starts with the same flow noise per decision, so all of
them pair start by start (docs/architecture.md, "Measurement rules"). Per condition the result
holds both success rates (n, 95% Wilson interval, per task and overall), the paired change of
each stage against clean (:func:`eva_lab.eval.compare.compare`: perturbed - clean, bootstrap
interval, exact McNemar p) and the paired Stage 3 - Stage 2 difference under the perturbation.
``probes/robustness.json`` is written once every cell is done.

Scale. Episodes per task, K and the time limit default to those of the run's clean evaluation of
``stage3`` (the largest pair of proposal and refined results with the checkpoint's own Euler
steps), so the clean cells are reused rather than re-run; without one, to the demo's evaluation
scale (``eva_lab.demo.FULL``: 20 episodes per task, K = 8, T = 200). ``settings.chosen`` says which.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from eva_lab.config import EvaConfig
from eva_lab.envs.perturb import CATEGORIES, LEVELS, Perturbation, describe
from eva_lab.eval.compare import compare
from eva_lab.eval.evaluate import EvalPlan, check_request, execute_plan, plan_evaluation
from eva_lab.eval.request import EvalRequest
from eva_lab.eval.results import EvalResult, stored_results
from eva_lab.model.checkpoint import require_checkpoint
from eva_lab.run import RunDir
from eva_lab.validate import choice, device, optional_positive_int
from probes.common import open_run, provenance, write_result

CHECKPOINT = "stage3"
"""Both stages are evaluated from the Stage 3 checkpoint (the proposal is its frozen Stage 2 policy)."""

STAGES = (("stage2", "proposal"), ("stage3", "refined"))
"""Each stage of the table and the mode of ``CHECKPOINT`` that executes it."""

CLEAN = "clean"


@dataclass(frozen=True)
class RobustnessSettings:
    """The study's flags; ``None`` scales are chosen from the run (module docstring), workers from the machine."""

    level: int = 1
    categories: tuple[str, ...] = CATEGORIES
    episodes_per_task: int | None = None
    execute: int | None = None
    max_steps: int | None = None
    workers: int | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        choice("level", self.level, LEVELS)
        if isinstance(self.categories, str) or not self.categories:
            raise ValueError(f"categories must name at least one of {CATEGORIES}, got {self.categories!r}")
        for category in self.categories:
            choice("category", category, CATEGORIES)
        repeated = sorted({c for c in self.categories if list(self.categories).count(c) > 1})
        if repeated:
            raise ValueError(f"categories must name each category once, got {', '.join(repeated)} more than once")
        object.__setattr__(self, "categories", tuple(self.categories))
        optional_positive_int("episodes_per_task", self.episodes_per_task, "the run's clean evaluation's")
        optional_positive_int("execute", self.execute, "the run's clean evaluation's")
        optional_positive_int("max_steps", self.max_steps, "the run's clean evaluation's")
        optional_positive_int("workers", self.workers, "up to 2, one per CPU")
        device("device", self.device)

    @property
    def perturbations(self) -> list[str]:
        """``camera:1``, ... for each category at the level (their canonical spelling)."""
        return [str(Perturbation(category, self.level)) for category in self.categories]


@dataclass(frozen=True)
class Scale:
    """What every cell shares: episodes per task, K, the time limit, the tasks, and how they were chosen."""

    episodes_per_task: int
    execute: int
    max_steps: int | None
    tasks: tuple[str, ...]
    chosen: str


def _clean_candidates(run: RunDir, sidecar: dict[str, Any], steps: int, device_type: str) -> dict[tuple, dict]:
    """Clean ``stage3`` evaluations of the current save reusable as cells: (episodes, K, T, tasks) -> {mode: file}."""
    groups: dict[tuple, dict[str, str]] = {}
    for path, data in stored_results(run):  # a damaged file is never a cell (at a cell's own name it is refused)
        s = data["settings"]
        plain = s.get("rounds") == 1 and not s.get("imagine_with") and s.get("split", "test") == "test"
        mine = s["checkpoint"] == CHECKPOINT and s.get("checkpoint_id") == sidecar.get("checkpoint_id")
        clean = "perturbation" not in s and "future" not in s
        if plain and mine and clean and s["steps"] == steps and s.get("device") == device_type:
            key = (s["episodes_per_task"], s["execute"], s["max_steps"], tuple(s["tasks"]))
            groups.setdefault(key, {})[s["mode"]] = f"eval/{path.name}"
    return groups


SCALE_FLAGS = ("episodes_per_task", "execute", "max_steps")


def choose_scale(run: RunDir, settings: RobustnessSettings, sidecar: dict[str, Any], steps: int) -> Scale:
    """The given values, the rest from the run's largest clean evaluation that fits them, else the demo's scale."""
    from eva_lab.demo import FULL

    given = tuple(getattr(settings, flag) for flag in SCALE_FLAGS)
    groups = _clean_candidates(run, sidecar, steps, settings.device.split(":")[0])
    fits = [
        (len(files), key[0] * len(key[3]), key, files)
        for key, files in groups.items()
        if all(value is None or value == key[i] for i, value in enumerate(given))
    ]
    if fits:
        _, _, (episodes, execute, max_steps, tasks), files = max(fits, key=lambda fit: fit[:2])
        return Scale(
            episodes,
            execute,
            max_steps,
            tasks,
            f"{episodes} per task, K={execute}, T={max_steps} and the tasks of the run's clean evaluation "
            f"({', '.join(files.values())}), which is reused",
        )
    horizon = run.config().action.horizon
    defaults = (FULL.eval_episodes_per_task, min(FULL.execute, horizon), FULL.eval_max_steps)
    episodes, execute, max_steps = (d if v is None else v for v, d in zip(given, defaults, strict=True))
    named = [f"{flag}={value}" for flag, value in zip(SCALE_FLAGS, given, strict=True) if value is not None]
    demo = (
        f"the demo's evaluation scale ({FULL.eval_episodes_per_task} per task, K={FULL.execute}, "
        f"T={FULL.eval_max_steps})"
    )
    if not named:
        source = demo
    elif len(named) == len(SCALE_FLAGS):
        source = "; ".join(named) + " as given"
    else:
        source = "; ".join(named) + " as given, the rest from " + demo
    return Scale(episodes, execute, max_steps, (), f"{source}: no clean evaluation of {CHECKPOINT} in eval/ fits")


def _request(scale: Scale, settings: RobustnessSettings, mode: str, perturbation: str, workers: int) -> EvalRequest:
    return EvalRequest(
        checkpoint=CHECKPOINT,
        mode=mode,
        episodes_per_task=scale.episodes_per_task,
        execute=scale.execute,
        max_steps=scale.max_steps,
        tasks=scale.tasks,
        workers=workers,
        device=settings.device,
        perturbation=perturbation,
    )


def _workers(run: RunDir, scale: Scale, settings: RobustnessSettings) -> int:
    """The given workers, or up to 2 (one per CPU) but no more than a cell's episodes."""
    if settings.workers is not None:
        return settings.workers
    tasks = check_request(run, _request(scale, settings, "proposal", "", 1))
    return max(1, min(2, os.cpu_count() or 1, len(tasks) * scale.episodes_per_task))


Cells = dict[tuple[str, str], EvalPlan]
"""``(condition, stage) -> plan``; condition is ``clean`` or a perturbation like ``camera:1``."""


def plan_cells(run: RunDir, settings: RobustnessSettings) -> tuple[Scale, Cells]:
    """Every cell's evaluation planned (so checked against the run) before any rollout."""
    sidecar = require_checkpoint(
        run.checkpoint(CHECKPOINT),
        f"the robustness study evaluates {CHECKPOINT}; train it first (`eva-lab train --run {run.root} --stage 3`)",
    )
    steps = EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    scale = choose_scale(run, settings, sidecar, steps)
    workers = _workers(run, scale, settings)
    cells: Cells = {}
    for condition in [CLEAN, *settings.perturbations]:
        for stage, mode in STAGES:
            perturbation = "" if condition == CLEAN else condition
            cells[(condition, stage)] = plan_evaluation(run, _request(scale, settings, mode, perturbation, workers))
    return scale, cells


def evaluate_cells(cells: Cells, progress: bool = True) -> dict[tuple[str, str], EvalResult]:
    """Evaluate every cell (an up-to-date one is reused, an interrupted one resumed), with an ETA over cells."""
    done = sum(plan.existing is not None for plan in cells.values())
    results = {}
    with tqdm(total=len(cells), initial=done, desc="robustness", unit="cell", disable=not progress, smoothing=0) as bar:
        for (condition, stage), plan in cells.items():
            if plan.existing is None:
                bar.set_postfix_str(f"{condition} {stage}")
            results[(condition, stage)] = execute_plan(plan)
            if not results[(condition, stage)].reused:
                bar.update(1)
    return results


@dataclass
class Condition:
    """One row: clean or one perturbation, both stages, their changes against clean and their paired difference.

    ``stage2`` / ``stage3``: ``overall`` and ``per_task`` success (n, rate, Wilson interval);
    ``difference``: the paired Stage 3 - Stage 2 comparison (``compare(...).to_dict()``);
    ``change``: per stage, the paired comparison clean -> this condition (difference = perturbed -
    clean; empty for the clean row); ``files``: each stage's evaluation in ``eval/``.
    """

    label: str
    category: str | None
    level: int | None
    kind: str
    description: str
    files: dict[str, str]
    stage2: dict[str, Any]
    stage3: dict[str, Any]
    difference: dict[str, Any]
    change: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class RobustnessResult:
    """``probes/robustness.json``: the settings, the clean row, one row per perturbation, the provenance."""

    settings: dict[str, Any]
    clean: Condition
    perturbed: list[Condition]
    cells: dict[str, int]
    provenance: dict[str, Any]


def _success(result: EvalResult) -> dict[str, Any]:
    return {
        "overall": result.overall["success"],
        "per_task": {task: row["success"] for task, row in result.per_task.items()},
    }


def _paired(a: Path, b: Path) -> dict[str, Any]:
    paired = compare(a, b).to_dict()
    return {"overall": paired["overall"], "per_task": paired["per_task"], "unpaired": paired["unpaired"]}


def _condition(run: RunDir, label: str, results: dict[tuple[str, str], EvalResult]) -> Condition:
    stage2, stage3 = results[(label, "stage2")], results[(label, "stage3")]
    spec = None if label == CLEAN else Perturbation.parse(label)
    row = Condition(
        label=label,
        category=None if spec is None else spec.category,
        level=None if spec is None else spec.level,
        kind=CLEAN if spec is None else spec.kind,
        description="the environments as trained" if spec is None else describe(spec),
        files={stage: str(results[(label, stage)].path.relative_to(run.root)) for stage, _ in STAGES},
        stage2=_success(stage2),
        stage3=_success(stage3),
        difference=_paired(stage2.path, stage3.path),
    )
    if spec is not None:
        row.change = {stage: _paired(results[(CLEAN, stage)].path, results[(label, stage)].path) for stage, _ in STAGES}
    return row


def _provenance(plan: EvalPlan, results: dict[tuple[str, str], EvalResult]) -> dict[str, Any]:
    evals = [r.data.get("provenance", {}) for r in results.values()]
    return {
        **provenance(plan.run, plan.config, {CHECKPOINT: plan.sidecar}, None),
        "seeds": next((p["seeds"] for p in evals if "seeds" in p), "?")
        + "; the same flow noise per decision in every cell; perturbation parameters drawn from "
        "(category, level, seed 0, the episode's start seed)",
        "eval_hardware": sorted({p["hardware"] for p in evals if "hardware" in p}),
    }


def run_probe(
    run_dir: Path, settings: RobustnessSettings = RobustnessSettings(), progress: bool = True
) -> tuple[RobustnessResult, Path]:
    """Evaluate (or reuse) every cell of the robustness table of ``run_dir`` and write ``probes/robustness.json``."""
    if not isinstance(settings, RobustnessSettings):
        raise ValueError(f"settings must be a RobustnessSettings, got {type(settings).__name__}")
    run, _ = open_run(run_dir)
    scale, cells = plan_cells(run, settings)
    reused = sum(plan.existing is not None for plan in cells.values())
    results = evaluate_cells(cells, progress)
    first = results[(CLEAN, "stage3")].settings
    result = RobustnessResult(
        settings={
            "checkpoint": CHECKPOINT,
            "stages": {stage: mode for stage, mode in STAGES},
            "level": settings.level,
            "categories": list(settings.categories),
            "episodes_per_task": scale.episodes_per_task,
            "execute": scale.execute,
            "max_steps": scale.max_steps,
            "steps": first["steps"],
            "tasks": first["tasks"],
            "split": first["split"],
            "device": first["device"],
            "chosen": scale.chosen,
        },
        clean=_condition(run, CLEAN, results),
        perturbed=[_condition(run, label, results) for label in settings.perturbations],
        cells={"total": len(cells), "reused": reused, "evaluated": len(cells) - reused},
        provenance=_provenance(cells[(CLEAN, "stage3")], results),
    )
    return result, write_result(run, "robustness", result)
