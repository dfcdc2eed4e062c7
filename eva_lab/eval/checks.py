"""Checking a request against the run before any rollout: the run, its checkpoint, the tasks and their starts.

:func:`planned_tasks` gives the tasks a request evaluates (its own, a suite's, or those of the
run's demonstrations), checked to have held-out starts, an environment that supports the
perturbation and enough episodes for the workers; :func:`checkpoint_sidecar` and
:func:`check_checkpoint` check the checkpoint against the run's ``config.json`` and the request;
:func:`stale_checkpoint` says which input of a checkpoint changed since it trained
(docs/architecture.md, "Measurement rules"; paper Sec. 3.6).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig
from eva_lab.envs import EVAL_SEED_OFFSET
from eva_lab.envs.perturb import Perturbation
from eva_lab.eval.request import EvalRequest
from eva_lab.run import RunDir


def _canonical(task: str) -> str:
    from eva_lab.envs.metaworld_env import canonical_task

    return task if task.startswith("libero:") else canonical_task(task)


def demo_summary(run: RunDir) -> tuple[list[str], int | None, set[int]]:
    """Tasks of the run's demos (first-seen order), their image resolution, and the seeds used."""
    from eva_lab.data.demos import DemoFile

    if not run.demos.is_file():
        return [], None, set()
    tasks: dict[str, None] = {}
    seeds: set[int] = set()
    with DemoFile(run.demos) as demos:
        resolution = demos.attrs.get("resolution")
        for key in demos.keys():
            demo = demos.read(key, images=False)
            tasks[demo.task] = None
            if demo.seed is not None:
                seeds.add(demo.seed)
        if resolution is None and demos.keys():
            first = demos.keys()[0]
            resolution = demos.read_images(first, demos.views(first)[0], 0).shape[0]
    return list(tasks), None if resolution is None else int(resolution), seeds


def _select_tasks(run: RunDir, suite: str, tasks: Sequence[str], demo_tasks: list[str]) -> list[str]:
    from eva_lab.envs.metaworld_env import suite_tasks

    if suite and tasks:
        raise ValueError(f"give either suite ({suite!r}) or tasks ({list(tasks)}), not both")
    if tasks:
        return list(dict.fromkeys(_canonical(t) for t in tasks))
    if suite:
        return suite_tasks(suite)
    if not demo_tasks:
        raise ValueError(f"{run.demos} holds no demonstrations to take the tasks from; pass --suite or --tasks")
    return demo_tasks


def open_run(run: Path | RunDir) -> RunDir:
    """The run, which must exist; its ``eval/`` must resolve inside it (results never land elsewhere)."""
    rundir = run if isinstance(run, RunDir) else RunDir(run)
    if not rundir.root.is_dir():
        raise ValueError(
            f"run directory {rundir.root} does not exist; pass the --run folder that collect and train wrote"
        )
    if not rundir.inside(rundir.eval):
        raise ValueError(
            f"{rundir.eval} resolves to {rundir.eval.resolve()}, outside the run; "
            "a run's results stay inside it -- replace the link with a folder"
        )
    return rundir


def _available(run: RunDir) -> str:
    names = sorted(
        p.name.removesuffix(".safetensors")
        for p in run.checkpoints.glob("*.safetensors")
        if not p.name.endswith(".resume.safetensors")
    )
    return f"checkpoints in {run.checkpoints}: {', '.join(names)}" if names else f"{run.checkpoints} holds none"


def checkpoint_sidecar(run: RunDir, name: str) -> dict[str, Any]:
    """The checkpoint's verified sidecar, checked against the run's ``config.json`` (before any rollout)."""
    from eva_lab.model.checkpoint import require_checkpoint
    from eva_lab.train.load import check_against_run

    hint = f"train it first (`eva-lab train --run {run.root} --stage ...`); {_available(run)}"
    sidecar = require_checkpoint(run.checkpoint(name), hint)
    if run.has_config():
        check_against_run(run.checkpoint(name), sidecar, run.config())
    return sidecar


def stale_checkpoint(run: RunDir, sidecar: dict[str, Any]) -> str:
    """Which checkpoint, ``normalization.json`` or set of demonstrations a training checkpoint read has changed since
    it trained ('' none).

    See :func:`eva_lab.train.load.stale_inputs`; a checkpoint not written by training has no recorded inputs.
    """
    from eva_lab.train.load import stale_inputs
    from eva_lab.train.variants import parse_variant

    meta = sidecar.get("metadata", {})
    if "stage" not in meta or "variant" not in meta:
        return ""
    return stale_inputs(run, parse_variant(int(meta["stage"]), str(meta["variant"])), sidecar)


def checkpoint_stage(sidecar: dict[str, Any]) -> int:
    return int(sidecar.get("metadata", {}).get("stage", 0))


def check_checkpoint(name: str, stage: int, config: EvaConfig, request: EvalRequest) -> None:
    if stage < 2:
        raise ValueError(
            f"{name!r} is a Stage {stage} checkpoint (a world model without a trained policy); "
            "evaluate a Stage 2 or Stage 3 checkpoint"
        )
    if request.mode == "refined" and stage < 3:
        raise ValueError(
            f"mode='refined' needs a Stage 3 checkpoint with a refiner, but {name!r} is Stage {stage}; "
            "use --mode proposal"
        )
    if request.execute > config.action.horizon:
        raise ValueError(
            f"execute K={request.execute} exceeds the chunk horizon H={config.action.horizon}; expected 1 <= K <= H"
        )


def _check_starts(run: RunDir, split: str, tasks: Sequence[str], demo_seeds: set[int]) -> None:
    """Evaluation starts must be held out from the demonstrations, and a validation split must exist."""
    if split == "validation" and any(task.startswith("libero:") for task in tasks):
        raise ValueError(
            "LIBERO tasks have only their 50 fixed benchmark starts (reset uses seed % 50), so there is no "
            "validation split distinct from the test starts; use --split test"
        )
    if any(seed >= EVAL_SEED_OFFSET for seed in demo_seeds):
        raise ValueError(
            f"{run.demos} has demonstrations from seeds >= EVAL_SEED_OFFSET={EVAL_SEED_OFFSET}; "
            "evaluation starts would not be held out"
        )


def planned_tasks(run: RunDir, request: EvalRequest, demo_tasks: list[str], demo_seeds: set[int]) -> list[str]:
    tasks = _select_tasks(run, request.suite, request.tasks, demo_tasks)
    _check_starts(run, request.split, tasks, demo_seeds)
    _check_workers(request, tasks)
    _check_perturbation(request.perturbation, tasks)
    return tasks


def _check_perturbation(spec: str, tasks: Sequence[str]) -> None:
    """Every task's environment supports the perturbation (as ``make_env`` checks it, but before any rollout)."""
    if not spec:
        return
    from eva_lab.envs.make import check_perturbation

    for task in tasks:
        check_perturbation(task, Perturbation.parse(spec))


def _check_workers(request: EvalRequest, tasks: Sequence[str]) -> None:
    episodes = len(tasks) * request.episodes_per_task
    if request.workers > episodes:
        raise ValueError(
            f"workers must be at most the {episodes} episode(s) of this evaluation "
            f"({len(tasks)} task(s) x {request.episodes_per_task}), got {request.workers}"
        )
