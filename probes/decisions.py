"""The agent's decisions at held-out frames, in batches: what the map probes attribute and check.

Frames: up to ``max_frames`` evaluation frames (:func:`probes.common.evaluation_episodes`: the
held-out demonstrations when the run has them, never training frames), evenly spaced
(:func:`probes.heatmap.pick_frames`). At each frame the decision is the one of
probes/attribution.py: the proposal a^0 from flow noise drawn with ``seed``, its imagination
I_f_hat = W(I_c, a^0) by the world model that imagines (the joint pass) and the refiner's inputs
(c_t, I_f_hat, a^0). A batch holds frames of one episode (one instruction).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.data.episodes import Episode
from eva_lab.model.eva import Eva
from probes.common import FrameSource, provenance

BATCH = 16


@dataclass
class DecisionBatch:
    """One batch of decisions: the encoder features I_c, text, noise, and the refiner's three inputs."""

    features: torch.Tensor
    text: torch.Tensor
    mask: torch.Tensor
    noise: torch.Tensor
    c_t: torch.Tensor
    future: torch.Tensor | None
    proposal: torch.Tensor
    episodes: np.ndarray


@dataclass
class HeldOutDecisions:
    """The model, its batches, where the frames came from and the result's provenance; ``sources`` are the
    evaluation episodes a batch's ``episodes`` index (task, instruction, text tokens)."""

    model: Eva
    batches: list[DecisionBatch]
    frames: dict[str, Any]
    provenance: dict[str, Any]
    sources: list[Episode] = field(default_factory=list)

    @property
    def episodes(self) -> np.ndarray:
        """Each decision's episode, in batch order (the resampling unit of every interval)."""
        return np.concatenate([b.episodes for b in self.batches])


def _batches(chosen: Sequence[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    by_episode: dict[int, list[tuple[int, int]]] = {}
    for e, t in chosen:
        by_episode.setdefault(e, []).append((e, t))
    return [frames[i : i + BATCH] for frames in by_episode.values() for i in range(0, len(frames), BATCH)]


@torch.no_grad()
def decide(model: Eva, episodes: Sequence[Episode], frames: list[tuple[int, int]], noise: torch.Tensor):
    """The :class:`DecisionBatch` of ``frames`` (all of one episode) from flow ``noise``."""
    episode = episodes[frames[0][0]]
    features = torch.stack([episode.features[t] for _, t in frames]).float()
    text = episode.text_tokens.float().expand(len(frames), -1, -1)
    mask = episode.text_mask.expand(len(frames), -1)
    decision = model.act(features, text, mask, mode="proposal", noise=noise)
    future = model.imaginer(features, decision.proposal)[0] if model.refiner.use_future else None
    owners = np.array([e for e, _ in frames])
    return DecisionBatch(features, text, mask, noise, decision.c_t, future, decision.proposal, owners)


def held_out_decisions(run_dir: str | Path, checkpoint: str, max_frames: int, seed: int) -> HeldOutDecisions:
    """The checkpoint's decisions at up to ``max_frames`` evaluation frames (module docstring)."""
    from probes.attribution import measured_frames

    measured = measured_frames(run_dir, checkpoint, max_frames, seed)
    run, config, model, sidecar = measured.run, measured.config, measured.model, measured.sidecar
    episodes, source, chosen = measured.episodes, measured.source, measured.chosen
    generator = torch.Generator().manual_seed(seed)
    shape = (config.action.horizon, config.action.dim)
    batches = [decide(model, episodes, b, torch.randn((len(b), *shape), generator=generator)) for b in _batches(chosen)]
    used = sorted({e for e, _ in chosen})
    frames = FrameSource(source, tuple(episodes[i].key for i in used), len(chosen)).to_dict()
    return HeldOutDecisions(
        model, batches, frames, provenance(run, config, {checkpoint: sidecar}, seed), list(episodes)
    )
