"""One dashboard decision re-run with c_t steered along a probe direction or with one activation patched.

The Patch/Steer tab (:mod:`dashboards.steer_tab`) asks two questions of the decision on screen.
*Steer*: moved along a linear probe's direction in c_t (:mod:`probes.steering`: ridge probes of
the end-effector, object and goal positions fitted in c_t's own space, offsets calibrated in cm of
the probe's target), how do the proposal, its imagined future and the refined chunk change?
*Patch*: with one hook point's activation taken from an earlier decision's run
(``eva_lab.model.hooks``), how does the refined chunk change? Both re-run the decision from its
own inputs (:class:`DecisionInputs`: the encoder features, the instruction, the evaluation's flow
noise and the decision's settings), so steering by zero and patching a decision from itself
reproduce it bit for bit. The re-run reads the imagination as the refiner's future (a decision that
read another future is re-run reading its imagination).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dashboards.episodes import DecisionRecord, Episode, decision_chunks
from eva_lab.agent import Encoded
from eva_lab.envs import Observation
from eva_lab.loop import DecisionSettings, decide, decision_noise
from eva_lab.model.hooks import hook_point_names, run_with_cache, run_with_patches
from probes.steering import AXES, HOOK, LABELS, QUANTITIES, fit_probes, steering_offset


@dataclass(frozen=True)
class DecisionInputs:
    """What one decision read: features I_c ``(N, d_v)``, the instruction, the flow noise ``(1, H, d_a)``, settings."""

    features: torch.Tensor
    instruction: str
    noise: torch.Tensor
    settings: DecisionSettings


@dataclass(frozen=True)
class ReDecision:
    """A re-run decision: raw ``(H, d_a)`` chunks (``proposal``, ``refined`` when it refined) and the
    proposal's imagined future ``(N, d_v)`` (None where the decision imagined none)."""

    chunks: dict[str, np.ndarray]
    imagined: torch.Tensor | None


def decision_inputs(episode: Episode, record: DecisionRecord, horizon: int, action_dim: int) -> DecisionInputs:
    """The inputs of ``record``, a decision of ``episode``: its features and the evaluation's noise for its index
    (on a demonstration, for its step, as :meth:`dashboards.replay.Replaying._demo_decision` draws it)."""
    index = decision_index(episode, record)
    if episode.expert is not None:
        index = record.step
    noise = decision_noise(episode.task, episode.seed or 0, index, horizon, action_dim)
    return DecisionInputs(record.features, episode.instruction, noise, record.settings)


def decision_index(episode: Episode, record: DecisionRecord) -> int:
    """``record``'s place among ``episode``'s decisions (the index its flow noise is drawn for)."""
    index = next((i for i, made in enumerate(episode.decisions) if made is record), None)
    if index is None:
        raise ValueError(f"decision {record.index} is not one of episode {episode.name!r}'s decisions")
    return index


def _run(agent, inputs: DecisionInputs) -> ReDecision:
    """The agent's decision from ``inputs`` (the observation's images are not read: the features are given)."""
    placeholder = Observation(images={}, ee_pos=np.zeros(3), state=np.zeros(0))
    encoded = Encoded(features=inputs.features, ms=0.0)
    decision = decide(agent, placeholder, inputs.instruction, inputs.settings, inputs.noise, encoded)
    imagined = decision.decision.proposal_future
    return ReDecision(decision_chunks(decision), None if imagined is None else imagined[0].detach().cpu())


def steered_decision(agent, inputs: DecisionInputs, offset: np.ndarray | torch.Tensor) -> ReDecision:
    """The decision from ``inputs`` with ``offset`` (``(N, d)`` or flat ``(N * d,)``) added to c_t at
    ``world_model.current_out`` (:mod:`probes.steering`); offset zero reproduces the decision bitwise."""
    offset = torch.as_tensor(np.asarray(offset, dtype=np.float32))

    def moved(c_t: torch.Tensor) -> torch.Tensor:
        if offset.numel() != c_t[0].numel():
            raise ValueError(f"a steering offset must have c_t's {c_t[0].numel()} values, got {offset.numel()}")
        return c_t + offset.reshape(c_t.shape[1:]).to(c_t)

    return run_with_patches(agent.model, lambda: _run(agent, inputs), {HOOK: moved})


def patch_points(model) -> list[str]:
    """Hook points a decision can be patched at: every activation but the attention probabilities (patching
    those switches the attention to the explicit softmax, so even a decision patched from itself would move)."""
    return [name for name in hook_point_names(model) if not name.endswith("attn_weights")]


def patched_decision(agent, inputs: DecisionInputs, donor: DecisionInputs, hook: str) -> ReDecision:
    """The decision from ``inputs`` with activation ``hook`` replaced, call by call, by the donor decision's
    (its run from ``donor``, cached); a decision patched from itself is unchanged bitwise."""
    if hook not in patch_points(agent.model):
        raise ValueError(f"no activation to patch named {hook!r}; expected one of hook_point_names (no attn_weights)")
    _, cache = run_with_cache(agent.model, lambda: _run(agent, donor), [hook])
    return run_with_patches(agent.model, lambda: _run(agent, inputs), {hook: cache.get(hook, [])})


def chunk_change(chunks: dict[str, np.ndarray], other: dict[str, np.ndarray]) -> dict[str, float]:
    """Per chunk both hold, ||a_other - a||_2 over the whole raw chunk."""
    return {name: float(np.linalg.norm(other[name] - chunks[name])) for name in chunks if name in other}


def direction_names() -> list[str]:
    """The steering directions, one per probe quantity and axis (``"end-effector position x"``)."""
    return [f"{LABELS[q]} {axis}" for q in QUANTITIES for axis in AXES]


def fit_directions(run_dir: str | Path, world_model, max_train_frames: int = 256, seed: int = 0) -> dict:
    """Offsets ``(N * d,)`` of c_t per cm along each of :func:`direction_names`, from probes fitted on the
    run's training frames (:func:`probes.steering.fit_probes`, the steering probe's; a quantity fewer than two
    training episodes have is left out)."""
    fit = fit_probes(run_dir, world_model, max_train_frames, seed)
    return {
        f"{LABELS[q]} {axis}": steering_offset(weights, np.eye(len(AXES))[i])
        for q, (weights, _) in fit.weights.items()
        for i, axis in enumerate(AXES)
    }


def axis_of(direction: str) -> int:
    """The action component a direction's axis names (its last word: x, y or z)."""
    return AXES.index(direction.rsplit(" ", 1)[-1])
