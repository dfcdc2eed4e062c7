"""Chained imagination: the chain itself and the trajectories it runs along (:mod:`probes.dream`).

The world model's imagination is fed back as the next current features (paper Sec. 3.3, "world
model"): I_hat_{t+H} = W(I_t, a_{t:t+H}), I_hat_{t+(r+1)H} = W(I_hat_{t+rH}, a_{t+rH:t+(r+1)H}).
:func:`imagine_next` is one link, :func:`dream_chain` the chain from one frame along a list of raw
chunks. A :class:`Trajectory` is an executed trajectory sampled every H steps: the run's held-out
demonstrations (:func:`demo_trajectories`) or closed-loop rollouts of a checkpoint from the test
starts (:func:`rollout_trajectories`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from eva_lab.agent import EvaAgent, check_features
from eva_lab.config import EvaConfig
from eva_lab.envs import eval_seed, make_env
from eva_lab.loop import DecisionLoop, DecisionSettings
from eva_lab.run import RunDir
from probes.common import evaluation_demos, evaluation_episodes

SOURCES: tuple[str, ...] = ("demos", "rollouts")
SOURCE_LABELS = {"demos": "held-out demos", "rollouts": "closed-loop rollouts"}


# -- the chain -----------------------------------------------------------------------------------
@torch.no_grad()
def imagine_next(imaginer: Any, features: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
    """One link of the chain: W(features, chunks) for ``(B, N, d_v)`` features and normalised ``(B, H, d_a)`` chunks."""
    return imaginer.imagine(imaginer.encode_current(features), chunks)


def dream_chain(agent: EvaAgent, features: torch.Tensor, chunks: Sequence[np.ndarray]) -> list[torch.Tensor]:
    """The imagined features ``(N, d_v)`` (CPU) after each raw ``(H, d_a)`` chunk, each imagined from the last.

    ``features`` are I_c ``(N, d_v)`` of the start frame; the first output is
    ``agent.imagine_prefix(features, [chunks[0]], H)[0]``, the r-th is W(output r-1, chunks[r]).
    """
    check_features(features, agent.config)
    if isinstance(chunks, np.ndarray) or not isinstance(chunks, Sequence) or not chunks:
        raise ValueError(f"chunks must be a non-empty list of raw (H, d_a) chunks, got {type(chunks).__name__}")
    normalised = [agent.prefix_chunk(chunk, agent.horizon).to(agent.device) for chunk in chunks]
    current, out = features[None].to(agent.device), []
    for chunk in normalised:
        current = imagine_next(agent.model.imaginer, current, chunk[None])
        out.append(current[0].cpu())
    return out


# -- trajectories --------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """One executed trajectory sampled every H steps.

    ``features`` ``(P, N, d_v)`` and ``images`` ``{view: (P, h, w, 3)}`` uint8 at t = 0, H, ..., (P-1)H;
    ``chunks`` ``(P-1, H, d_a)`` the raw actions executed between consecutive points.
    """

    source: str
    key: str
    task: str
    features: torch.Tensor
    chunks: np.ndarray
    images: dict[str, np.ndarray]
    success: bool | None = None

    @property
    def points(self) -> int:
        return int(self.features.shape[0])


def demo_trajectories(run: RunDir, config: EvaConfig) -> tuple[list[Trajectory], str]:
    """The evaluation demonstrations as trajectories (cached features, expert actions, stored images)."""
    from eva_lab.data.demos import DemoFile

    episodes, source = evaluation_episodes(run, config)
    horizon, out = config.action.horizon, []
    with DemoFile(evaluation_demos(run)) as demos:
        for episode in episodes:
            points = (episode.length - 1) // horizon + 1
            actions = episode.actions[: (points - 1) * horizon].numpy()
            dim = actions.shape[1]
            out.append(
                Trajectory(
                    source="demos",
                    key=episode.key,
                    task=episode.task,
                    features=episode.features[::horizon][:points].float(),
                    chunks=actions.reshape(points - 1, horizon, dim),
                    images={
                        v: demos.read_images(episode.key, v, slice(0, points * horizon, horizon))
                        for v in config.vision.views
                    },
                )
            )
    return out, source


def rollout_trajectory(agent: EvaAgent, env: Any, seed: int, settings: DecisionSettings) -> Trajectory:
    """One closed-loop episode from ``seed``: the executed actions and, every H steps, the frame and its features."""
    horizon, loop = agent.horizon, DecisionLoop(agent, env, settings)
    loop.reset(seed)
    features, images, actions = [], [], []
    while True:
        if loop.t % horizon == 0:
            features.append(loop.current_encoding().features)
            images.append(loop.current_observation().images)
        if loop.finished:
            break
        actions.extend(loop.step().executed)
    points = len(features)
    chunks = np.asarray(actions[: (points - 1) * horizon], dtype=np.float32)
    return Trajectory(
        source="rollouts",
        key=f"{env.task}/seed{seed}",
        task=env.task,
        features=torch.stack(features).float(),
        chunks=chunks.reshape(points - 1, horizon, agent.action_dim),
        images={v: np.stack([frame[v] for frame in images]) for v in agent.config.vision.views},
        success=loop.success,
    )


def rollout_trajectories(
    agent: EvaAgent, tasks: Sequence[str], rollouts: int, settings: DecisionSettings, resolution: int, progress: bool
) -> list[Trajectory]:
    """``rollouts`` closed-loop episodes per task from the test starts ``eval_seed(0..rollouts-1)``."""
    plan = [(task, i) for task in tasks for i in range(rollouts)]
    out = []
    for task, i in tqdm(plan, desc="dream rollouts", unit="episode", disable=not progress):
        with make_env(task, resolution=resolution) as env:
            out.append(rollout_trajectory(agent, env, eval_seed(i), settings))
    return out
