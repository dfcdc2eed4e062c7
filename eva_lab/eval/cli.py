"""``eva-lab eval``: the command over the evaluation library (docs/architecture.md, "Commands and entry points").

:func:`evaluate` takes an :class:`~eva_lab.eval.evaluate.EvalRequest`, whose fields are its flags
(:func:`eva_lab.vocabulary.settings_command`: each default written once, in the request), runs
:func:`~eva_lab.eval.evaluate.plan_evaluation` and :func:`~eva_lab.eval.evaluate.execute_plan`
(which write ``runs/NAME/eval/<result_name>.json``, skip an up-to-date result and resume an
interrupted one) and prints what happened and the success table. Code that needs an evaluation
calls the library, never this command.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from rich.console import Console
from rich.table import Table

from eva_lab.eval.evaluate import EvalPlan, EvalRequest, execute_plan, plan_evaluation
from eva_lab.futures import Future
from eva_lab.vocabulary import settings_command


def success_table(result: dict[str, Any]) -> Table:
    """Per-task and overall success, n, 95% interval, mean steps and median decision time of a result."""
    settings = result["settings"]
    title = (
        f"{result['run']}: {settings['checkpoint']} {settings['mode']} S={settings['steps']} K={settings['execute']}"
    )
    if settings.get("perturbation"):
        title += f" under {settings['perturbation']}"
    if settings.get("future"):
        title += f", refiner reads the {settings['future']} future"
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


def _announce(plan: EvalPlan, console: Console) -> None:
    """Say before any rollout that the result is up to date, or how much of it an interrupted call left."""
    if plan.unusable_partial is not None:
        console.print(
            f"eval: cannot resume from {plan.partial} ({plan.unusable_partial}); "
            f"moving it to {plan.set_aside} and starting the evaluation over"
        )
    if plan.stale:
        from eva_lab.train.load import train_command

        console.print(
            f"eval: warning: {plan.name} is stale ({plan.stale}); the result is of that checkpoint as it is -- "
            f"{train_command(plan.run.root, plan.name)} retrains it on its current inputs"
        )
    if plan.replaces is not None:
        console.print(f"eval: replacing {plan.path} ({plan.replaces}); the old file is kept as {plan.replaced_as}")
    if plan.existing is not None:
        console.print(f"[dim]eval: {plan.path} is up to date (same settings and checkpoint); skipped[/dim]")
    elif plan.finished:
        console.print(
            f"eval: resuming {plan.path.name} with {plan.resumed_episodes} of {len(plan.episodes)} "
            "episodes already done"
        )


@settings_command(
    EvalRequest,
    renamed={"steps": "euler_steps", "perturbation": "perturb"},
    typed={"mode": Literal["proposal", "refined"], "split": Literal["test", "validation"], "future": Future},
)
def evaluate(run: Path, request: EvalRequest) -> int:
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
        episodes_per_task: Seeded starts per task (1 .. 1000000, the starts of a split); other than 20, the
            result's file name ends in _eN.
        execute: K, actions executed from each chunk before re-planning (1 <= K <= H, the checkpoint's horizon).
        euler_steps: S, Euler steps of the proposal (0 .. 1000); default: the checkpoint's own.
        rounds: Imagine-refine rounds per decision (refined mode; 1 .. 100).
        suite: Named Meta-World suite (mt10, mt-easy, mt50); default: the tasks of the run's demos.
        tasks: Explicit task names (instead of a suite); a task named twice is evaluated once. A set
            other than the run's own tasks adds _tasks-KEY to the file name.
        workers: Parallel rollout processes, each with its own environment and model (1 .. the number of
            episodes).
        max_steps: Time limit per episode (1 .. 100000); default: the environment's.
        device: Torch device of the model and encoders (cpu, cuda, ...; one this machine has).
        imagine_with: Another checkpoint (e.g. stage1) whose world model imagines the proposal
            under this checkpoint's refiner (the world-model-source diagnostic, paper App. A).
        split: test (the reported starts) or validation (other held-out starts, for choosing
            training lengths and settings without looking at the test starts).
        perturb: CATEGORY[:LEVEL][@SEED] (camera, robot, language, light, background, noise, layout;
            level 1-3, default 1; SEED another draw, default 0): evaluate on perturbed environments
            from the same starts with the same flow noise, paired with the clean evaluation; the
            result's file name ends in _p-CATEGORYLEVEL.
        future: The future the refiner reads (refined mode, one round): imagined (the world model's
            imagination of the proposal, the paper), oracle (the proposal's true consequence from a
            branch of the simulator), current (the current features), mean (the training set's mean
            future) or shuffled (another decision's imagination). Same proposals and flow noise, so
            the result pairs with the imagined one; its file name ends in _f-FUTURE.
        overwrite: Replace a stored result of other settings under the same file name (one written
            before file names carried every setting); the old file is kept as NAME.replaced-TIME.
            Without it such a file is refused; a result of an earlier save of the checkpoint is
            always replaced (and kept the same way), an up-to-date one always reused.
        videos: Film the first VIDEOS episodes of every task as mp4 (0 .. episodes_per_task) into
            RUN/eval/videos/<result name>/: camera views, the patch-norm map, the decoded imagined
            future beside the real frame H steps later, and a text strip. Videos never change a result
            or its file name; asked for an up-to-date result, its episodes are played again to film them.
        video_size: Side in pixels of each video panel (16 .. 1024); default: the rendered resolution.
        video_every: Steps per video frame, dividing K and H (1: every step); default: every other step where
            2 divides both, else every step. Fewer rendered steps film faster; videos play at 20 frames a second.
        decoder_cache: Root of the decoder cache whose decoder draws the videos' imagined futures (overrides
            $EVA_LAB_DECODER_CACHE; default ~/.cache/eva-lab/decoders); a run's own decoder comes first.
    """
    plan = plan_evaluation(run, request)
    console = Console()
    _announce(plan, console)
    result = execute_plan(plan)
    console.print(success_table(result.data))
    if not result.reused:
        console.print(f"eval: wrote {result.path}")
    if result.videos is not None:
        console.print(f"eval: episode videos in {result.videos.parent} (listed in {result.videos.name})")
    return 0
