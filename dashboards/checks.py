"""What a dashboard or recording session is asked for, checked before anything loads; the agent and task it uses.

:func:`check_request` refuses a bad request (run, checkpoint, task, seed, time limit, device,
perturbation, K, future) with a one-line ``ValueError`` before any agent, environment, thread or
file is made; :func:`load_agent` and :func:`default_task` pick what a session runs by default, and
:func:`session_settings` the settings a session decides with.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from eva_lab.data.demos import DemoFile
from eva_lab.envs.base import Env
from eva_lab.envs.perturb import Perturbation, as_perturbation
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir
from eva_lab.validate import device as check_device
from eva_lab.validate import non_negative_int, optional_positive_int


def session_settings(
    settings: DecisionSettings, can_refine: bool, *, reads_future: bool = True, **changes
) -> DecisionSettings:
    """``settings`` with ``changes`` as the dashboard decides with them: the refiner always runs when there is one.

    Without a refiner the proposal is executed in one round, whatever the settings ask for. A
    future other than ``imagined`` is refused (``ValueError``) without a refiner, or where the
    refiner has no future branch (``reads_future=False``): there is no future input to replace.
    """
    values = {item.name: getattr(settings, item.name) for item in fields(DecisionSettings)} | changes
    if values["future"] != "imagined" and not (can_refine and reads_future):
        missing = "no refiner" if not can_refine else "a refiner without a future branch"
        raise ValueError(
            f"future={values['future']!r} replaces the refiner's future input, but this agent has {missing}; "
            "expected future='imagined'"
        )
    overrides = {"refine": True} if can_refine else {"mode": "proposal", "rounds": 1, "refine": False}
    return DecisionSettings(**(values | overrides))


def can_branch(env: Env) -> bool:
    """Whether ``env`` can branch its simulator (``Env.branch``), which the oracle's true consequence needs."""
    try:
        with env.branch():
            pass
    except NotImplementedError:
        return False
    return True


def checkpoint_name(run: Path, checkpoint: str = "") -> str:
    """``checkpoint`` if given, else ``stage3`` when the run has one, else ``stage2``: a Stage 2 or 3 checkpoint.

    ``ValueError`` saying what to train when there is none, or when the one named is missing,
    broken or not a policy (``eva_lab.agent.policy_sidecar``); only its sidecar is read.
    """
    from eva_lab.agent import policy_sidecar, train_policy_hint

    rundir = RunDir(Path(run))
    if not checkpoint:
        present = [name for name in ("stage3", "stage2") if rundir.checkpoint(name).exists()]
        if not present:
            raise ValueError(
                f"run {run} has no stage3 or stage2 checkpoint in {rundir.checkpoints}; {train_policy_hint(run)}"
            )
        checkpoint = present[0]
    policy_sidecar(run, checkpoint)
    return checkpoint


def check_task(task: str) -> str:
    """``task`` if it is empty (the run's default) or names a task (a LIBERO task is checked when it is built)."""
    if task and not task.startswith("libero:"):
        from eva_lab.envs.metaworld_env import canonical_task

        canonical_task(task)
    return task


def check_request(
    run: Path,
    task: str = "",
    seed: int = 0,
    settings: DecisionSettings | None = None,
    checkpoint: str = "",
    max_steps: int | None = None,
    device: str = "cpu",
    perturbation: Perturbation | str | None = None,
) -> str:
    """Check what a session is asked for before anything is loaded, created or started; returns the checkpoint name.

    The run's config (``--execute`` K must not exceed its chunk horizon H; a ``--future`` other than
    ``imagined`` needs a refiner with a future branch), the checkpoint (see
    :func:`checkpoint_name`), the task, the start seed, the time limit, the torch device and the
    perturbation (:func:`eva_lab.envs.perturb.as_perturbation`).
    """
    config = RunDir(Path(run)).config()
    non_negative_int("seed", seed)
    check_device("device", device)
    optional_positive_int("max_steps", max_steps, "the task's own limit")
    check_task(task)
    spec = as_perturbation(perturbation)
    if spec is not None:
        from eva_lab.envs.make import check_perturbation

        check_perturbation(task or default_task(run), spec)
    horizon, execute = config.action.horizon, (settings or DecisionSettings()).execute
    if execute > horizon:
        raise ValueError(
            f"--execute K={execute} exceeds the chunk horizon H={horizon} of run {run}; expected 1 <= K <= {horizon}"
        )
    name = checkpoint_name(run, checkpoint)
    check_future(run, name, (settings or DecisionSettings()).future)
    return name


def check_future(run: Path, checkpoint: str, future: str) -> None:
    """``ValueError`` unless ``future`` is ``imagined`` or ``checkpoint``'s refiner reads the future (its sidecar)."""
    from eva_lab.agent import policy_sidecar
    from eva_lab.config import EvaConfig

    if future == "imagined":
        return
    refiner = EvaConfig.from_dict(policy_sidecar(run, checkpoint)["config"]).refiner
    if not refiner.use_future:
        raise ValueError(
            f"--future {future} replaces the refiner's future input, but checkpoint {checkpoint!r} of run {run} has a "
            "refiner without a future branch (a 'no-future' variant); expected --future imagined"
        )


def load_agent(run: Path, checkpoint: str = "", device: str = "cpu"):
    """``run``'s agent (an ``eva_lab.agent.EvaAgent``) from the checkpoint :func:`checkpoint_name` picks."""
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(run, checkpoint=checkpoint_name(run, checkpoint), device=device)


def default_task(run: Path) -> str:
    """The task of the run's first demonstration, else ``reach-v3``."""
    demos = RunDir(Path(run)).demos
    if demos.is_file():
        with DemoFile(demos) as file:
            keys = file.keys()
            if keys:
                return file.read(keys[0], images=False).task
    return "reach-v3"
