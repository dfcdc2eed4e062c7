"""What a dashboard session holds: the frames and decisions of an episode, and their chunks as paths.

An :class:`Episode` is the frames observed along one rollout (or a demonstration) and the
:class:`DecisionRecord` of each decision made on it; :class:`Observer` receives them as a session
makes them (the rerun recorder is one). :func:`ee_path` turns a raw delta chunk into the
end-effector positions it commands (how the dashboard and the recording draw a chunk).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from eva_lab.envs import Observation
from eva_lab.envs.perturb import Perturbation
from eva_lab.loop import DecisionSettings

if TYPE_CHECKING:
    from dashboards.consequence import Consequence

METAWORLD_ACTION_SCALE = 1.0 / 100.0
"""Meta-World moves the end-effector mocap by ``action[:3] * action_scale`` per step."""

COLORS: dict[str, tuple[int, int, int]] = {
    "proposal": (59, 130, 246),
    "refined": (234, 88, 12),
    "expert": (22, 163, 74),
    "path": (71, 85, 105),
}
"""Colours of the chunks' end-effector paths and of the path so far (dashboard and recording)."""


@dataclass
class Frame:
    """One observed step of an episode."""

    step: int
    images: dict[str, np.ndarray] | None
    """None for a step between decisions that has not been shown yet (rendered on replay)."""
    ee_pos: np.ndarray
    state: np.ndarray
    success: bool = False

    @property
    def observation(self) -> Observation:
        """The frame as an observation (its images must be there)."""
        return Observation(images=self.images, ee_pos=self.ee_pos, state=self.state)


@dataclass
class DecisionRecord:
    """One decision, its chunks in raw action units and what was measured after executing it.

    ``chunks`` maps ``"proposal"``, ``"refined"`` (when a refiner ran) and ``"expert"`` (on
    a demonstration) to ``(H, d_a)`` raw chunks; ``executed`` names the one whose first
    ``executed_steps`` actions were executed. ``features`` and ``observed`` are the encoder
    features of the frame decided on and of the frame the prefix led to (None at the end of a
    demonstration); ``consequence`` measures, on first request, the world model's features for
    each chunk truncated to that prefix (:attr:`imagined`) and their errors
    (:class:`dashboards.consequence.Consequence`). The oracle fields compare the proposal's t+H
    imagination with its true consequence; they are None where no simulator branch was taken.
    """

    index: int
    step: int
    ee_start: np.ndarray
    chunks: dict[str, np.ndarray]
    executed: str
    executed_steps: int
    features: torch.Tensor
    observed: torch.Tensor | None
    refinement_size: float | None
    consequence: Consequence
    timings_ms: dict[str, float]
    settings: DecisionSettings
    proposal_future: torch.Tensor | None = None
    """The world model's t+H imagination of the proposal's whole chunk ``(N, d_v)`` (with a true future)."""
    true_future: torch.Tensor | None = None
    """Features ``(N, d_v)`` of the proposal's true consequence o_{t+H} (None on a demonstration)."""
    oracle_error: float | None = None
    """``feature_mse(proposal_future, true_future)``: how far the imagination the refiner reads is from the truth."""
    oracle_persistence: float | None = None
    """``feature_mse(features, true_future)``: the same for "nothing moves"."""
    substitution_change: float | None = None
    """||a_refined - a_default||_2 when the refiner read another future (None: it read the imagination)."""

    @property
    def imagined(self) -> dict[str, torch.Tensor]:
        """The world model's features ``(N, d_v)`` of each chunk truncated to the executed prefix (measured once)."""
        return self.consequence.imagined

    @property
    def consequence_error(self) -> float | None:
        """The executed chunk's imagination against the observed features (``feature_mse``; None: unobserved)."""
        return self.consequence.error

    @property
    def persistence_error(self) -> float | None:
        """I_t against the observed features: the "nothing moves" baseline of :attr:`consequence_error`."""
        return self.consequence.persistence


@dataclass
class Episode:
    """The frames of one episode and the decisions made along it (``expert``: a demo's actions).

    ``action_scale`` converts the first three action components to end-effector metres;
    ``perturbations`` maps the step from which each perturbation applied (None: none) to it.
    """

    name: str
    task: str
    instruction: str
    seed: int | None
    action_scale: float = METAWORLD_ACTION_SCALE
    frames: list[Frame] = field(default_factory=list)
    decisions: list[DecisionRecord] = field(default_factory=list)
    expert: np.ndarray | None = None
    perturbations: dict[int, Perturbation | None] = field(default_factory=dict)

    def decision_at(self, step: int) -> DecisionRecord | None:
        """The decision in force at ``step``: the last one made at or before it."""
        made = [d for d in self.decisions if d.step <= step]
        return made[-1] if made else None

    def perturbation_at(self, step: int) -> Perturbation | None:
        """The perturbation the frame at ``step`` was seen through."""
        applied = [p for start, p in sorted(self.perturbations.items()) if start <= step]
        return applied[-1] if applied else None


def starts_alike(a: Perturbation | None, b: Perturbation | None) -> bool:
    """Whether neither perturbation changes the start (so a scene can switch between them mid-episode)."""
    return all(p is None or p.kind != "physical" for p in (a, b))


class Observer(Protocol):
    """Receives what a session does (the rerun recorder is one)."""

    def on_episode(self, episode: Episode) -> None: ...

    def on_frame(self, episode: Episode, frame: Frame) -> None: ...

    def on_decision(self, episode: Episode, record: DecisionRecord) -> None: ...

    def close(self) -> object: ...


def ee_path(start: np.ndarray, actions: np.ndarray, scale: float = METAWORLD_ACTION_SCALE) -> np.ndarray:
    """``(H + 1, 3)`` end-effector positions a raw delta chunk commands from ``start``.

    Each action's first three components are clipped to [-1, 1] (as the environment does) and
    move the end effector by ``scale`` times themselves.
    """
    deltas = np.clip(np.asarray(actions, dtype=np.float64)[:, :3], -1.0, 1.0) * scale
    return np.concatenate([np.asarray(start, dtype=np.float64)[None], start + np.cumsum(deltas, axis=0)], axis=0)


def decision_chunks(decision) -> dict[str, np.ndarray]:
    """``{"proposal": ..., "refined": ...}`` raw ``(H, d_a)`` chunks of an agent decision (refined when it ran)."""
    chunks = {"proposal": decision.proposal_actions}
    if decision.refined_actions is not None:
        chunks["refined"] = decision.refined_actions
    return chunks


def expert_chunk(actions: np.ndarray, step: int, horizon: int, kind: str) -> np.ndarray:
    """The demonstration's ``(H, d_a)`` chunk from ``step``, padded past the episode's end with the raw
    stationary action (the last action for ``absolute`` actions, zeros for ``delta``)."""
    expert = actions[step : step + horizon]
    stationary = expert[-1:] if kind == "absolute" else np.zeros_like(expert[-1:])
    return np.concatenate([expert, np.repeat(stationary, horizon - len(expert), axis=0)])
