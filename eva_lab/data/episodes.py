"""Training episodes: a run's demonstrations joined with their cached frozen features.

Frame ``t`` of an episode pairs the observation o_t (its patch features ``features[t]``) with the
expert action a_t; executing a_t from o_t leads to o_{t+1}. An episode of T frames therefore has
T observations and T actions, and the last action a_{T-1} has no observed consequence. The
samplers (``eva_lab.data.samplers``) build the paper's training tuples (Alg. 1) from these.

Features stay float16 in memory (the cache's dtype) and are cast to float32 per batch; actions
are RAW (un-normalised) float32 -- normalisation is the sampler's job, with the run's
``ActionNormalizer``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.labels import DecisionLabels
from eva_lab.encoders.feature_cache import FeatureCache
from eva_lab.run import RunDir


@dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration as the samplers see it.

    ``features`` (T, N, d_v) float16, ``actions`` (T, d_a) float32 raw, ``text_tokens``
    (L, d_t) float16 and ``text_mask`` (L,) bool (True = real token, at least one).
    """

    key: str
    task: str
    instruction: str
    features: torch.Tensor
    actions: torch.Tensor
    text_tokens: torch.Tensor
    text_mask: torch.Tensor
    labels: DecisionLabels | None = None
    """An on-policy episode's expert chunks at its decision states (``actions`` are then the executed ones)."""

    def __post_init__(self) -> None:
        features = torch.as_tensor(self.features)
        actions = torch.as_tensor(self.actions)
        tokens = torch.as_tensor(self.text_tokens)
        mask = torch.as_tensor(self.text_mask)
        where = f"episode {self.key!r}"
        if features.ndim != 3 or not features.is_floating_point():
            raise ValueError(
                f"{where}: features must be a float (T, N, d_v) array, "
                f"got shape {tuple(features.shape)} dtype {features.dtype}"
            )
        if actions.ndim != 2 or not actions.is_floating_point():
            raise ValueError(
                f"{where}: actions must be a float (T, d_a) array, "
                f"got shape {tuple(actions.shape)} dtype {actions.dtype}"
            )
        if features.shape[0] != actions.shape[0]:
            raise ValueError(
                f"{where}: {features.shape[0]} feature frames but {actions.shape[0]} actions; "
                "expected one observation per action "
                "(re-encode the run if demos.h5 changed after the feature cache was written)"
            )
        if features.shape[0] == 0:
            raise ValueError(f"{where}: has no frames; expected T >= 1")
        if self.labels is not None:
            if not isinstance(self.labels, DecisionLabels):
                raise ValueError(f"{where}: labels must be eva_lab.data.labels.DecisionLabels, got {self.labels!r}")
            self.labels.check_length(features.shape[0], actions.shape[1])
        if tokens.ndim != 2 or mask.shape != tokens.shape[:1]:
            raise ValueError(
                f"{where}: text tokens {tuple(tokens.shape)} and mask {tuple(mask.shape)}; expected (L, d_t) and (L,)"
            )
        if mask.dtype != torch.bool or not bool(mask.any()):
            raise ValueError(
                f"{where}: text mask must be bool with at least one True token, "
                f"got dtype {mask.dtype} with {int(mask.sum())} True"
            )
        object.__setattr__(self, "features", features.to(torch.float16))
        object.__setattr__(self, "actions", actions.to(torch.float32))
        object.__setattr__(self, "text_tokens", tokens.to(torch.float16))
        object.__setattr__(self, "text_mask", mask)

    @property
    def length(self) -> int:
        """T, the number of frames (observations = actions)."""
        return int(self.actions.shape[0])

    def check(self, config: EvaConfig) -> None:
        """Raise ``ValueError`` if any width disagrees with ``config`` (N, d_v, d_a, d_t)."""
        expected = {
            "features tokens N": (self.features.shape[1], config.vision.num_tokens),
            "features width d_v": (self.features.shape[2], config.vision.feature_dim),
            "action dimension d_a": (self.actions.shape[1], config.action.dim),
            "text width d_t": (self.text_tokens.shape[1], config.text.dim),
        }
        if self.labels is not None:
            expected["expert chunk horizon H"] = (self.labels.horizon, config.action.horizon)
        for name, (got, want) in expected.items():
            if got != want:
                raise ValueError(f"episode {self.key!r}: {name} is {got}; config {config.name!r} expects {want}")


class _DemoLike(Protocol):
    key: str
    task: str
    instruction: str
    actions: np.ndarray
    labels: DecisionLabels | None


def episode_from(
    demo: _DemoLike, features: np.ndarray, text_tokens: np.ndarray, text_mask: np.ndarray, config: EvaConfig
) -> Episode:
    """Join one demonstration's raw actions with its cached features and instruction tokens."""
    episode = Episode(
        key=demo.key,
        task=demo.task,
        instruction=demo.instruction,
        features=torch.from_numpy(np.ascontiguousarray(features)),
        actions=torch.from_numpy(np.asarray(demo.actions, dtype=np.float32)),
        text_tokens=torch.from_numpy(np.ascontiguousarray(text_tokens)),
        text_mask=torch.from_numpy(np.asarray(text_mask, dtype=bool)),
        labels=getattr(demo, "labels", None),
    )
    episode.check(config)
    return episode


def load_episodes(run_dir: str | Path, config: EvaConfig, keys: Iterable[str] | None = None) -> list[Episode]:
    """Episodes of the run's ``demos.h5`` (all, or ``keys`` in that order) with the run's feature cache.

    The cache is the one for ``config``'s vision encoder, resolution and text encoder.
    """
    run = RunDir(run_dir)
    cache = FeatureCache.open(run.root, config.vision.encoder, config.vision.resolution, config.text.encoder)
    cached = set(cache.demo_keys())
    episodes = []
    with DemoFile(run.demos) as demos:
        available = demos.keys()
        wanted = list(available if keys is None else keys)
        unknown = [k for k in wanted if k not in set(available)]
        if unknown:
            raise ValueError(f"demo key(s) {unknown} not in {run.demos}; expected some of {available}")
        uncached = [k for k in wanted if k not in cached]
        if uncached:
            raise ValueError(
                f"demo key(s) {uncached} have no cached features for vision encoder {config.vision.encoder!r} at "
                f"{config.vision.resolution} px; run `eva-lab encode` on {run.root}"
            )
        for key in wanted:
            demo = demos.read(key, images=False)
            tokens, mask = cache.text(demo.instruction)
            episodes.append(episode_from(demo, cache.vision(key), tokens, mask, config))
    return episodes
