"""The on-policy study's plan: its settings, parts, units and checkpoints, and what each unit should cost.

:class:`OnPolicySettings` says what to run and at what scale; :func:`outline` lists every
:class:`Unit` of the whole study in execution order (:func:`part_units` per part, each unit once);
:class:`OnPolicyPlan` holds them with the study's scale, cost rates and the main checkpoints'
sidecars; :func:`unit_seconds` is a unit's expected seconds and :func:`variant_steps` every variant's
training steps. :func:`probes.onpolicy.plan_onpolicy` builds the plan from a run.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import EvalRequest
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
from probes.ablate import Cell, scaled_steps

if TYPE_CHECKING:
    from probes.study import Costs, Scale

PROBE = "onpolicy"
"""The study's record: ``probes/onpolicy.json``."""

PARTS = ("onpolicy", "grounded", "world_model")
"""The study's parts, in the order they run (:mod:`probes.onpolicy`)."""

KINDS = ("collect", "encode", "grounded", "train", "eval", "exposure")
"""The kinds of unit."""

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


def unit_seconds(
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
