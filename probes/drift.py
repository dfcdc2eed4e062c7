"""Representation drift under perturbations (the "why" behind the robustness table).

For the same simulator state rendered clean and perturbed, how far does each representation move
-- the raw encoder features I_c, the Stage 1 c_t and the Stage 2 (co-trained) c_t -- and what does
the move do to the imagination and to where the representation concentrates?

Frames. The heatmap probe's frames (:mod:`probes.heatmap`): the run's evaluation demonstrations
(:func:`probes.common.evaluation_episodes`: the held-out set ``heldout/`` that no model trained on,
when collected; their states and images are read from :func:`probes.common.evaluation_demos`),
``frames`` of them evenly spaced
(:func:`probes.heatmap.pick_frames`), here among the frames with a full chunk of H expert actions
ahead (t + H <= T - 1), so that every frame also has its expert chunk and its observed future.

Visual categories (camera, light, background, noise). Each frame's stored MuJoCo state is restored
in ``make_env(task, perturbation=Perturbation(category, level, seed))`` (the
:class:`~eva_lab.envs.perturb.PerturbedEnv` that ``eva-lab eval --perturb`` runs in, reset first
with the demonstration's seed, which draws that episode's perturbation parameters) and rendered
perturbed (``env.set_state(state).images``) and clean (``env.inner.render()``, checked to equal a
plain env's render: ``checks.clean_render_equals_plain_env``); both are encoded by the run's frozen
encoder at its training resolution. Per frame and representation:

* cosine -- cosine similarity of the flattened tokens, clean vs perturbed (1: unchanged), computed
  as 1 - ||u - v||^2 / 2 of the unit vectors (exact for identical inputs, accurate near 1);
* L1 -- mean |perturbed - clean| per element; relative L1 -- L1 / mean |clean|, which compares
  representations of different scales;
* imagination, per world model -- W(I, a_{t:t+H}) imagined from the clean and from the perturbed
  features, each compared (mean |.|, the Stage 1 loss) with the clean encoded o_{t+H} rendered
  from the stored state; copy-current (I itself as the prediction of o_{t+H}) is the baseline;
* localisation -- the activation mass s_p = ||z_p||_2 on robot + objects
  (:func:`probes.heatmap.shares`, each image segmented under its own camera), clean vs
  perturbed, averaged over the views of a frame.

Physical categories (robot, layout) change the start, not a stored state, so they are measured
on fresh starts: ``frames`` starts (the run's tasks in turn, the i-th start of a task from
``eval_seed(i)``), the clean start ``reset(seed)`` against the perturbed start from the same
seed. Raw features, c_t and localisation as above; the imagination is not applicable (a perturbed
start has no expert chunk and no observed future).

Language changes no image, so the features and c_t are not applicable: the text tokens
T_e = E_l(l) of the training instruction and of each held-out phrasing
(:func:`eva_lab.envs.perturb.language_variants`) through the run's text encoder are compared by
the cosine of their mean-pooled tokens (``cosine``: the phrasings the level draws from;
``cosine_all``: every held-out phrasing).

Every mean carries a percentile bootstrap interval that resamples episodes: the stored frames of one
demonstration together, each fresh start or phrasing on its own (:func:`eva_lab.stats.cluster_bootstrap`);
every clean -> perturbed change is paired (:func:`eva_lab.stats.paired_mean_difference`).
The probe runs in three steps: plan (:func:`plan_probe`), compute (:func:`measure`) and write
(:func:`write_probe`: ``probes/drift.json`` and ``probes/drift.png``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.table import Table

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.encoders import encode_views
from eva_lab.envs import Env, eval_seed, make_env
from eva_lab.envs.make import check_perturbation
from eva_lab.envs.perturb import CATEGORIES, LEVELS, Perturbation
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.stats import cluster_bootstrap, paired_mean_difference
from eva_lab.validate import choice, int_at_least, non_negative_int, path_component, positive_int
from probes.common import (
    FrameSource,
    evaluation_demos,
    evaluation_episodes,
    load_world_models,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)
from probes.heatmap import FrameRef, Segmenter, pick_frames, shares
from probes.patch_norm import patch_activation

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


# -- statistics ----------------------------------------------------------------------------------
def over_episodes(values: Sequence[float] | np.ndarray, seed: int, episodes: Sequence[str] | None = None) -> dict:
    """The mean of ``values`` with its percentile bootstrap interval over ``episodes`` (each sample's; None: each
    sample is its own episode, as fresh starts and phrasings are)."""
    return cluster_bootstrap(np.asarray(values, dtype=np.float64), episodes, N_BOOT, seed).to_dict()


def paired_change(clean: np.ndarray, perturbed: np.ndarray, seed: int, episodes: Sequence[str] | None) -> dict:
    """``perturbed - clean`` per sample, its mean and interval over ``episodes`` (:func:`over_episodes`)."""
    return paired_mean_difference(clean, perturbed, episodes, N_BOOT, seed).to_dict()


def token_drift(clean: torch.Tensor, perturbed: torch.Tensor) -> dict[str, np.ndarray]:
    """Per-sample ``cosine``, ``l1`` and ``relative_l1`` of ``(B, N, d)`` tokens, clean vs perturbed."""
    a, b = clean.double().flatten(1), perturbed.double().flatten(1)
    tiny = torch.finfo(torch.float64).tiny
    u = a / a.norm(dim=1, keepdim=True).clamp_min(tiny)
    v = b / b.norm(dim=1, keepdim=True).clamp_min(tiny)
    l1 = (b - a).abs().mean(dim=1)
    return {
        "cosine": (1.0 - 0.5 * ((u - v) ** 2).sum(dim=1)).numpy(),
        "l1": l1.numpy(),
        "relative_l1": (l1 / a.abs().mean(dim=1).clamp_min(tiny)).numpy(),
    }


def l1_error(prediction: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    """Per-sample mean |prediction - target| (the Stage 1 loss), float64."""
    return (prediction.double() - target.double()).abs().flatten(1).mean(dim=1).numpy()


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


# -- frames and rendering ------------------------------------------------------------------------
@dataclass
class StoredFrame:
    """A chosen frame: where it is from, the demo's start seed, its state, the state H steps on and its chunk."""

    ref: FrameRef
    seed: int
    state: np.ndarray
    future: np.ndarray
    chunk: torch.Tensor


def stored_frames(plan: DriftPlan) -> tuple[list[StoredFrame], int]:
    """The chosen frames with their stored states, and the resolution their images were rendered at."""
    horizon, frames = plan.config.action.horizon, []
    with DemoFile(evaluation_demos(plan.run)) as demos:
        first = plan.episodes[plan.chosen[0][0]]
        resolution = int(demos.read_images(first.key, plan.config.vision.views[0], 0).shape[0])
        for e in dict.fromkeys(e for e, _ in plan.chosen):
            episode = plan.episodes[e]
            demo = demos.read(episode.key, images=False)
            if demo.states is None:
                raise ValueError(
                    f"demo {episode.key!r} in {demos.path} stores no MuJoCo states, so its frames cannot be "
                    "re-rendered under a perturbation"
                )
            for t in (t for i, t in plan.chosen if i == e):
                chunk = plan.normalizer.normalize(episode.actions[t : t + horizon].float())
                frames.append(
                    StoredFrame(
                        FrameRef(episode.key, demo.task, t),
                        demo.seed or 0,
                        demo.states[t],
                        demo.states[t + horizon],
                        chunk,
                    )
                )
    return frames, resolution


class Rendered:
    """Images and robot/object class maps of a sequence of samples, per view."""

    def __init__(self, views: Sequence[str]) -> None:
        self.views = tuple(views)
        self.images: dict[str, list[np.ndarray]] = {view: [] for view in self.views}
        self.classes: dict[str, list[np.ndarray]] = {view: [] for view in self.views}

    def add(self, images: dict[str, np.ndarray], segmenter: Segmenter | None) -> None:
        for view in self.views:
            self.images[view].append(images[view])
            if segmenter is not None:
                self.classes[view].append(segmenter.classes(view))

    def stacked(self) -> dict[str, np.ndarray]:
        return {view: np.stack(self.images[view]) for view in self.views}

    def same_images(self, other: Rendered) -> bool:
        return all(np.array_equal(a, b) for view in self.views for a, b in zip(self.images[view], other.images[view]))


def perturbed_env(task: str, resolution: int, perturbation: Perturbation) -> Env:
    """``task`` under ``perturbation``, built as ``eva-lab eval --perturb`` builds it (``make_env``)."""
    return make_env(task, resolution=resolution, perturbation=perturbation)


def by_task(frames: Sequence[StoredFrame]) -> dict[str, list[StoredFrame]]:
    tasks: dict[str, list[StoredFrame]] = {}
    for frame in frames:
        tasks.setdefault(frame.ref.task, []).append(frame)
    return tasks


def render_reference(plan: DriftPlan, frames: Sequence[StoredFrame], resolution: int) -> tuple[Rendered, Rendered]:
    """Every frame and its future (the state H steps on) rendered by a plain, unperturbed env."""
    views = plan.config.vision.views
    now, future = Rendered(views), Rendered(views)
    for task, group in by_task(frames).items():
        with make_env(task, resolution=resolution) as env:
            segmenter = Segmenter(env, resolution)
            for frame in group:
                now.add(env.set_state(frame.state).images, segmenter)
                future.add(env.set_state(frame.future).images, None)
    return now, future


def render_stored(
    plan: DriftPlan, perturbation: Perturbation, frames: Sequence[StoredFrame], resolution: int
) -> tuple[Rendered, Rendered]:
    """(clean, perturbed) renders of every frame's stored state in a perturbed env of its task."""
    views = plan.config.vision.views
    clean, perturbed = Rendered(views), Rendered(views)
    for task, group in by_task(frames).items():
        env = perturbed_env(task, resolution, perturbation)
        try:
            inner, outer = Segmenter(env.inner, resolution), Segmenter(env, resolution)
            seed = None
            for frame in group:
                if frame.seed != seed:
                    env.reset(frame.seed)  # draws this episode's perturbation parameters
                    seed = frame.seed
                perturbed.add(env.set_state(frame.state).images, outer)
                clean.add(env.inner.render(), inner)
        finally:
            env.close()
    return clean, perturbed


def start_seeds(plan: DriftPlan, count: int) -> list[tuple[str, int]]:
    """``count`` fresh starts: the run's evaluation tasks in turn, the i-th start of a task from ``eval_seed(i)``."""
    tasks = list(dict.fromkeys(e.task for e in plan.episodes))
    return [(tasks[i % len(tasks)], eval_seed(i // len(tasks))) for i in range(count)]


def render_starts(
    plan: DriftPlan, perturbation: Perturbation, starts: Sequence[tuple[str, int]], resolution: int
) -> tuple[Rendered, Rendered]:
    """(clean, perturbed) first observations of each start, from a plain and a perturbed env of its task."""
    views = plan.config.vision.views
    clean, perturbed = Rendered(views), Rendered(views)
    for task in dict.fromkeys(task for task, _ in starts):
        with make_env(task, resolution=resolution) as plain:
            env = perturbed_env(task, resolution, perturbation)
            try:
                plain_segmenter, segmenter = Segmenter(plain, resolution), Segmenter(env, resolution)
                for _, seed in (s for s in starts if s[0] == task):
                    clean.add(plain.reset(seed).images, plain_segmenter)
                    perturbed.add(env.reset(seed).images, segmenter)
            finally:
                env.close()
    return clean, perturbed


# -- compute -------------------------------------------------------------------------------------
@dataclass
class Encoded:
    """Features of rendered samples, each representation's tokens and each world model's current state."""

    features: torch.Tensor
    tokens: dict[str, torch.Tensor]
    states: dict[str, Any]


def encode(plan: DriftPlan, vision: Any, rendered: Rendered) -> Encoded:
    """I_c of every sample (the run's encoder at its training resolution), c_t of every world model."""
    views = plan.config.vision.views
    features = encode_views(vision, rendered.stacked(), views, resolution=plan.config.vision.resolution).float()
    states = {key: model.encode_current(features) for key, model in plan.world_models.items()}
    return Encoded(features, {"raw": features, **{key: state.c_t for key, state in states.items()}}, states)


def representation_drift(
    plan: DriftPlan, clean: Encoded, perturbed: Encoded, episodes: Sequence[str] | None
) -> dict[str, dict[str, dict]]:
    out = {}
    for key in plan.names:
        drift = token_drift(clean.tokens[key], perturbed.tokens[key])
        out[key] = {name: over_episodes(values, plan.seed, episodes) for name, values in drift.items()}
    return out


def imagination_drift(
    plan: DriftPlan, clean: Encoded, perturbed: Encoded, ref: Reference, episodes: Sequence[str]
) -> dict[str, dict[str, Any]]:
    """Per world model: the expert chunk imagined from clean and perturbed features against the clean o_{t+H}."""
    chunks, future = ref.chunks, ref.future
    out, seed = {}, plan.seed
    copy_clean, copy_perturbed = l1_error(clean.features, future), l1_error(perturbed.features, future)
    for key, model in plan.world_models.items():
        from_clean = l1_error(model.imagine(clean.states[key], chunks), future)
        from_perturbed = l1_error(model.imagine(perturbed.states[key], chunks), future)
        out[key] = {
            "horizon": plan.config.action.horizon,
            "clean": over_episodes(from_clean, seed, episodes),
            "perturbed": over_episodes(from_perturbed, seed, episodes),
            "change": paired_change(from_clean, from_perturbed, seed, episodes),
            "copy_current_clean": over_episodes(copy_clean, seed, episodes),
            "copy_current_perturbed": over_episodes(copy_perturbed, seed, episodes),
        }
    return out


def interaction_mass(plan: DriftPlan, tokens: torch.Tensor, rendered: Rendered) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: the activation mass on robot + objects and the area they cover, averaged over views."""
    vision = plan.config.vision
    mass, area = np.zeros(len(tokens)), np.zeros(len(tokens))
    for i in range(len(tokens)):
        scores = patch_activation(tokens[i], len(vision.views), vision.grid_size)
        view_shares = [shares(scores[v], rendered.classes[view][i]) for v, view in enumerate(vision.views)]
        mass[i] = np.mean([s["interaction_mass"] for s in view_shares])
        area[i] = np.mean([s["interaction_area"] for s in view_shares])
    return mass, area


def localisation_drift(
    plan: DriftPlan,
    clean: Encoded,
    perturbed: Encoded,
    images: tuple[Rendered, Rendered],
    episodes: Sequence[str] | None,
) -> dict[str, dict[str, Any]]:
    clean_images, perturbed_images = images
    out = {}
    for key in plan.names:
        mass_clean, area_clean = interaction_mass(plan, clean.tokens[key], clean_images)
        mass_perturbed, area_perturbed = interaction_mass(plan, perturbed.tokens[key], perturbed_images)
        out[key] = {
            "clean": over_episodes(mass_clean, plan.seed, episodes),
            "perturbed": over_episodes(mass_perturbed, plan.seed, episodes),
            "change": paired_change(mass_clean, mass_perturbed, plan.seed, episodes),
            "area_clean": float(area_clean.mean()),
            "area_perturbed": float(area_perturbed.mean()),
        }
    return out


def describe_perturbation(perturbation: Perturbation) -> str:
    """What the perturbation does, in one line (:func:`eva_lab.envs.perturb.describe`)."""
    from eva_lab.envs.perturb import describe

    return describe(perturbation)


def category_result(plan: DriftPlan, perturbation: Perturbation, samples: int) -> CategoryDrift:
    """An empty :class:`CategoryDrift` of ``perturbation``, with what its kind cannot measure."""
    kind = perturbation.kind
    return CategoryDrift(
        category=perturbation.category,
        kind=kind,
        perturbation=str(perturbation),
        description=describe_perturbation(perturbation),
        measured_on=MEASURED_ON[kind],
        samples=samples,
        not_applicable=dict(NOT_APPLICABLE.get(kind, {})),
    )


@dataclass
class Reference:
    """The clean renders of the stored frames by a plain env, their encodings and the clean future's."""

    frames: list[StoredFrame]
    resolution: int
    now: Rendered
    encoded: Encoded
    future: torch.Tensor
    chunks: torch.Tensor


def measure_visual(plan: DriftPlan, vision: Any, ref: Reference, perturbation: Perturbation) -> CategoryDrift:
    """A visual category on the stored frames (see module docstring)."""
    clean_images, perturbed_images = render_stored(plan, perturbation, ref.frames, ref.resolution)
    same = clean_images.same_images(ref.now)
    clean = ref.encoded if same else encode(plan, vision, clean_images)
    perturbed = encode(plan, vision, perturbed_images)
    result = category_result(plan, perturbation, len(ref.frames))
    episodes = [frame.ref.demo_key for group in by_task(ref.frames).values() for frame in group]  # render order
    result.representations = representation_drift(plan, clean, perturbed, episodes)
    result.imagination = imagination_drift(plan, clean, perturbed, ref, episodes)
    result.localisation = localisation_drift(plan, clean, perturbed, (clean_images, perturbed_images), episodes)
    result.checks = {"clean_render_equals_plain_env": same}
    return result


def measure_physical(plan: DriftPlan, vision: Any, perturbation: Perturbation, resolution: int) -> CategoryDrift:
    """A physical category on fresh starts (see module docstring)."""
    starts = start_seeds(plan, len(plan.chosen))
    clean_images, perturbed_images = render_starts(plan, perturbation, starts, resolution)
    clean, perturbed = encode(plan, vision, clean_images), encode(plan, vision, perturbed_images)
    result = category_result(plan, perturbation, len(starts))
    result.representations = representation_drift(plan, clean, perturbed, None)  # one sample per start
    result.localisation = localisation_drift(plan, clean, perturbed, (clean_images, perturbed_images), None)
    result.checks = {"starts": [{"task": task, "seed": seed} for task, seed in starts]}
    return result


def measure_language(plan: DriftPlan, text: Any, perturbation: Perturbation) -> CategoryDrift:
    """The text tokens of each held-out phrasing against the training instruction's (mean-pooled cosine).

    ``cosine`` is over the phrasings the probe's level draws from (``LANGUAGE_LEVELS``), ``cosine_all``
    over every held-out phrasing; each row says whether it is one of the level's (``at_level``).
    """
    from eva_lab.agent import text_tokens
    from eva_lab.envs.perturb import LANGUAGE_LEVELS, language_variants

    max_tokens, rows = plan.config.text.max_tokens, []
    for task, training in dict.fromkeys((e.task, e.instruction) for e in plan.episodes):
        reference = text_tokens(text, training, max_tokens).double().mean(dim=0, keepdim=True)
        for i, variant in enumerate(language_variants(task)):
            pooled = text_tokens(text, variant, max_tokens).double().mean(dim=0, keepdim=True)
            cosine = float(token_drift(reference[None], pooled[None])["cosine"][0])
            at_level = i in LANGUAGE_LEVELS[plan.level]
            rows.append(
                {"task": task, "training": training, "variant": variant, "at_level": at_level, "cosine": cosine}
            )
    result = category_result(plan, perturbation, sum(row["at_level"] for row in rows))
    result.text = {
        "encoder": plan.config.text.encoder,
        "pooling": "mean over the real tokens of each instruction",
        "cosine": over_episodes([row["cosine"] for row in rows if row["at_level"]], plan.seed),
        "cosine_all": over_episodes([row["cosine"] for row in rows], plan.seed),
        "variants": rows,
    }
    return result


@torch.no_grad()
def measure(plan: DriftPlan) -> tuple[list[CategoryDrift], list[FrameRef]]:
    """Every category of the plan, in :data:`CATEGORIES` order, and the stored frames measured."""
    from eva_lab.agent import frozen_encoders

    vision, text = frozen_encoders(plan.config.vision.encoder, plan.config.text.encoder)
    for model in plan.world_models.values():
        model.eval()
    frames, resolution = stored_frames(plan)
    ref = None
    results = []
    for category in (c for c in CATEGORIES if c in plan.categories):
        perturbation = Perturbation(category, plan.level, plan.seed)
        if perturbation.kind == "visual":
            ref = ref or reference(plan, vision, frames, resolution)
            results.append(measure_visual(plan, vision, ref, perturbation))
        elif perturbation.kind == "physical":
            results.append(measure_physical(plan, vision, perturbation, resolution))
        else:
            results.append(measure_language(plan, text, perturbation))
    return results, [frame.ref for frame in frames]


def reference(plan: DriftPlan, vision: Any, frames: list[StoredFrame], resolution: int) -> Reference:
    """The clean renders and encodings every visual category is compared against."""
    now, future = render_reference(plan, frames, resolution)
    encoded_future = encode(plan, vision, future).features
    chunks = torch.stack([frame.chunk for frame in frames])
    return Reference(frames, resolution, now, encode(plan, vision, now), encoded_future, chunks)


# -- write: the figure and the result ------------------------------------------------------------
def bar_values(category: CategoryDrift, names: Sequence[str], metric: str) -> list[tuple[str, float, float, float]]:
    """(representation, value, low, high) bars of one category: 1 - cosine or the relative L1."""
    bars = []
    for key in names:
        stats = category.representations.get(key, {}).get(metric)
        if stats is not None:
            value = (lambda x: 1.0 - x) if metric == "cosine" else (lambda x: x)
            low, high = sorted((value(stats["low"]), value(stats["high"])))
            bars.append((key, value(stats["mean"]), low, high))
    if metric == "cosine" and category.text is not None:
        stats = category.text["cosine"]
        bars.append(("text", 1.0 - stats["mean"], 1.0 - stats["high"], 1.0 - stats["low"]))
    return bars


COLOURS = {"raw": "#64748b", "stage1": "#3b82f6", "stage2": "#ea580c", "text": "#16a34a"}


def draw_figure(categories: Sequence[CategoryDrift], title: str) -> Any:
    """Per category, the drift (1 - cosine; relative L1) of each representation, with bootstrap intervals."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(max(6.0, 1.3 * len(categories) + 2.0), 5.6))
    axes = figure.subplots(2, 1, squeeze=True)
    keys = [*REPRESENTATIONS, "text"]
    width = 0.8 / len(keys)
    for ax, metric, label in zip(axes, ("cosine", "relative_l1"), ("1 - cosine", "relative L1")):
        for c, category in enumerate(categories):
            for key, value, low, high in bar_values(category, REPRESENTATIONS, metric):
                x = c + (keys.index(key) - (len(keys) - 1) / 2) * width
                error = [[max(0.0, value - low)], [max(0.0, high - value)]]
                ax.bar(x, value, width, color=COLOURS[key], yerr=error, capsize=2, label=LABELS[key])
        ax.set_xticks(range(len(categories)), [c.perturbation for c in categories], fontsize=8)
        ax.set_ylabel(label, fontsize=8)
        handles, names = ax.get_legend_handles_labels()
        unique = dict(zip(names, handles))
        if unique:
            ax.legend(unique.values(), unique.keys(), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    figure.suptitle(title, fontsize=8)
    return figure


SETTINGS_TEXT = {
    "cosine": "1 - ||u - v||^2 / 2 of the unit-normalised flattened tokens, clean vs perturbed",
    "l1": "mean |perturbed - clean| per element; relative_l1 divides by mean |clean|",
    "imagination": "mean |W(I, a_t:t+H) - E(clean o_t+H)| of the expert chunk, from the clean and the perturbed I",
    "copy_current": "mean |I - E(clean o_t+H)|: the current features taken as the prediction",
    "localisation": "activation mass on robot + objects (probes.heatmap.shares), mean over the views of a sample",
    "intervals": f"percentile bootstrap over samples, {N_BOOT} resamples, 95%; changes paired",
}


def write_probe(plan: DriftPlan, categories: list[CategoryDrift], measured: list[FrameRef]) -> tuple[DriftResult, Path]:
    """Draw ``probes/drift.png`` and write ``probes/drift.json``; returns the result and the JSON path."""
    run, config = plan.run, plan.config
    made_by = provenance(run, config, plan.sidecars, plan.seed)
    figure_path = run.probe_figure("drift")
    title = (
        f"representation drift, level {plan.level} | run {run.name} | preset {config.name} | {config.vision.encoder} "
        f"| {len(measured)} frames | commit {short_commit(made_by['commit'])}"
    )
    save_figure(draw_figure(categories, title), figure_path)
    result = DriftResult(
        frames=FrameSource(
            plan.source + f"; {len(measured)} frames evenly spaced among those with H expert actions ahead",
            tuple(e.key for e in plan.episodes),
            len(measured),
        ).to_dict(),
        measured=measured,
        level=plan.level,
        categories=categories,
        missing_checkpoints=plan.missing,
        figure=figure_path.name,
        settings={**SETTINGS_TEXT, "seed": plan.seed, "labels": LABELS, "measured_on": MEASURED_ON},
        provenance=made_by,
    )
    return result, write_result(run, "drift", result)


def run_probe(
    run: Path,
    categories: Sequence[str] = CATEGORIES,
    level: int = 1,
    frames: int = 24,
    stage1: str = "stage1",
    stage2: str = "stage2",
    seed: int = 0,
) -> tuple[DriftResult, Path]:
    """Representation drift of every category at ``level``; writes ``probes/drift.json`` and ``probes/drift.png``.

    ``seed`` picks the perturbations' draw and the bootstrap's. Plan (:func:`plan_probe`), compute
    (:func:`measure`), write (:func:`write_probe`); prints nothing.
    """
    plan = plan_probe(run, categories, level, frames, stage1, stage2, seed)
    categories_measured, measured = measure(plan)
    return write_probe(plan, categories_measured, measured)


# -- the command's table --------------------------------------------------------------------------
def _cell(category: CategoryDrift, key: str) -> str:
    stats = category.representations.get(key)
    if stats is None:
        return "-"
    return f"{stats['cosine']['mean']:.4f} / {stats['relative_l1']['mean']:.3f}"


def _imagination_cell(category: CategoryDrift) -> str:
    """The last world model's imagination error, clean -> perturbed."""
    if not category.imagination:
        return "n/a"
    row = list(category.imagination.values())[-1]
    return f"{row['clean']['mean']:.3f} -> {row['perturbed']['mean']:.3f}"


def _localisation_cell(category: CategoryDrift) -> str:
    row = category.localisation.get("raw")
    return "n/a" if row is None else f"{row['clean']['mean']:.1%} -> {row['perturbed']['mean']:.1%}"


def drift_table(result: DriftResult) -> Table:
    """Per category: cosine / relative L1 of each representation, the imagination and localisation changes."""
    table = Table(
        title=f"representation drift, level {result.level} ({result.frames['frames']} frames)",
        caption=reading_line(result.categories),
    )
    world_model = next((c.imagination for c in result.categories if c.imagination), {})
    imagination = f"{LABELS[list(world_model)[-1]]} imagination L1" if world_model else "imagination L1"
    columns = (
        *(f"{LABELS[k]} cos / rel L1" for k in REPRESENTATIONS),
        "text cos",
        imagination,
        "raw mass on robot+obj",
    )
    table.add_column("category")
    for column in columns:
        table.add_column(column, justify="right")
    for category in result.categories:
        text = "-" if category.text is None else f"{category.text['cosine']['mean']:.4f}"
        cells = [_cell(category, key) for key in REPRESENTATIONS]
        table.add_row(category.perturbation, *cells, text, _imagination_cell(category), _localisation_cell(category))
    return table


def _as_dict(category: CategoryDrift | dict[str, Any]) -> dict[str, Any]:
    return category if isinstance(category, dict) else vars(category)


def reading_line(categories: Sequence[CategoryDrift | dict[str, Any]]) -> str:
    """One line read off the numbers: where the raw features move most, whether c_t moves less there,
    and where the imagination error changes most. Accepts the result's categories or their JSON.
    """
    rows = [_as_dict(c) for c in categories if _as_dict(c)["representations"].get("raw")]
    if not rows:
        return "No image representation was measured (only language was asked for)."
    cosine = {r["perturbation"]: {k: v["cosine"]["mean"] for k, v in r["representations"].items()} for r in rows}
    worst = min(cosine, key=lambda name: cosine[name]["raw"])
    raw = cosine[worst]["raw"]
    line = f"The raw features move most under {worst} (cos {raw:.4f})"
    ct = next((key for key in ("stage2", "stage1") if key in cosine[worst]), None)
    if ct is not None:
        cos = cosine[worst][ct]
        verb = "less" if cos > raw else "more" if cos < raw else "as much"
        less = sum(c[ct] > c["raw"] for c in cosine.values() if ct in c)
        line += (
            f"; {LABELS[ct]} moves {verb} than the raw features there (cos {cos:.4f} vs {raw:.4f}) "
            f"and less in {less} of {len(cosine)} image categories"
        )
    return line + _imagination_clause([_as_dict(c) for c in categories]) + "."


def _imagination_clause(rows: list[dict[str, Any]]) -> str:
    changes = {r["perturbation"]: list(r["imagination"].items())[-1] for r in rows if r["imagination"]}
    if not changes:
        return ""
    name = max(changes, key=lambda n: abs(changes[n][1]["change"]["mean"]))
    key, row = changes[name]
    change = row["change"]
    return (
        f"; the {LABELS[key]} imagination error changes most under {name} "
        f"({change['mean']:+.4f} L1 [{change['low']:+.4f}, {change['high']:+.4f}])"
    )
