"""The study's scale and cost rates: the evaluations' shared settings and what each unit of work costs.

:func:`resolve_scale` takes the evaluation flags a study (``eva-lab study``, :mod:`probes.study`) was given
and the rest from the run's demo evaluation of ``stage3`` (``eval/stage3_refined_*.json``, its
proposal twin beside it: :func:`demo_evaluations`), else from ``demo.json``, so every cell pairs start by
start with the demo's own evaluation. :func:`measure_costs` estimates each unit's cost from the run itself
(:class:`Costs`: seconds per training step from the main checkpoints' train logs, seconds per episode from
the demo's evaluation files, seconds per decision from their latencies). The on-policy study
(:mod:`probes.onpolicy`) and ``eva-lab replicate`` (:mod:`probes.replicate`) use the same scale.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from eva_lab.config import EvaConfig
from eva_lab.eval.evaluate import check_request
from eva_lab.eval.request import EvalRequest
from eva_lab.eval.results import result_name, stored_results
from eva_lab.run import RunDir, read_json
from probes.ablate import EvalSettings

if TYPE_CHECKING:
    from probes.study_plan import StudySettings

EPISODE_S = 1.0
"""Assumed seconds per episode per worker when the run has no evaluation to measure it from."""

DECISION_S = 0.05
"""Assumed seconds per decision when the run has no evaluation to measure it from."""


@dataclass(frozen=True)
class Scale:
    """The evaluations' shared settings, where they came from, and the demo's evaluation files (by mode)."""

    settings: EvalSettings
    source: str
    reference: dict[str, dict[str, Any]] = field(default_factory=dict)


SCALE_FIELDS = ("episodes_per_task", "execute", "max_steps", "workers")


def demo_tasks(run: RunDir) -> list[str]:
    """The tasks of the run's demonstrations, which every evaluation of the study runs on."""
    return check_request(run, EvalRequest(episodes_per_task=1, execute=1))


def _is_demo_evaluation(data: dict[str, Any], sidecar: dict[str, Any], steps: int, tasks: list[str]) -> bool:
    """A clean test evaluation of this ``stage3`` save with its own Euler steps on the run's tasks."""
    s = data["settings"]
    return (
        s["checkpoint"] == "stage3"
        and s.get("checkpoint_id") == sidecar.get("checkpoint_id")
        and s["rounds"] == 1
        and not s.get("imagine_with")
        and s.get("split", "test") == "test"
        and "perturbation" not in s
        and "future" not in s
        and s["steps"] == steps
        and s.get("tasks") == tasks
    )


def demo_evaluations(run: RunDir, sidecar: dict[str, Any], tasks: list[str]) -> dict[str, dict[str, Any]]:
    """The demo's evaluation of ``stage3`` by mode: the largest clean refined one, and its proposal twin if present."""
    steps = EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    results = stored_results(run)  # a damaged file is never a reference
    found = [
        (data["settings"]["episodes_per_task"], path.name, data)
        for path, data in results
        if data["settings"]["checkpoint"] == "stage3" and _is_demo_evaluation(data, sidecar, steps, tasks)
    ]
    if not found:
        return {}
    refined = max(found)[2]
    references = {"refined": refined}
    for _, proposal in results:
        twin = {**proposal["settings"], "mode": "refined"} == refined["settings"]
        if twin and proposal["settings"]["mode"] == "proposal":
            references["proposal"] = proposal
    return references


def _result_file(s: dict[str, Any]) -> str:
    """The file name of the demo's clean evaluation with settings ``s`` (of the run's own tasks)."""
    names = ("checkpoint", "mode", "steps", "execute", "max_steps", "episodes_per_task")
    return result_name(**{k: s[k] for k in names}, device_type=s.get("device", "cpu"))


def _demo_json_scale(run: RunDir) -> dict[str, Any] | None:
    """``episodes_per_task``, ``execute``, ``max_steps`` of ``demo.json``'s evaluation step, or None without one."""
    if not run.demo_summary.is_file():
        return None
    scale = read_json(run.demo_summary, "summary of `eva-lab demo`").get("scale", {})
    keys = {"episodes_per_task": "eval_episodes_per_task", "execute": "execute", "max_steps": "eval_max_steps"}
    if not all(key in scale for key in keys.values()):
        raise ValueError(
            f"{run.demo_summary} has no evaluation scale ({', '.join(keys.values())}); rerun `eva-lab demo`"
        )
    return {name: scale[key] for name, key in keys.items()}


def _found_scale(run: RunDir, references: dict[str, dict[str, Any]]) -> tuple[dict[str, Any] | None, str]:
    """The demo evaluation's scale (with its workers) and its file, else ``demo.json``'s, else None."""
    if "refined" in references:
        data = references["refined"]
        s = data["settings"]
        found = {key: s[key] for key in SCALE_FIELDS[:3]} | {"workers": data["provenance"].get("workers", 1)}
        return found, f"eval/{_result_file(s)}"
    demo = _demo_json_scale(run)
    if demo is None:
        return None, ""
    workers = min(2, os.cpu_count() or 1)
    return demo | {"workers": workers}, f"demo.json (workers {workers}, the demo's default on this machine)"


def resolve_scale(run: RunDir, settings: StudySettings, stage3: dict[str, Any]) -> Scale:
    """The given scale flags, the rest from the demo's evaluation of ``stage3``, else from ``demo.json``.

    ``ValueError`` naming the missing flags when one is not given and the run has neither (workers
    then default to 1). Default workers never exceed a cell's episodes.
    """
    tasks = demo_tasks(run)
    references = demo_evaluations(run, stage3, tasks)
    given = {name: getattr(settings, name) for name in SCALE_FIELDS if getattr(settings, name) is not None}
    found, source = _found_scale(run, references)
    if found is None:
        missing = [f"--{name.replace('_', '-')}" for name in SCALE_FIELDS[:3] if name not in given]
        if missing:
            raise ValueError(
                f"run {run.root} has no demo evaluation (eval/stage3_refined_*.json) and no demo.json to take "
                f"{', '.join(missing)} from; pass them, or run `eva-lab demo` first"
            )
        found, source = {"workers": 1}, "workers 1 (the run has no demo evaluation)"
    chosen = found | given
    if "workers" not in given:
        chosen["workers"] = max(1, min(chosen["workers"], chosen["episodes_per_task"] * len(tasks)))
    named = ", ".join(f"{k}={v}" for k, v in given.items())
    rest = f"the rest from {source}" if found.keys() - given.keys() else ""
    described = f"{named} as given" + (f"; {rest}" if rest else "") if given else f"from {source}"
    return Scale(EvalSettings(**chosen, device=settings.device), described, references)


# -- what each unit costs ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Costs:
    """Estimated seconds per training step of each stage, per episode and worker of each mode, per decision."""

    step_s: dict[int, float]
    episode_s: dict[str, float]
    decision_s: float
    sources: dict[str, str]


def seconds_per_step(run: RunDir, stage: int, sidecar: dict[str, Any]) -> tuple[float, str]:
    """From the last record of ``train_stage<N>.jsonl`` (``elapsed_s / step``), else the sidecar's wall time."""
    log = run.train_log(f"stage{stage}")
    lines = log.read_text().splitlines() if log.is_file() else []
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("step", 0) > 0 and record.get("elapsed_s", 0) > 0:
            return record["elapsed_s"] / record["step"], f"{log.name} (step {record['step']})"
    meta = sidecar["metadata"]
    return meta["wall_time_s"] / max(1, meta["steps"]), f"checkpoints/stage{stage}.json (wall_time_s)"


def _seconds_per_episode(reference: dict[str, Any] | None) -> tuple[float, str]:
    if reference is None:
        return EPISODE_S, f"assumed {EPISODE_S} s (no demo evaluation)"
    episodes = len(reference["episodes"])
    wall, workers = reference["provenance"]["wall_s"], reference["provenance"].get("workers", 1)
    name = _result_file(reference["settings"])
    return wall * workers / max(1, episodes), f"eval/{name} ({episodes} episodes in {wall:.0f} s)"


def measure_costs(run: RunDir, sidecars: dict[str, dict[str, Any]], scale: Scale) -> Costs:
    """Per-unit cost rates from the main checkpoints' train logs and the demo's evaluation files."""
    step_s, episode_s, sources = {}, {}, {}
    for stage in (2, 3):
        step_s[stage], sources[f"train stage {stage}"] = seconds_per_step(run, stage, sidecars[f"stage{stage}"])
    for mode in ("proposal", "refined"):
        reference = scale.reference.get(mode, scale.reference.get("refined"))
        episode_s[mode], sources[f"eval {mode}"] = _seconds_per_episode(reference)
    refined = scale.reference.get("refined")
    latency = refined["overall"].get("median_latency_ms") if refined else None
    decision_s = latency / 1000 if latency else DECISION_S
    sources["decision"] = "median decision latency of the demo evaluation" if latency else f"assumed {DECISION_S} s"
    return Costs(step_s, episode_s, decision_s, sources)
