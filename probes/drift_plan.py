"""The drift probe's vocabulary, its result types and its plan (:mod:`probes.drift`).

The representations and world models measured, what each kind of category is measured on and
cannot measure, the typed result (:class:`CategoryDrift` per category, :class:`DriftResult`), and
:func:`plan_probe`: the arguments checked, the run's world models loaded and the frames chosen
(those with a full chunk of H expert actions ahead).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.envs.make import check_perturbation
from eva_lab.envs.perturb import CATEGORIES, LEVELS, Perturbation
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.validate import choice, int_at_least, non_negative_int, path_component, positive_int
from probes.common import evaluation_episodes, load_world_models, open_run
from probes.heatmap import FrameRef, pick_frames

REPRESENTATIONS: tuple[str, ...] = ("raw", "stage1", "stage2")
"""Keys of the three representations: encoder features, Stage 1 c_t, Stage 2 co-trained c_t."""
WORLD_MODELS: tuple[str, ...] = ("stage1", "stage2")
LABELS = {"raw": "raw features", "stage1": "Stage 1 c_t", "stage2": "Stage 2 c_t", "text": "text tokens"}
N_BOOT = 10_000

MEASURED_ON = {
    "visual": "stored states of the evaluation frames, rendered clean (env.inner) and perturbed",
    "physical": "fresh starts: the clean reset(seed) against the perturbed start from the same seed",
    "language": "instruction text: the training instruction against each held-out phrasing",
}
NOT_APPLICABLE = {
    "physical": {"imagination": "a perturbed start has no expert chunk and no observed future to imagine"},
    "language": {
        "representations": "the images are unchanged, so the features and c_t are too",
        "imagination": "the world model reads no text",
        "localisation": "the images are unchanged",
    },
}


# -- the result ----------------------------------------------------------------------------------
@dataclass
class CategoryDrift:
    """One category at the probe's level.

    ``representations[rep]`` holds ``cosine``, ``l1`` and ``relative_l1`` (bootstrap means);
    ``imagination[wm]`` the imagination error from the clean and the perturbed features, the paired
    ``change`` and the copy-current baselines; ``localisation[rep]`` the robot+objects activation
    mass clean and perturbed, its paired ``change`` and the area both cover; ``text`` the language
    drift. What a category cannot measure is named, with the reason, in ``not_applicable``.
    """

    category: str
    kind: str
    perturbation: str
    description: str
    measured_on: str
    samples: int
    representations: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    imagination: dict[str, dict[str, Any]] = field(default_factory=dict)
    localisation: dict[str, dict[str, Any]] = field(default_factory=dict)
    text: dict[str, Any] | None = None
    not_applicable: dict[str, str] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)


@dataclass
class DriftResult:
    frames: dict[str, Any]
    measured: list[FrameRef]
    level: int
    categories: list[CategoryDrift]
    missing_checkpoints: list[str]
    figure: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


# -- plan ----------------------------------------------------------------------------------------
@dataclass
class DriftPlan:
    """What the probe measures: the run, its models and encoders, the categories and the frames."""

    run: RunDir
    config: EvaConfig
    categories: tuple[str, ...]
    level: int
    seed: int
    world_models: dict[str, WorldModel]
    sidecars: dict[str, dict[str, Any]]
    missing: list[str]
    episodes: list[Episode]
    source: str
    chosen: list[tuple[int, int]]
    normalizer: ActionNormalizer

    @property
    def names(self) -> list[str]:
        """The representations measured: raw first, then each world model that exists."""
        return ["raw", *self.world_models]


def check_categories(categories: Sequence[str]) -> tuple[str, ...]:
    """``categories`` as a tuple of distinct names from :data:`CATEGORIES`, checked before any work."""
    if isinstance(categories, str) or not categories:
        raise ValueError(f"categories must be a non-empty sequence of names from {CATEGORIES}, got {categories!r}")
    for category in categories:
        choice("category", category, CATEGORIES)
    repeated = sorted({c for c in categories if list(categories).count(c) > 1})
    if repeated:
        raise ValueError(f"categories must be distinct, got {repeated} more than once in {list(categories)}")
    return tuple(categories)


def chunk_frames(plan_episodes: Sequence[Episode], horizon: int, frames: int, root: Path) -> list[tuple[int, int]]:
    """``frames`` (episode, t) evenly spaced over the frames with H expert actions ahead (t + H <= T - 1)."""
    lengths = [max(0, e.length - horizon) for e in plan_episodes]
    available = sum(lengths)
    if available == 0:
        raise ValueError(
            f"no evaluation frame of {root} has H={horizon} expert actions ahead; collect longer demonstrations"
        )
    if frames > available:
        raise ValueError(
            f"frames must be at most the {available} evaluation frames of {root} with H={horizon} "
            f"expert actions ahead, got {frames}"
        )
    return pick_frames(lengths, frames)


def plan_probe(
    run_dir: Path, categories: Sequence[str], level: int, frames: int, stage1: str, stage2: str, seed: int
) -> DriftPlan:
    """Check the arguments, load the run's world models and choose the frames."""
    categories = check_categories(categories)
    int_at_least("level", level, 1, "1, 2 or 3")
    choice("level", level, LEVELS)
    positive_int("frames", frames)
    non_negative_int("seed", seed)
    names = {
        key: path_component(key, name, "a checkpoint name") for key, name in (("stage1", stage1), ("stage2", stage2))
    }
    run, config = open_run(run_dir)
    if config.vision.grid_size == 0:
        raise ValueError(
            f"vision.patches_per_view={config.vision.patches_per_view} is not a square grid; "
            "the localisation needs square patch grids"
        )
    episodes, source = evaluation_episodes(run, config)
    for task in dict.fromkeys(e.task for e in episodes):
        for category in categories:
            check_perturbation(task, Perturbation(category, level, seed))
    chosen = chunk_frames(episodes, config.action.horizon, frames, run.root)
    models, sidecars, missing = load_world_models(run, list(dict.fromkeys(names.values())))
    return DriftPlan(
        run=run,
        config=config,
        categories=categories,
        level=level,
        seed=seed,
        world_models={key: models[name] for key, name in names.items() if name in models},
        sidecars=sidecars,
        missing=missing,
        episodes=episodes,
        source=source,
        chosen=chosen,
        normalizer=ActionNormalizer.load(run.normalization),
    )
