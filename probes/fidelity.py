"""Action-conditioned latent future fidelity (paper Sec. 4.3, Table "latent fidelity", Figure 4).

Every evaluation frame o_t is paired with o_{t+H}, the observation after one complete chunk
(frames whose episode ends sooner are discarded). The full chunk imagines o_{t+H} (docs/architecture.md,
"Horizon of an imagination"), so each prediction below is compared with that observation.
Six conditions, all rendered by the same diagnostic decoder D:

* ``ceiling`` -- D(E(o_{t+H})), the true future features decoded: what D can show at best;
* ``copy_current`` -- I_f_hat = I_c, the current features as the prediction (nothing moves);
* ``mean_future`` -- the training set's mean future: per token and channel, the mean of E(o_{t+H})
  over every (o_t, o_{t+H}) pair of the run's TRAINING demonstrations, never the evaluation frames;
* ``gt_action`` -- W(I_c, a_{t:t+H}), the world model imagining the expert chunk;
* ``stage2_proposal`` -- W(I_c, a^0), the Stage 2 proposal's imagined future;
* ``stage3_refined`` -- W(I_c, a_hat), the future of the Stage 3 refined chunk.

The two references are the trivial predictors a world model must beat to have learned
action-conditioned dynamics: copying the present, and predicting the average future.

W is the imagination world model of the Stage 3 checkpoint (the co-trained Stage 2 WM, or the
Stage 1 WM for ``wm-stage1`` variants); proposals start from seeded noise. Metrics against the
raw future image: SSIM (torchmetrics, data_range=1.0, per image, averaged over views per frame);
a Frechet distance on the offline encoder's mean-pooled patch features of the images, labelled
with the extractor's name (real Inception FID only when torch-fidelity and its Inception weights
are on disk -- nothing is downloaded); KID on the same features with subsets no larger than the
sample; and, in latent space, the per-token cosine similarity and the L1 distance to the true
future features E(o_{t+H}). The Stage 2 -> Stage 3 change and GT-action minus each reference, per
frame, get paired bootstrap intervals that resample whole episodes (:func:`frame_episodes`). The raw
images come from the evaluation episodes' own demonstration file (:func:`probes.common.evaluation_demos`:
the held-out set's ``heldout/demos.h5`` when the run has one), so every decoded prediction is scored
against the very frame it predicts.

Latent error by horizon (``by_horizon``). For n in :data:`HORIZONS` up to H (and H itself), the
GT-action imagination of the n-action prefix (the rest padded with the stationary action, as
Stage 1 trains it: paper Sec. 3.3, ``future_pairs``) against E(o_{t+n}), next to copy-current
(I_c against E(o_{t+n})) and the training set's mean of E(o_{t+n}), with the paired per-frame
difference GT-action minus copy-current. Every n uses the main table's frames (those with
o_{t+H} observed), so the rows compare the same frames and the row n = H is the main table's
GT-action row.

The probe runs in three steps: plan (:func:`probes.fidelity_plan.plan_probe`: arguments, models,
which pairs, the training means), compute (:func:`probes.fidelity_collect.collect`, one batch of
pairs at a time, scored by :mod:`probes.fidelity_metrics`, then :func:`condition_metrics`,
:func:`stage_change`, :func:`reference_changes` and :func:`probes.fidelity_horizon.horizon_table`)
and write (:func:`write_probe`: the figure of :mod:`probes.fidelity_figure` and the JSON).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.config import EvaConfig
from eva_lab.stats.resampling import paired_mean_difference
from eva_lab.validate import positive_int
from probes.common import FrameSource, provenance, save_figure, short_commit, write_result
from probes.fidelity_collect import Collected, collect, per_frame_values
from probes.fidelity_figure import draw_figure
from probes.fidelity_horizon import horizon_table
from probes.fidelity_metrics import KID_MAX_SUBSET, KID_SUBSETS, frechet_distance, kernel_distance
from probes.fidelity_plan import (
    CONDITIONS,
    LABELS,
    METRICS,
    REFERENCES,
    ConditionMetrics,
    FidelityPlan,
    FidelityResult,
    HorizonTable,
    frame_episodes,
    plan_probe,
)


# -- compute: every condition's scores and the paired comparisons ---------------------------------
def condition_metrics(
    collected: Collected, values: dict[str, dict[str, np.ndarray | None]], seed: int
) -> list[ConditionMetrics]:
    """SSIM, FD, KID (seeded), Inception FID and latent distances of every condition, in ``CONDITIONS`` order."""
    real_features = torch.cat(collected.pooled["real"])
    conditions = []
    for c in CONDITIONS:
        fake = torch.cat(collected.pooled[c])
        kid, kid_std, _ = kernel_distance(real_features, fake, seed)
        ssim = values[c]["ssim"]
        conditions.append(
            ConditionMetrics(
                condition=c,
                label=LABELS[c],
                frames=int(ssim.size),
                images=int(fake.shape[0]),
                ssim=float(ssim.mean()),
                ssim_std=float(ssim.std()),
                fd=frechet_distance(real_features, fake),
                kid=kid,
                kid_std=kid_std,
                inception_fid=float(collected.inception[c].compute()) if collected.inception else None,
                latent_cosine=None if values[c]["cosine"] is None else float(values[c]["cosine"].mean()),
                latent_l1=None if values[c]["l1"] is None else float(values[c]["l1"].mean()),
            )
        )
    return conditions


def _paired(
    values: dict[str, dict[str, np.ndarray | None]], before: str, after: str, episodes: list[int], boot: dict
) -> dict[str, dict[str, float]]:
    """``after`` minus ``before`` per frame, for SSIM, latent L1 and latent cosine, with paired bootstrap intervals
    over ``episodes`` (``boot``: ``n_boot`` and ``seed``)."""
    return {
        name: paired_mean_difference(values[before][key], values[after][key], episodes, **boot).to_dict()
        for name, key in METRICS
    }


def stage_change(
    values: dict[str, dict[str, np.ndarray | None]], episodes: list[int], n_boot: int, seed: int
) -> dict[str, dict[str, float]]:
    """Stage 3 minus Stage 2 per-frame SSIM, latent L1 and cosine, each with a paired interval over episodes."""
    return _paired(values, "stage2_proposal", "stage3_refined", episodes, {"n_boot": n_boot, "seed": seed})


def reference_changes(
    values: dict[str, dict[str, np.ndarray | None]], episodes: list[int], n_boot: int, seed: int
) -> dict[str, dict[str, dict[str, float]]]:
    """GT-action minus each reference (copy-current, mean future), per frame, paired intervals over episodes."""
    boot = {"n_boot": n_boot, "seed": seed}
    return {reference: _paired(values, reference, "gt_action", episodes, boot) for reference in REFERENCES}


# -- write: the figure and the result -------------------------------------------------------------
@dataclass
class Measured:
    """Everything computed from the collected values: the table rows and the paired comparisons."""

    conditions: list[ConditionMetrics]
    stage2_to_stage3: dict[str, dict[str, float]]
    gt_action_vs_references: dict[str, dict[str, dict[str, float]]]
    by_horizon: HorizonTable


def metric_notes(config: EvaConfig, real_images: int, inception_note: str) -> dict[str, str]:
    """The ``metrics`` block of the result: how each number was computed."""
    encoder = config.vision.encoder
    return {
        "ssim": "torchmetrics SSIM, data_range=1.0, per image; mean over views per frame",
        "fd_label": f"FD ({encoder} pooled)",
        "fd": f"Frechet distance on mean-pooled {encoder} patch features, one sample per view image",
        "kid": f"torchmetrics KID on the same features, {KID_SUBSETS} subsets of {min(KID_MAX_SUBSET, real_images)}",
        "inception_fid": inception_note,
        "latent": "per-token cosine similarity (mean over tokens) and mean |z - E(o_t+H)| to the true future features",
        "references": "copy-current predicts I_c itself (decoded D(I_c)); mean future predicts, for every frame, the "
        "training demonstrations' mean of E(o_t+H) per token and channel (one image, decoded once, for every frame)",
        "change": "Stage 3 minus Stage 2, per frame, paired bootstrap 95% interval resampling whole episodes "
        "(frames within an episode are correlated)",
        "vs_references": "GT-action minus each reference, per frame, paired bootstrap 95% interval over episodes",
    }


def _settings(plan: FidelityPlan) -> dict[str, Any]:
    return {
        "checkpoint": plan.checkpoint,
        "imagination_world_model": "stage1"
        if plan.eva.imagine_world_model is not None
        else "checkpoint's own (stage 2 co-trained)",
        "proposal_steps": plan.eva.config.policy.euler_steps,
        "seed": plan.seed,
        "max_frames": plan.max_frames,
        "decoder": plan.decoder_used,
        "images": str(plan.demos),
    }


def write_probe(plan: FidelityPlan, collected: Collected, measured: Measured) -> tuple[FidelityResult, Path]:
    """Draw ``probes/fidelity.png`` and write ``probes/fidelity.json``; returns the result and the JSON path."""
    run, config, horizon, seed = plan.run, plan.config, plan.horizon, plan.seed
    made_by = provenance(run, config, {plan.checkpoint: plan.sidecar}, seed)
    figure_path = run.probe_figure("fidelity")
    title = (
        f"run {run.name} | preset {config.name} | {plan.checkpoint} | {config.vision.encoder} | seed {seed} "
        f"| commit {short_commit(made_by['commit'])}"
    )
    save_figure(draw_figure(collected.examples, config.vision.views, horizon, title), figure_path)
    real_images = sum(features.shape[0] for features in collected.pooled["real"])
    result = FidelityResult(
        frames=FrameSource(
            plan.source + f"; pairs (o_t, o_t+{horizon}), tails shorter than {horizon} discarded, "
            f"{len(plan.keep)} of {plan.total} pairs evenly spaced",
            tuple(e.key for e in plan.episodes),
            len(plan.keep),
        ).to_dict(),
        horizon=horizon,
        conditions=measured.conditions,
        stage2_to_stage3=measured.stage2_to_stage3,
        gt_action_vs_references=measured.gt_action_vs_references,
        by_horizon=measured.by_horizon,
        training=plan.training,
        metrics=metric_notes(config, real_images, collected.inception_note),
        figure=figure_path.name,
        settings=_settings(plan),
        provenance=made_by,
    )
    return result, write_result(run, "fidelity", result)


@torch.no_grad()
def run_probe(
    run_dir: Path,
    checkpoint: str = "stage3",
    max_frames: int | None = 512,
    examples: int = 2,
    seed: int = 0,
    batch_size: int = 64,
    n_boot: int = 10_000,
    decoder_cache: Path | None = None,
) -> tuple[FidelityResult, Path]:
    """Decode the six conditions for the run's evaluation pairs (o_t, o_t+H), and the latent error by horizon.

    Writes ``fidelity.json`` + ``.png``. Plan (:func:`plan_probe`), compute (:func:`collect`,
    :func:`condition_metrics`, :func:`stage_change`, :func:`reference_changes`,
    :func:`horizon_table`), write (:func:`write_probe`); prints nothing.
    """
    positive_int("batch_size", batch_size)
    positive_int("n_boot", n_boot)
    plan = plan_probe(run_dir, checkpoint, max_frames, examples, seed, decoder_cache)
    collected = collect(plan, batch_size)
    values = per_frame_values(collected)
    measured = Measured(
        conditions=condition_metrics(collected, values, seed),
        stage2_to_stage3=stage_change(values, frame_episodes(plan), n_boot, seed),
        gt_action_vs_references=reference_changes(values, frame_episodes(plan), n_boot, seed),
        by_horizon=horizon_table(plan, batch_size, n_boot),
    )
    return write_probe(plan, collected, measured)
