"""Episode videos' cost: one evaluation timed with and without ``--videos`` (a benchmark, not a test).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python -m dashboards.video_bench --run RUN --scale demo \\
        --write docs/video-budget.md

The project's budget (docs/architecture.md, "Episode videos"): filming the demo's episodes adds at
most 20 % to its Stage 3 evaluation. ``--scale`` takes the evaluation's settings from the demo
(``eva_lab.demo``: ``demo`` is its full scale, 20 episodes per task with 2 filmed; ``quick`` its
smoke scale, 2 with 1 filmed; both K = 8 and the demo's step limit); ``--workers`` is the demo's 2.
Each trial evaluates the run's ``stage3`` checkpoint (refined) from scratch in a fresh copy of the
run (its files hard-linked, no ``eval/``), on the same test starts, and times
:func:`~eva_lab.eval.evaluate.run_evaluation` whole (worker start-up and model loading included).
The trials alternate, without videos then with, ``--pairs`` times, so a drift of the shared
machine's load shows as a drift between pairs rather than as a difference between the two; every
trial's wall time and load average is kept.

Then one filmed episode is taken apart against the same episode unfilmed (same start, same noise,
one process): ``play`` is the unfilmed episode, ``render`` what rendering its filmed steps adds to it
(MuJoCo's renderer; the film's observer only keeps the events), ``patch_norm``, ``decode``
(every imagination of the episode in one decoder batch), ``compose`` and ``encode`` the film's
phases (``dashboards.video``), ``setup`` the filming process's own agent, environment and decoder.
Medians over ``--profile-repeats`` repeats.

``--write PATH`` keeps the scale's measurement in ``PATH`` with ``.json`` for its suffix (beside
the other scale's) and writes ``PATH`` from every scale measured there.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from dashboards.bench import commit_measured, cpu_name
from eva_lab.run import atomic_write_json, atomic_write_text, read_json
from eva_lab.validate import choice, positive_int

SCALES = ("demo", "quick")
"""The demo's scales (``eva_lab.demo.FULL`` and ``QUICK``) whose evaluation settings a trial uses."""

BUDGET = 0.20
"""At most this much longer with the demo's videos than without (docs/architecture.md, "Episode videos")."""

PHASES = {
    "play": "the episode unfilmed (decisions, physics, the decision frames' renders)",
    "render": "rendering the filmed steps (MuJoCo's renderer, both views)",
    "patch_norm": "the patch-norm maps (one per decision)",
    "decode": "decoding the imagined futures (one decoder batch per episode)",
    "compose": "composing the frames (OpenCV resizing and text)",
    "encode": "encoding the mp4 (PyAV H.264) and its poster",
    "setup": "the filming process's agent, environment and decoder (once per evaluation)",
}
"""The phases of one filmed episode, in the order they run."""

FILMING = ("render", "patch_norm", "decode", "compose", "encode")
"""The phases filming adds to an episode (``setup`` is once per evaluation)."""


@dataclass(frozen=True)
class Trial:
    """One timed evaluation: ``videos`` filmed per task, ``wall_s`` seconds, ``cpu_s`` CPU seconds of this process
    and its workers together, the 1-minute load before and after, the episodes and their success rate."""

    videos: int
    wall_s: float
    cpu_s: float
    load_before: float
    load_after: float
    episodes: int
    success: float


def scale_request(scale: str, workers: int, videos: int | None = None):
    """The demo's Stage 3 evaluation request at ``scale`` (``videos`` None: the scale's own count)."""
    from eva_lab.demo import FULL, QUICK
    from eva_lab.eval.request import EvalRequest

    settings = {"demo": FULL, "quick": QUICK}[choice("scale", scale, SCALES)]
    return EvalRequest(
        checkpoint="stage3",
        mode="refined",
        episodes_per_task=settings.eval_episodes_per_task,
        execute=settings.execute,
        max_steps=settings.eval_max_steps or None,
        workers=positive_int("workers", workers),
        videos=settings.eval_videos if videos is None else videos,
    )


def _link(source: str, destination: str) -> None:
    """A hard link of ``source`` at ``destination`` (a copy across file systems)."""
    try:
        os.link(source, destination)
    except OSError:
        shutil.copy2(source, destination)


def trial_run(source: Path, folder: Path) -> Path:
    """A fresh run at ``folder`` holding every file of ``source`` (hard-linked) but its evaluations and lock."""
    top = Path(source).resolve()

    def skipped(at: str, names: list[str]) -> set[str]:
        return {n for n in names if n == ".lock" or (n == "eval" and Path(at).resolve() == top)}

    shutil.copytree(top, folder, copy_function=_link, ignore=skipped)
    return folder


def time_trial(source: Path, request, folder: Path) -> Trial:
    """Evaluate ``request`` from scratch on a fresh copy of ``source`` in ``folder``; its wall time and load."""
    from eva_lab.eval.evaluate import run_evaluation

    run = trial_run(source, folder)
    before, cpu = os.getloadavg()[0], cpu_seconds()
    started = time.perf_counter()
    result = run_evaluation(run, request)
    wall, cpu = time.perf_counter() - started, cpu_seconds() - cpu
    after, episodes = os.getloadavg()[0], result.data["episodes"]
    success = sum(e["success"] for e in episodes) / len(episodes)
    return Trial(request.videos, wall, cpu, before, after, len(episodes), success)


def cpu_seconds() -> float:
    """CPU seconds (user and system) of this process and of its children that have ended (the worker processes)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def interleaved(source: Path, request, pairs: int, work: Path) -> list[Trial]:
    """``pairs`` x (without videos, with ``request.videos``), alternating, each in its own fresh run."""
    from dataclasses import replace

    trials = []
    for pair in range(positive_int("pairs", pairs)):
        for videos in (0, request.videos):
            folder = work / f"pair{pair}-videos{videos}"
            trials.append(time_trial(source, replace(request, videos=videos), folder))
    return trials


@contextmanager
def clock(into: dict[str, list[float]], phase: str) -> Iterator[None]:
    """Add the block's wall seconds to ``into[phase]``."""
    started = time.perf_counter()
    yield
    into.setdefault(phase, []).append(time.perf_counter() - started)


def _film_once(times: dict[str, list[float]], agent, env, plan, decoder, path: Path) -> None:
    """Episode 0 of ``env``'s task played unfilmed, then filmed phase by phase (each timed into ``times``)."""
    from dashboards import video
    from eva_lab.eval.rollout import run_episode

    with clock(times, "play"):
        run_episode(agent, env, 0, plan.settings)
    events: list[Any] = []
    every = filmed_every(plan)
    with clock(times, "render"):
        run_episode(agent, env, 0, plan.settings, events.append, render_frames=every)
    views = plan.config.vision.views
    tape = video.tape_of_events(env.task, views, plan.config.action.horizon, events, every)
    with clock(times, "patch_norm"):
        maps = video.overlays(tape)
    with clock(times, "decode"):
        futures = video.imaginations(tape, decoder)
    side = plan.request.video_size or video.first_side(tape)
    with clock(times, "compose"):
        frames = video.compose_all(tape, video.Decoded(maps, futures), side, video.missing_label(decoder))
    with clock(times, "encode"):
        video.write_poster(video.write_video(path, frames).path.with_suffix(".png"), frames[-1])


def filmed_every(plan) -> int:
    """Steps per video frame of the plan's evaluation (``eva_lab.eval.videos.frame_every``)."""
    from eva_lab.eval.videos import frame_every

    return frame_every(plan.request.video_every, plan.request.execute, plan.config.action.horizon)


def profile_filming(source: Path, request, repeats: int, work: Path) -> dict[str, float]:
    """Median seconds of each of :data:`PHASES` for the first episode of the run's first task, filmed."""
    from dashboards.futures import load_run_decoder
    from eva_lab.eval.evaluate import _factories, plan_evaluation
    from eva_lab.eval.rollout import single_thread

    plan = plan_evaluation(trial_run(source, work / "profile"), request)
    agent_factory, env_factory = _factories(plan)
    times: dict[str, list[float]] = {}
    with single_thread():
        with clock(times, "setup"):
            agent, env = agent_factory(), env_factory(plan.tasks[0])
            decoder = load_run_decoder(plan.run.root, request.decoder_cache)
        try:
            for _ in range(positive_int("profile_repeats", repeats)):
                _film_once(times, agent, env, plan, decoder, work / "profile.mp4")
        finally:
            env.close()
    phases = {phase: statistics.median(values) for phase, values in times.items()}
    phases["render"] = max(phases["render"] - phases["play"], 0.0)
    return phases


def measure(source: Path, scale: str, workers: int, pairs: int, repeats: int) -> dict[str, Any]:
    """The scale's interleaved trials and its filmed episode's phases, with the settings, machine and commit."""
    from eva_lab.eval.videos import frame_every

    request = scale_request(scale, workers)
    with tempfile.TemporaryDirectory(prefix="video-bench-") as folder:
        trials = interleaved(Path(source), request, pairs, Path(folder))
        phases = profile_filming(Path(source), request, repeats, Path(folder))
    config = read_json(Path(source) / "config.json", "the run's configuration")
    return {
        "scale": scale,
        "run": str(source),
        "preset": config.get("name"),
        "episodes_per_task": request.episodes_per_task,
        "videos": request.videos,
        "workers": workers,
        "execute": request.execute,
        "max_steps": request.max_steps,
        "every": frame_every(request.video_every, request.execute, config["action"]["horizon"]),
        "trials": [asdict(trial) for trial in trials],
        "phases": phases,
        "commit": commit_measured(),
        "cpu": f"{cpu_name()}, {os.cpu_count()} cores",
        "torch_threads": 1,
        "measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


# -- the page ------------------------------------------------------------------------------------
def pair_ratios(trials: list[dict[str, Any]], field: str = "wall_s") -> list[float]:
    """Per interleaved pair: ``field`` (wall or CPU seconds) with videos over without, minus 1, in trial order."""
    without = [t[field] for t in trials if t["videos"] == 0]
    filmed = [t[field] for t in trials if t["videos"] > 0]
    if not without or len(without) != len(filmed):
        raise ValueError(f"expected pairs of trials without and with videos, got {len(without)} and {len(filmed)}")
    return [with_ / plain - 1.0 for plain, with_ in zip(without, filmed)]


def trial_table(measured: dict[str, Any]) -> list[str]:
    """One row per interleaved pair: both wall times, their ratio and the load around each."""
    trials, rows = measured["trials"], []
    pairs = zip(trials[0::2], trials[1::2], pair_ratios(trials), pair_ratios(trials, "cpu_s"))
    for i, (plain, filmed, wall, cpu) in enumerate(pairs):
        loads = f"{plain['load_before']:.1f} -> {plain['load_after']:.1f} / {filmed['load_before']:.1f} -> " + (
            f"{filmed['load_after']:.1f}"
        )
        walls = f"{plain['wall_s']:.1f} | {filmed['wall_s']:.1f} | {100 * wall:+.1f} %"
        cpus = f"{plain['cpu_s']:.1f} | {filmed['cpu_s']:.1f} | {100 * cpu:+.1f} %"
        rows.append(f"| {i + 1} | {walls} | {cpus} | {loads} |")
    head = (
        "| pair | wall without videos, s | wall with, s | added | CPU without, s | CPU with, s | added "
        "| 1-min load before -> after (without / with) |"
    )
    return [head, "|---|---|---|---|---|---|---|---|", *rows]


def phase_table(phases: dict[str, float]) -> list[str]:
    """Seconds of each of :data:`PHASES` for one filmed episode and its share of what filming adds to it."""
    added = sum(phases[p] for p in FILMING)
    rows = []
    for phase, what in PHASES.items():
        share = f"{100 * phases[phase] / added:.0f} %" if phase in FILMING and added > 0 else "-"
        rows.append(f"| {phase} | {what} | {phases[phase]:.3f} | {share} |")
    head = "| phase | what | s per filmed episode | share of filming's added time |"
    return [head, "|---|---|---|---|", *rows, f"| filming | everything filming adds to the episode | {added:.3f} | |"]


def spread(ratios: list[float]) -> str:
    """The pairs' median added fraction and their range, in per cent."""
    low, high = 100 * min(ratios), 100 * max(ratios)
    return f"{100 * statistics.median(ratios):+.1f} % (median of {len(ratios)} pairs; {low:+.1f} % to {high:+.1f} %)"


def verdict(ratios: list[float]) -> str:
    """Whether the pairs' added fractions keep to :data:`BUDGET`: in every pair, in none, or in how many."""
    above = sum(ratio > BUDGET for ratio in ratios)
    budget = f"the {100 * BUDGET:.0f} % budget"
    if above == 0:
        return f"within {budget} in every pair"
    return f"above {budget} in " + ("every pair" if above == len(ratios) else f"{above} of {len(ratios)} pairs")


def workers_busy(tasks: int, episodes: int, workers: int) -> int:
    """Worker processes an evaluation of ``episodes`` per task keeps busy (each task's run split into up to
    ``workers`` chunks, ``eva_lab.eval.rollout``; every worker started loads the model)."""
    return min(workers, tasks * min(workers, episodes))


def scale_section(measured: dict[str, Any]) -> list[str]:
    """The page's section of one scale: settings, the interleaved trials, the verdict and the phases."""
    m, ratios, cpu = measured, pair_ratios(measured["trials"]), pair_ratios(measured["trials"], "cpu_s")
    episodes = m["trials"][0]["episodes"]
    tasks = episodes // m["episodes_per_task"]
    return [
        f"## {m['scale']} scale",
        "",
        f"{episodes} episodes ({tasks} task(s) x {m['episodes_per_task']}), {tasks * m['videos']} of them filmed "
        f"({m['videos']} per task, {filmed_steps(m)}), {m['workers']} workers, K = {m['execute']}, at most "
        f"{m['max_steps']} steps; "
        f"run `{m['run']}` (`{m['preset']}` preset); commit `{m['commit']}`; {m['cpu']}, {m['torch_threads']} torch "
        f"thread per process; measured {m['measured']}.",
        "",
        *trial_table(m),
        "",
        f"Videos add {spread(ratios)} to the wall time: {verdict(ratios)}. In CPU seconds (the evaluating process "
        f"and its workers, which the wall time of a machine with {m['workers']} free cores follows while the "
        f"processes keep them busy, and which the shared machine's load changes much less) they add {spread(cpu)}: "
        f"{verdict(cpu)}.",
        *_fewer_workers(m, tasks),
        "",
        f"One filmed episode ({m['max_steps']}-step limit, the run's first task, episode 0) against the same episode "
        "unfilmed, one process:",
        "",
        *phase_table(m["phases"]),
        "",
    ]


def filmed_steps(m: dict[str, Any]) -> str:
    """Which steps the scale's videos film (a page written before the stride existed filmed every step)."""
    every = m.get("every", 1)
    return "every step filmed" if every == 1 else f"one frame every {every} steps"


def _fewer_workers(m: dict[str, Any], tasks: int) -> list[str]:
    """A note when the filmed episodes leave the workers fewer chunks than workers (one start fewer with videos)."""
    plain = workers_busy(tasks, m["episodes_per_task"], m["workers"])
    filmed = workers_busy(tasks, m["episodes_per_task"] - m["videos"], m["workers"])
    if filmed >= plain:
        return []
    return [
        "",
        f"Here the episodes left to the workers keep {filmed} of the {m['workers']} workers busy (without videos: "
        f"{plain}), so the evaluation with videos starts fewer worker processes, each of which loads the model: the "
        "comparison favours filming at this scale.",
    ]


def budget_page(measurements: dict[str, dict[str, Any]], command: str) -> str:
    """The generated page of every scale measured (demo first)."""
    tiny = [name for name, m in measurements.items() if m["preset"] == "tiny"]
    lines = [
        "# Episode videos' cost",
        "",
        f"Generated by `{command}` (once per scale); do not edit by hand. The budget: filming the demo's videos "
        f"({measurements.get('demo', {}).get('videos', 2)} episodes per task) adds at most {100 * BUDGET:.0f} % "
        "to its Stage 3 evaluation's wall time. Each pair evaluates the same starts from scratch without videos, then "
        "with them; the machine is shared, so its load average is beside every trial and timings under load are "
        "upper bounds.",
        "",
    ]
    if tiny:
        lines += [
            f"The {' and '.join(tiny)} scale's run is the `tiny` preset's: its decisions cost less than the `small` "
            "model's the demo trains, while filming costs the same per step, so filming's share there is larger than "
            "in the demo (conservative).",
            "",
        ]
    for scale in SCALES:
        if scale in measurements:
            lines += scale_section(measurements[scale])
    return "\n".join(lines).rstrip() + "\n"


def write_page(path: Path, measured: dict[str, Any], command: str) -> None:
    """Keep ``measured`` beside the other scales' in ``path`` with ``.json`` for its suffix; write the page."""
    path = Path(path)
    store = path.with_suffix(".json")
    measurements = read_json(store, "the video budget's measurements") if store.is_file() else {}
    measurements[measured["scale"]] = measured
    atomic_write_json(store, measurements)
    atomic_write_text(path, budget_page(measurements, command))


def main(
    run: Path,
    scale: str = "demo",
    workers: int = 2,
    pairs: int = 2,
    profile_repeats: int = 2,
    write: Path | None = None,
) -> int:
    """Time the demo's Stage 3 evaluation at ``scale`` with and without its videos on ``run`` (a trained run) and
    print the measurement as JSON; ``--write PATH`` also writes the generated page."""
    import torch

    torch.set_num_threads(1)
    try:
        measured = measure(Path(run), scale, workers, pairs, profile_repeats)
    except ValueError as err:
        print(f"dashboards.video_bench: {err}", file=sys.stderr)
        return 2
    print(json.dumps(measured, indent=2))
    if write is not None:
        command = f"python -m dashboards.video_bench --run RUN --scale SCALE --workers {workers} --pairs {pairs}"
        write_page(Path(write), measured, command + f" --write {write}")
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(tyro.cli(main))
