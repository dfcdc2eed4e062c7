"""``eva-lab probe NAME --run R``: the diagnostics of paper Sec. 4.3 and App. A as commands.

``COMMANDS`` is the entry point of the ``probe`` command group (``pyproject.toml``); each
function's signature is its flags, and each stands behind its front door (:mod:`probes.front_door`:
``--overwrite``, a stored result of the same request reused). A probe whose command lives in its own
module is named by ``"module:function"``, which the dispatcher imports only when that command runs. Each command is a
thin wrapper (docs/architecture.md, "Commands and entry points"): the probe module's ``run_probe``
measures, writes its result (``runs/NAME/probes/<probe>.json``, or the file its request chose) and its figure
and returns its typed result without printing;
the command prints that result as a table and returns the exit status. The probe modules are
imported only when their command runs.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import tyro
from rich.console import Console
from rich.table import Table

from eva_lab.envs.perturb import CATEGORIES
from eva_lab.futures import FUTURES, Future
from eva_lab.run import RunDir
from probes.front_door import front_door
from probes.verify import PARTS as VERIFY_PARTS

if TYPE_CHECKING:
    from probes.fidelity import FidelityResult
    from probes.heatmap import HeatmapResult
    from probes.invariance import InvarianceResult
    from probes.robustness import RobustnessResult

TableName = Literal["branches", "steps", "wm_source", "representation"]


def invariance_table(result: InvarianceResult) -> Table:
    """Expert vs each other action input, per checkpoint."""
    table = Table(title=f"action invariance of c_t ({result.frames['frames']} frames)")
    for column in ("checkpoint", "comparison", "mean |diff|", "max |diff|", "cosine (mean / min)", "frames differing"):
        table.add_column(column, justify="left" if column in ("checkpoint", "comparison") else "right")
    for checkpoint in result.checkpoints:
        for c in checkpoint.comparisons:
            table.add_row(
                checkpoint.checkpoint,
                f"expert vs {c.comparison}",
                f"{c.mean_abs_diff:.3g}",
                f"{c.max_abs_diff:.3g}",
                f"{c.cosine_mean:.6f} / {c.cosine_min:.6f}",
                str(c.differing_frames),
            )
    return table


def invariance(
    run: Path,
    checkpoints: tuple[str, ...] = ("stage1", "stage2"),
    assert_: Annotated[bool, tyro.conf.arg(name="assert")] = False,
    seed: int = 0,
) -> int:
    """Action invariance of c_t: expert vs dummy, random and shuffled chunks (paper Table "Action-invariance").

    Runs the joint world-model pass on the run's evaluation frames and writes probes/invariance.json.
    Exit status: 0 invariant (or measured, without --assert), 1 a difference found under --assert,
    2 bad input -- including, under --assert, a named checkpoint that is missing (nothing is
    measured then: an assertion about a checkpoint that is not there cannot pass).

    Args:
        run: The run directory (runs/NAME).
        checkpoints: Checkpoints whose world model is measured.
        assert_: Exit with status 1, naming the first offending frame, if any difference is non-zero;
            refuse (status 2) if any named checkpoint is missing.
        seed: Seed of the random chunks and the shuffle (>= 0).
    """
    from probes.invariance import run_probe

    console = Console()
    console.print(
        f"probe invariance: loading {', '.join(checkpoints)} and the evaluation frames of {run}", highlight=False
    )
    result, path = run_probe(run, checkpoints=checkpoints, seed=seed, require_all=assert_, progress=True)
    console.print(invariance_table(result))
    missing = result.missing_checkpoints
    console.print(
        f"probe invariance: wrote {path}" + (f" (missing checkpoints: {', '.join(missing)})" if missing else "")
    )
    offender = result.first_offender
    if assert_ and offender is not None:
        name, frame = offender
        print(
            f"invariance violated: c_t of {name} depends on the action input at demo {frame.demo_key}, t={frame.t} "
            f"(expert vs {frame.comparison}: max |diff| = {frame.max_abs_diff:.3g})",
            file=sys.stderr,
        )
        return 1
    return 0


def heatmap_table(result: HeatmapResult) -> Table:
    """Activation mass against area on robot and objects, per representation."""
    table = Table(title=f"activation mass on robot + objects ({result.settings['images']} images)")
    columns = (
        "representation",
        "mass",
        "area (chance)",
        "robot mass / area",
        "objects mass / area",
        "top-10% precision",
    )
    for column in columns:
        table.add_column(column, justify="left" if column == "representation" else "right")
    for rep in result.representations:
        o = rep.overall
        table.add_row(
            rep.label,
            f"{o['interaction_mass']:.1%}",
            f"{o['interaction_area']:.1%}",
            f"{o['robot_mass']:.1%} / {o['robot_area']:.1%}",
            f"{o['objects_mass']:.1%} / {o['objects_area']:.1%}",
            f"{o['interaction_top10_precision']:.1%}",
        )
    return table


def heatmap(run: Path, frames: int = 24, figure_frames: int = 2, stage1: str = "stage1", stage2: str = "stage2") -> int:
    """Patch-norm heatmaps of raw features, Stage 1 and Stage 2 c_t, and their activation mass on robot and objects.

    Writes probes/heatmap.json and probes/heatmap.png (the paper's Figure 3 layout).

    Args:
        run: The run directory (runs/NAME).
        frames: Evaluation frames measured (evenly spaced), each re-rendered with segmentation
            (1 .. the run's evaluation frames).
        figure_frames: Frames drawn in the figure, one row per view (>= 1; with fewer FRAMES, all are drawn).
        stage1: Checkpoint of the Stage 1 world model.
        stage2: Checkpoint of the Stage 2 co-trained world model.
    """
    from probes.heatmap import run_probe

    result, path = run_probe(run, frames=frames, figure_frames=figure_frames, stage1=stage1, stage2=stage2)
    console = Console()
    console.print(heatmap_table(result))
    console.print(f"probe heatmap: wrote {path} and {RunDir(run).probe_figure('heatmap')}")
    return 0


def fidelity_table(result: FidelityResult) -> Table:
    """SSIM, FD, KID and latent distances of every condition against the raw future."""
    fd = result.metrics["fd_label"]
    table = Table(title=f"latent future fidelity vs raw o_t+{result.horizon} ({result.frames['frames']} frames)")
    for column in ("condition", "SSIM", fd, "KID", "latent cosine", "latent L1"):
        table.add_column(column, justify="left" if column == "condition" else "right")
    for c in result.conditions:
        table.add_row(
            c.label,
            f"{c.ssim:.4f}",
            f"{c.fd:.2f}",
            f"{c.kid:.3g}",
            "-" if c.latent_cosine is None else f"{c.latent_cosine:.4f}",
            "-" if c.latent_l1 is None else f"{c.latent_l1:.4f}",
        )
    return table


def horizon_table(result: FidelityResult) -> Table:
    """Latent L1 by prefix length n: GT-action imagination against copying the current frame."""
    table = Table(title=f"latent L1 by horizon ({result.by_horizon.frames})")
    for column in ("n", "GT-action", "copy-current", "mean future", "GT - copy [95%]"):
        table.add_column(column, justify="right")
    for row in result.by_horizon.rows:
        d = row.gt_minus_copy["latent_l1"]
        table.add_row(
            str(row.n),
            *(f"{row.latent_l1[c]:.4f}" for c in ("gt_action", "copy_current", "mean_future")),
            f"{d['mean']:+.4f} [{d['low']:+.4f}, {d['high']:+.4f}]",
        )
    return table


def fidelity(
    run: Path,
    checkpoint: str = "stage3",
    max_frames: int | None = 512,
    examples: int = 2,
    seed: int = 0,
    decoder_cache: Path | None = None,
) -> int:
    """Latent future fidelity of imagined futures vs o_t+H, with copy-current and mean-future references.

    Six rows (decoder ceiling, copy-current, the training set's mean future, GT-action, Stage 2
    proposal and Stage 3 refined imaginations) and the latent error by horizon n against copying.

    Writes probes/fidelity.json and probes/fidelity.png (the paper's Figure 4 layout). Needs the
    diagnostic decoder (`eva-lab decoder train --run R`).

    Args:
        run: The run directory (runs/NAME).
        checkpoint: The Stage 3 checkpoint whose proposals, refinements and imagination WM are measured.
        max_frames: At most this many (o_t, o_t+H) pairs, evenly spaced (>= 1; None: all).
        examples: Frames drawn in the decoded-future figure (1 .. the pairs measured).
        seed: Seed of the proposals' initial noise and of the bootstrap (>= 0).
        decoder_cache: Root of the decoder cache (overrides $EVA_LAB_DECODER_CACHE; default
            ~/.cache/eva-lab/decoders); a run's own decoder comes first.
    """
    from probes.fidelity import run_probe

    result, path = run_probe(
        run, checkpoint=checkpoint, max_frames=max_frames, examples=examples, seed=seed, decoder_cache=decoder_cache
    )
    console = Console()
    console.print(fidelity_table(result))
    console.print(horizon_table(result))
    change = result.stage2_to_stage3["ssim"]
    console.print(
        f"Stage 2 -> Stage 3 SSIM change {change['mean']:+.4f} "
        f"(95% CI {change['low']:+.4f} .. {change['high']:+.4f}, n={change['n']})"
    )
    console.print(f"probe fidelity: wrote {path} and {RunDir(run).probe_figure('fidelity')}")
    return 0


def ablate(
    run: Path,
    tables: tuple[TableName, ...] = ("branches", "steps", "wm_source", "representation"),
    episodes_per_task: int = 20,
    train_steps: int | None = None,
    execute: int = 8,
    max_steps: int | None = None,
    workers: int = 1,
    device: str = "cpu",
    timing_repeats: int = 30,
) -> int:
    """Train (or reuse) and evaluate the ablation variants and write the paper's ablation tables.

    Resumable: trained checkpoints and each cell's eval JSON are reused. Writes probes/ablate.json.

    Args:
        run: The run directory (runs/NAME).
        tables: Which tables to build.
        episodes_per_task: Seeded evaluation starts per task for every cell (>= 1).
        train_steps: Training steps per variant (>= 1; default: as many as the main checkpoint of its stage).
        execute: K, actions executed per decision (1 <= K <= H, the run's horizon).
        max_steps: Episode time limit (>= 1; default: the environment's).
        workers: Parallel rollout processes per evaluation (1 .. the episodes of a cell).
        device: Torch device of the evaluations (one this machine has).
        timing_repeats: Decisions timed per cell of the steps table, after 5 warm-up decisions (>= 1).
    """
    from probes.ablate import EvalSettings, run_probe

    settings = EvalSettings(
        episodes_per_task=episodes_per_task, execute=execute, max_steps=max_steps, workers=workers, device=device
    )
    result, path = run_probe(run, tables=tables, settings=settings, steps=train_steps, timing_repeats=timing_repeats)
    console = Console()
    for name in tables:
        spec = result.tables[name]
        table = Table(title=spec["title"])
        for column in ("variant", "checkpoint", "mode", "S", "success", "n", "95% CI", "vs reference"):
            table.add_column(column, justify="left" if column in ("variant", "checkpoint", "mode") else "right")
        for row in spec["rows"]:
            rate = row["success"]["overall"]
            paired = row.get("vs_reference", {}).get("overall")
            versus = "reference" if paired is None else f"{paired['difference']:+.1%} (p={paired['mcnemar_p']:.2f})"
            table.add_row(
                row["label"],
                row["checkpoint"],
                row["mode"],
                str(row["steps"]),
                f"{rate['rate']:.1%}",
                str(rate["n"]),
                f"{rate['low']:.1%} - {rate['high']:.1%}",
                versus,
            )
        console.print(table)
    console.print(f"probe ablate: wrote {path}")
    return 0


def _points(paired: dict) -> str:
    """``+12.5 [-10.0, +35.0] p=0.63``: a paired difference in points, its paired interval and exact McNemar p."""
    o = paired["overall"]
    return f"{100 * o['difference']:+.1f} [{100 * o['low']:+.1f}, {100 * o['high']:+.1f}] p={o['mcnemar_p']:.2g}"


def _rate(success: dict) -> str:
    o = success["overall"]
    return f"{o['rate']:.0%} [{o['low']:.0%}, {o['high']:.0%}]"


def robustness_table(result: RobustnessResult) -> Table:
    """Per condition: both stages' success, each stage's change against clean, and Stage 3 - Stage 2 (paired)."""
    s = result.settings
    table = Table(
        title=f"robustness at level {s['level']}: {s['episodes_per_task']} starts x {len(s['tasks'])} task(s), "
        f"K={s['execute']}, T={s['max_steps']} (points, paired 95% CI)"
    )
    for column in ("condition", "n", "Stage 2", "Stage 3", "Stage 2 vs clean", "Stage 3 vs clean", "Stage 3 - Stage 2"):
        table.add_column(column, justify="left" if column == "condition" else "right")
    for row in [result.clean, *result.perturbed]:
        change = [_points(row.change[stage]) if row.change else "-" for stage in ("stage2", "stage3")]
        n = str(row.stage3["overall"]["n"])
        table.add_row(row.label, n, _rate(row.stage2), _rate(row.stage3), *change, _points(row.difference))
    return table


def robustness(
    run: Path,
    level: int = 1,
    categories: tuple[str, ...] = CATEGORIES,
    episodes_per_task: int | None = None,
    execute: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    device: str = "cpu",
) -> int:
    """Stage 2 vs Stage 3 under each perturbation category, paired with the clean evaluation (robustness table).

    Evaluates checkpoint stage3 in proposal (Stage 2) and refined (Stage 3) mode on the clean
    environments and under CATEGORY:LEVEL for each category, all from the same seeded starts with
    the same flow noise; each cell is an `eva-lab eval` result in RUN/eval/ (reused when up to date,
    resumed when interrupted). Writes probes/robustness.json.

    Args:
        run: The run directory (runs/NAME).
        level: Perturbation level of every category (1 mild, 2 moderate, 3 strong).
        categories: Perturbation categories (camera, robot, language, light, background, noise, layout).
        episodes_per_task: Seeded starts per task (>= 1); default: the run's clean evaluation's, else 20.
        execute: K, actions executed per decision (1 <= K <= H); default: the clean evaluation's, else 8.
        max_steps: Episode time limit (>= 1); default: the clean evaluation's, else 200 (the demo's).
        workers: Parallel rollout processes per cell (1 .. a cell's episodes); default: up to 2, one per CPU.
        device: Torch device of the evaluations (one this machine has).
    """
    from probes.robustness import RobustnessSettings, run_probe

    settings = RobustnessSettings(
        level=level,
        categories=categories,
        episodes_per_task=episodes_per_task,
        execute=execute,
        max_steps=max_steps,
        workers=workers,
        device=device,
    )
    result, path = run_probe(run, settings)
    console = Console()
    console.print(robustness_table(result))
    cells = result.cells
    console.print(
        f"probe robustness: scale {result.settings['chosen']}; {cells['evaluated']} of {cells['total']} cells "
        f"evaluated, {cells['reused']} reused; wrote {path}"
    )
    return 0


def drift(
    run: Path,
    categories: tuple[str, ...] = CATEGORIES,
    level: int = 1,
    frames: int = 24,
    stage1: str = "stage1",
    stage2: str = "stage2",
    seed: int = 0,
) -> int:
    """Representation drift: the same simulator state rendered clean and perturbed, per category.

    The cosine and L1 change of the raw features, Stage 1 and Stage 2 c_t, the change in
    imagination error and in the heatmap localisation. Writes probes/drift.json and probes/drift.png.

    Args:
        run: The run directory (runs/NAME).
        categories: Perturbation categories (camera, robot, language, light, background, noise, layout).
        level: Perturbation level of every category (1 mild, 2 moderate, 3 strong).
        frames: Evaluation frames (or fresh starts, for robot and layout) measured per category (>= 1).
        stage1: Checkpoint of the Stage 1 world model.
        stage2: Checkpoint of the Stage 2 co-trained world model.
        seed: Seed of the perturbations' draw and of the bootstrap (>= 0).
    """
    from probes.drift import run_probe
    from probes.drift_table import drift_table

    result, path = run_probe(
        run, categories=categories, level=level, frames=frames, stage1=stage1, stage2=stage2, seed=seed
    )
    console = Console()
    console.print(drift_table(result))
    console.print(f"probe drift: wrote {path} and {path.with_name(result.figure)}")
    return 0


def verify(
    run: Path,
    futures: tuple[Future, ...] = FUTURES,
    parts: tuple[str, ...] = VERIFY_PARTS,
    episodes_per_task: int | None = None,
    execute: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    max_frames: int | None = 400,
    points: int = 24,
    candidates: int = 8,
    attention_frames: int = 256,
    seed: int = 0,
    device: str = "cpu",
    decoder_cache: Path | None = None,
) -> int:
    """Does the refiner use what it imagines? Test-time interventions on the Verify step and what they show.

    Closed loop: stage3 evaluated with each future the refiner can read (imagined, oracle = the
    proposal's true consequence from a branch of the simulator, current, mean, shuffled) on the
    paired test starts, against its own proposal. Offline, on the held-out demonstrations: the same
    interventions with the masked L1 to the expert's chunk, the world model's consequence
    sensitivity, and the attention attribution. From closed-loop decisions with oracle queries:
    imagination against reality and the anatomy of the failed episodes. Writes probes/verify.json
    and probes/verify_*.png; each part is stored as it finishes, so an interrupted call resumes.

    Args:
        run: The run directory (runs/NAME).
        futures: Futures of the closed-loop table (imagined, oracle, current, mean, shuffled; imagined is required).
        parts: Parts to run (closed_loop, interventions, consequence, distributions, attribution).
        episodes_per_task: Seeded test starts per task (>= 1); default: the run's clean evaluation's.
        execute: K, actions executed per decision (1 <= K <= H); default: the clean evaluation's.
        max_steps: Episode time limit (>= 1); default: the clean evaluation's.
        workers: Rollout processes per closed-loop cell; default: up to 2, one per CPU.
        max_frames: Held-out frames of the offline interventions (>= 1), evenly spaced.
        points: States of the consequence-sensitivity part (>= 1).
        candidates: Candidate chunks per state (>= 4).
        attention_frames: Held-out frames of the attention attribution (>= 1).
        seed: Seed of the frame choices, the proposals' noise offline and the bootstrap (>= 0).
        device: Torch device (one this machine has).
        decoder_cache: Root of the decoder cache (overrides $EVA_LAB_DECODER_CACHE; default
            ~/.cache/eva-lab/decoders); a run's own decoder comes first (draws the worst decisions).
    """
    from probes.verify import VerifySettings, run_probe
    from probes.verify_table import closed_loop_rows

    settings = VerifySettings(
        futures=futures,
        parts=parts,
        episodes_per_task=episodes_per_task,
        execute=execute,
        max_steps=max_steps,
        workers=workers,
        max_frames=max_frames,
        points=points,
        candidates=candidates,
        attention_frames=attention_frames,
        seed=seed,
        device=device,
        decoder_cache=decoder_cache,
    )
    result, path = run_probe(run, settings)
    console = Console()
    if "closed_loop" in result.parts:
        headers, rows = closed_loop_rows(result.parts["closed_loop"])
        table = Table(title="probe verify: closed loop (paired test starts)")
        for header in headers:
            table.add_column(header)
        for row in rows:
            table.add_row(*row)
        console.print(table)
    timings = ", ".join(f"{part} {seconds:.0f} s" for part, seconds in result.wall_s.items())
    console.print(f"probe verify: {timings}; wrote {path} and {len(result.figures)} figure(s)")
    return 0


COMMANDS = {
    "invariance": front_door("invariance", invariance),
    "heatmap": front_door("heatmap", heatmap),
    "fidelity": front_door("fidelity", fidelity),
    "ablate": front_door("ablate", ablate),
    "robustness": front_door("robustness", robustness),
    "drift": front_door("drift", drift),
    "verify": front_door("verify", verify),
    "dream": front_door("dream", "probes.dream:command"),
    "linear": front_door("linear", "probes.linear:command"),
    "exposure": front_door("exposure", "probes.exposure:command"),
    "onpolicy": front_door("onpolicy", "probes.onpolicy:command"),
    "gradients": front_door("gradients", "probes.gradients:command"),
    "sanity": front_door("sanity", "probes.sanity:command"),
    "patching": front_door("patching", "probes.patching:command"),
    "steering": front_door("steering", "probes.steering:command"),
}
"""The ``probe`` group: every command behind its front door (:mod:`probes.front_door`). A command that lives in
its probe's own module is named ``"module:function"`` and imported only when it runs."""
