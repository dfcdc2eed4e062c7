"""``eva-lab eval``: closed-loop success rates of a checkpoint, and paired Stage 2 vs Stage 3 comparison.

:func:`evaluate` rolls out a checkpoint on held-out seeded starts (``eva_lab.eval.rollout``)
and writes ``runs/NAME/eval/<checkpoint>_<mode>_s<S>_k<K>[_r<R>][_t<T>].json``: the name holds
every setting that changes an episode's outcome (checkpoint, mode, Euler steps S, executed
prefix K, imagine-refine rounds R when not 1, time limit T when overridden). The file has
per-task and overall success with n and a 95% Wilson interval, episode lengths, median
decision latency, and one record per episode, so two evaluations can be compared start by
start with :func:`compare` (docs/architecture.md, "Measurement rules"). A second call with the same
settings and the same checkpoint save returns the stored result without rolling out; an
interrupted call resumes from ``.<name>.partial``, which holds every finished episode.

Images are rendered at the resolution the run's demonstrations were stored at and resized to
the encoder's resolution exactly as the feature cache was, so the policy sees observations
processed like its training data.
"""

from __future__ import annotations

import functools
import json
import re
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import torch
from rich.console import Console
from rich.table import Table

from eva_lab.envs import EVAL_SEED_OFFSET, eval_seed, make_env
from eva_lab.eval.rollout import EpisodeResult, RolloutSettings, episode_plan, run_episodes
from eva_lab.eval.stats import SuccessRate, paired_comparison
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_write_json

FORMAT = "eva-lab/eval/v1"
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
    from eva_lab.model.checkpoint import is_valid_checkpoint, read_sidecar

    path = run.checkpoint(name)
    if not is_valid_checkpoint(path):
        raise ValueError(
            f"no valid checkpoint {name!r} at {path}; train it first (`eva-lab train --run {run.root} --stage ...`)"
        )
    return read_sidecar(path)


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


def _resume(partial: Path, identity: dict[str, Any]) -> dict[tuple[str, int], EpisodeResult]:
    """Episodes an interrupted evaluation with the same settings already finished, by (task, index)."""
    if not partial.is_file():
        return {}
    data = json.loads(partial.read_text())
    if data.get("settings") != identity:
        return {}
    return {(e["task"], e["episode"]): EpisodeResult.from_dict(e) for e in data["episodes"]}


def _table(result: dict[str, Any]) -> Table:
    settings = result["settings"]
    title = (
        f"{result['run']}: {settings['checkpoint']} {settings['mode']} S={settings['steps']} K={settings['execute']}"
    )
    table = Table(title=title)
    for column in ("task", "success", "n", "95% CI", "mean steps", "median decision"):
        table.add_column(column, justify="left" if column == "task" else "right")
    rows = [*result["per_task"].items(), ("overall", result["overall"])]
    for task, row in rows:
        rate = row["success"]
        latency = row["median_latency_ms"]
        table.add_row(
            task,
            f"{rate['rate']:.1%}",
            str(rate["n"]),
            f"{rate['low']:.1%} - {rate['high']:.1%}",
            f"{row['mean_steps']:.1f}",
            f"{latency:.1f} ms" if latency is not None else "-",
        )
    return table


def evaluate(
    run: Path,
    checkpoint: str = "stage3",
    mode: Literal["proposal", "refined"] = "refined",
    episodes_per_task: int = 20,
    execute: int = 8,
    steps: int | None = None,
    rounds: int = 1,
    suite: str = "",
    tasks: tuple[str, ...] = (),
    workers: int = 1,
    max_steps: int | None = None,
    device: str = "cpu",
    imagine_with: str = "",
    split: Literal["test", "validation"] = "test",
) -> int:
    """Closed-loop success of a checkpoint on held-out seeded starts, written to RUN/eval/.

    Receding-horizon execution (paper Sec. 3.6): each decision's chunk is executed for its
    first EXECUTE actions, then the agent re-plans. Episode i of every task starts from seed
    EVAL_SEED_OFFSET + i (VALIDATION_SEED_OFFSET + i with --split validation) and decision j
    draws the same flow noise in every mode, so a ``proposal`` and a ``refined`` evaluation are
    paired start by start.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: Checkpoint name, e.g. stage3, stage2, or stage3:no-future (= stage3-no-future).
        mode: proposal (execute the Stage 2 proposal) or refined (the Stage 3 refinement).
        episodes_per_task: Seeded starts per task.
        execute: K, actions executed from each chunk before re-planning (1 <= K <= H).
        steps: S, Euler steps of the proposal; default: the checkpoint's own.
        rounds: Imagine-refine rounds per decision (refined mode).
        suite: Named Meta-World suite (mt10, mt-easy, mt50); default: the tasks of the run's demos.
        tasks: Explicit task names (instead of a suite).
        workers: Parallel rollout processes, each with its own environment and model.
        max_steps: Time limit per episode; default: the environment's.
        device: Torch device of the model and encoders (cpu, cuda, ...).
        imagine_with: Another checkpoint (e.g. stage1) whose world model imagines the proposal
            under this checkpoint's refiner (the world-model-source diagnostic, paper App. A).
        split: test (the reported starts) or validation (other held-out starts, for choosing
            training lengths and settings without looking at the test starts).
    """
    from eva_lab.agent import EvaAgent
    from eva_lab.config import EvaConfig

    rundir = RunDir(run)
    name = checkpoint_name(checkpoint)
    sidecar = _checkpoint_sidecar(rundir, name)
    config = EvaConfig.from_dict(sidecar["config"])
    stage = int(sidecar.get("metadata", {}).get("stage", 0))
    if mode == "refined" and stage < 3:
        raise ValueError(
            f"mode='refined' needs a Stage 3 checkpoint with a refiner, but {name!r} is Stage {stage}; use --mode proposal"
        )
    steps = config.policy.euler_steps if steps is None else steps
    settings = RolloutSettings(mode=mode, execute=execute, steps=steps, rounds=rounds, max_steps=max_steps, split=split)
    if execute > config.action.horizon:
        raise ValueError(
            f"execute K={execute} exceeds the chunk horizon H={config.action.horizon}; expected 1 <= K <= H"
        )
    demo_tasks, resolution, demo_seeds = _demo_summary(rundir)
    task_list = _select_tasks(rundir, suite, tasks, demo_tasks)
    if split == "validation" and any(task.startswith("libero:") for task in task_list):
        raise ValueError(
            "LIBERO tasks have only their 50 fixed benchmark starts (reset uses seed % 50), so there is no validation split distinct from the test starts; use --split test"
        )
    if any(seed >= EVAL_SEED_OFFSET for seed in demo_seeds):
        raise ValueError(
            f"{rundir.demos} has demonstrations from seeds >= EVAL_SEED_OFFSET={EVAL_SEED_OFFSET}; evaluation starts would not be held out"
        )
    identity = {
        "format": FORMAT,
        "checkpoint": name,
        "checkpoint_id": sidecar.get("checkpoint_id"),
        "mode": mode,
        "steps": steps,
        "execute": execute,
        "rounds": rounds,
        "max_steps": max_steps,
        "imagine_with": imagine_with or None,
        "split": split,
        "tasks": task_list,
        "episodes_per_task": episodes_per_task,
        "env_resolution": resolution or config.vision.resolution,
        "device": torch.device(device).type,
    }
    if imagine_with:
        _checkpoint_sidecar(rundir, checkpoint_name(imagine_with))
    out = rundir.eval / result_name(name, mode, steps, execute, rounds, max_steps, imagine_with, split)
    console = Console()
    if out.is_file():
        existing = json.loads(out.read_text())
        if existing.get("settings") == identity:
            console.print(f"[dim]eval: {out} is up to date (same settings and checkpoint); skipped[/dim]")
            console.print(_table(existing))
            return 0

    partial = out.with_name(f".{out.name}.partial")
    plan = episode_plan(task_list, episodes_per_task)
    finished = _resume(partial, identity)
    if finished:
        console.print(
            f"eval: resuming {out.name} with {sum(key in finished for key in plan)} of {len(plan)} episodes already done"
        )

    def save_partial(result: EpisodeResult) -> None:
        finished[(result.task, result.episode)] = result
        atomic_write_json(partial, {"settings": identity, "episodes": [e.to_dict() for e in finished.values()]})

    started = time.perf_counter()
    run_episodes(
        [key for key in plan if key not in finished],
        settings,
        agent_factory=functools.partial(EvaAgent.from_run, rundir.root, name, device, imagine_with),
        env_factory=functools.partial(make_env, resolution=identity["env_resolution"], max_steps=max_steps),
        workers=workers,
        on_result=save_partial,
    )
    order = {task: i for i, task in enumerate(task_list)}
    episodes = sorted(finished.values(), key=lambda e: (order.get(e.task, len(order)), e.episode))
    result = {
        "run": rundir.name,
        "settings": identity,
        **summarize(episodes),
        "episodes": [e.to_dict() for e in episodes],
        "provenance": {
            "config": config.name,
            "vision_encoder": config.vision.encoder,
            "text_encoder": config.text.encoder,
            "checkpoint_stage": stage,
            "checkpoint_variant": sidecar.get("metadata", {}).get("variant"),
            "checkpoint_step": sidecar.get("metadata", {}).get("step"),
            "model_commit": sidecar.get("git_commit"),
            "seeds": f"{split} split: episode i starts from seed {eval_seed(0, split)} + i",
            "device": device,
            "hardware": hardware() + (f", {torch.cuda.get_device_name(device)}" if device.startswith("cuda") else ""),
            "workers": workers,
            "torch_threads_per_worker": 1,
            "wall_s": time.perf_counter() - started,
        },
    }
    atomic_write_json(out, result)
    partial.unlink(missing_ok=True)
    console.print(_table(result))
    console.print(f"eval: wrote {out}")
    return 0


def _load(path: str | Path) -> dict[str, Any]:
    data = json.loads(Path(path).read_text())
    if data.get("settings", {}).get("format") != FORMAT:
        raise ValueError(f"{path} is not an eva-lab evaluation (expected settings.format == {FORMAT!r})")
    return data


def compare(a_json: str | Path, b_json: str | Path, n_boot: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Paired comparison of two evaluations (A = e.g. Stage 2 proposal, B = Stage 3 refined).

    Episodes are matched by (task, seed); per task and overall the result holds both-solved,
    only-A, only-B and neither counts, both Wilson rates, the paired difference B - A with a
    bootstrap interval, and the exact McNemar p-value. ``unpaired`` counts episodes present in
    only one file (they are left out).
    """
    a, b = _load(a_json), _load(b_json)
    outcomes_a = {(e["task"], e["seed"]): int(e["success"]) for e in a["episodes"]}
    outcomes_b = {(e["task"], e["seed"]): int(e["success"]) for e in b["episodes"]}
    shared = [key for key in outcomes_a if key in outcomes_b]
    if not shared:
        raise ValueError(
            f"{a_json} and {b_json} share no (task, seed) episode; evaluate both on the same tasks and seeds"
        )
    tasks = list(dict.fromkeys(task for task, _ in shared))

    def paired(keys: list[tuple[str, int]]) -> dict[str, Any]:
        return paired_comparison(
            [outcomes_a[k] for k in keys], [outcomes_b[k] for k in keys], n_boot=n_boot, seed=seed
        ).to_dict()

    return {
        "a": {
            "file": str(a_json),
            **{k: a["settings"][k] for k in ("checkpoint", "mode", "steps", "execute", "rounds")},
        },
        "b": {
            "file": str(b_json),
            **{k: b["settings"][k] for k in ("checkpoint", "mode", "steps", "execute", "rounds")},
        },
        "unpaired": len(outcomes_a) + len(outcomes_b) - 2 * len(shared),
        "per_task": {task: paired([k for k in shared if k[0] == task]) for task in tasks},
        "overall": paired(shared),
    }
