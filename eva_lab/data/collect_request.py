"""What ``eva-lab collect`` is asked, checked before any work: the numbers, the tasks, the seeds' room,
the start perturbation, the set's settings, and agreement with what the run already stores.

Each check raises ``ValueError`` naming the value and what was expected before any file is created, so a
refused collection leaves the run as it was (:mod:`eva_lab.data.collect`, "One set per folder").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eva_lab.data.demos import DemoFile
from eva_lab.data.workers import check_workers
from eva_lab.envs.base import (
    DEMO_SEED_OFFSET,
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    ONPOLICY_SEED_OFFSET,
    check_resolution,
)
from eva_lab.envs.make import check_perturbation
from eva_lab.envs.metaworld_env import canonical_task, suite_tasks
from eva_lab.envs.perturb import PHYSICAL, as_perturbation
from eva_lab.run import RunDir
from eva_lab.validate import is_number, non_negative_int, positive_int

MAX_ATTEMPTS_FACTOR = 3
"""Attempts per task are capped at this multiple of ``episodes_per_task``."""


def check_args(
    episodes_per_task: int,
    resolution: int,
    action_noise: float,
    settle_steps: int,
    workers: int,
    seed: int,
    held_out: bool,
) -> None:
    """Every number before any work: counts, the image size the renderer supports, workers per core, seeds."""
    positive_int("episodes_per_task", episodes_per_task)
    check_resolution("resolution", resolution)
    check_workers(workers)
    non_negative_int("settle_steps", settle_steps)
    non_negative_int("seed", seed)
    if not (is_number(action_noise) and 0 <= action_noise < 1):
        raise ValueError(f"action_noise must be a standard deviation in [0, 1), got {action_noise!r}")
    check_seed_room(seed, episodes_per_task, held_out)


def check_seed_room(seed: int, episodes_per_task: int, held_out: bool) -> None:
    """The attempt budget's seed indices must stay inside the set's own seed range."""
    budget = MAX_ATTEMPTS_FACTOR * episodes_per_task
    if held_out:
        what, first, end = "held-out", HELDOUT_SEED_OFFSET, EVAL_SEED_OFFSET
        limit = f"the evaluation seeds start at EVAL_SEED_OFFSET={EVAL_SEED_OFFSET}"
    else:
        what, first, end = "demonstration", DEMO_SEED_OFFSET, ONPOLICY_SEED_OFFSET
        limit = (
            f"the on-policy seeds start at ONPOLICY_SEED_OFFSET={ONPOLICY_SEED_OFFSET} (the held-out seeds start "
            f"at HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET} and the evaluation seeds at "
            f"EVAL_SEED_OFFSET={EVAL_SEED_OFFSET})"
        )
    if first + seed + budget > end:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs {what} seeds up to "
            f"{first + seed + budget} ({MAX_ATTEMPTS_FACTOR} attempts per episode), but {limit}; "
            "use fewer episodes or a smaller seed"
        )


def task_names(suite: str, tasks: tuple[str, ...]) -> list[str]:
    """The canonical names of ``tasks`` (each once), or the tasks of ``suite`` when none is given.

    With a LIBERO suite (``libero-object``) a task is its id or name in the suite (``0``, or
    ``libero:libero_object/0``); one set holds the tasks of one simulator (one action size)."""
    libero = suite.startswith("libero")
    if not tasks:
        return libero_backend().suite_tasks(suite) if libero else suite_tasks(suite)
    names = [_canonical(task, suite) for task in tasks]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"tasks names {repeated} more than once (given: {list(tasks)}); expected each task once")
    if len({name.startswith("libero:") for name in names}) > 1:
        raise ValueError(f"tasks {list(tasks)} mix LIBERO and Meta-World tasks; collect each into its own run")
    return names


def episodes_wanted(
    names: list[str], suite: str, episodes_per_task: int, task_episodes: tuple[str, ...]
) -> dict[str, int]:
    """Episodes to keep of each task: ``episodes_per_task``, or N where ``task_episodes`` has ``TASK=N``.

    A task named there must be one of ``names`` (in any spelling :func:`task_names` accepts for ``suite``) and be named
    once; N is a positive count. ``ValueError`` naming the entry otherwise."""
    wanted = dict.fromkeys(names, episodes_per_task)
    named: set[str] = set()
    for entry in task_episodes:
        task, sep, count = entry.rpartition("=")
        if not sep or not task or not count.isdigit() or int(count) < 1:
            raise ValueError(f"task_episodes entry {entry!r} is not TASK=N with N a positive count, e.g. reach-v3=100")
        name = _canonical(task, suite)
        if name not in wanted:
            raise ValueError(f"task_episodes entry {entry!r} names {name}, which is not collected here ({names})")
        if name in named:
            raise ValueError(f"task_episodes names {name} more than once ({list(task_episodes)}); name it once")
        named.add(name)
        wanted[name] = int(count)
    return wanted


def libero_backend() -> Any:
    """The LIBERO backend module (imported only for LIBERO tasks)."""
    from eva_lab.envs import libero_env

    return libero_env


def _canonical(task: str, suite: str) -> str:
    """A Meta-World task's ``-v3`` name, or a LIBERO task's ``libero:<suite>/<name>`` (ids resolved in ``suite``)."""
    if task.startswith("libero:"):
        return libero_backend().canonical_task(task)
    if suite.startswith("libero"):
        libero = libero_backend()
        if suite not in libero.SUITES:
            raise ValueError(f"unknown LIBERO suite {suite!r}; expected one of {sorted(libero.SUITES)}")
        return libero.canonical_task(f"libero:{libero.SUITES[suite]}/{task}")
    return canonical_task(task)


def seed_budgets(names: list[str], seed: int, wanted: dict[str, int], perturbation: str) -> dict[str, int]:
    """:func:`seed_budget` of each task for its ``wanted`` episodes."""
    return {task: seed_budget(names, seed, count, perturbation) for task, count in wanted.items()}


def seed_budget(names: list[str], seed: int, episodes_per_task: int, perturbation: str) -> int:
    """Attempts per task: ``MAX_ATTEMPTS_FACTOR * episodes_per_task``, and on LIBERO's fixed starts (no
    perturbation) no more than the init states from ``seed`` on, so no start is tried twice."""
    budget = MAX_ATTEMPTS_FACTOR * episodes_per_task
    if perturbation or not names[0].startswith("libero:"):
        return budget
    starts = libero_backend().INIT_STATES
    if seed + episodes_per_task > starts:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs LIBERO init states up to "
            f"{seed + episodes_per_task - 1}, but each task has {starts} (0 to {starts - 1}); use fewer episodes or "
            "a smaller seed, or --perturb robot:1 for fresh perturbed starts"
        )
    return min(budget, starts - seed)


def checked_perturbation(perturb: str, names: list[str]) -> str:
    """``perturb`` as ``CATEGORY:LEVEL[@SEED]`` ('' for none): a start perturbation every task's simulator supports."""
    spec = as_perturbation(perturb)
    if spec is None:
        return ""
    if spec.kind != "physical":
        raise ValueError(
            f"perturb={perturb!r} changes the {spec.kind} input, not the start; collect --perturb takes a start "
            f"perturbation ({', '.join(PHYSICAL)}); the others are for eval --perturb"
        )
    for name in names:
        check_perturbation(name, spec)
    return str(spec)


def collection_settings(
    names: list[str],
    resolution: int,
    action_noise: float,
    settle_steps: int,
    seed: int,
    held_out: bool,
    perturbation: str,
) -> dict[str, Any]:
    """The set's settings (``demos.h5`` attributes); a perturbation is named only when there is one."""
    env = "libero" if names[0].startswith("libero:") else "metaworld"
    settings: dict[str, Any] = {"env": env, "resolution": resolution, "action_noise": float(action_noise)}
    settings.update(settle_steps=settle_steps, seed=seed, split="heldout" if held_out else "train")
    settings["tasks"] = ",".join(sorted(names))
    if perturbation:
        settings["perturbation"] = perturbation
    return settings


def check_same_resolution(rundir: RunDir, resolution: int, held_out: bool) -> None:
    """``ValueError`` unless the run's other demonstration set (if collected) has images of ``resolution`` px.

    The probes encode held-out frames with the encoder and resolution the models trained with, so the
    held-out set and the training demonstrations are rendered alike.
    """
    other = rundir.demos if held_out else rundir.heldout.demos
    if not other.is_file():
        return
    with DemoFile(other) as demos:
        stored = demos.attrs.get("resolution")
    if stored is not None and stored != resolution:
        this, that = ("held-out set", "training demonstrations") if held_out else ("training set", "held-out set")
        raise ValueError(
            f"resolution={resolution} but the {that} in {other} were collected at {stored} px; "
            f"collect the {this} at --resolution {stored}"
        )


def _stored_tasks(path: Path) -> set[str]:
    """The tasks of every episode stored in ``path`` (none if absent), every episode read, so a damaged
    file is refused here (``ValueError`` naming it and how to rebuild it)."""
    if not path.is_file():
        return set()
    with DemoFile(path) as demos:
        return {demos.read(key, images=False).task for key in demos.keys()}


def check_same_tasks(path: Path, names: list[str], failed: set[tuple[str, int]]) -> None:
    """``ValueError`` unless ``path`` is absent, empty or was collected for exactly the tasks ``names``: those of
    its episodes and of its failed attempts (a task whose expert never succeeded has only those)."""
    stored = _stored_tasks(path)
    stored |= {task for task, _ in failed} if stored else set()
    if stored and stored != set(names):
        raise ValueError(
            f"{path} holds the tasks {sorted(stored)}, not {sorted(names)}; collect into it with --tasks "
            f"{' '.join(sorted(stored))} (more --episodes-per-task adds episodes), or collect other tasks "
            "into a new run directory"
        )
