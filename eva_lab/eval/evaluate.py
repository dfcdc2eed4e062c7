"""The evaluation library: closed-loop success rates of a checkpoint (docs/architecture.md, "Measurement rules").

:func:`run_evaluation` rolls out a checkpoint on held-out seeded starts
(``eva_lab.eval.rollout``), writes ``runs/NAME/eval/<checkpoint>_<mode>_s<S>_k<K>[...].json``
(:func:`result_name`: every setting of the request, nothing else) and
returns an :class:`EvalResult`; it prints nothing (the ``eva-lab eval`` command,
``eva_lab.eval.cli``, prints the table). The file has per-task and overall success with n and a
95% Wilson interval, episode lengths, median decision latency, and one record per episode, so
two evaluations can be compared start by start (``eva_lab.eval.compare``). A second call with
the same settings and the same checkpoint save returns the stored result without rolling out;
an interrupted call resumes from ``.<name>.partial``, which holds every finished episode.

A result's identity is everything that made it (its ``settings``: checkpoint and save, mode,
S, K, rounds, T, the set of tasks, episodes per task, split -- which fixes the start seeds --,
future, perturbation, device, image resolution), and its file name carries every part of the
request, so a differing request writes a different file and evaluating a subset never touches the
full result. Nothing is replaced silently: a stored result of an earlier save of the checkpoint
is replaced with a notice, and one of other settings under the same name only with
``overwrite``; either way the old file is kept as ``<name>.replaced-<UTC time>``. Old runs: a
file written before names carried the tasks, episodes and device is reused where its recorded
settings match the request exactly, refused (naming the differences) where they do not, and
never renamed.

Bad input and bad files: the request is checked before anything is read (names that
become file names, counts, the device), the plan before any rollout (the run and its
``config.json``, the checkpoint against that configuration, K against its horizon, the workers
against the episodes). A result file that is not an evaluation result is an error naming it
(never overwritten unasked). A partial file is a cache a rerun rebuilds: one that cannot be read
or holds episodes of other starts is moved aside to ``.<name>.partial.unusable`` and the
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
import hashlib
import json
import os
import re
import statistics
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig
from eva_lab.envs import EVAL_SEED_OFFSET, SPLITS, VALIDATION_SEED_OFFSET, eval_seed, make_env
from eva_lab.envs.perturb import Perturbation
from eva_lab.eval.rollout import MODES, EpisodeResult, RolloutSettings, episode_plan, run_episodes
from eva_lab.eval.videos import film_episodes, unfilmed
from eva_lab.futures import NEEDS_REFERENCES, check_executed_future
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.stats import SuccessRate
from eva_lab.validate import (
    MAX_EPISODE_STEPS,
    MAX_EULER_STEPS,
    MAX_ROUNDS,
    MAX_WORKERS,
    choice,
    count,
    device,
    flag,
    int_in_range,
    is_int,
    path_component,
    positive_int,
)

FORMAT = "eva-lab/eval/v1"
"""``settings.format`` of every evaluation result."""

_STAGE = re.compile(r"stage([123])")

MAX_EPISODES_PER_TASK = VALIDATION_SEED_OFFSET - EVAL_SEED_OFFSET
"""Seeded starts a task has per split: test starts end where the validation starts begin."""

DEFAULT_EPISODES = 20
"""Episodes per task of the default request: its result's file name does not mention them."""

MAX_VIDEO_SIZE = 1024
"""The largest side, in pixels, of one panel of an episode video."""


def checkpoint_name(spec: str, field: str = "checkpoint") -> str:
    """``"stage3"`` -> ``"stage3"``; ``"stage3:no-future"`` -> ``"stage3-no-future"`` (canonical variant spelling).

    The name becomes a file name under ``checkpoints/``, so anything with a path separator
    (``../../x/stage3``) is refused here, before a path is built. ``field`` names the flag.
    """
    from eva_lab.train.stages import parse_variant

    what = "a checkpoint name like 'stage3' or 'stage3:no-future'"
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"{field} must be {what}, got {spec!r}")
    if ":" not in spec:
        return path_component(field, spec, what)
    stage, variant = spec.split(":", 1)
    match = _STAGE.fullmatch(stage)
    if match is None or not variant:
        raise ValueError(f"{field} {spec!r} must look like 'stage<1|2|3>:<variant>', e.g. 'stage3:no-future'")
    return path_component(field, parse_variant(int(match.group(1)), variant).checkpoint_name, what)


def result_name(
    checkpoint: str,
    mode: str,
    steps: int,
    execute: int,
    rounds: int = 1,
    max_steps: int | None = None,
    imagine_with: str = "",
    split: str = "test",
    perturbation: str = "",
    future: str = "imagined",
    episodes_per_task: int = DEFAULT_EPISODES,
    tasks_key: str = "",
    device_type: str = "cpu",
) -> str:
    """The deterministic file name of an evaluation (every setting of the request, nothing else).

    The default request keeps the plain name ``<checkpoint>_<mode>_s<S>_k<K>``: test split, the
    run's own tasks, :data:`DEFAULT_EPISODES` per task, clean, the imagined future, on the CPU.
    Every other setting adds its part: ``_e5`` (5 episodes per task), ``_tasks-<key>``
    (:func:`tasks_key` of another set of tasks), ``_dev-cuda``, ``_validation``, a perturbation
    (``"camera:2"``) ``_p-camera2`` (``"camera:2@7"``, another draw, ``_p-camera2-s7``), a substituted
    future (``eva_lab.futures``) ``_f-oracle``.
    """
    name = f"{checkpoint}_{mode}_s{steps}_k{execute}"
    if imagine_with:
        name += f"_wm-{imagine_with}"
    if rounds != 1:
        name += f"_r{rounds}"
    if max_steps is not None:
        name += f"_t{max_steps}"
    if episodes_per_task != DEFAULT_EPISODES:
        name += f"_e{episodes_per_task}"
    if tasks_key:
        name += f"_tasks-{tasks_key}"
    if device_type != "cpu":
        name += f"_dev-{device_type}"
    if future != "imagined":
        name += f"_f-{future}"
    if perturbation:
        spec = Perturbation.parse(perturbation)
        name += f"_p-{spec.category}{spec.level}" + (f"-s{spec.seed}" if spec.seed else "")
    if split != "test":
        name += f"_{split}"
    return name + ".json"


def tasks_key(tasks: Sequence[str], run_tasks: Sequence[str]) -> str:
    """``""`` for the run's own set of tasks (in any order), else 8 hex digits naming the set ``tasks``."""
    if set(tasks) == set(run_tasks):
        return ""
    return hashlib.sha256("\n".join(sorted(set(tasks))).encode()).hexdigest()[:8]


@dataclass(frozen=True)
class EvalRequest:
    """What to evaluate and how (the ``eva-lab eval`` flags; see ``eva_lab.eval.cli.evaluate`` for each).

    ``steps=None`` means the checkpoint's own Euler steps, ``max_steps=None`` the environment's
    time limit, empty ``suite`` and ``tasks`` the tasks of the run's demonstrations. A
    ``perturbation`` (``CATEGORY[:LEVEL][@SEED]``, :class:`eva_lab.envs.perturb.Perturbation`;
    empty: none) evaluates on perturbed environments from the same starts with the same flow noise, so
    the result pairs with the clean one; it is stored in its canonical spelling (``camera:1``).
    ``future`` is the refiner's future input (``eva_lab.futures.FUTURES``; ``imagined``: the paper's),
    on the same starts and flow noise, so the result pairs with the default one decision for decision.
    A task named twice is evaluated once (``tasks`` is a set; the order only orders the table).
    ``videos`` films the first that many episodes of every task (``eva_lab.eval.videos``), each
    panel ``video_size`` pixels square (None: the rendered resolution), the imagination decoded by the run's
    decoder (its own, else the one cached in ``decoder_cache``, default the user cache); none of these is part
    of the result's identity.
    ``overwrite`` replaces a stored result of other settings under the same file name (a result
    written before names carried every setting); the old file is kept beside it.
    """

    checkpoint: str = "stage3"
    mode: str = "refined"
    episodes_per_task: int = DEFAULT_EPISODES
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
    perturbation: str = ""
    future: str = "imagined"
    overwrite: bool = False
    videos: int = 0
    video_size: int | None = None
    decoder_cache: Path | None = None

    def __post_init__(self) -> None:
        choice("mode", self.mode, MODES)
        check_executed_future(self.future, self.mode, self.rounds)
        choice("split", self.split, SPLITS)
        positive_int("execute", self.execute)
        count("episodes_per_task", self.episodes_per_task, MAX_EPISODES_PER_TASK, "the seeded starts of a split")
        count("rounds", self.rounds, MAX_ROUNDS, "MAX_ROUNDS")
        count("workers", self.workers, MAX_WORKERS, "MAX_WORKERS")
        if self.steps is not None:
            int_in_range("steps", self.steps, 0, MAX_EULER_STEPS, "MAX_EULER_STEPS; None: the checkpoint's own")
        if self.max_steps is not None:
            count("max_steps", self.max_steps, MAX_EPISODE_STEPS, "MAX_EPISODE_STEPS; None: the environment's")
        flag("overwrite", self.overwrite)
        int_in_range("videos", self.videos, 0, self.episodes_per_task, "episodes_per_task (episodes filmed per task)")
        if self.video_size is not None:
            int_in_range("video_size", self.video_size, 16, MAX_VIDEO_SIZE, "MAX_VIDEO_SIZE; None: the rendered size")
        checkpoint_name(self.checkpoint)
        if self.imagine_with:
            checkpoint_name(self.imagine_with, "imagine_with")
        device("device", self.device)
        if self.decoder_cache is not None and not isinstance(self.decoder_cache, (str, Path)):
            raise ValueError(f"decoder_cache must be a folder path or None, got {self.decoder_cache!r}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "perturbation", perturbation_spec(self.perturbation))


def perturbation_spec(text: str) -> str:
    """The canonical spelling of a ``CATEGORY[:LEVEL][@SEED]`` spec (``"camera"`` -> ``"camera:1"``); ``""``: none."""
    if not isinstance(text, str):
        raise ValueError(f"perturbation must be a string like 'camera:2' (or '' for none), got {text!r}")
    return str(Perturbation.parse(text)) if text else ""


@dataclass(frozen=True)
class EvalResult:
    """An evaluation on disk: ``data`` is the JSON content of ``path``.

    ``reused`` is true when ``path`` was already up to date (nothing rolled out);
    ``resumed_episodes`` counts the episodes taken from an interrupted evaluation's partial file;
    ``videos`` is the ``videos.json`` of its episode videos (None: none asked for).
    """

    path: Path
    data: dict[str, Any]
    reused: bool = False
    resumed_episodes: int = 0
    videos: Path | None = None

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


# -- plan ----------------------------------------------------------------------------------------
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


def _open_run(run: Path | RunDir) -> RunDir:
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


def _checkpoint_sidecar(run: RunDir, name: str) -> dict[str, Any]:
    """The checkpoint's verified sidecar, checked against the run's ``config.json`` (before any rollout)."""
    from eva_lab.model.checkpoint import require_checkpoint
    from eva_lab.train.load import check_against_run

    hint = f"train it first (`eva-lab train --run {run.root} --stage ...`); {_available(run)}"
    sidecar = require_checkpoint(run.checkpoint(name), hint)
    if run.has_config():
        check_against_run(run.checkpoint(name), sidecar, run.config())
    return sidecar


def stale_checkpoint(run: RunDir, sidecar: dict[str, Any]) -> str:
    """Which checkpoint or ``normalization.json`` a training checkpoint read has changed since it trained ('' none).

    See :func:`eva_lab.train.load.stale_inputs`; a checkpoint not written by training has no recorded inputs.
    """
    from eva_lab.train.load import stale_inputs
    from eva_lab.train.stages import parse_variant

    meta = sidecar.get("metadata", {})
    if "stage" not in meta or "variant" not in meta:
        return ""
    return stale_inputs(run, parse_variant(int(meta["stage"]), str(meta["variant"])), sidecar)


def _checkpoint_stage(sidecar: dict[str, Any]) -> int:
    return int(sidecar.get("metadata", {}).get("stage", 0))


def _check_checkpoint(name: str, stage: int, config: EvaConfig, request: EvalRequest) -> None:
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


def check_request(run: Path | RunDir, request: EvalRequest) -> list[str]:
    """Check what ``request`` asks of the run without a checkpoint (for callers that train one first).

    The run exists, K fits the horizon of its ``config.json``, the tasks and their held-out
    starts, and the workers against the episodes; returns the tasks. ``ValueError`` otherwise.
    """
    rundir = _open_run(run)
    horizon = rundir.config().action.horizon
    if request.execute > horizon:
        raise ValueError(f"execute K={request.execute} exceeds the chunk horizon H={horizon}; expected 1 <= K <= H")
    demo_tasks, _, demo_seeds = demo_summary(rundir)
    return _planned_tasks(rundir, request, demo_tasks, demo_seeds)


def _planned_tasks(run: RunDir, request: EvalRequest, demo_tasks: list[str], demo_seeds: set[int]) -> list[str]:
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


def _identity(
    request: EvalRequest,
    name: str,
    sidecar: dict[str, Any],
    steps: int,
    tasks: list[str],
    resolution: int,
    normalization_id: str | None,
) -> dict[str, Any]:
    """The result's ``settings``: everything that makes two evaluations the same one.

    ``normalization_id`` is the content id of the ``normalization.json`` the actions were
    de-normalised with (:func:`eva_lab.train.load.file_id`).

    ``perturbation`` is there only for a perturbed evaluation, so clean results stay as they were.
    """
    identity = {
        "format": FORMAT,
        "checkpoint": name,
        "checkpoint_id": sidecar.get("checkpoint_id"),
        "normalization_id": normalization_id,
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
    if request.perturbation:
        identity["perturbation"] = request.perturbation
    if request.future != "imagined":
        identity["future"] = request.future
    return identity


RESULT_SETTINGS = ("checkpoint", "mode", "steps", "execute", "rounds")
"""The settings every evaluation result names (and a comparison reports for each side)."""


def _result_problem(data: Any) -> str | None:
    """What makes ``data`` not an evaluation result (the fields readers rely on), or ``None``."""
    if not isinstance(data, dict) or not isinstance(data.get("settings"), dict):
        return "not a JSON object with a 'settings' object"
    if data["settings"].get("format") != FORMAT:
        return f"settings.format is {data['settings'].get('format')!r}, expected {FORMAT!r}"
    lacking = [key for key in RESULT_SETTINGS if key not in data["settings"]]
    if lacking:
        return f"settings lack {', '.join(lacking)}"
    episodes = data.get("episodes")
    if not isinstance(episodes, list):
        return "no 'episodes' list"
    for i, e in enumerate(episodes):
        if not (isinstance(e, dict) and isinstance(e.get("task"), str) and is_int(e.get("seed"))):
            return f"episode {i} lacks a task name and an integer seed"
        if not isinstance(e.get("success"), bool):
            return f"episode {i} has no true/false 'success'"
    return None


def load_result(path: Path) -> dict[str, Any]:
    """An evaluation result file, checked; a ``ValueError`` naming the file and how to remake it otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} does not exist; expected an evaluation result that `eva-lab eval` writes")
    data = read_json(path, "result of `eva-lab eval`")
    problem = _result_problem(data)
    if problem is not None:
        raise ValueError(
            f"{path} is not an eva-lab evaluation result ({problem}); expected the JSON `eva-lab eval` writes "
            "-- delete it and rerun the `eva-lab eval` command that makes it"
        )
    return data


STALE_SETTINGS = frozenset({"checkpoint_id", "normalization_id"})
"""Identity fields of the files a result was computed from: a result differing only there is stale."""


def stored_results(run: RunDir, strict: bool = False) -> list[tuple[Path, dict[str, Any]]]:
    """Every evaluation result in the run's ``eval/`` by name: the one lookup of the report, probes and studies.

    Each file must resolve inside ``eval/`` and be a result (:func:`load_result`: no non-finite
    number, the fields readers rely on); readers then choose by ``settings``, never by file name. A
    file that fails is left out (it is never a cell or a reference), or with ``strict`` a
    ``ValueError`` naming it (the report refuses a damaged result instead of leaving a table out).
    """
    found = []
    for path in sorted(run.eval.glob("*.json")) if run.eval.is_dir() else []:
        try:
            if not path.resolve().is_relative_to(run.eval.resolve()):
                raise ValueError(
                    f"{path} resolves to {path.resolve()}, outside {run.eval}; a run's results stay inside it "
                    "-- replace the link with the file itself"
                )
            found.append((path, load_result(path)))
        except ValueError:
            if strict:
                raise
    return found


def setting_differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """The settings where a stored result's identity differs from a request's (``tasks`` as a set).

    Old runs: a result written before results recorded ``normalization_id`` is not compared on it.
    """

    def canonical(settings: dict[str, Any]) -> dict[str, Any]:
        tasks = settings.get("tasks")
        return {**settings, "tasks": sorted(tasks) if isinstance(tasks, list) else tasks}

    a, b = canonical(stored), canonical(wanted)
    keys = {*a, *b} - ({"normalization_id"} - a.keys())
    return [key for key in sorted(keys) if a.get(key) != b.get(key)]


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


def _episode(data: Any) -> EpisodeResult:
    """One episode of a partial file, its types checked (``TypeError`` otherwise)."""
    episode = EpisodeResult.from_dict(data)
    counts = (episode.episode, episode.seed, episode.steps, episode.decisions)
    if not (isinstance(episode.task, str) and isinstance(episode.success, bool) and all(map(is_int, counts))):
        raise TypeError(f"episode {data!r} has fields of the wrong type")
    if not (isinstance(episode.latency_ms, list) and isinstance(episode.phase_ms, dict)):
        raise TypeError(f"episode {episode.task} #{episode.episode} has no latency_ms list or phase_ms object")
    return episode


def _resume(
    partial: Path, identity: dict[str, Any], plan: Sequence[tuple[str, int]]
) -> tuple[dict[tuple[str, int], EpisodeResult], str | None]:
    """Episodes an interrupted evaluation with the same settings already finished, by (task, index).

    The partial file is a cache a rerun can rebuild, so one that cannot be read, or whose
    episodes are not this evaluation's (an index outside the plan, a seed that is not that
    index's start), is not an error: the second value says why, and the evaluation starts over.
    A partial file of other settings (e.g. an earlier save of the checkpoint) is simply replaced.
    """
    if not partial.is_file():
        return {}, None
    try:
        data = json.loads(partial.read_text())
        if not isinstance(data, dict) or data.get("settings") != identity:
            return {}, None if isinstance(data, dict) else "not a JSON object"
        episodes = [_episode(e) for e in data["episodes"]]
    except (ValueError, UnicodeDecodeError) as err:
        return {}, f"not valid JSON: {err}"
    except (KeyError, TypeError, AttributeError) as err:
        return {}, f"not a partial evaluation: {err}"
    planned, split = set(plan), identity["split"]
    for e in episodes:
        if (e.task, e.episode) not in planned or e.seed != eval_seed(e.episode, split):
            return {}, f"episode {e.task} #{e.episode} (seed {e.seed}) is not one of this evaluation's starts"
    return {(e.task, e.episode): e for e in episodes}, None


def _check_workers(request: EvalRequest, tasks: Sequence[str]) -> None:
    episodes = len(tasks) * request.episodes_per_task
    if request.workers > episodes:
        raise ValueError(
            f"workers must be at most the {episodes} episode(s) of this evaluation "
            f"({len(tasks)} task(s) x {request.episodes_per_task}), got {request.workers}"
        )


def plan_evaluation(run: Path | RunDir, request: EvalRequest) -> EvalPlan:
    """Check ``request`` against the run (checkpoint, tasks, held-out starts) and find what is on disk.

    Raises ``ValueError`` for a request that cannot be evaluated. Rolls out nothing.
    """
    rundir = _open_run(run)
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
        future=request.future,
    )
    demo_tasks, resolution, demo_seeds = demo_summary(rundir)
    tasks = _planned_tasks(rundir, request, demo_tasks, demo_seeds)
    from eva_lab.train.load import file_id

    identity = _identity(
        request, name, sidecar, steps, tasks, resolution or config.vision.resolution, file_id(rundir.normalization)
    )
    if request.imagine_with:
        _checkpoint_sidecar(rundir, checkpoint_name(request.imagine_with, "imagine_with"))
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
        plan.finished, plan.unusable_partial = _resume(partial, identity, plan.episodes)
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
    refinement = [v for e in episodes for v in e.refinement]
    change = [v for e in episodes for v in e.change]
    return {
        "success": SuccessRate.of([e.success for e in episodes]).to_dict(),
        "mean_steps": statistics.fmean(e.steps for e in episodes),
        "mean_steps_success": statistics.fmean(solved) if solved else None,
        "decisions": sum(e.decisions for e in episodes),
        "median_latency_ms": statistics.median(latencies) if latencies else None,
        "median_phase_ms": {phase: statistics.median(values) for phase, values in phases.items()},
        "env_steps_per_s": steps / wall if wall > 0 else None,
        "mean_refinement": statistics.fmean(refinement) if refinement else None,
        "mean_change": statistics.fmean(change) if change else None,
    }


def summarize(episodes: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Per-task (in order of appearance) and overall (pooled) success, lengths and latencies."""
    tasks = dict.fromkeys(e.task for e in episodes)
    per_task = {task: _task_summary([e for e in episodes if e.task == task]) for task in tasks}
    return {"per_task": per_task, "overall": _task_summary(episodes)}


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
        "checkpoint_stage": _checkpoint_stage(sidecar),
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
