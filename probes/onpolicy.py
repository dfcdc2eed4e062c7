"""``eva-lab probe onpolicy``: the refiner's training distribution, trained and measured end to end.

Stage 3 (paper Sec. 3.5) learns the refiner from Stage 2 proposals on demonstration frames, with
imagined futures only. This study runs three training options on one run, each as a part made of
units of work (:func:`plan_onpolicy`), every evaluation a cell on the demo's paired test starts at
the demo's scale (:func:`probes.study.resolve_scale`), so every row pairs start by start and flow
noise by flow noise with the Stage 2 proposal (``stage3`` in proposal mode) and the offline Stage 3:

Every Stage 3 variant fine-tunes the paper's refiner for :data:`FINETUNE_FRACTION` of Stage 3's steps,
and so does the control ``stage3-finetune`` on the paper's own data, against which each variant is
also paired (:data:`CONTROL`).

* ``onpolicy`` -- collect one on-policy round (``eva_lab.data.onpolicy.collect_onpolicy``: the
  checkpoint rolls out from demonstration-range seeds under the DAgger mixing rule ``beta``, every
  decision state labelled with the scripted expert's chunk), encode it, train the control and
  ``stage3-onpolicy+finetune`` (demonstrations + on-policy decisions), evaluate them on the test
  starts (and, with ``validation``, them, Stage 3 and the proposal on the validation starts), and
  measure the exposure gap (:mod:`probes.exposure`) of the offline and the on-policy refiner;
* ``grounded`` -- the true futures of the cached proposals (``eva_lab.train.grounded.ensure_grounded``,
  its own unit so its cost is timed apart), train ``stage3-future-true+finetune`` and
  ``stage3-future-mix+finetune``, and evaluate {control, future-true, future-mix} x the test-time
  future {imagined, oracle};
* ``world_model`` -- train ``stage1-onpolicy`` (Stage 2's world model fine-tuned on demonstrations
  plus the on-policy transitions, for :data:`FINETUNE_FRACTION` of the main Stage 1 steps),
  measure the imagination error against copy-current on visited states, split moved / still, with
  Stage 2's world model and with it on exactly the same states (the exposure probe of ``stage3``,
  then its paired re-decision with ``imagine_with``, which reads the first one's cached states), and
  what that does to the refiner's gain; evaluate Stage 3 imagining with it (the swap's closed-loop
  effect), and train and evaluate ``stage3-wm-onpolicy+finetune`` (the refiner fine-tuned on its
  imaginations; its exposure on the states it visits itself).

The plan always holds the whole study; ``parts`` selects what runs (a unit two parts share, e.g. the
collection, belongs to the first selected part that reads it), and the units of the other parts are
recorded as done or "not selected", so a later call with other parts keeps the earlier tables. Every
variant trains for :data:`FINETUNE_FRACTION` x ``training_fraction`` x the steps of the main
checkpoint of its stage (:func:`variant_steps`, :func:`probes.ablate.scaled_steps`).
:func:`run_onpolicy_study` executes the plan in order; a unit whose work is already on disk is
skipped: a training finished with the planned steps, an up-to-date evaluation, and -- for
collection, encoding, grounded futures and exposure, whose libraries cache their own outputs -- a
unit recorded as done in ``probes/onpolicy.json`` with the same identity (the settings it reads and
the main checkpoints' saves; an exposure also the saves it measured). A unit that reads a unit about
to run is redone after it (a training then restarts, so no checkpoint outlives the data it was
trained on). ``probes/onpolicy.json`` is rewritten atomically after every unit (settings, plan,
per-unit wall seconds and skipped flags, per-part totals against the study's budgets -- 20 min for
``onpolicy``, 30 min for ``grounded`` + ``world_model`` -- the tables, provenance), so a kill loses
at most the units in progress. The study engine (:mod:`probes.engine`) marks, records and runs the
units -- in this process in plan order, or as Ray tasks with ``--ray`` -- and shows them on a bar with an
ETA (:func:`probes.engine.eta_s`, from the run's own cost rates).

The plan -- settings, parts, checkpoints, :data:`FINETUNE_FRACTION`, units, estimates -- is
:mod:`probes.onpolicy_plan`; the unit kinds' real work is :class:`probes.onpolicy_work.Library` (a
caller, a test, may pass another :class:`probes.onpolicy_work.Work`); the tables
(:mod:`probes.onpolicy_tables`) hold numbers only, and ``reports.onpolicy`` formats them with their
readings.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import check_request
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from probes import engine
from probes.ablate import MAIN_CHECKPOINTS, Cell, checkpoint_sidecar
from probes.common import open_run, provenance
from probes.engine import clock
from probes.onpolicy_plan import (
    BUDGET_PARTS,
    BUDGETS_S,
    KINDS,
    OFFLINE,
    PARTS,
    PROBE,
    VARIANTS,
    OnPolicyPlan,
    OnPolicySettings,
    Unit,
    outline,
    unit_seconds,
    variant_steps,
)
from probes.onpolicy_tables import build_tables
from probes.onpolicy_work import Library, Work
from probes.study import Scale, StudySettings, measure_costs, resolve_scale, seconds_per_step

DEFAULTS = OnPolicySettings()
"""The study's settings when a call names none."""


def _demo_frames(run: RunDir) -> int:
    """Frames of the training demonstrations (what grounded futures are computed for)."""
    from eva_lab.data.demos import DemoFile

    with DemoFile(run.demos) as demos:
        return sum(len(demos.read(key, images=False).actions) for key in demos.keys())


def _check_run(run: RunDir, config: EvaConfig, settings: OnPolicySettings, scale: Scale) -> int:
    """What the plan's evaluations ask of the run (K, workers, tasks, splits), before anything runs; the tasks."""
    request = scale.settings.request(Cell("check", OFFLINE, "proposal"), None)
    tasks = check_request(run, request)
    if settings.validation:
        check_request(run, replace(request, split="validation"))
    if not config.refiner.use_future:
        raise ValueError(
            f"the on-policy study trains and measures refiners that read a future, but {run.root}'s reads none"
        )
    return len(tasks)


def _mark(plan: OnPolicyPlan, work: Work, before: dict[str, Any]) -> OnPolicyPlan:
    """Each unit marked done when its work is on disk and nothing it reads is about to run, with its result."""

    def held(unit: Unit) -> str:
        return "" if unit.part in plan.settings.parts else f"part {unit.part} not selected"

    marked, found = engine.mark(plan.units, lambda unit: work.status(plan, unit, before.get(unit.id, {})), held)
    return replace(plan, units=tuple(marked), found=found)


def stored_study(run: RunDir) -> dict[str, Any]:
    """``probes/onpolicy.json`` of an earlier call (empty if absent); a ``ValueError`` naming it if it is broken."""
    return engine.stored_study(run, PROBE, "an on-policy study record", "eva-lab probe onpolicy")


def plan_onpolicy(run_dir: str | Path, settings: OnPolicySettings = DEFAULTS, work: Work | None = None) -> OnPolicyPlan:
    """Every unit of the study and which are already done on disk; checks everything, runs nothing."""
    if not isinstance(settings, OnPolicySettings):
        raise ValueError(f"settings must be an OnPolicySettings, got {type(settings).__name__}")
    run, config = open_run(run_dir)
    sidecars = {name: checkpoint_sidecar(run, name) for name in dict.fromkeys((*MAIN_CHECKPOINTS, settings.checkpoint))}
    flags = {name: getattr(settings, name) for name in ("execute", "max_steps", "workers", "device")}
    scale = resolve_scale(
        run, StudySettings(episodes_per_task=settings.eval_episodes_per_task, probes=(), **flags), sidecars[OFFLINE]
    )
    tasks = _check_run(run, config, settings, scale)
    costs = measure_costs(run, sidecars, scale)
    costs = replace(costs, step_s={1: seconds_per_step(run, 1, sidecars["stage1"])[0], **costs.step_s})
    main = {f"stage{stage}": int(sidecars[f"stage{stage}"]["metadata"]["steps"]) for stage in (1, 3)}
    steps = variant_steps(main, settings.training_fraction)
    frames = _demo_frames(run) if "grounded" in settings.parts else 0
    units = [
        replace(u, estimate_s=unit_seconds(u, costs, settings, scale, tasks, frames)) for u in outline(settings, steps)
    ]
    plan = OnPolicyPlan(run, config, settings, scale, costs, sidecars, steps, tasks, tuple(units))
    return _mark(plan, work or Library(), stored_study(run).get("units", {}))


# -- execution --------------------------------------------------------------------------------------
class StudyLog(engine.StudyLog):
    """``probes/onpolicy.json`` while the study runs: the plan, each unit's record, the parts' totals, the tables."""

    def __init__(self, plan: OnPolicyPlan, before: dict[str, Any]):
        super().__init__(plan.run, PROBE)
        self.plan = plan
        self.tables: dict[str, Any] = {}
        for unit in plan.units:
            earlier = before.get(unit.id, {}) if unit.done else {}
            status = "skipped" if unit.done else "pending" if unit.part in plan.settings.parts else "not selected"
            record = {"part": unit.part, "kind": unit.kind, "status": status}
            record |= {"wall_s": 0.0, "estimate_s": unit.estimate_s, "work_s": earlier.get("work_s")}
            record["identity"] = plan.identity(unit)
            if unit.done:
                record["result"] = plan.found[unit.id]
            self.units[unit.id] = record

    def parts(self) -> dict[str, dict[str, Any]]:
        """Per part: seconds this call ran, seconds of the calls that did its units, and what is unknown or left."""
        totals = {}
        for part in PARTS:
            records = [r for r in self.units.values() if r["part"] == part]
            done = [r for r in records if r["status"] in ("ran", "skipped")]
            totals[part] = {
                "selected": part in self.plan.settings.parts,
                "wall_s": sum(r["wall_s"] for r in records),
                "work_s": sum(r["work_s"] for r in done if r["work_s"] is not None),
                "units": len(records),
                "work_unknown": sum(r["work_s"] is None for r in done),
                "left": len(records) - len(done),
            }
        return totals

    def budgets(self) -> dict[str, dict[str, Any]]:
        """Each of the study's budgets against the work seconds of its parts (``complete``: every unit done)."""
        parts, out = self.parts(), {}
        for name, members in BUDGET_PARTS.items():
            work = sum(parts[p]["work_s"] for p in members)
            out[name] = {"parts": list(members), "budget_s": BUDGETS_S[name], "work_s": work,
                         "within": work <= BUDGETS_S[name], "complete": all(parts[p]["left"] == 0 for p in members),
                         "work_unknown": sum(parts[p]["work_unknown"] for p in members)}  # fmt: skip
        return out

    def content(self, complete: bool) -> dict[str, Any]:
        plan = self.plan
        sidecars = {n: s for n in _checkpoints() if (s := valid_sidecar(plan.run.checkpoint(n))) is not None}
        return {
            **plan.to_dict(),
            "units": self.units,
            "skipped": [unit.id for unit in plan.units if unit.done],
            "parts": self.parts(),
            "budgets": self.budgets(),
            "wall_s": time.perf_counter() - self.started,
            "tables": self.tables,
            "complete": complete,
            "provenance": {
                **provenance(plan.run, plan.config, sidecars, plan.settings.seed),
                "machine": engine.machine(),
            },
        }


def _checkpoints() -> tuple[str, ...]:
    return (*MAIN_CHECKPOINTS, *VARIANTS)


@dataclass(frozen=True)
class OnPolicyStudyResult:
    """A finished study: its plan, each unit's record, the parts' totals and budgets, the tables, where it wrote."""

    plan: OnPolicyPlan
    units: dict[str, dict[str, Any]]
    parts: dict[str, dict[str, Any]]
    budgets: dict[str, dict[str, Any]]
    tables: dict[str, Any]
    path: Path
    wall_s: float = 0.0
    ran: list[str] = field(default_factory=list)

    @property
    def skipped(self) -> list[str]:
        return [uid for uid, record in self.units.items() if record["status"] == "skipped"]


def run_onpolicy_study(
    run_dir: str | Path,
    settings: OnPolicySettings = DEFAULTS,
    progress: bool = True,
    work: Work | None = None,
    runner: engine.Executor | None = None,
) -> OnPolicyStudyResult:
    """Plan the study, run every pending unit part by part and write ``probes/onpolicy.json`` after each (and the
    tables after each part). ``work`` does the units (default :class:`Library`); ``runner`` runs them
    (:mod:`probes.engine`; default in-process, in plan order)."""
    work = work or Library()
    plan = plan_onpolicy(run_dir, settings, work)
    log = StudyLog(plan, stored_study(plan.run).get("units", {}))
    log.tables = build_tables(plan.run, log.results())
    log.write()
    ran: list[str] = []
    with engine.Progress(plan.pending, KINDS, progress, name=PROBE) as bar:
        for part in plan.settings.parts:
            units = [u for u in plan.pending if u.part == part]
            ran += engine.execute(
                units, lambda unit, restart: work.run(plan, unit, restart, progress), log, bar, runner
            )
            log.tables = build_tables(plan.run, log.results())
            log.write()
    path = log.write(complete=True)
    return OnPolicyStudyResult(
        plan, log.units, log.parts(), log.budgets(), log.tables, path, time.perf_counter() - log.started, ran
    )


# -- the command ------------------------------------------------------------------------------------
def command(
    run: Path,
    checkpoint: str = "stage3",
    episodes_per_task: int = 20,
    beta: float = 0.5,
    samples: int = 1,
    training_fraction: float = 1.0,
    validation: bool = True,
    parts: tuple[str, ...] = PARTS,
    eval_episodes_per_task: int | None = None,
    execute: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    device: str = "cpu",
    frames: int = 200,
    visited: int = 200,
    seed: int = 0,
    ray: str | None = None,
) -> int:
    """The on-policy study: on-policy correction data, grounded futures and the world model on visited states.

    Collects one on-policy round, fine-tunes stage3 into stage3-onpolicy+finetune, stage3-future-true /
    -mix+finetune and stage3-wm-onpolicy+finetune (with stage1-onpolicy, a fine-tune of stage2's world
    model), and into the control stage3-finetune (its own data, the same steps), evaluates them paired
    with the Stage 2 proposal, Stage 3 and the control on the demo's test starts and measures the
    exposure gap. Skips what exists and resumes after a kill. Writes
    probes/onpolicy.json (the report's on-policy section reads it).

    Args:
        run: The run directory (runs/NAME), after `eva-lab demo`.
        checkpoint: The checkpoint that collects the on-policy round.
        episodes_per_task: On-policy episodes per task (demonstration-range seeds, >= 1).
        beta: DAgger mixing: probability that a decision executes the expert's chunk, in [0, 1].
        samples: Proposal samples per demonstration frame with a grounded (true) future (>= 1).
        training_fraction: Share of the study's training steps every variant trains for, in (0, 1] (1: every
            variant, a fine-tune, trains a quarter of its stage's main steps).
        validation: Also evaluate the on-policy part on the validation starts.
        parts: Parts to run (onpolicy, grounded, world_model).
        eval_episodes_per_task: Seeded test starts per task and cell (>= 1); default: the demo evaluation's.
        execute: K, actions executed per decision (1 <= K <= H); default: the demo evaluation's.
        max_steps: Episode time limit (>= 1); default: the demo evaluation's.
        workers: Rollout processes per evaluation; default: the demo evaluation's.
        device: Torch device of the evaluations (one this machine has).
        frames: Held-out demonstration frames of each exposure measurement (>= 1).
        visited: Closed-loop states of each exposure measurement (>= 1).
        seed: Seed of the on-policy round, the exposure frames' noise and the bootstraps (>= 0).
        ray: Run the units as tasks on this Ray cluster (auto: the running one; local: a new one on this
            machine; or host:port) instead of one after the other in this process (needs the ray extra).
    """
    from rich.console import Console

    settings = OnPolicySettings(
        checkpoint=checkpoint,
        episodes_per_task=episodes_per_task,
        beta=beta,
        samples=samples,
        training_fraction=training_fraction,
        validation=validation,
        parts=parts,
        eval_episodes_per_task=eval_episodes_per_task,
        execute=execute,
        max_steps=max_steps,
        workers=workers,
        device=device,
        frames=frames,
        visited=visited,
        seed=seed,
    )
    result = run_onpolicy_study(run, settings, runner=engine.executor(ray))
    console = Console()
    for row in result.tables.get("success", {}).get("rows", []):
        rate = row["test"]["success"]
        console.print(f"{row['label']}: {rate['rate']:.1%} [{rate['low']:.1%}, {rate['high']:.1%}] n={rate['n']}")
    for name, budget in result.budgets.items():
        verdict = "within" if budget["within"] else "over"
        console.print(f"budget {name}: {clock(budget['work_s'])} of {clock(budget['budget_s'])} ({verdict})")
    console.print(
        f"probe onpolicy: {len(result.ran)} units ran, {len(result.skipped)} skipped in {clock(result.wall_s)}; "
        f"wrote {result.path}"
    )
    return 0
