"""The exposure probe's summaries: per task and source, the gap, the motion split, the paired change.

Means carry 95% percentile bootstrap intervals over episodes (an episode's states resampled
together); the gap (visited - demonstration) resamples episodes within each source independently
(:mod:`probes.exposure`). :func:`exposure_table` is the probe's rows, :func:`paired_table` those of
the same states decided twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from eva_lab.stats.resampling import cluster_bootstrap, two_sample_bootstrap
from probes.exposure_states import QUANTITIES, SourceStates

N_BOOT = 2000
"""Bootstrap resamples of every interval."""

MOVED_THRESHOLD_M = 0.01
"""Default end-effector displacement (metres) over the chunk at and above which the robot "moved".

Meta-World moves the hand's mocap target by at most 1 cm per step at full action (``action_scale``
1/100), so a chunk of H >= 8 steps that ends within 1 cm of where it started is one in which the hand
was blocked or barely commanded: the stuck-gripper states."""

MOTIONS = ("moved", "still")
"""The two halves of the motion split, in table order."""


# -- statistics ------------------------------------------------------------------------------------
def source_summary(values: dict[str, np.ndarray], keys: Sequence[str], seed: int) -> dict[str, Any]:
    """States, episodes and each quantity's mean with its 95% bootstrap interval over episodes."""
    episodes = len(set(keys))
    summary: dict[str, Any] = {"states": len(keys), "episodes": episodes}
    for name in QUANTITIES:
        summary[name] = cluster_bootstrap(values[name], keys, N_BOOT, seed).to_dict()
    return summary


def motion_summary(
    values: dict[str, np.ndarray], keys: Sequence[str], displacement: np.ndarray, threshold: float, seed: int
) -> dict[str, Any]:
    """The displacement's mean (bootstrap interval) and :func:`source_summary` of the moved and the still states
    (``None`` for a half without states); moved = displacement >= ``threshold`` metres (:mod:`probes.exposure`)."""
    moved = displacement >= threshold
    summary: dict[str, Any] = {"threshold_m": threshold}
    summary["displacement_m"] = cluster_bootstrap(displacement, keys, N_BOOT, seed).to_dict()
    for name, mask in zip(MOTIONS, (moved, ~moved)):
        chosen = [k for k, m in zip(keys, mask) if m]
        summary[name] = source_summary({q: v[mask] for q, v in values.items()}, chosen, seed) if chosen else None
    return summary


def summarise(
    values: dict[str, np.ndarray], keys: Sequence[str], displacement: np.ndarray, threshold: float, seed: int
) -> dict[str, Any]:
    """:func:`source_summary` with its ``motion`` split (:func:`motion_summary`): one source's entry in a row."""
    return source_summary(values, keys, seed) | {"motion": motion_summary(values, keys, displacement, threshold, seed)}


def gap_summary(visited: tuple[dict, Sequence[str]], demo: tuple[dict, Sequence[str]], seed: int) -> dict[str, Any]:
    """Visited - demonstration per quantity, episodes resampled within each source independently."""
    return {
        name: two_sample_bootstrap(demo[0][name], demo[1], visited[0][name], visited[1], N_BOOT, seed).to_dict()
        for name in QUANTITIES
    }


def _task_masks(demo: SourceStates, visited: SourceStates) -> list[tuple[str, dict[str, np.ndarray]]]:
    """Each task present in both sources, then ``all``, with the mask of its states in each source."""
    tasks = [t for t in dict.fromkeys(demo.tasks) if t in set(visited.tasks)]
    return [
        (task, {s.source: np.ones(len(s.keys), bool) if task == "all" else np.asarray(s.tasks) == task
                for s in (demo, visited)})
        for task in [*tasks, "all"]
    ]  # fmt: skip


def _masked(values: dict[str, np.ndarray], keys: Sequence[str], mask: np.ndarray) -> tuple[dict, list[str]]:
    return {k: v[mask] for k, v in values.items()}, [k for k, m in zip(keys, mask) if m]


def exposure_table(
    demo: SourceStates, visited: SourceStates, seed: int, threshold: float = MOVED_THRESHOLD_M
) -> list[dict[str, Any]]:
    """One row per task present in both sources, then ``all`` (:mod:`probes.exposure`); each source's summary
    holds its ``motion`` split at ``threshold`` metres (:func:`motion_summary`)."""
    states = {s.source: s for s in (demo, visited)}
    values = {source: s.values() for source, s in states.items()}
    rows = []
    for task, masks in _task_masks(demo, visited):
        parts = {source: _masked(values[source], states[source].keys, mask) for source, mask in masks.items()}
        row: dict[str, Any] = {"task": task}
        for source, (vals, keys) in parts.items():
            row[source] = summarise(vals, keys, states[source].displacement[masks[source]], threshold, seed)
        rows.append(row | {"gap": gap_summary(parts["visited"], parts["demonstration"], seed)})
    return rows


def paired_table(
    before: tuple[SourceStates, SourceStates],
    after: tuple[SourceStates, SourceStates],
    seed: int,
    threshold: float = MOVED_THRESHOLD_M,
) -> list[dict[str, Any]]:
    """The rows of :func:`exposure_table` for the same states decided twice (``before``, ``after``: demonstration
    and visited each): per task and source the ``after`` summary and the paired ``difference`` (after - before per
    state, episodes resampled), each with its motion split at the states' own displacement."""
    for old, new in zip(before, after):
        if old.source != new.source or old.keys != new.keys:
            raise ValueError(f"a paired comparison needs the same states twice; got {old.source} and {new.source}")
    states = {s.source: s for s in before}
    values = {s.source: (s.values(), new.values()) for s, new in zip(before, after)}
    rows = []
    for task, masks in _task_masks(*before):
        row: dict[str, Any] = {"task": task}
        for source, mask in masks.items():
            old, new = values[source]
            difference = {q: new[q] - old[q] for q in QUANTITIES}
            displacement = states[source].displacement[mask]
            row[source] = {
                name: summarise(*_masked(vals, states[source].keys, mask), displacement, threshold, seed)
                for name, vals in (("after", new), ("difference", difference))
            }
        rows.append(row)
    return rows
