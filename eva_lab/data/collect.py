"""``eva-lab collect``: expert demonstrations from Meta-World's scripted policies.

Each episode starts from a seeded fresh start, is driven by the task's scripted expert
(optionally with clipped Gaussian action noise) and is kept from the first observation until
``settle_steps`` steps after the task first succeeds. An attempt that never succeeds within
the task's time limit is dropped, recorded as a failure, and replaced by the next seed.

Seeds: task ``t``'s attempts use demonstration seeds ``demo_seed(seed + k)`` for
k = 0, 1, ... in order (always the smallest untried one), so the kept set is the same for any
number of workers and stays in the demonstration range ``[0, ONPOLICY_SEED_OFFSET)``, below the
on-policy, held-out and evaluation ranges. At most ``MAX_ATTEMPTS_FACTOR * episodes_per_task``
attempts are made per task.

Held-out set (``held_out=True``, ``eva-lab collect --held-out``): the same collection with seeds
``heldout_seed(seed + k)`` in ``[HELDOUT_SEED_OFFSET, EVAL_SEED_OFFSET)`` into the run-shaped
folder ``RUN/heldout/`` (:attr:`eva_lab.run.RunDir.heldout`: its own ``demos.h5`` and
``collect.json``). No training step reads that folder, so fidelity, invariance and heatmaps
measure frames that no model (world model, policy, refiner, decoder) trained on, from starts
that are no evaluation start either (docs/architecture.md, "Data splits"). The two
sets share one image resolution, since the probes encode both with the run's encoder.

On-policy correction data (``eva-lab collect --on-policy CHECKPOINT``): a checkpoint's own
closed-loop episodes, mixed with the scripted expert and labelled by it at every decision, into
``RUN/onpolicy/`` from on-policy seeds; :mod:`eva_lab.data.onpolicy` does the work.

One set per folder: a ``demos.h5`` holds the tasks and settings it was collected with (file
attributes, ``tasks`` among them), and a collection with other tasks or settings into it is refused,
naming both, before anything is written (collect them into a new run directory). Every stored
episode is read before the first attempt, so a damaged file is refused before anything is added.
``collect.json`` describes everything stored; its ``calls`` keep the work of every call (the earlier
ones read back from the previous ``collect.json``), ``this_call`` the latest.

Resume: every finished attempt is committed at once to ``demos.h5.parts/``; only a collection
that runs to its end merges them into ``demos.h5`` (in (task, seed) order), so a killed or failed
collection publishes nothing a later step would accept, and rerunning it ends with the same
``demos.h5``, byte for byte in every episode, as an uninterrupted run. Every number is checked
before any file is created.

:func:`collect_demos` is the library function (it returns a :class:`CollectSummary` and prints
nothing); :func:`collect` is the ``eva-lab collect`` command over it, which writes the summary
to ``collect.json`` and prints one line (docs/architecture.md, "Commands and entry points").

Its parts, a module each: the request's checks (:mod:`eva_lab.data.collect_request`), one attempt of the
expert (:mod:`eva_lab.data.expert_rollout`), the attempts' seeds and worker pool
(:mod:`eva_lab.data.collect_pool`) and what ``collect.json`` says (:mod:`eva_lab.data.collect_summary`).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from eva_lab.data.collect_pool import SeedPlan, first_attempts, run_attempts
from eva_lab.data.collect_request import (
    check_args,
    check_same_resolution,
    check_same_tasks,
    check_seed_room,
    checked_perturbation,
    collection_settings,
    episodes_wanted,
    seed_budgets,
    task_names,
)
from eva_lab.data.collect_summary import (
    CollectSummary,
    call_stats,
    earlier_calls,
    libero_starts,
    per_task_summary,
    seeds_text,
    totals,
)
from eva_lab.data.demos import DemoWriter
from eva_lab.data.expert_rollout import release_env
from eva_lab.envs.base import demo_seed, heldout_seed
from eva_lab.run import RunDir, atomic_write_json
from eva_lab.validate import flag


def collect_demos(
    run: Path,
    suite: str = "mt10",
    episodes_per_task: int = 10,
    resolution: int = 128,
    action_noise: float = 0.0,
    settle_steps: int = 5,
    workers: int = 1,
    seed: int = 0,
    tasks: tuple[str, ...] = (),
    held_out: bool = False,
    perturb: str = "",
    task_episodes: tuple[str, ...] = (),
) -> CollectSummary:
    """Collect scripted-expert demonstrations into the run's ``demos.h5`` (resumable); prints nothing.

    With ``held_out`` the episodes go to the held-out set ``RUN/heldout/demos.h5`` from held-out
    seeds (module docstring). The arguments are those of :func:`collect`. Returns the summary over
    everything stored (this call and earlier ones) plus this call's work (``this_call``).
    """
    flag("held_out", held_out)
    check_args(episodes_per_task, resolution, action_noise, settle_steps, workers, seed, held_out)
    names = task_names(suite, tasks)
    wanted = episodes_wanted(names, suite, episodes_per_task, task_episodes)
    check_seed_room(seed, max(wanted.values()), held_out)
    perturbation = checked_perturbation(perturb, names)
    budget = seed_budgets(names, seed, wanted, perturbation)
    rundir = RunDir(run)
    target = rundir.heldout if held_out else rundir
    settings = collection_settings(names, resolution, action_noise, settle_steps, seed, held_out, perturbation)
    writer = DemoWriter(target.demos, attrs=settings)  # reads (and checks) what is there, creates nothing
    check_same_resolution(rundir, resolution, held_out)
    check_same_tasks(target.demos, names, writer.failed)
    plan = SeedPlan(names, writer, seed, budget, heldout_seed if held_out else demo_seed)
    queue = first_attempts(plan, writer, wanted)
    started = time.perf_counter()
    options = (resolution, float(action_noise), settle_steps, perturbation)
    try:
        tally = run_attempts(queue, plan, writer, workers, options)
    finally:
        if workers == 1:
            release_env()
    # Only a collection that ran to its end merges; an interrupted one leaves its episodes in demos.h5.parts/
    # (resumed by the next call), so demos.h5 never holds the output of a failed step.
    path = writer.close()
    per_task = per_task_summary(path, names, writer.failed)
    wall = time.perf_counter() - started
    return CollectSummary(
        per_task=per_task,
        **totals(per_task, wanted),
        settings=settings,
        suite=suite if not tasks else None,
        episodes_per_task=episodes_per_task,
        task_episodes={task: count for task, count in wanted.items() if count != episodes_per_task},
        workers=workers,
        seeds=seeds_text(seed, held_out) + (libero_starts(perturbation) if settings["env"] == "libero" else ""),
        this_call=(this_call := call_stats(tally, wall)),
        calls=[*earlier_calls(target.collect_summary), asdict(this_call)],
        file_size_bytes=path.stat().st_size,
    )


DEMO_EPISODES_PER_TASK = 10
"""``eva-lab collect``'s default number of demonstrations per task."""

ONPOLICY_EPISODES_PER_TASK = 20
"""``eva-lab collect --on-policy``'s default number of on-policy episodes per task."""

_DEMO_DEFAULTS = {
    "suite": "mt10",
    "resolution": 128,
    "action_noise": 0.0,
    "settle_steps": 5,
    "tasks": (),
    "held_out": False,
    "perturb": "",
    "task_episodes": (),
}
"""The demonstration-only flags of ``collect`` and their defaults (an on-policy collection takes none of them)."""

_ONPOLICY_DEFAULTS = {"beta": 0.5, "execute": 8, "max_steps": None}
"""The on-policy-only flags of ``collect`` and their defaults."""


def _check_flags(on_policy: str, given: dict[str, Any]) -> None:
    """``ValueError`` naming the flags given for the other kind of collection (demonstrations vs on-policy)."""
    foreign = _DEMO_DEFAULTS if on_policy else _ONPOLICY_DEFAULTS
    changed = sorted(name for name, default in foreign.items() if given[name] != default)
    if not changed:
        return
    flags = ", ".join("--" + name.replace("_", "-") for name in changed)
    one = len(changed) == 1
    if on_policy:
        raise ValueError(
            f"{flags} {'does' if one else 'do'} not apply to --on-policy {on_policy}: an on-policy collection rolls "
            f"out the run's own tasks at the resolution of its demonstrations; drop {'it' if one else 'them'}"
        )
    raise ValueError(
        f"{flags} {'applies' if one else 'apply'} to on-policy collection only; add --on-policy CHECKPOINT or drop "
        f"{'it' if one else 'them'}"
    )


def collect(
    run: Path,
    suite: str = "mt10",
    episodes_per_task: int | None = None,
    resolution: int = 128,
    action_noise: float = 0.0,
    settle_steps: int = 5,
    workers: int = 1,
    seed: int = 0,
    tasks: tuple[str, ...] = (),
    held_out: bool = False,
    perturb: str = "",
    on_policy: str = "",
    beta: float = 0.5,
    execute: int = 8,
    max_steps: int | None = None,
    task_episodes: tuple[str, ...] = (),
) -> int:
    """Collect scripted-expert demonstrations into RUN/demos.h5, or on-policy correction data (resumable).

    Rolls out Meta-World's own scripted expert for every task of SUITE (or of TASKS, when
    given) from seeded fresh starts, keeping each episode until SETTLE_STEPS steps after its
    first success and retrying failed attempts with the next seed. Episodes are stored in the
    LIBERO/robomimic HDF5 layout with upright agentview and eye-in-hand images at RESOLUTION
    px, the MuJoCo state of every step and the task's instruction. An interrupted collection
    resumes where it stopped. Writes RUN/collect.json with per-task expert success rates,
    episode and step counts, steps per minute and the file size, and prints one line (episodes,
    steps, complete or not). Returns 0 when every task has EPISODES_PER_TASK episodes, 1
    otherwise. With --held-out the same goes to RUN/heldout/ (demos.h5 and collect.json) from
    held-out seeds (500000 and above, below the evaluation seeds): the set the probes measure on,
    which no training step reads; run `eva-lab encode` afterwards to encode it.

    With --suite libero-object (LIBERO, `make setup-libero`) the scripted pick-and-place expert
    collects from the benchmark's fixed init states (seed s is init state s % 50, as in evaluation,
    whose k-th episode is init state k, so collect with --seed above the evaluation's episodes per
    task); --tasks then takes task ids (0-9) or names. With --perturb CATEGORY[:LEVEL] every start
    is perturbed (LIBERO: robot, the hand's start moved, a fresh start per seed, or layout, LIBERO-PRO's
    moved-object init states, seed s the init state s % 50 of a variant drawn for s; Meta-World: robot
    or layout, a fresh start per seed); as always only successful episodes are kept and collect.json
    gives the success rate.

    With --on-policy CHECKPOINT (e.g. stage3) the run's checkpoint acts instead, in
    closed loop on the run's own tasks from on-policy seeds (400000 and above, below the held-out
    seeds): at every decision the scripted expert labels the state with its chunk (computed on a
    copy of the simulator) and, with probability BETA (DAgger's mixing rule), its chunk is
    executed instead of the policy's. Every episode is kept, failures too, in RUN/onpolicy/
    (demos.h5 with the labels, collect.json); run `eva-lab encode` afterwards to encode it.

    Args:
        run: Run directory; demonstrations go to RUN/demos.h5 (RUN/heldout/demos.h5 with --held-out,
            RUN/onpolicy/demos.h5 with --on-policy).
        suite: Named task suite: mt10, mt-easy or mt50 (Meta-World), or libero-object (LIBERO).
        episodes_per_task: Successful episodes to keep per task (default 10); with --on-policy,
            episodes to roll out per task (default 20).
        resolution: Image side in pixels for both views (1 to 2048, MAX_RESOLUTION); the training and
            held-out sets of a run must share it.
        action_noise: Standard deviation of Gaussian noise added to expert actions (clipped to [-1, 1]).
        settle_steps: Steps recorded after the first success.
        workers: Parallel rollout processes (1 = in this process; at most the machine's CPU cores).
        seed: First seed index; seeds stay inside their range (training, on-policy or held-out).
        tasks: Explicit task names (overrides SUITE), e.g. reach-v3 drawer-close-v3; with a LIBERO
            suite, ids or names in it (0 3, or libero:libero_object/0).
        held_out: Collect the held-out demonstration set (RUN/heldout/) instead of the training one.
        perturb: A physical perturbation of every start, CATEGORY[:LEVEL][@SEED] (e.g. robot:1), or ''
            for the task's own starts.
        on_policy: Checkpoint of the run to roll out (stage3 executes its refined chunk, stage2 its
            proposal) for on-policy correction data in RUN/onpolicy/.
        beta: With --on-policy: the probability that a decision executes the expert's chunk (0: the
            pure policy; 1: the expert alone).
        execute: With --on-policy: K, the actions executed of each chunk before the next decision.
        max_steps: With --on-policy: the episodes' time limit (default: the task's own).
        task_episodes: TASK=N: keep N episodes of TASK instead of EPISODES_PER_TASK (e.g. reach-v3=100), one
            entry per task collected to its own count.
    """
    given = {"suite": suite, "resolution": resolution, "action_noise": action_noise, "settle_steps": settle_steps}
    given.update(tasks=tuple(tasks), held_out=held_out, perturb=perturb, beta=beta, execute=execute)
    given["task_episodes"] = tuple(task_episodes)
    given["max_steps"] = max_steps
    _check_flags(on_policy, given)
    if on_policy:
        return _collect_onpolicy(run, on_policy, episodes_per_task, beta, seed, max_steps, execute, workers)
    episodes = DEMO_EPISODES_PER_TASK if episodes_per_task is None else episodes_per_task
    summary = collect_demos(
        run,
        suite,
        episodes,
        resolution,
        action_noise,
        settle_steps,
        workers,
        seed,
        tasks,
        held_out,
        perturb,
        tuple(task_episodes),
    )
    target = RunDir(run).heldout if held_out else RunDir(run)
    atomic_write_json(target.collect_summary, summary.to_dict())
    state = "complete" if summary.complete else f"incomplete: some task has fewer than {_wanted_text(summary)}"
    rate = summary.expert_success_rate
    expert_rate = f", expert succeeded in {rate:.0%} of attempts" if perturb and rate is not None else ""
    print(f"collect: {summary.episodes} episodes, {summary.steps} steps in {target.demos} ({state}{expert_rate})")
    return 0 if summary.complete else 1


def _wanted_text(summary: CollectSummary) -> str:
    """The episodes each task should have, for the console: "25 episodes" or "25 episodes (reach-v3: 100)"."""
    own = ", ".join(f"{task}: {count}" for task, count in summary.task_episodes.items())
    return f"{summary.episodes_per_task} episodes" + (f" ({own})" if own else "")


def _collect_onpolicy(
    run: Path,
    checkpoint: str,
    episodes_per_task: int | None,
    beta: float,
    seed: int,
    max_steps: int | None,
    execute: int,
    workers: int,
) -> int:
    """``collect --on-policy``: :func:`eva_lab.data.onpolicy.collect_onpolicy` and its one line."""
    from eva_lab.data.onpolicy import collect_onpolicy  # here: the expert's rollout workers never load a policy

    episodes = ONPOLICY_EPISODES_PER_TASK if episodes_per_task is None else episodes_per_task
    summary = collect_onpolicy(run, checkpoint, episodes, beta, seed, max_steps, execute, workers)
    print(
        f"collect --on-policy {summary.checkpoint}: {summary.episodes} episodes ({summary.successes} succeeded), "
        f"{summary.decisions} decisions ({summary.expert_fraction:.0%} executed the expert, beta={summary.beta:g}), "
        f"{summary.steps} steps in {RunDir(run).onpolicy.demos}"
    )
    return 0
