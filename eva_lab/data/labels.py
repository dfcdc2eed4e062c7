"""Expert labels of the states a policy visited: the on-policy data (beyond the paper).

An on-policy episode is stored like a demonstration (:mod:`eva_lab.data.demos`): every executed
step's observation, the action actually executed (``actions``, the real transition the world model
can learn from) and the MuJoCo state. Its :class:`DecisionLabels` add, for every decision state,
the chunk Meta-World's scripted expert would have executed from that very state (stepped on a
copy of the simulator, so the episode goes on undisturbed), and whether the mixing rule executed
the expert's chunk or the policy's there. Stage 3 learns from these labels what the paper's
refiner only learns from demonstration frames: to correct proposals in the states the policy
reaches (DAgger, Ross et al. 2011).

On disk (``demo_<i>/labels/`` in the episode's group)::

    steps            (D,)          int64    frame index t of each decision, strictly increasing, < T
    expert_actions   (D, H, d_a)   float32  raw expert chunk from the state of frame t
    executed_expert  (D,)          uint8    1 where the mixing rule executed the expert's chunk
"""

from __future__ import annotations

from dataclasses import dataclass

import h5py
import numpy as np

LABELS_GROUP = "labels"
"""Name of the labels' group inside an episode's ``demo_<i>`` group."""


@dataclass(frozen=True, eq=False)
class DecisionLabels:
    """The expert's chunk at each decision state of one episode (module docstring for the fields)."""

    steps: np.ndarray
    expert_actions: np.ndarray
    executed_expert: np.ndarray

    def __post_init__(self) -> None:
        steps = np.asarray(self.steps)
        expert = np.asarray(self.expert_actions)
        executed = np.asarray(self.executed_expert)
        if steps.ndim != 1 or not len(steps) or not np.issubdtype(steps.dtype, np.integer):
            raise ValueError(f"labels: steps must be a non-empty integer (D,) array, got {steps.dtype} {steps.shape}")
        if np.any(steps < 0) or np.any(np.diff(steps) <= 0):
            raise ValueError(f"labels: steps must be non-negative and strictly increasing, got {steps.tolist()}")
        if expert.ndim != 3 or expert.shape[0] != len(steps) or expert.shape[1] == 0:
            raise ValueError(
                f"labels: expert_actions must have shape ({len(steps)}, H, d_a) with H >= 1 (one chunk per decision), "
                f"got {expert.shape}"
            )
        if not np.all(np.isfinite(expert)):
            raise ValueError("labels: expert_actions must be finite")
        if executed.shape != steps.shape:
            raise ValueError(f"labels: executed_expert must have shape {steps.shape} like steps, got {executed.shape}")
        object.__setattr__(self, "steps", steps.astype(np.int64))
        object.__setattr__(self, "expert_actions", expert.astype(np.float32))
        object.__setattr__(self, "executed_expert", executed.astype(bool))

    def __len__(self) -> int:
        """D, the number of labelled decisions."""
        return len(self.steps)

    @property
    def horizon(self) -> int:
        """H, the length of every expert chunk."""
        return int(self.expert_actions.shape[1])

    def check_length(self, length: int, action_dim: int) -> None:
        """ValueError unless every decision lies in an episode of ``length`` frames with ``action_dim`` actions."""
        if int(self.steps[-1]) >= length:
            raise ValueError(f"labels: decision step {int(self.steps[-1])} is outside the episode's {length} frames")
        if self.expert_actions.shape[2] != action_dim:
            raise ValueError(
                f"labels: expert chunks have d_a={self.expert_actions.shape[2]}, the episode's actions {action_dim}"
            )


def write_labels(group: h5py.Group, labels: DecisionLabels) -> None:
    """Write ``labels`` into the episode group ``group`` (as ``labels/``)."""
    out = group.create_group(LABELS_GROUP)
    out.create_dataset("steps", data=labels.steps)
    out.create_dataset("expert_actions", data=labels.expert_actions)
    out.create_dataset("executed_expert", data=labels.executed_expert.astype(np.uint8))


def read_labels(group: h5py.Group) -> DecisionLabels | None:
    """The labels of the episode group ``group``, or None when it has none (a demonstration)."""
    if LABELS_GROUP not in group:
        return None
    labels = group[LABELS_GROUP]
    return DecisionLabels(
        steps=labels["steps"][()],
        expert_actions=labels["expert_actions"][()],
        executed_expert=labels["executed_expert"][()].astype(bool),
    )
