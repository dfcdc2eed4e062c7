"""The drift probe's computation (:mod:`probes.drift`): every category of a plan, measured.

Per-sample drift of tokens (cosine, L1, relative L1), the imagination error from clean and
perturbed features, the robot+objects activation mass, and the language drift of the text
tokens, each mean with its bootstrap interval over episodes and each change paired
(:func:`measure`; the module docstring of :mod:`probes.drift` says what each category is
measured on).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from eva_lab.encoders import encode_views
from eva_lab.envs.perturb import CATEGORIES, Perturbation
from eva_lab.stats.resampling import cluster_bootstrap, paired_mean_difference
from probes.drift_plan import MEASURED_ON, N_BOOT, NOT_APPLICABLE, CategoryDrift, DriftPlan
from probes.drift_render import (
    Rendered,
    StoredFrame,
    by_task,
    render_reference,
    render_starts,
    render_stored,
    start_seeds,
    stored_frames,
)
from probes.heatmap import FrameRef, shares
from probes.patch_norm import patch_activation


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
    """A visual category on the stored frames (see :mod:`probes.drift`)."""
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
    """A physical category on fresh starts (see :mod:`probes.drift`)."""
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

    ``cosine`` is over the phrasings the probe's level draws from (``language_levels(task)``), ``cosine_all``
    over every held-out phrasing; each row says whether it is one of the level's (``at_level``).
    """
    from eva_lab.agent import text_tokens
    from eva_lab.envs.perturb import language_levels, language_variants

    max_tokens, rows = plan.config.text.max_tokens, []
    for task, training in dict.fromkeys((e.task, e.instruction) for e in plan.episodes):
        reference = text_tokens(text, training, max_tokens).double().mean(dim=0, keepdim=True)
        for i, variant in enumerate(language_variants(task)):
            pooled = text_tokens(text, variant, max_tokens).double().mean(dim=0, keepdim=True)
            cosine = float(token_drift(reference[None], pooled[None])["cosine"][0])
            at_level = i in language_levels(task)[plan.level]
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
