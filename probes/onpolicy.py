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

The tables (:func:`build_tables`) hold numbers only; ``reports.onpolicy`` formats them with their
readings. The unit kinds' real work is :class:`Library`; a caller (a test) may pass another
:class:`Work`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import EvalRequest, check_request, plan_evaluation, run_evaluation
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from eva_lab.validate import (
    choice,
    device,
    flag,
    is_number,
    non_negative_int,
    optional_positive_int,
    path_component,
    positive_int,
    probability,
)
from probes import engine
from probes.ablate import MAIN_CHECKPOINTS, Cell, checkpoint_sidecar, scaled_steps
from probes.common import open_run, provenance
from probes.engine import Status, clock
from probes.study import (
    Costs,
    Scale,
    StudySettings,
    measure_costs,
    resolve_scale,
    seconds_per_step,
    training_done,
)

PROBE = "onpolicy"
"""The study's record: ``probes/onpolicy.json``."""

PARTS = ("onpolicy", "grounded", "world_model")
"""The study's parts, in the order they run (module docstring)."""

KINDS = ("collect", "encode", "grounded", "train", "eval", "exposure")
"""The kinds of unit."""

RECORDED_KINDS = ("collect", "encode", "grounded", "exposure")
"""Kinds whose done-ness is their record in ``probes/onpolicy.json`` (their libraries cache their own outputs)."""

BUDGETS_S = {"onpolicy": 20 * 60.0, "grounded+world_model": 30 * 60.0}
"""The study's time budgets on this CPU for the demo's tasks, by group of parts."""

BUDGET_PARTS = {"onpolicy": ("onpolicy",), "grounded+world_model": ("grounded", "world_model")}
"""The parts each budget covers."""

OFFLINE, CONTROL, ONPOLICY = "stage3", "stage3-finetune", "stage3-onpolicy+finetune"
FUTURE_TRUE, FUTURE_MIX = "stage3-future-true+finetune", "stage3-future-mix+finetune"
WORLD_MODEL, WM_REFINER = "stage1-onpolicy", "stage3-wm-onpolicy+finetune"
"""The checkpoints of the study: the paper's refiner, the control and the variants each part trains.

Every Stage 3 variant fine-tunes the paper's refiner (``finetune``, :data:`FINETUNE_FRACTION`); the
control ``stage3-finetune`` is the same fine-tune on the paper's own data and futures, so a variant's
paired difference against it is what its data or future changed, not the extra steps."""

GROUNDED_COST = ("frames", "samples", "futures", "seconds", "seconds_by_phase", "seconds_per_future", "machine")
"""What the study keeps of the grounded futures' ``meta.json`` (their cost)."""

TRAIN_START_S = 10.0
"""Assumed seconds to start a training (episodes and earlier checkpoints loaded)."""

COLLECT_FACTOR = 1.5
"""Assumed cost of an on-policy episode against an evaluation episode (expert labels, frames stored)."""

ENCODE_FRAME_S = 0.02
"""Assumed seconds to encode one stored frame (both views)."""

ORACLE_S = 0.1
"""Assumed seconds per true future (H simulator steps, one render, one encoding)."""

EXPERT_S = 0.02
"""Assumed seconds per expert label (H scripted steps in a branch, no render)."""

FINETUNE_FRACTION = 0.25
"""Share of its stage's main steps (times ``training_fraction``) that every variant trains for.

Every variant is a fine-tune: ``stage1-onpolicy`` of Stage 2's trained world model, the Stage 3
variants and the control of the trained ``stage3`` refiner (``finetune``). Fine-tuning what the
paper trained, rather than learning from scratch, lets the whole study fit its budgets
(:data:`BUDGETS_S`; from scratch the grounded-future and world-model parts took 37.6 min of their 30 here)
while the control keeps the comparison fair. Recorded in the study's ``settings``
(``finetune_fraction``)."""


@dataclass(frozen=True)
class OnPolicySettings:
    """What to run and at what scale.

    ``checkpoint`` collects the on-policy round (``episodes_per_task`` per task, DAgger mixing
    ``beta``: the probability that the expert's action is executed, from seed ``seed``);
    ``samples`` proposal samples per frame get a grounded future; every variant (a fine-tune)
    trains for :data:`FINETUNE_FRACTION` x ``training_fraction`` x its stage's main steps;
    ``validation`` adds the validation starts to the on-policy part. ``eval_episodes_per_task``,
    ``execute``, ``max_steps`` and ``workers`` default to the demo's evaluation
    (:func:`probes.study.resolve_scale`); ``frames`` and ``visited`` are the exposure probe's
    states per source.
    """

    checkpoint: str = "stage3"
    episodes_per_task: int = 20
    beta: float = 0.5
    samples: int = 1
    training_fraction: float = 1.0
    validation: bool = True
    parts: tuple[str, ...] = PARTS
    eval_episodes_per_task: int | None = None
    execute: int | None = None
    max_steps: int | None = None
    workers: int | None = None
    device: str = "cpu"
    frames: int = 200
    visited: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        path_component("checkpoint", self.checkpoint, "a checkpoint name")
        positive_int("episodes_per_task", self.episodes_per_task)
        probability("beta", self.beta)
        positive_int("samples", self.samples)
        fraction = self.training_fraction
        if not (is_number(fraction) and 0.0 < fraction <= 1.0):
            raise ValueError(f"training_fraction must be a number in (0, 1] (1 = the main steps), got {fraction!r}")
        flag("validation", self.validation)
        if isinstance(self.parts, str) or not self.parts:
            raise ValueError(f"parts must name at least one of {list(PARTS)}, got {self.parts!r}")
        for part in self.parts:
            choice("part", part, PARTS)
        object.__setattr__(self, "parts", tuple(p for p in PARTS if p in self.parts))
        for name in ("eval_episodes_per_task", "execute", "max_steps", "workers"):
            optional_positive_int(name, getattr(self, name), "the demo evaluation's")
        device("device", self.device)
        positive_int("frames", self.frames)
        positive_int("visited", self.visited)
        non_negative_int("seed", self.seed)


# -- the plan ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unit:
    """One unit of work of ``part``: ``kind`` on ``checkpoint`` (train: for ``steps`` steps; eval: in ``mode`` on
    ``split`` with the refiner reading ``future``; eval and exposure: imagining with ``imagine_with``).

    ``after`` names the units whose output it reads; ``done`` whether its work was on disk when planned.
    """

    id: str
    part: str
    kind: str
    checkpoint: str = ""
    steps: int = 0
    mode: str = "refined"
    split: str = "test"
    future: str = "imagined"
    imagine_with: str = ""
    after: tuple[str, ...] = ()
    estimate_s: float = 0.0
    done: bool = False
    note: str = ""

    @property
    def cell(self) -> Cell:
        """The unit as a :class:`probes.ablate.Cell` (its checkpoint's stage and variant)."""
        return Cell(self.id, self.checkpoint, self.mode, None, {}, self.imagine_with)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()} | {
            "done_when_planned": self.done
        }


def eval_id(checkpoint: str, mode: str, split: str, future: str = "imagined", imagine_with: str = "") -> str:
    """``eval stage3 refined test`` (+ ``future-oracle``, ``wm-stage1-onpolicy``): an evaluation unit's id."""
    extra = (f" future-{future}" if future != "imagined" else "") + (f" wm-{imagine_with}" if imagine_with else "")
    return f"eval {checkpoint} {mode}{extra} {split}"


def exposure_id(checkpoint: str, imagine_with: str = "") -> str:
    return f"exposure {checkpoint}" + (f" wm-{imagine_with}" if imagine_with else "")


COLLECT, ENCODE, GROUND = "collect onpolicy", "encode onpolicy", "grounded futures"


def _train(part: str, checkpoint: str, after: Sequence[str], steps: dict[str, int]) -> Unit:
    return Unit(f"train {checkpoint}", part, "train", checkpoint, steps[checkpoint], after=tuple(after))


def _eval(part: str, checkpoint: str, mode: str = "refined", split: str = "test", **options: str) -> Unit:
    after = [f"train {c}" for c in (checkpoint, options.get("imagine_with", "")) if "-" in c]
    return Unit(eval_id(checkpoint, mode, split, **options), part, "eval", checkpoint, mode=mode, split=split,
                after=tuple(after), **options)  # fmt: skip


def _exposure(part: str, checkpoint: str, imagine_with: str = "") -> Unit:
    """An exposure unit; with ``imagine_with`` the paired re-decision of the plain unit's (cached) states."""
    after = tuple(f"train {c}" for c in (checkpoint, imagine_with) if "-" in c)
    after += (exposure_id(checkpoint),) if imagine_with else ()
    return Unit(exposure_id(checkpoint, imagine_with), part, "exposure", checkpoint, imagine_with=imagine_with,
                after=after)  # fmt: skip


def _data(part: str) -> list[Unit]:
    return [Unit(COLLECT, part, "collect"), Unit(ENCODE, part, "encode", after=(COLLECT,))]


def _references(part: str) -> list[Unit]:
    """The Stage 2 proposal and the offline Stage 3 on the test starts: every table's references."""
    return [_eval(part, OFFLINE, "proposal"), _eval(part, OFFLINE)]


def part_units(part: str, settings: OnPolicySettings, steps: dict[str, int]) -> list[Unit]:
    """The units of ``part`` in execution order (units shared with an earlier part included; deduplicated later)."""
    control = _train(part, CONTROL, [], steps)
    if part == "onpolicy":
        splits = ("test", "validation") if settings.validation else ("test",)
        rows = ((OFFLINE, "proposal"), (OFFLINE, "refined"), (CONTROL, "refined"), (ONPOLICY, "refined"))
        evals = [_eval(part, c, m, s) for s in splits for c, m in rows]
        return [*_data(part), control, _train(part, ONPOLICY, [ENCODE], steps), *evals,
                _exposure(part, OFFLINE), _exposure(part, ONPOLICY)]  # fmt: skip
    if part == "grounded":
        trained = [_train(part, c, [GROUND], steps) for c in (FUTURE_TRUE, FUTURE_MIX)]
        grid = [_eval(part, c, future=f) for c in (CONTROL, FUTURE_TRUE, FUTURE_MIX) for f in ("imagined", "oracle")]
        return [Unit(GROUND, part, "grounded"), control, *trained, *_references(part), *grid]
    return [
        *_data(part),
        _train(part, WORLD_MODEL, [ENCODE], steps),
        *_references(part),
        _exposure(part, OFFLINE),
        _exposure(part, OFFLINE, WORLD_MODEL),
        _eval(part, OFFLINE, imagine_with=WORLD_MODEL),
        control,
        _eval(part, CONTROL),
        _train(part, WM_REFINER, [f"train {WORLD_MODEL}"], steps),
        _eval(part, WM_REFINER),
        _exposure(part, WM_REFINER),
    ]


def outline(settings: OnPolicySettings, steps: dict[str, int]) -> list[Unit]:
    """Every unit of the whole study, in order, each once: in the first selected part that needs it, else the first
    part (so a selected part runs everything it reads, and the record always describes the whole study)."""
    units: dict[str, Unit] = {}
    for part in PARTS:
        for unit in part_units(part, settings, steps):
            first = units.setdefault(unit.id, unit)
            if part in settings.parts and first.part not in settings.parts:
                units[unit.id] = replace(first, part=part)
    return list(units.values())


@dataclass(frozen=True)
class OnPolicyPlan:
    """Every unit of the study in execution order, with the scale, the cost rates and the main checkpoints."""

    run: RunDir
    config: EvaConfig
    settings: OnPolicySettings
    scale: Scale
    costs: Costs
    sidecars: dict[str, dict[str, Any]]
    """The verified sidecars of the main checkpoints and of the collecting one."""
    steps: dict[str, int]
    """Training steps of every variant."""
    tasks: int
    """The run's tasks (those of its demonstrations)."""
    units: tuple[Unit, ...]
    found: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    """The result of every unit found done when planned (an evaluation's file, a record's result)."""

    @property
    def pending(self) -> list[Unit]:
        """The units this call runs: not done, of a selected part, in order."""
        return [unit for unit in self.units if not unit.done and unit.part in self.settings.parts]

    def eval_request(self, unit: Unit) -> EvalRequest:
        """The evaluation of an ``eval`` unit at the study's scale (the checkpoint's own Euler steps)."""
        settings = replace(self.scale.settings, split=unit.split)
        return replace(settings.request(unit.cell, None), future=unit.future)

    def identity(self, unit: Unit) -> dict[str, Any]:
        """What makes a recorded unit the same work: the settings it reads and the main checkpoints' saves."""
        s, scale = self.settings, self.scale.settings
        reads = {
            "collect": {"checkpoint": s.checkpoint, "episodes_per_task": s.episodes_per_task, "beta": s.beta,
                        "seed": s.seed, "execute": scale.execute, "max_steps": scale.max_steps},
            "grounded": {"samples": s.samples},
            "exposure": {"checkpoint": unit.checkpoint, "imagine_with": unit.imagine_with, "frames": s.frames,
                         "visited": s.visited, "seed": s.seed, "episodes_per_task": scale.episodes_per_task,
                         "max_steps": scale.max_steps},
        }  # fmt: skip
        kind = "collect" if unit.kind == "encode" else unit.kind
        saves = {name: sidecar.get("checkpoint_id") for name, sidecar in sorted(self.sidecars.items())}
        return {"kind": unit.kind, **reads.get(kind, {}), "saves": saves}

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": asdict(self.settings) | {"finetune_fraction": FINETUNE_FRACTION},
            "evaluation": {**self.scale.settings.to_dict(), "chosen": self.scale.source},
            "costs": asdict(self.costs),
            "training_steps": self.steps,
            "plan": [unit.to_dict() for unit in self.units],
            "estimate_s": {
                "all": sum(u.estimate_s for u in self.units),
                "pending": sum(u.estimate_s for u in self.pending),
            },
        }


class Work(Protocol):
    """What each kind of unit does: whether it is done (``record``: its entry in an earlier ``onpolicy.json``)
    and doing it (``restart``: a training's data changed, start it over)."""

    def status(self, plan: OnPolicyPlan, unit: Unit, record: dict[str, Any]) -> Status: ...

    def run(self, plan: OnPolicyPlan, unit: Unit, restart: bool, progress: bool) -> dict[str, Any] | None: ...


def _relative(run: RunDir, path: Path) -> str:
    return str(Path(path).relative_to(run.root))


def _measured_saves(run: RunDir, result: dict[str, Any]) -> bool:
    """Whether an exposure result was measured with the checkpoint saves now on disk."""
    recorded = result.get("provenance", {}).get("checkpoints", {})
    return bool(recorded) and all(
        entry.get("checkpoint_id") is not None
        and entry.get("checkpoint_id") == (valid_sidecar(run.checkpoint(name)) or {}).get("checkpoint_id")
        for name, entry in recorded.items()
    )


class Library:
    """The real work: the on-policy, grounded-future, training, evaluation and exposure libraries."""

    def status(self, plan: OnPolicyPlan, unit: Unit, record: dict[str, Any]) -> Status:
        run = plan.run
        if unit.kind == "train":
            done, note = training_done(run, unit)
            return Status(done, note, self._trained(run, unit) if done else None)
        if unit.kind == "eval":
            evaluation = plan_evaluation(run, plan.eval_request(unit))
            if evaluation.existing is not None:
                return Status(True, "reused", {"file": _relative(run, evaluation.path)})
            resumes = f"resumes {evaluation.resumed_episodes} finished episodes" if evaluation.finished else ""
            return Status(False, resumes)
        same = record.get("status") in ("ran", "skipped") and record.get("identity") == plan.identity(unit)
        result = record.get("result")
        if same and unit.kind == "collect":
            same = run.onpolicy.demos.is_file()
        if same and unit.kind == "exposure":
            same = isinstance(result, dict) and _measured_saves(run, result)
        return Status(True, "recorded as done", result) if same else Status(False)

    @staticmethod
    def _trained(run: RunDir, unit: Unit) -> dict[str, Any]:
        sidecar = checkpoint_sidecar(run, unit.checkpoint)
        return {"steps": sidecar["metadata"]["steps"], "checkpoint_id": sidecar.get("checkpoint_id")}

    def run(self, plan: OnPolicyPlan, unit: Unit, restart: bool, progress: bool) -> dict[str, Any] | None:
        run, s, scale = plan.run, plan.settings, plan.scale.settings
        if unit.kind == "collect":
            from eva_lab.data.onpolicy import collect_onpolicy

            summary = collect_onpolicy(
                run.root,
                checkpoint=s.checkpoint,
                episodes_per_task=s.episodes_per_task,
                beta=s.beta,
                seed=s.seed,
                max_steps=scale.max_steps,
                execute=scale.execute,
                workers=min(scale.workers, s.episodes_per_task * plan.tasks),
                progress=progress,
            )
            return summary.to_dict()
        if unit.kind == "encode":
            from eva_lab.encoders.cache import encode_features

            encode_features(run.root)
            return None
        if unit.kind == "grounded":
            from eva_lab.train.grounded import ensure_grounded

            meta = ensure_grounded(run.root, samples=s.samples, progress=progress, workers=scale.workers).meta
            return {key: meta[key] for key in GROUNDED_COST}
        if unit.kind == "train":
            from eva_lab.train.pipeline import train_checkpoint

            cell = unit.cell
            train_checkpoint(
                run.root,
                stage=cell.stage,
                variant=cell.variant,
                steps=unit.steps,
                restart=restart,
                grounded_samples=s.samples,  # the future-* variants read the P proposals the grounded unit cached
                replace=True,  # the plan announced a finished checkpoint of other steps as replaced
            )
            return self._trained(run, unit)
        if unit.kind == "eval":
            result = run_evaluation(run, plan.eval_request(unit))
            return {"file": _relative(run, result.path)}
        from probes.exposure import measure_exposure

        measured = measure_exposure(
            run.root,
            checkpoint=unit.checkpoint,
            frames=s.frames,
            visited=s.visited,
            episodes_per_task=scale.episodes_per_task,
            max_steps=scale.max_steps,
            seed=s.seed,
            progress=progress,
            imagine_with=unit.imagine_with,
        )
        return {key: value for key, value in measured.to_dict().items() if key != "episodes"} | {
            "episodes": len(measured.episodes)
        }


def _estimate(
    unit: Unit, plan_costs: Costs, settings: OnPolicySettings, scale: Scale, tasks: int, frames: int
) -> float:
    """Seconds the unit is expected to take, from the run's own cost rates (:func:`probes.study.measure_costs`)."""
    s = scale.settings
    episode = plan_costs.episode_s
    if unit.kind == "collect":
        return COLLECT_FACTOR * episode["refined"] * settings.episodes_per_task * tasks / s.workers
    if unit.kind == "encode":
        return ENCODE_FRAME_S * settings.episodes_per_task * tasks * (s.max_steps or 500)
    if unit.kind == "grounded":
        return ORACLE_S * frames * settings.samples
    if unit.kind == "train":
        return TRAIN_START_S + plan_costs.step_s[unit.cell.stage] * unit.steps
    if unit.kind == "exposure" and unit.imagine_with:  # re-decides the cached states of the unit it comes after
        return plan_costs.decision_s * (settings.frames + settings.visited)
    rollouts = episode[unit.mode] * s.episodes_per_task * tasks
    if unit.kind == "eval":
        return rollouts * (2.0 if unit.future == "oracle" else 1.0) / s.workers
    return rollouts + ORACLE_S * (settings.frames + settings.visited) + EXPERT_S * settings.visited


VARIANTS = (CONTROL, ONPOLICY, FUTURE_TRUE, FUTURE_MIX, WORLD_MODEL, WM_REFINER)
"""The checkpoints the study trains."""


def variant_steps(main: dict[str, int], training_fraction: float) -> dict[str, int]:
    """Training steps of every variant from the main checkpoints' (``stage1``, ``stage3``): a
    :data:`FINETUNE_FRACTION` x ``training_fraction`` share of its stage's."""
    share = FINETUNE_FRACTION * training_fraction
    return {name: scaled_steps(main[name.split("-", 1)[0]], share) for name in VARIANTS}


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


def plan_onpolicy(
    run_dir: str | Path, settings: OnPolicySettings = OnPolicySettings(), work: Work | None = None
) -> OnPolicyPlan:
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
        replace(u, estimate_s=_estimate(u, costs, settings, scale, tasks, frames)) for u in outline(settings, steps)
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
    settings: OnPolicySettings = OnPolicySettings(),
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


# -- tables (numbers; reports.onpolicy formats them and reads them) ----------------------------------
SUCCESS_ROWS = (("Stage 2 proposal", OFFLINE, "proposal"), ("Stage 3 (offline refiner)", OFFLINE, "refined"),
                ("Stage 3 fine-tuned on its own data (control)", CONTROL, "refined"),
                ("Stage 3 fine-tuned with on-policy data", ONPOLICY, "refined"))  # fmt: skip
"""Table (a): label, checkpoint, mode."""

EXPOSURE_ROWS = (("Stage 3 (offline refiner)", OFFLINE), ("Stage 3 fine-tuned with on-policy data", ONPOLICY))
"""Table (b): label, checkpoint."""

GRID_ROWS = (("imagined (the control)", CONTROL), ("true", FUTURE_TRUE), ("mix", FUTURE_MIX))
"""Table (c): the future the fine-tune trained on and its checkpoint; the columns are the test-time futures."""

TEST_FUTURES = ("imagined", "oracle")
"""Table (c)'s columns: the future the refiner reads at test time."""

WM_ROWS = (
    ("before", "Stage 2 co-trained WM (Stage 3's own)", OFFLINE, ""),
    ("after", "stage1-onpolicy WM swapped in, same states", OFFLINE, WORLD_MODEL),
    ("difference", "paired difference (swapped - own)", OFFLINE, WORLD_MODEL),
    ("retrained", "stage1-onpolicy WM, refiner fine-tuned with it (its own visited states)", WM_REFINER, ""),
)
"""Table (d): each row's kind, label, checkpoint and the world model it imagines with (empty: its own)."""


def eval_cell(run: RunDir, file: str, against: dict[str, str]) -> dict[str, Any]:
    """One evaluation as a table cell: its file, success (Wilson), mean refinement size with a bootstrap interval
    over episodes, and the paired difference (McNemar, bootstrap; :func:`eva_lab.eval.compare.compare`) against
    each of ``against`` (name -> file; the file itself is left out)."""
    from eva_lab.eval.compare import compare
    from eva_lab.eval.evaluate import load_result
    from probes.verify import episode_bootstrap

    data = load_result(run.root / file)
    cell = {
        "file": file,
        "success": data["overall"]["success"],
        "refinement": episode_bootstrap([e.get("refinement", []) for e in data["episodes"]]),
        "vs": {},
    }
    for name, other in against.items():
        if other != file:
            cell["vs"][name] = compare(run.root / other, run.root / file).to_dict()["overall"]
    return cell


def _files(results: dict[str, dict[str, Any] | None], ids: Sequence[str]) -> list[str] | None:
    """The eval files of ``ids``, or None while any of them has no result."""
    files = [(results.get(uid) or {}).get("file") for uid in ids]
    return None if any(f is None for f in files) else files


def success_table(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (a): per row and split, success and refinement size, paired against Stage 3, the proposal and the
    control."""
    splits = {}
    for split in ("test", "validation"):
        files = _files(results, [eval_id(c, m, split) for _, c, m in SUCCESS_ROWS])
        if files is not None:
            against = {"stage3": files[1], "proposal": files[0], "control": files[2]}
            splits[split] = [eval_cell(run, f, against) for f in files]
    if "test" not in splits:
        return None
    rows = [{"label": label, "checkpoint": c, "mode": m} for label, c, m in SUCCESS_ROWS]
    for split, cells in splits.items():
        for row, cell in zip(rows, cells):
            row[split] = cell
    return {"rows": rows, "splits": list(splits)}


def _exposure_all(result: dict[str, Any]) -> dict[str, Any]:
    """The ``all`` row of an exposure result, with its settings' scale."""
    row = result["rows"][-1]
    settings = result["settings"]
    scale = {k: settings.get(k) for k in ("decisions", "visited", "frames", "moved_threshold_m", "imagine_with")}
    return {k: row[k] for k in ("demonstration", "visited", "gap")} | {"scale": scale}


def exposure_table(results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (b): the exposure gap (``all`` row) of the offline and the on-policy refiner."""
    found = [results.get(exposure_id(c)) for _, c in EXPOSURE_ROWS]
    if any(r is None for r in found):
        return None
    return {
        "rows": [{"label": label, "checkpoint": c} | _exposure_all(r) for (label, c), r in zip(EXPOSURE_ROWS, found)]
    }


def grid_table(
    run: RunDir, results: dict[str, dict[str, Any] | None], grounded: dict[str, Any] | None
) -> dict[str, Any] | None:
    """Table (c): train future x test future, each cell paired with Stage 3 imagining (the paper), the control
    imagining and the proposal, an oracle cell also with the same refiner imagining (``imagined``); ``cost`` is the
    grounded futures' record."""
    ids = [eval_id(c, "refined", "test", future=f) for _, c in GRID_ROWS for f in TEST_FUTURES]
    files = _files(results, [eval_id(OFFLINE, "proposal", "test"), eval_id(OFFLINE, "refined", "test"), *ids])
    if files is None:
        return None
    against = {"stage3": files[1], "proposal": files[0], "control": files[2]}
    rows = []
    for i, (label, checkpoint) in enumerate(GRID_ROWS):
        imagined, oracle = files[2 + 2 * i : 4 + 2 * i]
        cells = {
            "imagined": eval_cell(run, imagined, against),
            "oracle": eval_cell(run, oracle, against | {"imagined": imagined}),
        }
        rows.append({"label": label, "checkpoint": checkpoint, "cells": cells})
    return {"rows": rows, "cost": grounded}


def world_model_table(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (d): the world model on visited states, rows of :data:`WM_ROWS`.

    ``before``, ``after`` and ``difference`` come from the paired exposure unit (the offline Stage 3's
    visited states decided with its own world model, then again with ``stage1-onpolicy`` imagining;
    :mod:`probes.exposure`): imagination error, copy-current and refinement gain, all / moved / still, on
    exactly the same states; ``retrained`` is ``stage3-wm-onpolicy``'s exposure on the states it visits.
    ``success``: the closed-loop evaluation of each configuration (the swap's is Stage 3 imagining with
    the on-policy world model), paired with the proposal, Stage 3 and the control; the difference row's
    ``paired_success`` is the swap against Stage 3.
    """
    paired, retrained = results.get(exposure_id(OFFLINE, WORLD_MODEL)), results.get(exposure_id(WM_REFINER))
    ids = [eval_id(OFFLINE, "refined", "test", imagine_with=wm) for wm in ("", WORLD_MODEL)]
    ids += [eval_id(c, "refined", "test") for c in (CONTROL, WM_REFINER)]
    files = _files(results, [eval_id(OFFLINE, "proposal", "test"), *ids])
    if files is None or retrained is None or (paired or {}).get("paired") is None:
        return None
    against = {"stage3": files[1], "proposal": files[0], "control": files[3]}
    own, swapped, wm = (eval_cell(run, file, against) for file in (files[1], files[2], files[4]))
    comparison = paired["paired"]["rows"][-1]["visited"]
    visited = {"before": _exposure_all(paired)["visited"], "after": comparison["after"],
               "difference": comparison["difference"], "retrained": _exposure_all(retrained)["visited"]}  # fmt: skip
    success = {"before": own, "after": swapped, "difference": None, "retrained": wm}
    rows = [
        {"kind": kind, "label": label, "checkpoint": checkpoint, "imagine_with": imagine_with,
         "visited": visited[kind], "success": success[kind]}
        for kind, label, checkpoint, imagine_with in WM_ROWS
    ]  # fmt: skip
    rows[2]["paired_success"] = swapped["vs"]["stage3"]
    return {"rows": rows, "scale": _exposure_all(paired)["scale"], "retrained_scale": _exposure_all(retrained)["scale"]}


PART_OF_TABLE = {"success": "onpolicy", "exposure": "onpolicy", "grid": "grounded", "world_model": "world_model"}
"""The part whose units each table needs (the last of them, for a table that reads several)."""


def build_tables(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any]:
    """Every table whose units have all finished (``results``: unit id -> result), by name."""
    tables = {
        "success": success_table(run, results),
        "exposure": exposure_table(results),
        "grid": grid_table(run, results, results.get(GROUND)),
        "world_model": world_model_table(run, results),
    }
    return {name: table for name, table in tables.items() if table is not None}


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
