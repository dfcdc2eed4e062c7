"""``eva-lab replicate``: the headline comparisons across training seeds (docs/architecture.md, "Training seeds as
replicates").

:func:`run_replicates` trains the missing replicates of a stage (one unit of the study engine,
:mod:`probes.engine`, per checkpoint: :func:`eva_lab.train.replicate.train_replicate_checkpoint`, resumable;
in-process or on Ray), evaluates every finished replicate on the disk -- Stage 3 seeds on the run's Stage 2 and
Stage 2 seeds with their own Stage 3, whichever calls trained them -- on the demo's test starts, K,
time limit and workers (:func:`probes.study.resolve_scale`, so seed 0 reuses the demo's and the
study's evaluations), and compares, per seed and pooled (:func:`eva_lab.eval.seeds.compare_seeds`):

* Stage 3 against Stage 2 (the replicate's own Stage 2 proposal; paper Sec. 4.2's headline), and
* every other compared Stage 3 variant against the replicate's Stage 3 (the branch ablation's
  "w/o imagined future" row, paper Sec. 4.3, by default).

Each comparison's per-seed exact p-values are Holm-adjusted over every per-seed comparison of the result (one
family). The pooled difference is distinguishable across seeds when its hierarchical interval (seeds, then
starts) excludes 0. ``findings`` restates every reading of the run's own seed (overall, and per task Holm-
adjusted over the tasks) beside the same reading across seeds, with a verdict
(:func:`eva_lab.eval.findings.seed_findings`). ``probes/replicate.json`` holds the settings, the replicates, the
comparisons, the findings, this call's wall times and under ``calls`` every call's (when, what it trained, its
seconds, executor, machine and commit; a call that trains nothing keeps the earlier ones); the report's section
is :mod:`reports.replicate`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from eva_lab.eval.findings import seed_findings
from eva_lab.eval.seeds import compare_seeds, holm_over_seeds
from eva_lab.provenance import git_commit, hardware
from eva_lab.run import read_json
from eva_lab.train.replicate import (
    Replicate,
    check_main_checkpoints,
    found_replicates,
    replicate_checkpoints,
    train_replicate_checkpoint,
)
from eva_lab.validate import choice, device, optional_positive_int, positive_int
from probes import engine
from probes.ablate import BRANCH_ROWS, Cell, checkpoint_sidecar, evaluate_cell
from probes.common import open_run, provenance, write_result

PROBE = "replicate"

STAGE2_LABEL = "Stage 2 (no refiner)"

LABELS = {"": "Stage 3", **{c[len("stage3-") :]: label for label, c, *_ in BRANCH_ROWS if c.startswith("stage3-")}}
"""The branch table's row labels by Stage 3 variant ('' for ``stage3``)."""


def variant_label(variant: str) -> str:
    """The row label of a compared Stage 3 variant (the branch table's, else its checkpoint name)."""
    return LABELS.get(variant, f"stage3-{variant}")


@dataclass(frozen=True)
class ReplicateSettings:
    """What to replicate and at what scale (``None`` scale values: the run's demo evaluation's, as in the study).

    ``stage`` 3 trains Stage 3 seeds on the run's Stage 2, 2 Stage 2 seeds with their own Stage 3;
    ``seeds`` counts the run's own checkpoints as seed 0; ``variants`` are the Stage 3 variants compared
    with the main model (each replicated with it).
    """

    stage: int = 3
    seeds: int = 5
    variants: tuple[str, ...] = ("no-future",)
    episodes_per_task: int | None = None
    execute: int | None = None
    max_steps: int | None = None
    workers: int | None = None
    device: str = "cpu"
    n_boot: int = 10_000

    def __post_init__(self) -> None:
        choice("stage", self.stage, (2, 3))
        positive_int("seeds", self.seeds)
        if isinstance(self.variants, str) or "" in self.variants:
            raise ValueError(
                f"variants must be Stage 3 variant names besides the main model (e.g. no-future), got {self.variants!r}"
            )
        object.__setattr__(self, "variants", tuple(dict.fromkeys(self.variants)))
        for name in ("episodes_per_task", "execute", "max_steps", "workers"):
            optional_positive_int(name, getattr(self, name), "the run's demo evaluation's")
        device("device", self.device)
        positive_int("n_boot", self.n_boot)

    @property
    def compared(self) -> tuple[str, ...]:
        """The main model ``''`` and the compared variants."""
        return ("", *self.variants)


@dataclass(frozen=True)
class ReplicateResult:
    """What :func:`run_replicates` wrote: ``probes/replicate.json`` (``path``) and its content."""

    path: Path
    trained: list[str]
    replicates: list[dict[str, Any]]
    comparisons: dict[str, Any]
    wall_s: dict[str, float] = field(default_factory=dict)


def _scale(run: Any, settings: ReplicateSettings) -> Any:
    """The evaluations' shared settings, from the flags and the demo's evaluation (the study's rule)."""
    from probes.study import StudySettings, resolve_scale

    given = {k: getattr(settings, k) for k in ("episodes_per_task", "execute", "max_steps", "workers")}
    study = StudySettings(**given, device=settings.device, probes=())
    return resolve_scale(run, study, checkpoint_sidecar(run, "stage3"))


@dataclass(frozen=True)
class Unit:
    """A unit of the study engine (:mod:`probes.engine`): train a replicate checkpoint, or evaluate one cell."""

    id: str
    kind: str
    cell: Cell
    after: tuple[str, ...] = ()
    estimate_s: float = 1.0
    done: bool = False
    note: str = ""


def _training_units(settings: ReplicateSettings) -> list[Unit]:
    """One per checkpoint to train, in training order; a Stage 3 on a Stage 2 seed after that seed's training."""
    names = replicate_checkpoints(settings.stage, settings.seeds, settings.compared)
    units = []
    for name in names:
        upstream = [f"train {n}" for n in names if n.startswith("stage2-") and name.endswith(f"+{n}")]
        units.append(Unit(f"train {name}", "train", Cell(name, name, "refined"), tuple(upstream)))
    return units


def _cells(replicate: Replicate) -> list[Cell]:
    """The replicate's rows: its Stage 2 proposal and every compared Stage 3 variant."""
    cells = [Cell(STAGE2_LABEL, replicate.stage2, "proposal")]
    return cells + [Cell(variant_label(v), name, "refined") for v, name in replicate.stage3.items()]


def _run_units(units: list[Unit], call: engine.Call, runner: engine.Executor, progress: bool) -> dict[str, Any]:
    """Every unit through ``runner`` with a progress bar; each unit's result by id."""
    results: dict[str, Any] = {}

    def started(unit: Unit) -> bool:
        bar.start(unit)
        return False  # a replicate's training resumes, never restarts: its inputs are finished checkpoints

    def finished(unit: Unit, wall_s: float, result: Any) -> None:
        results[unit.id] = result
        bar.finish(unit, wall_s)

    with engine.Progress(units, ("train", "eval"), progress, name=PROBE) as bar:
        runner.run(units, call, started, finished)
    return results


def _train(run: Any, settings: ReplicateSettings, runner: engine.Executor, progress: bool) -> list[str]:
    """The missing replicate checkpoints trained (finished ones skipped); the names this call trained."""
    units = _training_units(settings)
    done = _run_units(units, lambda unit, _: train_replicate_checkpoint(run, unit.cell.checkpoint), runner, progress)
    return [done[unit.id].name for unit in units if done[unit.id].trained]


def _evaluate(
    run: Any, replicates: list[Replicate], scale: Any, runner: engine.Executor, progress: bool
) -> list[dict[str, str]]:
    """Every row of every replicate evaluated (an up-to-date result is reused): per replicate, label -> file."""
    units = {
        f"eval {cell.checkpoint} {cell.mode}": Unit(f"eval {cell.checkpoint} {cell.mode}", "eval", cell)
        for r in replicates
        for cell in _cells(r)
    }

    def call(unit: Unit, _: bool) -> str:
        sidecar = checkpoint_sidecar(run, unit.cell.checkpoint)
        return str(evaluate_cell(run, unit.cell, sidecar, scale.settings).path)

    files = _run_units(list(units.values()), call, runner, progress)
    return [{cell.label: files[f"eval {cell.checkpoint} {cell.mode}"] for cell in _cells(r)} for r in replicates]


def replicate_comparisons(
    files: list[dict[str, str]], replicates: list[Replicate], variants: tuple[str, ...], n_boot: int
) -> dict[str, Any]:
    """Stage 3 vs Stage 2 and every variant vs Stage 3 (``files``: each replicate's row label -> result file), per
    seed and pooled; every per-seed exact p is Holm-adjusted over all of them (one family)."""
    labels = [r.label for r in replicates]
    pairs = {f"Stage 3 vs {STAGE2_LABEL}": (STAGE2_LABEL, "Stage 3")}
    pairs |= {f"{variant_label(v)} vs Stage 3": ("Stage 3", variant_label(v)) for v in variants}
    out = {}
    for name, (a, b) in pairs.items():
        compared = compare_seeds([(f[a], f[b]) for f in files], labels, n_boot=n_boot).to_dict()
        out[name] = {"a": a, "b": b, **compared}
    holm_over_seeds(out)
    return out


def run_replicates(
    run_dir: str | Path,
    settings: ReplicateSettings = ReplicateSettings(),
    progress: bool = True,
    runner: engine.Executor | None = None,
) -> ReplicateResult:
    """Train the missing replicates, evaluate every finished one and write ``probes/replicate.json``.

    The trainings, then the evaluations, are units of the study engine run by ``runner`` (default
    in-process, in order; :class:`probes.engine.OnRay`: as Ray tasks, a Stage 3 after its Stage 2 seed).
    """
    run, config = open_run(run_dir)
    runner = runner or engine.InProcess()
    check_main_checkpoints(run)
    scale = _scale(run, settings)  # checks the scale before any training
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    start = time.perf_counter()
    trained = _train(run, settings, runner, progress)
    trained_s = time.perf_counter() - start
    replicates = found_replicates(run.root, settings.compared)
    files = _evaluate(run, replicates, scale, runner, progress)
    evaluated_s = time.perf_counter() - start - trained_s
    comparisons = replicate_comparisons(files, replicates, settings.variants, settings.n_boot)
    findings = seed_findings(comparisons)
    rows = [
        {"label": r.label, "stage2_seed": r.stage2_seed, "stage3_seed": r.stage3_seed, "files": f}
        for r, f in zip(replicates, files, strict=True)
    ]
    names = sorted({name for r in replicates for name in r.checkpoints})
    call = {
        "started": started,
        "stage": settings.stage,
        "seeds": settings.seeds,
        "trained": trained,
        "wall_s": {"train": trained_s, "evaluate": evaluated_s},
        "executor": type(runner).__name__ + (f" {runner.address}" if isinstance(runner, engine.OnRay) else ""),
        "machine": hardware(),
        "commit": git_commit(),
    }
    record = {
        "settings": {**vars(settings), "variants": list(settings.variants)},
        "scale": {**scale.settings.to_dict(), "source": scale.source},
        "trained": trained,
        "replicates": rows,
        "comparisons": comparisons,
        "findings": findings,
        "wall_s": {"train": trained_s, "evaluate": evaluated_s},
        "calls": [*earlier_calls(run), call],
        "provenance": provenance(run, config, {n: checkpoint_sidecar(run, n) for n in names}, None),
    }
    path = write_result(run, PROBE, record)
    return ReplicateResult(path, trained, rows, comparisons, record["wall_s"])


def earlier_calls(run: Any) -> list[dict[str, Any]]:
    """The calls an earlier ``probes/replicate.json`` records (oldest first), so a call that trains nothing keeps the
    times of those that trained; none when there is no readable earlier result. A result written before calls were
    recorded counts as its one call (its ``trained`` and ``wall_s``, its provenance's machine, commit and time)."""
    path = run.probe_result(PROBE)
    try:
        data = read_json(path, "replicate result") if path.is_file() else {}
    except ValueError:
        return []
    if not isinstance(data, dict):
        return []
    if "calls" not in data and isinstance(data.get("wall_s"), dict):
        made = data.get("provenance") or {}
        settings = data.get("settings") or {}
        legacy = {"finished": made.get("created"), "stage": settings.get("stage"), "seeds": settings.get("seeds")}
        trained = {"trained": data.get("trained", []), "wall_s": data["wall_s"], "executor": "not recorded"}
        return [{**legacy, **trained, "machine": made.get("hardware"), "commit": made.get("commit")}]
    calls = data.get("calls", [])
    return [c for c in calls if isinstance(c, dict)] if isinstance(calls, list) else []


def _pooled_table(comparisons: dict[str, Any]) -> Any:
    from rich.table import Table

    table = Table(title="across training seeds (hierarchical bootstrap: seeds, then starts)")
    for column in ("comparison", "seeds", "starts", "A", "B", "B - A [95% CI]", "seed share"):
        table.add_column(column, justify="left" if column == "comparison" else "right")
    for name, c in comparisons.items():
        share = "-" if c["variance"] is None else f"{c['variance']['seed_share']:.0%}"
        pooled = c["pooled"]
        table.add_row(
            name,
            str(len(c["seeds"])),
            str(c["starts"]),
            f"{c['rate_a']['mean']:.1%}",
            f"{c['rate_b']['mean']:.1%}",
            f"{100 * pooled['mean']:+.1f} [{100 * pooled['low']:+.1f}, {100 * pooled['high']:+.1f}]",
            share,
        )
    return table


def replicate(
    run: Path,
    stage: int = 3,
    seeds: int = 5,
    variants: tuple[str, ...] = ("no-future",),
    episodes_per_task: int | None = None,
    execute: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    device: str = "cpu",
    ray: str | None = None,
) -> int:
    """Train training-seed replicates of a stage, evaluate every replicate and compare across seeds.

    Writes probes/replicate.json (per-seed rows, the pooled differences with hierarchical intervals, the
    share of the spread due to the training seed); the report's "Across training seeds" section reads it.
    Resumable: finished checkpoints and evaluations are kept, an interrupted training continues.

    Args:
        run: The run directory (runs/NAME), after `eva-lab demo`.
        stage: 3: Stage 3 seeds on the run's Stage 2 (stage3-seed-K); 2: Stage 2 seeds, each with its own
            Stage 3 of the same seed (stage2-seed-K, stage3-seed-K+stage2-seed-K).
        seeds: Replicates wanted, the run's own checkpoints counted as seed 0 (5: seeds 0-4, 4 trained).
        variants: Stage 3 variants compared with Stage 3 in every replicate (none with --variants).
        episodes_per_task: Seeded test starts per task (>= 1); default: the demo evaluation's.
        execute: K, actions executed per decision (1 <= K <= H); default: the demo evaluation's.
        max_steps: Episode time limit (>= 1); default: the demo evaluation's.
        workers: Rollout processes per evaluation; default: the demo evaluation's.
        device: Torch device of training and evaluation (one this machine has).
        ray: Run the trainings and evaluations as tasks on this Ray cluster (auto: the running one; local: a
            new one on this machine; or host:port) instead of one after the other here (needs the ray extra).
    """
    from rich.console import Console

    settings = ReplicateSettings(
        stage=stage,
        seeds=seeds,
        variants=variants,
        episodes_per_task=episodes_per_task,
        execute=execute,
        max_steps=max_steps,
        workers=workers,
        device=device,
    )
    result = run_replicates(run, settings, runner=engine.executor(ray))
    console = Console()
    console.print(_pooled_table(result.comparisons))
    console.print(
        f"replicate: {len(result.replicates)} replicates, trained {len(result.trained)} checkpoints "
        f"({result.wall_s['train']:.0f} s), evaluated in {result.wall_s['evaluate']:.0f} s; wrote {result.path}"
    )
    return 0
