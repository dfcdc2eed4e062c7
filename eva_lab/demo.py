"""``eva-lab demo``: the main job end to end on the embedded default (docs/architecture.md, "The house").

The demo is a pipeline of ordinary ``eva-lab`` commands run by name -- collect, collect the
held-out set (``RUN/heldout/``, which no model trains on and the probes measure on), encode,
train stages 1-3, evaluate Stage 2 proposals against Stage 3 refinements, train the
diagnostic decoder, run the probes, build the report -- each of which skips itself when its
output in the run directory is already valid and resumes an interrupted run of itself, so a
demo killed at any point and rerun finishes with the same checkpoints and evaluation episodes
as an uninterrupted one (training resumes bit for bit; ``tests/test_demo.py`` checks it).
A step whose package is not installed (or not built yet) is reported as skipped, not failed.
The demo writes ``demo.json`` (``RunDir.demo_summary``: each step's status and wall time, the machine and
commit, and the summaries of the run's earlier demos) and
prints the paired Stage 2 vs Stage 3 success table (``eva_lab.eval.compare``).
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from eva_lab.cli import CommandUnavailable
from eva_lab.cli import run as run_command
from eva_lab.json_file import read_json
from eva_lab.provenance import git_commit, hardware
from eva_lab.run import RunDir, atomic_write_json
from eva_lab.stats.rates import SuccessRate
from eva_lab.validate import positive_int


@dataclass(frozen=True)
class DemoScale:
    """How big each step of the demo is."""

    preset: str
    suite: str
    tasks: tuple[str, ...]
    episodes_per_task: int
    eval_episodes_per_task: int
    execute: int
    stage_steps: tuple[int, int, int]
    eval_max_steps: int | None = None
    heldout_episodes_per_task: int = 5
    """Episodes per task of the held-out set (``RUN/heldout/``) the probes measure on; no model trains on it."""
    decoder_steps: int = 600
    """Steps of the run's own decoder (``decoder_cached=False``)."""
    decoder_cached: bool = True
    """Use the decoder cached for the run's encoder: reused when it reaches its target (``decoders.cache.TARGET_SSIM``),
    else trained into the cache for ``decoder_minutes`` (or, without cache access, the run's own for that long)."""
    decoder_minutes: float = 3.0
    """Training minutes of the cached decoder in each demo until it reaches its target: the first demo's session, then
    one more, continued from its weights, per later demo (rendering its frames not counted)."""
    decoder_render_minutes: float = 4.0
    """At most this long rendering the cached decoder's training frames in one demo (the rest in the next ones)."""
    probes: tuple[tuple[str, ...], ...] = (("invariance",), ("heatmap",), ("fidelity",))
    """Each probe as ``(name, *extra command-line arguments)``."""
    eval_videos: int = 2
    """Episodes per task of the Stage 3 evaluation filmed (``eva-lab eval --videos``) for the report's Watch section."""
    seed: int = 0
    """First seed index of the training demonstrations (``collect --seed``)."""
    task_episodes: tuple[str, ...] = ()
    """Tasks whose training demonstrations number other than ``episodes_per_task``, as ``TASK=N``
    (``collect --task-episodes``); the held-out set keeps ``heldout_episodes_per_task`` of every task."""
    heldout_seed: int = 0
    """First seed index of the held-out set (``collect --held-out --seed``)."""


FULL = DemoScale(
    preset="small",
    suite="mt-easy",
    tasks=(),
    episodes_per_task=25,
    eval_episodes_per_task=20,
    execute=8,
    stage_steps=(1000, 1500, 1000),
    eval_max_steps=200,
    heldout_episodes_per_task=5,
    probes=(("invariance",), ("heatmap",), ("fidelity", "--max-frames", "256")),
)
"""About 26 min on a 2-core CPU once the decoder is cached (41 min the first time, which trains it): four
Meta-World tasks at 128 px, the ``small`` model."""

QUICK = DemoScale(
    preset="tiny",
    suite="mt-easy",
    tasks=("reach-v3", "button-press-topdown-v3"),
    episodes_per_task=2,
    eval_episodes_per_task=2,
    execute=8,
    stage_steps=(40, 40, 20),
    eval_max_steps=80,
    heldout_episodes_per_task=1,
    decoder_steps=30,
    decoder_cached=False,
    probes=(("invariance",),),
    eval_videos=1,
)
"""Smoke scale (under 5 minutes): the whole pipeline on a couple of short episodes; its tiny decoder is the run's
own (a few steps on its demonstrations), so the smoke test never reads or writes the user's decoder cache."""


@dataclass
class StepResult:
    name: str
    status: str
    seconds: float
    detail: str = ""


DECODING_PROBES = ("fidelity", "dream", "verify")
"""The probes that read the diagnostic decoder (they take ``--decoder-cache``)."""


@dataclass
class Pipeline:
    run: RunDir
    scale: DemoScale
    workers: int
    decoder_cache: Path | None = None
    """The decoder cache's root for the decoder step and the decoding probes (None: their default)."""
    results: list[StepResult] = field(default_factory=list)

    def step(self, name: str, command: str, args: list[str]) -> None:
        start = time.perf_counter()
        try:
            code = run_command(command, args)
            status = "ok" if code in (None, 0) else f"exit {code}"
            detail = ""
        except CommandUnavailable as err:
            status, detail = "skipped", str(err)
        self.results.append(StepResult(name, status, time.perf_counter() - start, detail))
        if status not in ("ok", "skipped"):
            raise SystemExit(f"demo step {name!r} failed with {status}")

    def collect_args(self, episodes_per_task: int, seed: int = 0, task_episodes: tuple[str, ...] = ()) -> list[str]:
        """``eva-lab collect`` flags: ``episodes_per_task`` episodes of each task (``task_episodes``: ``TASK=N``
        for a task with its own count) from seed index ``seed``."""
        s = self.scale
        task_args = ["--tasks", *s.tasks] if s.tasks else []
        task_args += ["--task-episodes", *task_episodes] if task_episodes else []
        return [
            "--run",
            str(self.run.root),
            "--suite",
            s.suite,
            "--episodes-per-task",
            str(episodes_per_task),
            "--workers",
            str(self.workers),
            "--seed",
            str(seed),
            *task_args,
        ]

    def decoder_args(self) -> list[str]:
        """``eva-lab decoder train`` flags: the cached decoder of the run's encoder, trained for ``decoder_minutes``
        when missing or below its target (one at its target is reused at no cost), or the run's own for
        ``decoder_steps``."""
        s, r = self.scale, str(self.run.root)
        if s.decoder_cached:
            budget = ["--minutes", str(s.decoder_minutes), "--render-minutes", str(s.decoder_render_minutes)]
            return ["train", "--run", r, *budget, "--if-missing", *self.cache_flag()]
        return ["train", "--run", r, "--own", "--train-steps", str(s.decoder_steps)]

    def note_decoder_quality(self) -> None:
        """A cached decoder still below its target after the decoder step (``decoders.cache.shortfall``: the budget
        ran out) is named, in one line, in that step's row; the next demo trains it on."""
        try:
            from decoders.cache import run_shortfall
        except ImportError:  # no decoders package: the step was skipped
            return
        below = run_shortfall(self.run.root, self.decoder_cache) if self.results[-1].status == "ok" else None
        if below is not None:
            self.results[-1].detail = below

    def cache_flag(self) -> list[str]:
        """``--decoder-cache DIR`` when the demo was given one."""
        return [] if self.decoder_cache is None else ["--decoder-cache", str(self.decoder_cache)]

    def steps(self) -> None:
        s, r = self.scale, str(self.run.root)
        self.step("collect", "collect", self.collect_args(s.episodes_per_task, s.seed, s.task_episodes))
        # The held-out set (RUN/heldout/, its own seeds) is what the probes measure on; no training step reads it.
        heldout = self.collect_args(s.heldout_episodes_per_task, s.heldout_seed)
        self.step("collect held-out", "collect", [*heldout, "--held-out"])
        self.step("encode", "encode", ["--run", r])
        for stage, steps in zip((1, 2, 3), s.stage_steps):
            self.step(
                f"train stage {stage}",
                "train",
                ["--run", r, "--stage", str(stage), "--preset", s.preset, "--train-steps", str(steps)],
            )
        eval_args = [
            "--run",
            r,
            "--episodes-per-task",
            str(s.eval_episodes_per_task),
            "--execute",
            str(s.execute),
            "--workers",
            str(self.workers),
        ]
        if s.eval_max_steps:
            eval_args += ["--max-steps", str(s.eval_max_steps)]
        self.step("decoder", "decoder", self.decoder_args())  # before the evaluations: it draws their videos
        self.note_decoder_quality()
        self.step("eval stage 2 (proposal)", "eval", [*eval_args, "--checkpoint", "stage3", "--mode", "proposal"])
        videos = ["--videos", str(s.eval_videos), *self.cache_flag()]
        self.step(
            "eval stage 3 (refined)", "eval", [*eval_args, "--checkpoint", "stage3", "--mode", "refined", *videos]
        )
        for probe, *extra in s.probes:
            flag = self.cache_flag() if probe in DECODING_PROBES else []
            self.step(f"probe {probe}", "probe", [probe, "--run", r, *extra, *flag])
        self.step("report", "report", ["--run", r])


def _summary(pipeline: Pipeline, console: Console) -> None:
    table = Table(title=f"eva-lab demo: {pipeline.run.root}")
    for col in ("step", "status", "wall time"):
        table.add_column(col)
    for res in pipeline.results:
        table.add_row(
            res.name, res.status if not res.detail else f"{res.status} ({res.detail})", f"{res.seconds:7.1f} s"
        )
    console.print(table)
    console.print(
        f"Everything is in {pipeline.run.root}/: "
        "config.json, demos.h5, heldout/, features/, checkpoints/, eval/, probes/, report/"
    )


def demo(
    run: Path = Path("runs/demo"),
    quick: bool = False,
    workers: int | None = None,
    decoder_cache: Path | None = None,
    suite: str = "",
) -> int:
    """Collect demos and a held-out set, encode, train stages 1-3, evaluate Stage 2 vs Stage 3, and report.

    Args:
        run: the run directory; every step reads and writes only this folder (and the decoder cache).
        quick: a smoke-sized pipeline (tiny model, two tasks, a few episodes; < 5 minutes).
        workers: worker processes for collection and evaluation (default: 2, or 1 on a one-core machine).
        decoder_cache: root of the decoder cache (overrides $EVA_LAB_DECODER_CACHE; default
            ~/.cache/eva-lab/decoders): the full demo reuses the decoder cached there, or trains it there first.
        suite: libero-object runs the pipeline on LIBERO-Object (`make setup-libero`) at the scale of
            eva_lab/demo_libero.py: tasks 0-2, 10 demonstrations and 10 evaluation episodes per task, the small
            model, estimated at 40-60 min on a 2-core Intel Xeon (--quick: task 0, 2 demonstrations, the tiny model).
    """
    scale, config = QUICK if quick else FULL, None
    if suite:
        from eva_lab.demo_libero import libero_config, libero_scale

        scale = DemoScale(**libero_scale(suite, quick))
        config = libero_config(scale.preset)
    workers = min(2, os.cpu_count() or 1) if workers is None else positive_int("workers", workers)
    rundir = RunDir(run)
    rundir.ensure_config(scale.preset, config)  # a damaged config.json is named before any step runs
    console = Console()
    pipeline = Pipeline(rundir, scale, workers, decoder_cache)
    started, start = datetime.now(timezone.utc).isoformat(timespec="seconds"), time.perf_counter()
    try:
        pipeline.steps()
    finally:
        _summary(pipeline, console)
        _write_summary(pipeline, started, time.perf_counter() - start, console)
    _success_table(rundir, console)
    return 0


def _write_summary(pipeline: Pipeline, started: str, total_seconds: float, console: Console) -> None:
    """``demo.json``: the scale, when and where it ran (machine, commit), each step's status and wall time, the
    total, and under ``earlier`` the summaries of the run's earlier demos, oldest first, so a rerun whose steps
    all skip keeps the times of the demo that did the work."""
    path = pipeline.run.demo_summary
    summary = {
        "scale": dataclasses.asdict(pipeline.scale),
        "started": started,
        "machine": hardware(),
        "commit": git_commit(),
        "total_seconds": total_seconds,
        "steps": [dataclasses.asdict(result) for result in pipeline.results],
        "earlier": _earlier_summaries(path, console),
    }
    atomic_write_json(path, summary)


def _earlier_summaries(path: Path, console: Console) -> list[dict[str, Any]]:
    """The summaries a new ``demo.json`` keeps: the file's own earlier ones, then itself. A damaged file is kept
    beside as ``demo.json.damaged`` instead of being read, and ``console`` says so."""
    if not path.is_file():
        return []
    try:
        previous = read_json(path, "demo summary (demo.json)")
    except ValueError:
        kept = path.with_name(path.name + ".damaged")
        os.replace(path, kept)
        console.print(f"demo: {path} could not be read (its earlier demos' times are lost); kept it as {kept}")
        return []
    if not isinstance(previous, dict):
        return []
    earlier = previous.pop("earlier", [])
    return [*(earlier if isinstance(earlier, list) else []), previous]


def _rate_cell(rate: SuccessRate) -> str:
    return f"{100 * rate.rate:.0f}% [{100 * rate.low:.0f}, {100 * rate.high:.0f}]"


def _largest_pair(rundir: RunDir) -> tuple[Path, Path] | None:
    """(proposal, refined) results of ``stage3`` with the same settings but the mode, the most episodes first."""
    from eva_lab.eval.results import stored_results

    results = stored_results(rundir)
    pairs = [
        (len(r["episodes"]), proposal_path, refined_path)
        for refined_path, r in results
        if r["settings"]["checkpoint"] == "stage3" and r["settings"]["mode"] == "refined"
        for proposal_path, p in results
        if p["settings"]["mode"] == "proposal" and {**p["settings"], "mode": "refined"} == r["settings"]
    ]
    return max(pairs)[1:] if pairs else None


def _success_table(rundir: RunDir, console: Console) -> None:
    """Stage 2 (proposal) vs Stage 3 (refined) on the same seeded starts, with intervals."""
    from eva_lab.eval.compare import compare

    pair = _largest_pair(rundir)
    if pair is None:
        return
    comparison = compare(*pair)
    table = Table(title="closed-loop success: Stage 2 proposal vs Stage 3 refined (paired, 95% Wilson)")
    for col in ("task", "n", "Stage 2", "Stage 3", "B-A [95% CI]", "McNemar p"):
        table.add_column(col)
    for task, row in [*comparison.per_task.items(), ("overall", comparison.overall)]:
        diff = f"{100 * row.difference:+.0f} [{100 * row.low:+.0f}, {100 * row.high:+.0f}]"
        table.add_row(task, str(row.n), _rate_cell(row.a), _rate_cell(row.b), diff, f"{row.mcnemar_p:.3f}")
    console.print(table)
