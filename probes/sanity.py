"""Sanity checks for maps: does a map change when the model's weights stop meaning anything?

Adebayo et al. (2018), "Sanity checks for saliency maps": a map that survives the randomisation
of the parameters it is meant to explain describes the input, not the model. The check here is
their cascading randomisation: starting from the trained model, the parameters of one more
module are re-drawn at each stage, from the top block down (the refiner's last block first,
then the world model's, down to their input projections), so stage k has the top k modules
randomised (:func:`cascade`). At every stage each frame's map is compared with the trained
model's map of the same frame by Spearman rank correlation; the mean over frames carries an
interval that resamples whole episodes (``eva_lab.stats.cluster_indices``).

A re-drawn parameter keeps its tensor's mean and standard deviation (a Gaussian with the
trained tensor's moments; constant tensors such as LayerNorm gains stay constant), so the
randomised model has the trained model's scales and only its structure is lost.

Verdict (:func:`verdict`) from the fully randomised stage: ``"fails"`` when the interval's lower
bound is at least :data:`SURVIVES` (the map survives randomisation: it is about the input),
``"passes"`` when its upper bound is below it, ``"undecided"`` otherwise. A map that ignores the
model (an edge detector on the image) fails; a map computed through the model passes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn

from eva_lab.stats import cluster_indices, resampled_interval
from eva_lab.validate import non_negative_int, positive_int

SURVIVES = 0.5
"""Rank correlation with the trained map above which a randomised model's map counts as unchanged."""
N_BOOT = 2_000

MapFn = Callable[[nn.Module], np.ndarray]
"""``map_fn(model) -> (frames, points)``: one map per measured frame, computed with ``model``."""


@dataclass
class StageCorrelation:
    """Stage ``stage`` (top ``stage`` modules randomised, the last one ``module``): the frames' rank correlation."""

    stage: int
    module: str
    correlation: dict[str, float]


@dataclass
class SanityCheck:
    """One map method's cascade: a correlation per stage and the verdict of the last one."""

    method: str
    stages: list[StageCorrelation]
    verdict: str
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def randomise(module: nn.Module, generator: torch.Generator) -> None:
    """Re-draw every parameter of ``module`` in place from a Gaussian with that tensor's mean and std."""
    with torch.no_grad():
        for p in module.parameters():
            mean, std = p.double().mean(), p.double().std() if p.numel() > 1 else torch.tensor(0.0)
            draw = torch.randn(p.shape, generator=generator, dtype=torch.float64)
            p.copy_((mean + std * draw).to(p.dtype))


def cascade(model: nn.Module, modules: Sequence[str], seed: int = 0) -> Iterator[tuple[str, nn.Module]]:
    """``(module, copy)`` per stage: a copy of ``model`` with ``modules[:k+1]`` randomised (top first).

    ``modules`` are qualified names of submodules (``"refiner.blocks.1"``); ``model`` is untouched.
    """
    names = dict(model.named_modules())
    unknown = [m for m in modules if m not in names]
    if unknown:
        raise ValueError(f"no module named {unknown[0]!r} to randomise; e.g. {list(names)[1:4]}")
    randomised = copy.deepcopy(model)
    generator = torch.Generator().manual_seed(non_negative_int("seed", seed))
    inside = dict(randomised.named_modules())
    for name in modules:
        randomise(inside[name], generator)
        yield name, randomised


def top_down(model: nn.Module, prefix: str, inputs: Sequence[str]) -> list[str]:
    """``prefix``'s blocks from the last to the first, then its ``inputs`` modules (the cascade order)."""
    blocks = dict(model.named_modules())[prefix].blocks
    return [f"{prefix}.blocks.{i}" for i in reversed(range(len(blocks)))] + [f"{prefix}.{name}" for name in inputs]


def rank_correlations(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Per frame, the Spearman correlation of two ``(frames, points)`` maps (a constant map correlates 0)."""
    if reference.shape != other.shape or reference.ndim != 2:
        raise ValueError(
            f"maps must be two (frames, points) arrays of one shape, got {reference.shape} and {other.shape}"
        )
    values = []
    for a, b in zip(reference, other):
        constant = np.ptp(a) == 0 or np.ptp(b) == 0
        values.append(0.0 if constant else float(spearmanr(a, b).statistic))
    return np.asarray(values)


def mean_interval(values: np.ndarray, episodes: np.ndarray, seed: int) -> dict[str, float]:
    """The mean of per-frame values with its 95% interval over episodes."""
    boot = [values[rows].mean() for rows in cluster_indices(episodes, N_BOOT, seed)]
    return resampled_interval(float(values.mean()), boot, values.size, len(set(episodes.tolist()))).to_dict()


def verdict(last: dict[str, float]) -> str:
    """``fails`` / ``passes`` / ``undecided`` from the fully randomised stage's interval (module docstring)."""
    if last["low"] >= SURVIVES:
        return "fails"
    return "passes" if last["high"] < SURVIVES else "undecided"


def check_map(
    method: str,
    map_fn: MapFn,
    model: nn.Module,
    modules: Sequence[str],
    episodes: Sequence | np.ndarray,
    seed: int = 0,
) -> SanityCheck:
    """The cascading randomisation check of one map method (module docstring)."""
    positive_int("modules", len(modules))
    owners = np.asarray(episodes)
    trained = np.asarray(map_fn(model), dtype=np.float64)
    if trained.ndim != 2 or trained.shape[0] != owners.size:
        raise ValueError(f"map {method!r} must give (frames={owners.size}, points) values, got {trained.shape}")
    stages = []
    for k, (name, randomised) in enumerate(cascade(model, modules, seed), start=1):
        rho = rank_correlations(trained, np.asarray(map_fn(randomised), dtype=np.float64))
        stages.append(StageCorrelation(k, name, mean_interval(rho, owners, seed)))
    settings = {"modules": list(modules), "seed": seed, "survives": SURVIVES, "n_boot": N_BOOT}
    return SanityCheck(method, stages, verdict(stages[-1].correlation), settings)
