"""The evaluation library: closed-loop success rates of a checkpoint (docs/architecture.md, "Measurement rules").

:func:`run_evaluation` rolls out a checkpoint on held-out seeded starts
(``eva_lab.eval.rollout``), writes ``runs/NAME/eval/<checkpoint>_<mode>_s<S>_k<K>[...].json``
(:func:`result_name`: every setting that changes an episode's outcome, nothing else) and
returns an :class:`EvalResult`; it prints nothing (the ``eva-lab eval`` command,
``eva_lab.eval.cli``, prints the table). The file has per-task and overall success with n and a
95% Wilson interval, episode lengths, median decision latency, and one record per episode, so
two evaluations can be compared start by start (``eva_lab.eval.compare``). A second call with
the same settings and the same checkpoint save returns the stored result without rolling out;
an interrupted call resumes from ``.<name>.partial``, which holds every finished episode.

The work is split in two so a caller can report what is about to happen:
:func:`plan_evaluation` checks the request and finds what is already on disk (an
:class:`EvalPlan`), :func:`execute_plan` rolls out what is missing and writes the result.

Images are rendered at the resolution the run's demonstrations were stored at and resized to
the encoder's resolution exactly as the feature cache was, so the policy sees observations
processed like its training data.
"""

from __future__ import annotations

import functools
import re
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig
from eva_lab.envs import EVAL_SEED_OFFSET, SPLITS, eval_seed, make_env
from eva_lab.eval.rollout import MODES, EpisodeResult, RolloutSettings, episode_plan, run_episodes
from eva_lab.eval.stats import SuccessRate
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.validate import choice, int_at_least, optional_positive_int, positive_int

FORMAT = "eva-lab/eval/v1"
"""``settings.format`` of every evaluation result."""

_STAGE = re.compile(r"stage([123])")


def checkpoint_name(spec: str) -> str:
    """``"stage3"`` -> ``"stage3"``; ``"stage3:no-future"`` -> ``"stage3-no-future"`` (canonical variant spelling)."""
    from eva_lab.train.stages import parse_variant

    if not isinstance(spec, str) or not spec:
        raise ValueError(f"checkpoint must be a name like 'stage3' or 'stage3:no-future', got {spec!r}")
    if ":" not in spec:
        return spec
    stage, variant = spec.split(":", 1)
    match = _STAGE.fullmatch(stage)
    if match is None or not variant:
        raise ValueError(f"checkpoint {spec!r} must look like 'stage<1|2|3>:<variant>', e.g. 'stage3:no-future'")
    return parse_variant(int(match.group(1)), variant).checkpoint_name


def result_name(
    checkpoint: str,
    mode: str,
    steps: int,
    execute: int,
    rounds: int = 1,
    max_steps: int | None = None,
    imagine_with: str = "",
    split: str = "test",
) -> str:
    """The deterministic file name of an evaluation (every outcome-changing setting, nothing else).

    Test-split results keep the plain name; validation results end in ``_validation``.
    """
    name = f"{checkpoint}_{mode}_s{steps}_k{execute}"
    if imagine_with:
        name += f"_wm-{imagine_with}"
    if rounds != 1:
        name += f"_r{rounds}"
    if max_steps is not None:
        name += f"_t{max_steps}"
    if split != "test":
        name += f"_{split}"
    return name + ".json"


@dataclass(frozen=True)
class EvalRequest:
    """What to evaluate and how (the ``eva-lab eval`` flags; see ``eva_lab.eval.cli.evaluate`` for each).

    ``steps=None`` means the checkpoint's own Euler steps, ``max_steps=None`` the environment's
    time limit, empty ``suite`` and ``tasks`` the tasks of the run's demonstrations.
    """

    checkpoint: str = "stage3"
    mode: str = "refined"
    episodes_per_task: int = 20
    execute: int = 8
    steps: int | None = None
    rounds: int = 1
    suite: str = ""
    tasks: tuple[str, ...] = ()
    workers: int = 1
    max_steps: int | None = None
    device: str = "cpu"
    imagine_with: str = ""
    split: str = "test"

    def __post_init__(self) -> None:
        choice("mode", self.mode, MODES)
        choice("split", self.split, SPLITS)
        for name in ("episodes_per_task", "execute", "rounds", "workers"):
            positive_int(name, getattr(self, name))
        if self.steps is not None:
            int_at_least("steps", self.steps, 0, "None (the checkpoint's own) or an integer >= 0")
        optional_positive_int("max_steps", self.max_steps, "the environment's limit")
        object.__setattr__(self, "tasks", tuple(self.tasks))


@dataclass(frozen=True)
class EvalResult:
    """An evaluation on disk: ``data`` is the JSON content of ``path``.

    ``reused`` is true when ``path`` was already up to date (nothing rolled out);
    ``resumed_episodes`` counts the episodes taken from an interrupted evaluation's partial file.
    """

    path: Path
    data: dict[str, Any]
    reused: bool = False
    resumed_episodes: int = 0

    @property
    def settings(self) -> dict[str, Any]:
        return self.data["settings"]

    @property
    def overall(self) -> dict[str, Any]:
        return self.data["overall"]

    @property
    def per_task(self) -> dict[str, dict[str, Any]]:
        return self.data["per_task"]


@dataclass
class EvalPlan:
    """A checked request: the checkpoint, the rollout settings, the result's identity and what is on disk.

    ``identity`` is the result's ``settings`` (a stored result with equal settings is up to date);
    ``existing`` is that up-to-date result, or ``None``; ``finished`` holds the episodes of an
    interrupted evaluation with the same identity, by ``(task, index)``.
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

    @property
    def episodes(self) -> list[tuple[str, int]]:
        """Every ``(task, index)`` the evaluation consists of, task-major."""
        return episode_plan(self.tasks, self.request.episodes_per_task)

    @property
    def resumed_episodes(self) -> int:
        return sum(key in self.finished for key in self.episodes)


# -- plan ----------------------------------------------------------------------------------------
def _canonical(task: str) -> str:
    from eva_lab.envs.metaworld_env import canonical_task

    return task if task.startswith("libero:") else canonical_task(task)


def _demo_summary(run: RunDir) -> tuple[list[str], int | None, set[int]]:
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


def _checkpoint_sidecar(run: RunDir, name: str) -> dict[str, Any]:
    from eva_lab.model.checkpoint import require_checkpoint

    hint = f"train it first (`eva-lab train --run {run.root} --stage ...`)"
    return require_checkpoint(run.checkpoint(name), hint)


def _checkpoint_stage(sidecar: dict[str, Any]) -> int:
    return int(sidecar.get("metadata", {}).get("stage", 0))


def _check_checkpoint(name: str, stage: int, config: EvaConfig, request: EvalRequest) -> None:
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


def _identity(
    request: EvalRequest, name: str, sidecar: dict[str, Any], steps: int, tasks: list[str], resolution: int
) -> dict[str, Any]:
    """The result's ``settings``: everything that makes two evaluations the same one."""
    return {
        "format": FORMAT,
        "checkpoint": name,
        "checkpoint_id": sidecar.get("checkpoint_id"),
        "mode": request.mode,
        "steps": steps,
        "execute": request.execute,
        "rounds": request.rounds,
        "max_steps": request.max_steps,
        "imagine_with": request.imagine_with or None,
        "split": request.split,
        "tasks": tasks,
        "episodes_per_task": request.episodes_per_task,
        "env_resolution": resolution,
        "device": torch.device(request.device).type,
    }


def _up_to_date(path: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The stored result at ``path`` if it was made with exactly these settings, else ``None``."""
    if not path.is_file():
        return None
    existing = read_json(path, "evaluation result")
    return existing if existing.get("settings") == identity else None


def _resume(partial: Path, identity: dict[str, Any]) -> dict[tuple[str, int], EpisodeResult]:
    """Episodes an interrupted evaluation with the same settings already finished, by (task, index)."""
    if not partial.is_file():
        return {}
    data = read_json(partial, "partial evaluation")
    if data.get("settings") != identity:
        return {}
    return {(e["task"], e["episode"]): EpisodeResult.from_dict(e) for e in data["episodes"]}


def plan_evaluation(run: Path | RunDir, request: EvalRequest) -> EvalPlan:
    """Check ``request`` against the run (checkpoint, tasks, held-out starts) and find what is on disk.

    Raises ``ValueError`` for a request that cannot be evaluated. Rolls out nothing.
    """
    rundir = run if isinstance(run, RunDir) else RunDir(run)
    name = checkpoint_name(request.checkpoint)
    sidecar = _checkpoint_sidecar(rundir, name)
    config = EvaConfig.from_dict(sidecar["config"])
    _check_checkpoint(name, _checkpoint_stage(sidecar), config, request)
    steps = config.policy.euler_steps if request.steps is None else request.steps
    settings = RolloutSettings(
        mode=request.mode,
        execute=request.execute,
        steps=steps,
        rounds=request.rounds,
        max_steps=request.max_steps,
        split=request.split,
    )
    demo_tasks, resolution, demo_seeds = _demo_summary(rundir)
    tasks = _select_tasks(rundir, request.suite, request.tasks, demo_tasks)
    _check_starts(rundir, request.split, tasks, demo_seeds)
    identity = _identity(request, name, sidecar, steps, tasks, resolution or config.vision.resolution)
    if request.imagine_with:
        _checkpoint_sidecar(rundir, checkpoint_name(request.imagine_with))
    file_name = result_name(
        name,
        request.mode,
        steps,
        request.execute,
        request.rounds,
        request.max_steps,
        request.imagine_with,
        request.split,
    )
    path, partial = rundir.eval_result(file_name), rundir.eval_partial(file_name)
    plan = EvalPlan(rundir, request, name, sidecar, config, settings, tasks, identity, path, partial)
    plan.existing = _up_to_date(path, identity)
    if plan.existing is None:
        plan.finished = _resume(partial, identity)
    return plan


# -- compute -------------------------------------------------------------------------------------
def _task_summary(episodes: Sequence[EpisodeResult]) -> dict[str, Any]:
    solved = [e.steps for e in episodes if e.success]
    latencies = [ms for e in episodes for ms in e.latency_ms]
    phases: dict[str, list[float]] = {}
    for e in episodes:
        for phase, values in e.phase_ms.items():
            phases.setdefault(phase, []).extend(values)
    steps, wall = sum(e.steps for e in episodes), sum(e.wall_s for e in episodes)
    return {
        "success": SuccessRate.of([e.success for e in episodes]).to_dict(),
        "mean_steps": statistics.fmean(e.steps for e in episodes),
        "mean_steps_success": statistics.fmean(solved) if solved else None,
        "decisions": sum(e.decisions for e in episodes),
        "median_latency_ms": statistics.median(latencies) if latencies else None,
        "median_phase_ms": {phase: statistics.median(values) for phase, values in phases.items()},
        "env_steps_per_s": steps / wall if wall > 0 else None,
    }


def summarize(episodes: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Per-task (in order of appearance) and overall (pooled) success, lengths and latencies."""
    tasks = dict.fromkeys(e.task for e in episodes)
    per_task = {task: _task_summary([e for e in episodes if e.task == task]) for task in tasks}
    return {"per_task": per_task, "overall": _task_summary(episodes)}


def _roll_out(plan: EvalPlan) -> list[EpisodeResult]:
    """Run the episodes the plan still lacks (saving each to the partial file) and return all, in plan order."""
    from eva_lab.agent import EvaAgent

    request, finished = plan.request, plan.finished

    def save_partial(result: EpisodeResult) -> None:
        finished[(result.task, result.episode)] = result
        atomic_write_json(
            plan.partial, {"settings": plan.identity, "episodes": [e.to_dict() for e in finished.values()]}
        )

    run_episodes(
        [key for key in plan.episodes if key not in finished],
        plan.settings,
        agent_factory=functools.partial(
            EvaAgent.from_run, plan.run.root, plan.name, request.device, request.imagine_with
        ),
        env_factory=functools.partial(
            make_env, resolution=plan.identity["env_resolution"], max_steps=request.max_steps
        ),
        workers=request.workers,
        on_result=save_partial,
    )
    order = {task: i for i, task in enumerate(plan.tasks)}
    return sorted(finished.values(), key=lambda e: (order.get(e.task, len(order)), e.episode))


def _provenance(plan: EvalPlan, wall_s: float) -> dict[str, Any]:
    config, sidecar, device = plan.config, plan.sidecar, plan.request.device
    metadata = sidecar.get("metadata", {})
    return {
        "config": config.name,
        "vision_encoder": config.vision.encoder,
        "text_encoder": config.text.encoder,
        "checkpoint_stage": _checkpoint_stage(sidecar),
        "checkpoint_variant": metadata.get("variant"),
        "checkpoint_step": metadata.get("step"),
        "model_commit": sidecar.get("git_commit"),
        "seeds": f"{plan.request.split} split: episode i starts from seed {eval_seed(0, plan.request.split)} + i",
        "device": device,
        "hardware": hardware() + (f", {torch.cuda.get_device_name(device)}" if device.startswith("cuda") else ""),
        "workers": plan.request.workers,
        "torch_threads_per_worker": 1,
        "wall_s": wall_s,
    }


# -- write ---------------------------------------------------------------------------------------
def execute_plan(plan: EvalPlan) -> EvalResult:
    """Roll out what ``plan`` lacks, write the result atomically and remove the partial file.

    An up-to-date result (``plan.existing``) is returned as it is, without rolling out.
    """
    if plan.existing is not None:
        return EvalResult(plan.path, plan.existing, reused=True)
    resumed = plan.resumed_episodes
    started = time.perf_counter()
    episodes = _roll_out(plan)
    data = {
        "run": plan.run.name,
        "settings": plan.identity,
        **summarize(episodes),
        "episodes": [e.to_dict() for e in episodes],
        "provenance": _provenance(plan, time.perf_counter() - started),
    }
    atomic_write_json(plan.path, data)
    plan.partial.unlink(missing_ok=True)
    return EvalResult(plan.path, data, resumed_episodes=resumed)


def run_evaluation(run: Path | RunDir, request: EvalRequest) -> EvalResult:
    """Evaluate ``request`` on the run (paper Sec. 3.6), reusing or resuming what is on disk; prints nothing."""
    return execute_plan(plan_evaluation(run, request))
