"""The fidelity probe's vocabulary, its result types and its plan (:mod:`probes.fidelity`).

The six conditions and the two references, the prefix lengths of the horizon table, the typed
result (:class:`FidelityResult` and its rows), and :func:`plan_probe`: the arguments checked, the
decoder and the Stage 3 Eva loaded, the pairs (o_t, o_t+H) and the figure's examples chosen, the
training set's mean futures taken.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.futures import mean_future
from eva_lab.model.eva import Eva
from eva_lab.run import RunDir
from eva_lab.validate import int_at_least, non_negative_int, optional_positive_int, path_component, positive_int
from probes.common import evaluation_demos, evaluation_episodes, open_run

if TYPE_CHECKING:
    from decoders.train import LoadedDecoder

CONDITIONS: tuple[str, ...] = (
    "ceiling",
    "copy_current",
    "mean_future",
    "gt_action",
    "stage2_proposal",
    "stage3_refined",
)
LABELS = {
    "ceiling": "Decoder ceiling D(E(o_t+H))",
    "copy_current": "Copy-current (I_f_hat = I_c)",
    "mean_future": "Training-set mean future",
    "gt_action": "GT-action imagination",
    "stage2_proposal": "Stage 2 proposal imagination",
    "stage3_refined": "Stage 3 refined-action imagination",
}
REFERENCES: tuple[str, ...] = ("copy_current", "mean_future")
"""The trivial predictors every imagination is compared with."""
HORIZONS: tuple[int, ...] = (1, 4, 8, 16)
"""Prefix lengths n of the latent-error-by-horizon table (those up to H, and H itself)."""
HORIZON_CONDITIONS: tuple[str, ...] = ("gt_action", "copy_current", "mean_future")
METRICS: tuple[tuple[str, str], ...] = (("ssim", "ssim"), ("latent_l1", "l1"), ("latent_cosine", "cosine"))
"""(result name, per-frame key) of the paired metrics."""


@dataclass
class ConditionMetrics:
    condition: str
    label: str
    frames: int
    images: int
    ssim: float
    ssim_std: float
    fd: float
    kid: float
    kid_std: float
    inception_fid: float | None
    latent_cosine: float | None
    latent_l1: float | None


@dataclass
class HorizonRow:
    """Latent error at one prefix length n: mean L1 and cosine per condition, and GT-action minus copy-current."""

    n: int
    frames: int
    latent_l1: dict[str, float]
    latent_cosine: dict[str, float]
    gt_minus_copy: dict[str, dict[str, float]]


@dataclass
class HorizonTable:
    """The latent-error-by-horizon table: which frames and which mean, then one row per n."""

    frames: str
    mean_future: str
    rows: list[HorizonRow]


@dataclass
class FidelityResult:
    frames: dict[str, Any]
    horizon: int
    conditions: list[ConditionMetrics]
    stage2_to_stage3: dict[str, dict[str, float]]
    gt_action_vs_references: dict[str, dict[str, dict[str, float]]]
    by_horizon: HorizonTable
    training: dict[str, Any]
    metrics: dict[str, Any]
    figure: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def selected_rows(total: int, max_frames: int | None) -> np.ndarray:
    """Indices of at most ``max_frames`` pairs, evenly spaced over ``total``."""
    optional_positive_int("max_frames", max_frames, "all pairs")
    if max_frames is None or max_frames >= total:
        return np.arange(total)
    return np.unique(np.linspace(0, total - 1, max_frames).round().astype(int))


# -- plan: the models, the pairs (o_t, o_t+H) and the training means -----------------------------
@dataclass
class FidelityPlan:
    """What the probe measures: the Stage 3 Eva, the decoder, which pairs (rows of ``future_pairs``), the means.

    ``frames`` holds the chosen pairs as (episode, t); ``means`` the training set's mean future
    features ``(N, d_v)`` for every prefix length n of the horizon table (H included);
    ``demos`` is the demonstration file the evaluation episodes' images are read from.
    """

    run: RunDir
    config: EvaConfig
    checkpoint: str
    eva: Eva
    sidecar: dict[str, Any]
    decoder: nn.Module
    decoder_used: dict[str, Any]
    episodes: list[Episode]
    source: str
    demos: Path
    normalizer: ActionNormalizer
    total: int
    keep: set[int]
    frames: set[tuple[int, int]]
    example_rows: set[int]
    means: dict[int, torch.Tensor]
    training: dict[str, Any]
    seed: int
    max_frames: int | None

    @property
    def horizon(self) -> int:
        return self.config.action.horizon


def horizons(horizon: int) -> tuple[int, ...]:
    """The prefix lengths of the horizon table: :data:`HORIZONS` up to ``horizon``, and ``horizon`` itself."""
    positive_int("horizon", horizon)
    return tuple(sorted({n for n in HORIZONS if n <= horizon} | {horizon}))


def training_means(
    run: RunDir, config: EvaConfig, lengths: Sequence[int]
) -> tuple[dict[int, torch.Tensor], dict[str, Any]]:
    """The mean future of the run's training demonstrations at each n in ``lengths``, and which they are.

    Only the demonstrations the models trained on (``load_episodes(run.root, config)``) enter the
    mean, so the reference knows nothing about the evaluation frames.
    """
    try:
        episodes = load_episodes(run.root, config)
    except FileNotFoundError as err:
        raise ValueError(str(err)) from None
    described = {
        "source": f"every training demonstration of the run ({run.demos.name})",
        "demos": len(episodes),
        "frames": sum(e.length for e in episodes),
    }
    return {n: mean_future(episodes, n) for n in lengths}, described


def _check_arguments(checkpoint: str, max_frames: int | None, examples: int, seed: int) -> None:
    path_component("checkpoint", checkpoint, "a checkpoint name")
    optional_positive_int("max_frames", max_frames, "all pairs")
    int_at_least("examples", examples, 1, "a positive integer (rows of the decoded-future figure)")
    non_negative_int("seed", seed)


def _load_models(run: RunDir, checkpoint: str, decoder_cache: Path | None) -> tuple[LoadedDecoder, Eva, dict[str, Any]]:
    """The decoder the run uses (its own, else the cached one of its encoder) and the Stage 3 Eva of
    ``checkpoint`` with its sidecar."""
    from decoders import open_decoder
    from eva_lab.train.load import load_eva

    loaded = open_decoder(run.root, decoder_cache)
    if loaded is None:
        raise ValueError(
            f"{run.root} has no diagnostic decoder (its own or a cached one for its encoder); "
            f"train it with `eva-lab decoder train --run {run.root}`"
        )
    eva, sidecar = load_eva(run.root, checkpoint)
    if eva.refiner is None:
        raise ValueError(
            f"checkpoint {checkpoint!r} has no refiner; the fidelity probe needs a Stage 3 checkpoint (e.g. stage3)"
        )
    return loaded, eva, sidecar


def pair_frames(episodes: Sequence[Episode], k: int) -> list[tuple[int, int]]:
    """(episode, t) of every pair (o_t, o_{t+k}), in ``future_pairs`` order (episode, then time)."""
    return [(e, t) for e, episode in enumerate(episodes) for t in range(episode.length - k)]


def plan_probe(
    run_dir: Path, checkpoint: str, max_frames: int | None, examples: int, seed: int, decoder_cache: Path | None = None
) -> FidelityPlan:
    """Check the arguments, load the decoder and the Stage 3 Eva, choose the pairs and examples, take the means."""
    _check_arguments(checkpoint, max_frames, examples, seed)
    run, config = open_run(run_dir)
    horizon = config.action.horizon
    episodes, source = evaluation_episodes(run, config)
    pairs = pair_frames(episodes, horizon)
    if not pairs:
        raise ValueError(f"no evaluation frame has an observation {horizon} steps later; the episodes are too short")
    keep = set(selected_rows(len(pairs), max_frames).tolist())
    if examples > len(keep):
        raise ValueError(f"examples must be at most the {len(keep)} (o_t, o_t+H) pairs measured, got {examples}")
    loaded, eva, sidecar = _load_models(run, checkpoint, decoder_cache)
    means, training = training_means(run, config, horizons(horizon))
    ordered = sorted(keep)
    return FidelityPlan(
        run=run,
        config=config,
        checkpoint=checkpoint,
        eva=eva,
        sidecar=sidecar,
        decoder=loaded.decoder,
        decoder_used=loaded.choice.to_dict(),
        episodes=episodes,
        source=source,
        demos=evaluation_demos(run),
        normalizer=ActionNormalizer.load(run.normalization),
        total=len(pairs),
        keep=keep,
        frames={pairs[r] for r in keep},
        example_rows={ordered[int((k + 0.5) * len(ordered) / examples)] for k in range(examples)},
        means=means,
        training=training,
        seed=seed,
        max_frames=max_frames,
    )


def frame_episodes(plan: FidelityPlan) -> list[int]:
    """The episode of each measured frame, in the order every per-frame value comes in (``future_pairs``:
    episode, then time), so the intervals resample whole episodes."""
    return [episode for episode, _ in sorted(plan.frames)]
