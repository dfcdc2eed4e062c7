"""An evaluation result's identity and files: its name, its ``settings``, reading stored results and partial files.

A result's identity is everything that made it (:func:`result_identity`: checkpoint and save,
mode, S, K, rounds, T, the set of tasks, episodes per task, split -- which fixes the start seeds
--, future, perturbation, device, image resolution), and its file name (:func:`result_name`)
carries every part of the request. :func:`stored_results` is the one lookup of the results in a
run's ``eval/``; :func:`setting_differences` says where a stored result differs from a request;
:func:`resume_partial` reads the episodes an interrupted evaluation finished; :func:`summarize`
makes a result's per-task and overall numbers (docs/architecture.md, "Measurement rules";
paper Sec. 3.6).
"""

from __future__ import annotations

import hashlib
import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from eva_lab.envs import eval_seed
from eva_lab.envs.perturb import Perturbation
from eva_lab.eval.request import DEFAULT_EPISODES, EvalRequest
from eva_lab.eval.rollout import EpisodeResult
from eva_lab.run import RunDir, read_json
from eva_lab.stats.rates import SuccessRate
from eva_lab.validate import is_int

FORMAT = "eva-lab/eval/v1"
"""``settings.format`` of every evaluation result."""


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


def result_identity(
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


def _episode(data: Any) -> EpisodeResult:
    """One episode of a partial file, its types checked (``TypeError`` otherwise)."""
    episode = EpisodeResult.from_dict(data)
    counts = (episode.episode, episode.seed, episode.steps, episode.decisions)
    if not (isinstance(episode.task, str) and isinstance(episode.success, bool) and all(map(is_int, counts))):
        raise TypeError(f"episode {data!r} has fields of the wrong type")
    if not (isinstance(episode.latency_ms, list) and isinstance(episode.phase_ms, dict)):
        raise TypeError(f"episode {episode.task} #{episode.episode} has no latency_ms list or phase_ms object")
    return episode


def resume_partial(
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
