"""What does c_t know? Linear probes from each representation to simulator truth.

The paper (omega-eva.tex, Sec. 3.2 "World model" and Sec. 4.3's heatmaps) argues that predicting
the future makes the current state c_t "dynamics-aware". The simulator knows, for every stored
frame, where the hand, the gripper's claws, the task objects and the goal are, and where the hand
will be H steps later; this probe asks how much of that a linear read-out recovers from

* ``raw`` -- the frozen encoder's patch features I_t (the run's feature cache),
* ``stage1`` / ``stage2`` -- c_t = ``world_model.encode_current(I_t).c_t`` of the Stage 1 and the
  Stage 2 (co-trained) checkpoints,
* ``random`` -- the floor: i.i.d. standard Gaussian features of the same width k, drawn per frame
  from a seeded generator, independent of the frame. A fixed random projection of the features
  would keep their information (Johnson-Lindenstrauss) and so be no floor; features that carry
  nothing score R^2 ~ 0 (slightly below: the held-out mean is not the training mean).

Pooling (the same for every representation). The N x d tokens of a frame (both views) are
flattened, standardised per element on the training frames and reduced to their first k principal
components (a seeded randomised SVD of the training frames). Positions live in *which* patch
responds, so mean pooling over tokens would discard the spatial layout a linear read-out of a
position needs; the same k for every representation gives every probe the same number of inputs
(the comparison is not one of capacity), and keeps the closed-form ridge and its cross-validation
cheap. The PCA sees no target, so fitting it once on all training frames leaks nothing into the CV.

Targets (:func:`simulator_targets`). Each demonstration's environment is reset to its seed (Meta-
World's goal is set there) and every stored MuJoCo state is restored without rendering
(``Env._restore_state``); Meta-World's 39-d goal-observable ``policy_observation``
(``_get_curr_obs_combined_no_goal`` + previous frame + goal) then holds the hand at [0:3], the
claw distance / 0.1 m (clipped to [0, 1]) at [3], object 1 at [4:7], object 2 at [11:14] and the
goal at [36:39]. Positions are reported in cm; the gripper opening as the claw distance in cm
(obs[3] x 10 cm, so 0 to 10 cm). An object slot that is all zeros over a task's frames (in either split)
is skipped for that task's frames (a quantity no task has is not measured). The end-effector
position H steps later is the hand at the demonstration's state t + H, for frames with t + H < T.

Fit. Ridge regression in closed form (one eigendecomposition of X^T X per fit gives every alpha) on inputs and targets
standardised on the fitting frames; alpha from ``alphas`` by K-fold cross-validation over the
training demonstrations (folds split by episode, seeded), minimising the squared error summed
over the quantity's coordinates; refitted on all training frames and scored on the evaluation
demonstrations (:func:`probes.common.evaluation_episodes`: the held-out set when present).

Scores. R^2 = 1 - SSE / SST pooled over the quantity's coordinates (SST about the held-out mean),
R^2 within task (SST about each task's own held-out mean: the tasks occupy different regions of
the table, so this is what a representation knows beyond which task it shows), and RMSE =
sqrt(mean over frames of the squared Euclidean error), in the quantity's unit; 95%
percentile bootstrap over held-out episodes (the frames of resampled episodes pooled), the same
resamples for every representation, so the differences of R^2 between representations are paired.

The probe runs in layers: frames, targets and representations (:mod:`probes.linear_frames`), the
ridge fit and its scores (:mod:`probes.ridge`), the measurement (:mod:`probes.linear_measure`)
and the table, reading and figure (:mod:`probes.linear_table`); :func:`run_probe` runs and writes
it and :func:`command` is ``eva-lab probe linear``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from eva_lab.run import RunDir
from probes.common import save_figure, write_result
from probes.linear_measure import LinearResult, linear_measurement
from probes.linear_table import draw_linear, linear_table
from probes.ridge import DEFAULT_ALPHAS


def run_probe(
    run_dir: str | Path,
    stage1: str = "stage1",
    stage2: str = "stage2",
    folds: int = 5,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    components: int = 256,
    seed: int = 0,
    max_train_frames: int | None = None,
    progress: bool = True,
) -> tuple[LinearResult, Path]:
    """:func:`linear_measurement`, then ``probes/linear.png`` (:func:`draw_linear`) and ``probes/linear.json``."""
    result, predictions = linear_measurement(
        run_dir, stage1, stage2, folds, alphas, components, seed, max_train_frames, progress
    )
    run = RunDir(run_dir)
    save_figure(draw_linear(result.to_dict(), predictions), run.probe_figure("linear"))
    return result, write_result(run, "linear", result)


def command(
    run: Path,
    stage1: str = "stage1",
    stage2: str = "stage2",
    folds: int = 5,
    components: int = 256,
    max_train_frames: int | None = None,
    seed: int = 0,
) -> int:
    """Linear probes: what raw features, Stage 1 and Stage 2 c_t (and a random floor) know of the simulator.

    Ridge regression (alpha by K-fold CV over training demonstrations) from k principal components
    of each representation to the end-effector, gripper opening, objects, goal and the end-effector
    H steps later, scored on the held-out demonstrations (R^2 and RMSE in cm, bootstrap intervals
    over episodes). Writes probes/linear.json and probes/linear.png.

    Args:
        run: The run directory (runs/NAME).
        stage1: Checkpoint of the Stage 1 world model.
        stage2: Checkpoint of the Stage 2 co-trained world model.
        folds: Cross-validation folds over training demonstrations (>= 2).
        components: Principal components k kept of every representation (>= 1).
        max_train_frames: Fit on at most this many training frames, evenly spaced (default: all).
        seed: Seed of the folds, the PCA, the random floor and the bootstrap (>= 0).
    """
    from rich.console import Console

    result, path = run_probe(
        run,
        stage1=stage1,
        stage2=stage2,
        folds=folds,
        components=components,
        seed=seed,
        max_train_frames=max_train_frames,
    )
    console = Console()
    console.print(linear_table(result))
    console.print(f"probe linear: wrote {path} and {path.with_name(result.figure)}")
    return 0
