"""The evaluation library: closed-loop success rates of a checkpoint (docs/architecture.md, "Measurement rules").

:func:`run_evaluation` rolls out a checkpoint on held-out seeded starts
(``eva_lab.eval.rollout``), writes ``runs/NAME/eval/<checkpoint>_<mode>_s<S>_k<K>[...].json``
(``eva_lab.eval.results.result_name``: every setting of the request, nothing else) and
returns an :class:`~eva_lab.eval.results.EvalResult`; it prints nothing (the ``eva-lab eval`` command,
``eva_lab.eval.cli``, prints the table). The file has per-task and overall success with n and a
95% Wilson interval, episode lengths, median decision latency, and one record per episode, so
two evaluations can be compared start by start (``eva_lab.eval.compare``). A second call with
the same settings and the same checkpoint save returns the stored result without rolling out;
an interrupted call resumes from ``.<name>.partial``, which holds every finished episode.

The request (``eva_lab.eval.request``) is checked before anything is read, the plan before any
rollout (``eva_lab.eval.checks``: the run and its ``config.json``, the checkpoint against that
configuration, K against its horizon, the workers against the episodes). A result's identity and
its files are ``eva_lab.eval.results``. Nothing is replaced silently: a stored result of an
earlier save of the checkpoint is replaced with a notice, and one of other settings under the
same name only with ``overwrite``; either way the old file is kept as ``<name>.replaced-<UTC
time>``. Old runs: a file written before names carried the tasks, episodes and device is reused
where its recorded settings match the request exactly, refused (naming the differences) where
they do not, and never renamed. A result file that is not an evaluation result is an error naming
it (never overwritten unasked). A partial file is a cache a rerun rebuilds: one that cannot be
read or holds episodes of other starts is moved aside to ``.<name>.partial.unusable`` and the
evaluation starts over, which the command says.

The work is split in two so a caller can report what is about to happen:
:func:`plan_evaluation` checks the request and finds what is already on disk (an
:class:`EvalPlan`), :func:`execute_plan` rolls out what is missing and writes the result.

Images are rendered at the resolution the run's demonstrations were stored at and resized to
the encoder's resolution exactly as the feature cache was, so the policy sees observations
processed like its training data.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig
from eva_lab.envs import eval_seed, make_env
from eva_lab.envs.perturb import Perturbation
from eva_lab.eval.checks import (
    check_checkpoint,
    checkpoint_sidecar,
    checkpoint_stage,
    demo_summary,
    open_run,
    planned_tasks,
    stale_checkpoint,
)
from eva_lab.eval.request import EvalRequest, checkpoint_name
from eva_lab.eval.results import (
    STALE_SETTINGS,
    EvalResult,
    load_result,
    result_identity,
    result_name,
    resume_partial,
    setting_differences,
    summarize,
    tasks_key,
)
from eva_lab.eval.rollout import EpisodeResult, RolloutSettings, episode_plan, run_episodes
from eva_lab.eval.videos import film_episodes, film_maker, frame_every, unfilmed
from eva_lab.futures import NEEDS_REFERENCES
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_write_json


@dataclass
class EvalPlan:
    """A checked request: the checkpoint, the rollout settings, the result's identity and what is on disk.

    ``identity`` is the result's ``settings`` (a stored result with equal settings is up to date);
    ``existing`` is that up-to-date result, or ``None``; ``finished`` holds the episodes of an
    interrupted evaluation with the same identity, by ``(task, index)``. ``unusable_partial``
    says why the partial file cannot be resumed (unreadable or inconsistent); :func:`execute_plan`
    then sets it aside as :attr:`set_aside` and starts the evaluation over. ``replaces`` says why
    the result of other settings at ``path`` is replaced (an earlier save of the checkpoint, or
    ``overwrite``); :func:`execute_plan` keeps it as :attr:`replaced_as`. ``stale`` says which
    input of the checkpoint changed since it trained (:func:`stale_checkpoint`; ``""``: none).
    """

    run: RunDir
    request: EvalRequest
    name: str
    sidecar: dict[str, Any]
    config: EvaConfig
    settings: RolloutSettings
    tasks: list[str]
    identity: dict[str, Any]
    path: Path
    partial: Path
    existing: dict[str, Any] | None = None
    finished: dict[tuple[str, int], EpisodeResult] = field(default_factory=dict)
    unusable_partial: str | None = None
    replaces: str | None = None
    stale: str = ""
    stamp: str = field(default_factory=lambda: time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))

    @property
    def replaced_as(self) -> Path:
        """Where a replaced result is kept (``<name>.replaced-<UTC time>``, never read as a result)."""
        return self.path.with_name(f"{self.path.name}.replaced-{self.stamp}")

    @property
    def episodes(self) -> list[tuple[str, int]]:
        """Every ``(task, index)`` the evaluation consists of, task-major."""
        return episode_plan(self.tasks, self.request.episodes_per_task)

    @property
    def resumed_episodes(self) -> int:
        return sum(key in self.finished for key in self.episodes)

    @property
    def set_aside(self) -> Path:
        """Where an unusable partial file is moved (kept for inspection, never read again)."""
        return self.partial.with_name(self.partial.name + ".unusable")


def check_request(run: Path | RunDir, request: EvalRequest) -> list[str]:
    """Check what ``request`` asks of the run without a checkpoint (for callers that train one first).

    The run exists, K fits the horizon of its ``config.json``, the tasks and their held-out
    starts, and the workers against the episodes; returns the tasks. ``ValueError`` otherwise.
    """
    rundir = open_run(run)
    horizon = rundir.config().action.horizon
    if request.execute > horizon:
        raise ValueError(f"execute K={request.execute} exceeds the chunk horizon H={horizon}; expected 1 <= K <= H")
    demo_tasks, _, demo_seeds = demo_summary(rundir)
    return planned_tasks(rundir, request, demo_tasks, demo_seeds)


def _stored(path: Path, identity: dict[str, Any], overwrite: bool) -> tuple[dict[str, Any] | None, str | None]:
    """The stored result at ``path`` if it has these settings, else why the file there is replaced.

    A result of an earlier save of the checkpoint is stale and replaced. A result of other settings
    under this name (written before names carried the tasks, episodes and device) is replaced
    only with ``overwrite``, else refused naming the differences. A file that is not an evaluation
    result is an error. Nothing is removed: :func:`execute_plan` keeps the old file beside the new.
    """
    if not path.is_file():
        return None, None
    existing = load_result(path)
    differing = setting_differences(existing["settings"], identity)
    if not differing:
        return existing, None
    if set(differing) <= STALE_SETTINGS:
        changed = " and ".join(
            {"checkpoint_id": "an earlier save of the checkpoint", "normalization_id": "other normalization.json"}[key]
            for key in differing
        )
        return None, f"it was computed with {changed}"
    shown = "; ".join(f"{k}: stored {existing['settings'].get(k)!r}, asked {identity.get(k)!r}" for k in differing)
    if overwrite:
        return None, f"--overwrite, and it has other settings ({shown})"
    raise ValueError(
        f"{path} holds an evaluation with other settings ({shown}); pass --overwrite to replace it "
        "(the old file is kept beside it as <name>.replaced-<time>), or move it away"
    )


def plan_evaluation(run: Path | RunDir, request: EvalRequest) -> EvalPlan:
    """Check ``request`` against the run (checkpoint, tasks, held-out starts) and find what is on disk.

    Raises ``ValueError`` for a request that cannot be evaluated. Rolls out nothing.
    """
    rundir = open_run(run)
    name = checkpoint_name(request.checkpoint)
    sidecar = checkpoint_sidecar(rundir, name)
    config = EvaConfig.from_dict(sidecar["config"])
    check_checkpoint(name, checkpoint_stage(sidecar), config, request)
    steps = config.policy.euler_steps if request.steps is None else request.steps
    settings = RolloutSettings(
        mode=request.mode,
        execute=request.execute,
        steps=steps,
        rounds=request.rounds,
        max_steps=request.max_steps,
        split=request.split,
        future=request.future,
    )
    demo_tasks, resolution, demo_seeds = demo_summary(rundir)
    tasks = planned_tasks(rundir, request, demo_tasks, demo_seeds)
    from eva_lab.train.load import file_id

    identity = result_identity(
        request, name, sidecar, steps, tasks, resolution or config.vision.resolution, file_id(rundir.normalization)
    )
    if request.imagine_with:
        checkpoint_sidecar(rundir, checkpoint_name(request.imagine_with, "imagine_with"))
    if request.videos:
        frame_every(request.video_every, request.execute, config.action.horizon)
    if request.future != "imagined" and not config.refiner.use_future:
        raise ValueError(
            f"future={request.future!r} replaces the refiner's future input, but {name!r} has no future branch "
            "(a 'no-future' variant); evaluate a refiner that reads the future"
        )
    file_name = result_name(
        name,
        request.mode,
        steps,
        request.execute,
        request.rounds,
        request.max_steps,
        request.imagine_with,
        request.split,
        request.perturbation,
        request.future,
        request.episodes_per_task,
        tasks_key(tasks, demo_tasks),
        identity["device"],
    )
    path, partial = rundir.eval_result(file_name), rundir.eval_partial(file_name)
    plan = EvalPlan(rundir, request, name, sidecar, config, settings, tasks, identity, path, partial)
    plan.existing, plan.replaces = _stored(path, identity, request.overwrite)
    plan.stale = stale_checkpoint(rundir, sidecar)
    if plan.existing is None:
        plan.finished, plan.unusable_partial = resume_partial(partial, identity, plan.episodes)
    return plan


# -- compute -------------------------------------------------------------------------------------
def _factories(plan: EvalPlan) -> tuple[functools.partial, functools.partial]:
    """The plan's agent factory and environment factory (picklable, for worker processes)."""
    from eva_lab.agent import EvaAgent

    request = plan.request
    agent_factory = functools.partial(EvaAgent.from_run, plan.run.root, plan.name, request.device, request.imagine_with)
    env_factory = functools.partial(
        make_env,
        resolution=plan.identity["env_resolution"],
        max_steps=request.max_steps,
        perturbation=request.perturbation,
    )
    return agent_factory, env_factory


def _references(plan: EvalPlan, agent_factory: functools.partial) -> Any:
    """The ``mean``/``shuffled`` futures when the plan's refiner reads one, else None."""
    from eva_lab.futures import reference_futures

    return reference_futures(plan.run.root, agent_factory()) if plan.request.future in NEEDS_REFERENCES else None


def _roll_out(plan: EvalPlan) -> tuple[list[EpisodeResult], Path | None]:
    """Run the episodes the plan still lacks (saving each to the partial file) and return all, in plan order.

    The episodes to film (``eva_lab.eval.videos``) are played in this process, while the worker
    processes (``workers > 1``) play the rest; the second value is their ``videos.json`` (None: no
    videos asked for).
    """
    request, finished, lock = plan.request, plan.finished, threading.Lock()

    def save_partial(result: EpisodeResult) -> None:
        with lock:
            finished[(result.task, result.episode)] = result
            episodes = [e.to_dict() for e in finished.values()]
            atomic_write_json(plan.partial, {"settings": plan.identity, "episodes": episodes})

    factories = _factories(plan)
    to_film = unfilmed(plan) if request.videos else []
    missing = [key for key in plan.episodes if key not in finished and key not in to_film]
    references = _references(plan, factories[0]) if missing or to_film else None
    stored = dict(finished)

    def play_rest() -> None:
        run_episodes(missing, plan.settings, *factories, request.workers, on_result=save_partial, references=references)

    if not (to_film and request.workers > 1):
        videos = film_episodes(plan, to_film, stored, factories, references, save_partial) if to_film else None
        play_rest()
    else:  # the worker processes play the rest while this one films
        film_maker()  # imported first: OpenCV's import edits sys.path for a moment, and a worker spawned then fails
        os.environ.setdefault("LP_NUM_THREADS", "1")  # one rasteriser thread, as the workers': they keep the cores busy
        with ThreadPoolExecutor(1) as background:
            playing = background.submit(play_rest)
            videos = film_episodes(plan, to_film, stored, factories, references, save_partial)
            playing.result()
    order = {task: i for i, task in enumerate(plan.tasks)}
    episodes = sorted(finished.values(), key=lambda e: (order.get(e.task, len(order)), e.episode))
    return episodes, videos or _index(plan)


def _index(plan: EvalPlan) -> Path | None:
    """``videos.json`` of the plan's videos when they were asked for and are there."""
    path = plan.run.eval_video_index(plan.path.name)
    return path if plan.request.videos and path.is_file() else None


def _film_stored(plan: EvalPlan) -> Path | None:
    """Film the episodes of an up-to-date result that have no video yet (their outcomes checked against it)."""
    to_film = unfilmed(plan) if plan.request.videos else []
    if not to_film:
        return _index(plan)
    stored = {(e["task"], e["episode"]): e for e in plan.existing["episodes"]}
    factories = _factories(plan)
    return film_episodes(plan, to_film, stored, factories, _references(plan, factories[0]))


def _perturbation_provenance(spec: str) -> dict[str, Any]:
    """What a perturbed evaluation's environments did (the spec, in words, and where its draws come from)."""
    from eva_lab.envs.perturb import describe

    perturbation = Perturbation.parse(spec)
    return {
        "spec": spec,
        "kind": perturbation.kind,
        "what": describe(perturbation),
        "draws": f"per episode from ({perturbation.category}, level {perturbation.level}, seed {perturbation.seed}, "
        "the episode's start seed)",
    }


def _provenance(plan: EvalPlan, wall_s: float) -> dict[str, Any]:
    config, sidecar, device = plan.config, plan.sidecar, plan.request.device
    metadata = sidecar.get("metadata", {})
    provenance = {
        "config": config.name,
        "vision_encoder": config.vision.encoder,
        "text_encoder": config.text.encoder,
        "checkpoint_stage": checkpoint_stage(sidecar),
        "checkpoint_variant": metadata.get("variant"),
        "checkpoint_step": metadata.get("step"),
        "model_commit": sidecar.get("git_commit"),
        "checkpoint_stale": plan.stale or None,
        "seeds": f"{plan.request.split} split: episode i starts from seed {eval_seed(0, plan.request.split)} + i",
        "device": device,
        "hardware": hardware() + (f", {torch.cuda.get_device_name(device)}" if device.startswith("cuda") else ""),
        "workers": plan.request.workers,
        "torch_threads_per_worker": 1,
        "wall_s": wall_s,
    }
    if plan.request.perturbation:
        provenance["perturbation"] = _perturbation_provenance(plan.request.perturbation)
    if plan.request.future != "imagined":
        provenance["future"] = _future_provenance(plan.request.future)
    return provenance


def _future_provenance(future: str) -> str:
    """What the refiner read instead of the imagination (``eva_lab.futures``)."""
    from eva_lab.futures import BANK_SEED, BANK_SIZE

    return {
        "oracle": "the encoded o_t+H after the proposal's whole chunk, executed in a branch of the simulator",
        "current": "the current features I_c (nothing changes)",
        "mean": "the training demonstrations' mean E(o_t+H) per token and channel",
        "shuffled": f"another decision's imagination: one of {BANK_SIZE} imagined futures at training frames "
        f"(seed {BANK_SEED}), picked per decision by its noise seed",
    }[future]


# -- write ---------------------------------------------------------------------------------------
def execute_plan(plan: EvalPlan) -> EvalResult:
    """Roll out what ``plan`` lacks, write the result atomically and remove the partial file.

    An up-to-date result (``plan.existing``) is returned as it is, without rolling out. An
    unusable partial file is first moved to ``plan.set_aside``; a replaced result
    (``plan.replaces``) to ``plan.replaced_as`` once the new one is complete. Nothing is written under the
    result's name until every episode is done, so a failed or interrupted call leaves only the
    partial file (hidden, never read as a result).
    """
    if plan.existing is not None:
        return EvalResult(plan.path, plan.existing, reused=True, videos=_film_stored(plan))
    if plan.unusable_partial is not None and plan.partial.is_file():
        os.replace(plan.partial, plan.set_aside)
    resumed = plan.resumed_episodes
    started = time.perf_counter()
    episodes, videos = _roll_out(plan)
    data = {
        "run": plan.run.name,
        "settings": plan.identity,
        **summarize(episodes),
        "episodes": [e.to_dict() for e in episodes],
        "provenance": _provenance(plan, time.perf_counter() - started),
    }
    if plan.replaces is not None and plan.path.is_file():
        os.replace(plan.path, plan.replaced_as)
    atomic_write_json(plan.path, data)
    plan.partial.unlink(missing_ok=True)
    return EvalResult(plan.path, data, resumed_episodes=resumed, videos=videos)


def run_evaluation(run: Path | RunDir, request: EvalRequest) -> EvalResult:
    """Evaluate ``request`` on the run (paper Sec. 3.6), reusing or resuming what is on disk; prints nothing."""
    return execute_plan(plan_evaluation(run, request))
