"""The exposure gap: proposal and refiner on demonstration frames vs the states the policy visits.

Stage 3 learns the refiner R(c_t, I_f_hat, a^0) (paper Sec. 3.5) from Stage 2 proposals sampled on
demonstration frames. In closed loop (paper Sec. 3.6, Algorithm 2) the policy reaches states no
demonstration contains. Meta-World's scripted expert can label any simulator state, so the same
quantities are measured on both sources:

* ``demonstration`` -- held-out demonstration frames (:func:`probes.common.evaluation_episodes`,
  evenly subsampled to ``frames``), decided in batch from seeded flow noise with the imagination
  (:func:`probes.interventions.decide_frames`); the target is Stage 3's own (the demonstration's
  next H actions, masked where the episode ends, :func:`probes.interventions.expert_targets`);
* ``visited`` -- the decisions of closed-loop rollouts of the checkpoint in refined mode on the test
  starts, at the scale of the run's stored default evaluation (``probes.anatomy_trace._request``), evenly
  subsampled to ``visited``; the target is the scripted expert's chunk from the decision's state,
  stepped in a branch (:func:`probes.consequence.expert_chunk`), every step valid.

Per state: the proposal's and the refined chunk's masked L1 to the target (L_refine,
:func:`probes.interventions.masked_l1`, normalised actions), the refinement gain (proposal L1 -
refined L1), the imagination error feature_mse(I_f_hat, E(o_{t+H})) of the proposal's t+H
imagination against its true consequence (the raw proposal executed from the state in a branch,
:func:`probes.interventions.true_outcomes`), and copy-current's error feature_mse(I_c, E(o_{t+H})).
Means carry 95% percentile bootstrap intervals over episodes (an episode's states resampled
together); the gap (visited - demonstration) resamples episodes within each source independently.
The rollouts are plain evaluation episodes: labels and true futures are computed afterwards on
separate simulators, so no episode is disturbed.

Moved or still: every state is also split by whether the robot moved over the
chunk -- the end effector's displacement ||ee(o_{t+H}) - ee(o_t)||_2 from the state to the true
consequence of the proposal is at least ``moved_threshold`` metres (:data:`MOVED_THRESHOLD_M`) -- and
each source's quantities are summarised for the moved and the still states apart (``motion``), so an
imagination of motion that does not happen (the gripper stuck over the button) shows as a large
error on still states.

Which world model imagines, paired: ``imagine_with`` names another checkpoint
whose world model imagines. The states are always the checkpoint's own (its rollouts, its stored
features and flow noise), measured as above (``rows``); then every state is decided again
(:func:`redecide`) by the same checkpoint with the other world model imagining
(:func:`probes.interventions.load_refining_agent`): the same policy reading the same c_t (the
checkpoint's world model) from the same noise gives the same proposal -- checked bit for bit -- the
new world model imagines it, and the refiner refines from that imagination. Target, true future,
copy-current and displacement are the state's own, so ``paired`` holds, per task and source (moved /
still too), the other world model's summary (``after``) and the paired difference after - before
per state (``difference``), its interval resampling episodes as above. The closed-loop effect of a
swap is an evaluation (``eva-lab eval --imagine-with``), not this probe.

The states are measured once per identity and cached (:mod:`probes.exposure_cache`); the
states themselves (:mod:`probes.exposure_states`) and their summaries (:mod:`probes.exposure_stats`)
have modules of their own, and so do the tables with their readings (:mod:`probes.exposure_tables`),
which the command prints and the report's section (:mod:`reports.exposure`) shows.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from eva_lab.agent import policy_sidecar
from eva_lab.envs import eval_seed
from eva_lab.model.checkpoint import require_checkpoint
from eva_lab.run import RunDir
from eva_lab.validate import (
    finite_number,
    flag,
    non_negative_int,
    optional_positive_int,
    path_component,
    positive_int,
)
from probes.common import open_run, provenance, write_result
from probes.exposure_cache import measure_states, states_path
from probes.exposure_states import redecide
from probes.exposure_stats import MOVED_THRESHOLD_M, exposure_table, paired_table
from probes.exposure_tables import (
    exposure_reading,
    exposure_rows,
    motion_reading,
    motion_rows,
    paired_reading,
    paired_rows,
)
from probes.interventions import load_refining_agent


@dataclass(frozen=True)
class ExposureResult:
    """Rows per task and overall (``rows[-1]`` is ``all``), the paired comparison with another world model
    (``None`` without ``imagine_with``), the rollouts' episodes, timing, settings, provenance.

    Each row: ``task``, ``demonstration`` and ``visited`` (``states``, ``episodes``, one interval per
    quantity and the ``motion`` split) and ``gap`` (visited - demonstration per quantity, unpaired
    bootstrap). ``paired``: ``imagine_with`` and ``rows`` aligned with ``rows``, each source holding
    ``after`` and ``difference`` (after - before) shaped like a source's entry
    (:func:`probes.exposure_stats.paired_table`).
    """

    rows: list[dict[str, Any]]
    paired: dict[str, Any] | None
    episodes: list[dict[str, Any]]
    timing: dict[str, float]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- the measurement -------------------------------------------------------------------------------
def check_request(
    checkpoint,
    frames,
    visited,
    episodes_per_task,
    max_steps,
    seed,
    progress,
    imagine_with="",
    moved_threshold=MOVED_THRESHOLD_M,
) -> None:
    """``ValueError`` naming the first bad argument of :func:`measure_exposure`, before any work."""
    path_component("checkpoint", checkpoint, "a checkpoint name")
    if imagine_with != "":
        path_component("imagine_with", imagine_with, "a checkpoint name (or '' for the checkpoint's own)")
    finite_number("moved_threshold", moved_threshold, low=0.0, strict=True)
    positive_int("frames", frames)
    positive_int("visited", visited)
    optional_positive_int("episodes_per_task", episodes_per_task, "the stored evaluation's")
    optional_positive_int("max_steps", max_steps, "the stored evaluation's")
    non_negative_int("seed", seed)
    flag("progress", progress)


def measure_exposure(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    episodes_per_task: int | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> ExposureResult:
    """The exposure gap on ``frames`` demonstration frames and ``visited`` closed-loop states (module docstring).

    ``imagine_with`` names the checkpoint whose world model imagines in the paired re-decision of the same states
    (empty: none); ``moved_threshold`` (metres, > 0) splits the states into moved and still.
    """
    check_request(
        checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress, imagine_with, moved_threshold
    )
    start = time.perf_counter()
    run, config = open_run(run_dir)
    sidecars = {checkpoint: policy_sidecar(run.root, checkpoint)}
    if imagine_with:
        sidecars[imagine_with] = require_checkpoint(run.checkpoint(imagine_with), "the imagination's world model")
    measured = measure_states(run, config, checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress)
    before = (measured.demonstration, measured.visited)
    paired, redecide_s = None, 0.0
    if imagine_with:
        redecide_start = time.perf_counter()
        other, _ = load_refining_agent(run.root, checkpoint, imagine_with)
        after = tuple(redecide(other, states, measured.decided[states.source]) for states in before)
        paired = {"imagine_with": imagine_with, "rows": paired_table(before, after, seed, moved_threshold)}
        redecide_s = time.perf_counter() - redecide_start
    seeds = (
        f"test split: episode i from seed {eval_seed(0, 'test')} + i, decision noise from noise_seed(task, seed, j); "
        f"demonstration noise and bootstrap seed {seed}"
    )
    where = states_path(run, checkpoint).relative_to(run.root)
    settings = measured.settings | {
        "frames": frames, "visited": visited, "seed": seed, "seeds": seeds, "moved_threshold_m": moved_threshold,
        "imagine_with": imagine_with or None, "states": f"{'reused' if measured.reused else 'measured'}: {where}",
    }  # fmt: skip
    rollout_s = 0.0 if measured.reused else measured.seconds["rollout_s"]
    return ExposureResult(
        rows=exposure_table(*before, seed, moved_threshold),
        paired=paired,
        episodes=measured.episodes,
        timing={
            "total_s": time.perf_counter() - start,
            "rollout_s": rollout_s,
            "redecide_s": redecide_s,
            "states_s": measured.seconds["states_s"],
        },
        settings=settings,
        provenance=provenance(run, config, sidecars, seed),
    )


def run_probe(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    episodes_per_task: int | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> tuple[ExposureResult, Path]:
    """:func:`measure_exposure`, written to ``probes/exposure.json``."""
    result = measure_exposure(
        run_dir,
        checkpoint,
        frames,
        visited,
        episodes_per_task,
        max_steps,
        seed,
        progress,
        imagine_with,
        moved_threshold,
    )
    return result, write_result(RunDir(run_dir), "exposure", result)


def command(
    run: Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    seed: int = 0,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> int:
    """Exposure gap: the proposal and the refiner on demonstration frames against the states the policy visits.

    Masked L1 of the proposal and the refined chunk to the expert's chunk (the demonstration's on held-out
    frames, Meta-World's scripted expert's from each visited state), the refinement gain and the world
    model's imagination error (with copy-current) per task, with 95% bootstrap intervals over episodes,
    split by whether the hand moved. With --imagine-with, the same states decided again with another
    world model imagining, paired. Writes probes/exposure.json (the states are cached in
    probes/exposure_states/).

    Args:
        run: The run directory (runs/NAME).
        checkpoint: The Stage 3 checkpoint to roll out and decide with.
        frames: Held-out demonstration frames, evenly subsampled (>= 1).
        visited: Closed-loop decisions kept, evenly subsampled (>= 1).
        seed: Seed of the demonstration frames' flow noise and of the bootstrap (>= 0).
        imagine_with: Another checkpoint (e.g. stage1) whose world model imagines in a paired re-decision.
        moved_threshold: End-effector displacement over the chunk (m, > 0) from which a state counts as moved.
    """
    from rich.console import Console
    from rich.table import Table

    result, path = run_probe(
        run,
        checkpoint=checkpoint,
        frames=frames,
        visited=visited,
        seed=seed,
        imagine_with=imagine_with,
        moved_threshold=moved_threshold,
    )
    data = result.to_dict()
    tables = [("exposure gap", exposure_rows, exposure_reading), ("moved / still", motion_rows, motion_reading)]
    if data["paired"] is not None:
        tables.append((f"imagining with {imagine_with}, paired", paired_rows, paired_reading))
    console = Console()
    for title, rows_of, reading_of in tables:
        headers, rows = rows_of(data)
        table = Table(*headers, title=title)
        for cells in rows:
            table.add_row(*cells)
        console.print(table)
        console.print(f"Reading: {reading_of(data)}")
    console.print(f"probe exposure: wrote {path}")
    return 0
