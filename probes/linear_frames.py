"""The linear probes' frames, simulator targets and representations (:mod:`probes.linear`).

Per demonstration, Meta-World's ``policy_observation`` at every stored state (the targets: hand,
gripper opening, objects, goal and the hand H steps on); the frames of each split with their
targets; each frame's raw features or c_t, and their scores on the training frames' principal
components.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.envs import make_env
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from probes.common import evaluation_demos, evaluation_episodes

QUANTITIES: dict[str, dict[str, Any]] = {
    "ee": {"label": "end-effector position", "slice": (0, 3), "scale": 100.0, "unit": "cm"},
    "gripper": {"label": "gripper opening (claw distance)", "slice": (3, 4), "scale": 10.0, "unit": "cm"},
    "object1": {"label": "object 1 position", "slice": (4, 7), "scale": 100.0, "unit": "cm"},
    "object2": {"label": "object 2 position", "slice": (11, 14), "scale": 100.0, "unit": "cm"},
    "goal": {"label": "goal position", "slice": (36, 39), "scale": 100.0, "unit": "cm"},
    "ee_future": {"label": "end-effector position H steps later", "slice": (0, 3), "scale": 100.0, "unit": "cm"},
}
"""Each quantity: its slice of ``policy_observation`` (of the state H steps on for ``ee_future``) and its unit."""
OPTIONAL_SLOTS = ("object1", "object2")


# -- frames and simulator targets ----------------------------------------------------------------
def simulator_targets(
    demos_path: Path, keys: Sequence[str], horizon: int, resolution: int, progress: bool = False
) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """Per demo key: its task, Meta-World's ``policy_observation`` ``(T, 39)`` at every stored state, and the
    hand ``(T, 3)`` at the state t + H (NaN where t + H >= T). The env is reset to the demo's seed (the goal
    is set there), then each state is restored without rendering (``Env._restore_state``)."""
    envs: dict[str, Any] = {}
    out = {}
    try:
        with DemoFile(demos_path) as demos:
            for key in tqdm(keys, desc="simulator targets", disable=not progress):
                demo = demos.read(key, images=False)
                if demo.states is None or demo.seed is None:
                    raise ValueError(f"demo {key!r} of {demos_path} stores no MuJoCo states or seed; recollect it")
                env = envs.get(demo.task) or envs.setdefault(demo.task, make_env(demo.task, resolution=resolution))
                env.reset(demo.seed)
                observations = []
                for state in demo.states:
                    env._restore_state(state)
                    observations.append(np.array(env.policy_observation, dtype=np.float64))
                obs = np.stack(observations)
                future = np.full((len(obs), 3), np.nan)
                future[: max(0, len(obs) - horizon)] = obs[horizon:, 0:3]
                out[key] = (demo.task, obs, future)
    finally:
        for env in envs.values():
            env.close()
    return out


@dataclass
class FrameSet:
    """The frames of one split: per frame its episode (index into ``episodes``), step and every target.

    ``targets[quantity]`` is ``(F, C)`` in the quantity's unit, NaN rows where it is not defined
    (an object slot a task lacks; no state H steps on).
    """

    episodes: list[Episode]
    episode: np.ndarray
    t: np.ndarray
    targets: dict[str, np.ndarray]


def frame_set(
    episodes: Sequence[Episode], truth: dict[str, tuple[str, np.ndarray, np.ndarray]], limit: int | None
) -> FrameSet:
    """Every frame of ``episodes`` (or ``limit`` of them evenly spaced) with its targets from ``truth``."""
    episode = np.concatenate([np.full(e.length, i) for i, e in enumerate(episodes)])
    t = np.concatenate([np.arange(e.length) for e in episodes])
    if limit is not None and limit < len(t):
        keep = np.unique(np.linspace(0, len(t) - 1, limit).round().astype(int))
        episode, t = episode[keep], t[keep]
    tasks = np.array([episodes[i].task for i in episode])
    obs = np.stack([truth[episodes[i].key][1][s] for i, s in zip(episode, t)])
    future = np.stack([truth[episodes[i].key][2][s] for i, s in zip(episode, t)])
    targets = {}
    for name, spec in QUANTITIES.items():
        low, high = spec["slice"]
        values = (future if name == "ee_future" else obs[:, low:high]) * spec["scale"]
        if name in OPTIONAL_SLOTS:
            empty = [task for task in np.unique(tasks) if not np.any(values[tasks == task])]
            values[np.isin(tasks, empty)] = np.nan
        targets[name] = values
    return FrameSet(list(episodes), episode, t, targets)


def split_episodes(run: RunDir, config: EvaConfig) -> tuple[list[Episode], list[Episode], str]:
    """(training, evaluation) episodes and the evaluation source: the training episodes never include an
    evaluation one (without a held-out set the fallback keys are taken out of the training set)."""
    evaluation, source = evaluation_episodes(run, config)
    held = {e.key for e in evaluation} if evaluation_demos(run) == run.demos else set()
    with DemoFile(run.demos) as demos:
        keys = [k for k in demos.keys() if k not in held]
    if not keys:
        raise ValueError(f"{run.demos} has no training demonstration outside the evaluation set")
    return load_episodes(run.root, config, keys), evaluation, source


# -- representations -----------------------------------------------------------------------------
@torch.inference_mode()
def representation_rows(frames: FrameSet, world_model: WorldModel | None, batch: int = 256) -> torch.Tensor:
    """``(F, N * d)`` float32: each frame's raw features (``world_model`` None) or its c_t, flattened."""
    rows = []
    for i, episode in enumerate(frames.episodes):
        steps = torch.from_numpy(frames.t[frames.episode == i])
        for start in range(0, len(steps), batch):
            features = episode.features[steps[start : start + batch]].float()
            value = features if world_model is None else world_model.encode_current(features).c_t.float()
            rows.append(value.flatten(1))
    return torch.cat(rows)


def principal_scores(train: torch.Tensor, new: torch.Tensor, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Both splits' scores on the first ``k`` principal components of the standardised training rows.

    A randomised SVD (10 extra columns, 2 power iterations) from a generator seeded by ``seed``.
    """
    mean, std = train.mean(dim=0), train.std(dim=0)
    std = torch.where(std > 1e-12, std, torch.ones_like(std))
    z = (train - mean) / std
    generator = torch.Generator().manual_seed(seed)
    q = torch.linalg.qr(z @ torch.randn(z.shape[1], k + 10, generator=generator)).Q
    for _ in range(2):
        q = torch.linalg.qr(z @ (z.T @ q)).Q
    basis = torch.linalg.svd(q.T @ z, full_matrices=False).Vh[:k].T
    return (z @ basis).double().numpy(), (((new - mean) / std) @ basis).double().numpy()
