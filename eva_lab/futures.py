"""Which future the refiner reads: the test-time interventions of the Verify step (paper Sec. 3.5, 3.6).

The refiner R(c_t, I_f_hat, a^0) was trained on the world model's imagination I_f_hat of the
proposal a^0. At test time the decision loop (``eva_lab.loop``, ``DecisionSettings.future``) can
hand it another future instead, decision for decision, on the same proposal and the same flow
noise (docs/architecture.md, "The decision loop"):

* ``imagined`` -- the world model's imagination of the proposal (the paper; the default);
* ``oracle`` -- the proposal's true consequence: the simulator is branched at o_t
  (:meth:`eva_lab.envs.Env.branch`), the proposal's whole chunk of H actions is executed in the
  branch, o_{t+H} is rendered and encoded exactly like an observation (:func:`true_consequence`);
  the simulator as a perfect world model;
* ``current`` -- the current features I_c: "nothing changes";
* ``mean`` -- the training demonstrations' mean future E[I_{t+H}] per token and channel
  (:func:`mean_future`);
* ``shuffled`` -- another decision's imagination: the imagined future of the proposal at one of a
  fixed bank of training frames, picked per decision by a stable hash (:class:`FutureReferences`).

None of them touches the proposal; only the refiner's future input changes. The
:class:`FutureReferences` that ``mean`` and ``shuffled`` read are built once per run and agent
(:func:`reference_futures`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
import torch

from eva_lab.envs import Env, Observation
from eva_lab.validate import choice, positive_int

if TYPE_CHECKING:
    from eva_lab.agent import EvaAgent
    from eva_lab.data.episodes import Episode

Future = Literal["imagined", "oracle", "current", "mean", "shuffled"]
"""The refiner's future input at test time (module docstring); ``imagined`` is the paper's."""

FUTURES: tuple[str, ...] = get_args(Future)
"""The values of :data:`Future`, in order."""

NEEDS_REFERENCES = ("mean", "shuffled")
"""Futures that read :class:`FutureReferences` (built from the run's training demonstrations)."""


def check_executed_future(future: str, mode: str, rounds: int, mode_flag: str = "mode") -> None:
    """The rule of every command that executes chunks under ``future`` (``eval``, ``record``), checked up front.

    Only the refiner reads the future, so a substituted one needs the refined chunk executed
    (``mode_flag`` names the command's flag for it) after one round.
    """
    choice("future", future, FUTURES)
    if future != "imagined" and (mode != "refined" or rounds != 1):
        raise ValueError(
            f"future={future!r} replaces the refiner's future input; it needs {mode_flag}='refined' and rounds=1, "
            f"got {mode_flag}={mode!r}, rounds={rounds}"
        )


BANK_SIZE = 64
"""Training frames whose imagined futures the ``shuffled`` intervention draws from."""

BANK_SEED = 0
"""Seed of the bank's frame choice and of its proposals' flow noise."""


@dataclass(frozen=True)
class FutureReferences:
    """The futures ``mean`` and ``shuffled`` hand the refiner, with where they came from.

    ``mean`` ``(N, d_v)`` is the training demonstrations' mean E(o_{t+H}); ``bank`` ``(M, N, d_v)``
    holds the world model's imaginations of the agent's proposals at M training frames;
    ``description`` says which frames (it goes into every result that used them).
    """

    mean: torch.Tensor
    bank: torch.Tensor
    description: dict[str, Any]

    def __post_init__(self) -> None:
        if self.mean.ndim != 2 or self.bank.ndim != 3 or tuple(self.bank.shape[1:]) != tuple(self.mean.shape):
            raise ValueError(
                f"future references need mean (N, d_v) and bank (M, N, d_v); got {tuple(self.mean.shape)} "
                f"and {tuple(self.bank.shape)}"
            )

    def shuffled(self, key: int) -> torch.Tensor:
        """The bank's imagination number ``key`` mod M, ``(N, d_v)`` (``key``: a decision's noise seed)."""
        return self.bank[int(key) % self.bank.shape[0]]


def mean_future(episodes: Sequence[Episode], n: int) -> torch.Tensor:
    """Per token and channel, the mean of E(o_{t+n}) over every pair (o_t, o_{t+n}) of ``episodes``: ``(N, d_v)``.

    The futures of those pairs are frames n .. T-1 of each episode, every one weighted once.
    """
    positive_int("n", n)
    futures = [e.features[n:] for e in episodes if e.length > n]
    if not futures:
        raise ValueError(f"no training demonstration is longer than {n} steps, so no future o_t+{n} has a mean")
    total = sum(f.double().sum(dim=0) for f in futures)
    return (total / sum(f.shape[0] for f in futures)).float()


def bank_frames(episodes: Sequence[Episode], size: int, seed: int = BANK_SEED) -> list[tuple[int, int]]:
    """``(episode, t)`` of ``size`` training frames drawn without replacement (all of them when fewer)."""
    frames = [(i, t) for i, episode in enumerate(episodes) for t in range(episode.length)]
    if not frames:
        raise ValueError("the run's training demonstrations hold no frames to build a future bank from")
    pick = np.random.default_rng(seed).permutation(len(frames))[: min(size, len(frames))]
    return [frames[i] for i in sorted(pick)]


def reference_futures(run_dir: str | Path, agent: EvaAgent, size: int = BANK_SIZE) -> FutureReferences:
    """The run's mean future and a bank of ``agent``'s imagined futures at ``size`` training frames.

    Only training demonstrations enter (the evaluation never sees them). Each bank frame's
    proposal starts from noise seeded by :data:`BANK_SEED` and is imagined by the agent's world model.
    """
    from eva_lab.data.episodes import load_episodes

    positive_int("size", size)
    try:
        episodes = load_episodes(run_dir, agent.config)
    except FileNotFoundError as err:
        raise ValueError(f"the 'mean' and 'shuffled' futures need the run's training features: {err}") from None
    horizon = agent.config.action.horizon
    frames = bank_frames(episodes, size)
    features = torch.stack([episodes[i].features[t].float() for i, t in frames])
    generator = torch.Generator().manual_seed(BANK_SEED)
    noise = torch.randn((len(frames), horizon, agent.config.action.dim), generator=generator)
    bank = agent.imagine_proposals(features, [episodes[i].instruction for i, _ in frames], noise)
    description = {
        "mean": f"E(o_t+{horizon}) over the {len(episodes)} training demonstrations",
        "bank": f"imagined futures of the proposals at {len(frames)} training frames (seed {BANK_SEED})",
    }
    return FutureReferences(mean=mean_future(episodes, horizon), bank=bank, description=description)


def true_consequence(env: Env, chunk: np.ndarray) -> Observation:
    """The observation after executing the raw ``(H, d_a)`` ``chunk`` (clipped) from ``env``'s state, in a branch.

    The episode in ``env`` is left exactly as it was (:meth:`eva_lab.envs.Env.branch`); only the
    last frame is rendered.
    """
    actions = np.asarray(chunk, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != env.action_dim or not len(actions):
        raise ValueError(f"a chunk must have shape (H, d_a={env.action_dim}) with H >= 1, got {actions.shape}")
    low, high = env.action_bounds
    actions = np.clip(actions, low, high)
    with env.branch():
        for i, action in enumerate(actions):
            step = env.step(action, observe=i == len(actions) - 1)
        return step.observation


def refinement_size(refined: torch.Tensor, proposal: torch.Tensor) -> torch.Tensor:
    """||a_refined - a_proposal||_2 over each whole normalised chunk: ``(B,)`` for ``(B, H, d_a)`` chunks."""
    return torch.linalg.vector_norm((refined - proposal).float().flatten(1), dim=1)


def feature_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of feature maps ``(..., N, d_v)`` per leading index (the consequence error)."""
    return ((a.float() - b.float()) ** 2).mean(dim=(-2, -1))
