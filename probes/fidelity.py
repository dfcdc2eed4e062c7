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

The probe runs in three steps: plan (:func:`plan_probe`: arguments, models, which pairs, the
training means), compute (:func:`collect`, one batch of pairs at a time, then
:func:`condition_metrics`, :func:`stage_change`, :func:`reference_changes` and :func:`horizon_table`) and write
(:func:`write_probe`: the figure and the JSON).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import future_pairs
from eva_lab.futures import mean_future
from eva_lab.model.eva import Eva
from eva_lab.run import RunDir
from eva_lab.stats import paired_mean_difference
from eva_lab.validate import int_at_least, non_negative_int, optional_positive_int, path_component, positive_int
from probes.common import (
    FrameSource,
    evaluation_demos,
    evaluation_episodes,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)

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
INCEPTION_WEIGHTS = "weights-inception-2015-12-05-6726825d.pth"
"""torch-fidelity's Inception file name under ``torch.hub.get_dir()/checkpoints``."""
KID_SUBSETS = 100
KID_MAX_SUBSET = 1000


class _Precomputed(nn.Module):
    """Identity "feature extractor" so torchmetrics' FID / KID run on features computed once."""

    def __init__(self, num_features: int):
        super().__init__()
        self.num_features = num_features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features


def inception_status() -> tuple[bool, str]:
    """Whether real Inception FID can run offline here, and why (not)."""
    from torchmetrics.utilities.imports import _TORCH_FIDELITY_AVAILABLE

    if not _TORCH_FIDELITY_AVAILABLE:
        return False, "torch-fidelity is not installed, so torchmetrics has no Inception network"
    weights = Path(torch.hub.get_dir()) / "checkpoints" / INCEPTION_WEIGHTS
    if not weights.is_file():
        return False, f"Inception weights are not on disk ({weights}); they are never downloaded"
    return True, f"Inception weights at {weights}"


def frechet_distance(real: torch.Tensor, fake: torch.Tensor) -> float:
    """Frechet distance between Gaussians fitted to two feature sets (torchmetrics' FID formula)."""
    from torchmetrics.image.fid import FrechetInceptionDistance

    metric = FrechetInceptionDistance(feature=_Precomputed(real.shape[1]))
    metric.update(real.double(), real=True)
    metric.update(fake.double(), real=False)
    return float(metric.compute())


def kernel_distance(real: torch.Tensor, fake: torch.Tensor, seed: int) -> tuple[float, float, int]:
    """KID (mean, std over subsets) and the subset size, at most the sample size."""
    from torchmetrics.image.kid import KernelInceptionDistance

    subset = min(KID_MAX_SUBSET, real.shape[0], fake.shape[0])
    with warnings.catch_warnings():
        # a few hundred rows here, so the buffer of extracted features stays small
        warnings.filterwarnings("ignore", message=".*will save all extracted features in buffer")
        metric = KernelInceptionDistance(feature=_Precomputed(real.shape[1]), subsets=KID_SUBSETS, subset_size=subset)
    metric.update(real.double(), real=True)
    metric.update(fake.double(), real=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mean, std = metric.compute()
    return float(mean), float(std), subset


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


def _images(demos: DemoFile, keys: list[str], ts: list[int], config: EvaConfig) -> torch.Tensor:
    from decoders.model import images_to_tensor

    frames = {view: np.stack([demos.read_images(k, view, t) for k, t in zip(keys, ts)]) for view in config.vision.views}
    return images_to_tensor(frames, config.vision.views, config.vision.resolution)


def _pooled(encoder: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """Mean-pooled patch features ``(B * views, d_v)`` of ``(B, views, 3, R, R)`` images."""
    return encoder(images.flatten(0, 1).clamp(0, 1)).mean(dim=1)


def _ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM (data_range=1.0) of every image: ``(B, views)``."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    values = structural_similarity_index_measure(
        pred.flatten(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none"
    )
    return values.reshape(pred.shape[0], pred.shape[1])


def _to_rgb(image: torch.Tensor) -> np.ndarray:
    return image.clamp(0, 1).permute(1, 2, 0).numpy()


def draw_figure(examples: list[dict[str, Any]], views: tuple[str, ...], horizon: int, title: str) -> Any:
    """The paper's Figure 4 layout per example and view: current, raw future, decoded future, three imaginations."""
    from matplotlib.figure import Figure

    columns = [
        ("current", "current o_t"),
        ("raw", f"raw future o_t+{horizon}"),
        ("ceiling", "decoded future"),
        ("gt_action", "GT-action imagination"),
        ("stage2_proposal", "Stage 2 proposal"),
        ("stage3_refined", "Stage 3 refinement"),
    ]
    rows = [(example, v, view) for example in examples for v, view in enumerate(views)]
    figure = Figure(figsize=(2.0 * len(columns), 2.2 * len(rows) + 0.4))
    axes = figure.subplots(len(rows), len(columns), squeeze=False)
    for ax_row, (example, v, view) in zip(axes, rows):
        for ax, (key, label) in zip(ax_row, columns):
            ax.imshow(_to_rgb(example["images"][key][v]))
            if key in example["ssim"]:
                label += f"\nSSIM {example['ssim'][key][v]:.3f}"
            elif key == "current":
                label += f"\n{example['demo_key']} t={example['t']} {view}"
            ax.set_title(label, fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
    figure.suptitle(title, fontsize=8)
    return figure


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


# -- compute: decode every condition, batch by batch ----------------------------------------------
@dataclass
class Collected:
    """Per-frame SSIM / latent values, pooled encoder features per condition and the figure's examples.

    ``constant`` holds the decoded image ``(views, 3, R, R)`` and its pooled features ``(views, d_v)``
    of a prediction that is the same for every frame (the mean future): decoded and encoded once.
    """

    per_frame: dict[str, dict[str, list[torch.Tensor]]]
    pooled: dict[str, list[torch.Tensor]]
    examples: list[dict[str, Any]]
    inception: dict[str, Any]
    inception_note: str
    constant: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)


def _inception_meters() -> tuple[dict[str, Any], str]:
    """Real Inception FID metrics per condition (empty when unavailable offline) and the JSON note."""
    inception_ok, inception_note = inception_status()
    if not inception_ok:
        return {}, f"not computed: {inception_note}"
    from torchmetrics.image.fid import FrechetInceptionDistance

    return {c: FrechetInceptionDistance(feature=2048, normalize=True) for c in CONDITIONS}, inception_note


def _picked(batch: dict[str, torch.Tensor], pick: torch.Tensor) -> dict[str, torch.Tensor]:
    names = ("current", "future", "actions", "text", "text_mask", "episode", "t")
    return {name: batch[name][pick] for name in names}


def latent_scores(latent: torch.Tensor, future: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per frame ``(B,)``: the mean per-token cosine similarity and the mean |latent - future| (tokens, channels)."""
    return {
        "cosine": F.cosine_similarity(latent, future, dim=-1).mean(dim=1),
        "l1": (latent - future).abs().mean(dim=(1, 2)),
    }


def predictions(plan: FidelityPlan, batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, Any]:
    """Every latent prediction of E(o_t+H) for one batch: the two references and the three imaginations.

    The decision is asked to imagine (``imagine=True``) because its ``proposal_future`` is read
    here even when the refiner would not need it.
    """
    eva, features = plan.eva, batch["current"]
    noise = torch.randn(features.shape[0], plan.horizon, plan.config.action.dim, generator=generator)
    decision = eva.act(features, batch["text"], batch["text_mask"], noise=noise, mode="refined", imagine=True)
    state = eva.imaginer.encode_current(features)
    return {
        "copy_current": features,
        "mean_future": plan.means[plan.horizon].expand_as(batch["future"]),
        "gt_action": eva.imaginer.imagine(state, batch["actions"]),
        "stage2_proposal": decision.proposal_future,
        "stage3_refined": eva.imaginer.imagine(state, decision.refined),
    }


def _score_images(
    decoded: dict[str, torch.Tensor], real: torch.Tensor, encoder: nn.Module, out: Collected
) -> dict[str, torch.Tensor]:
    """Per-frame SSIM, pooled features and Inception updates of every decoded condition; the SSIM per image."""
    out.pooled["real"].append(_pooled(encoder, real))
    ssim = {condition: _ssim(images, real) for condition, images in decoded.items()}
    for condition, images in decoded.items():
        out.per_frame[condition]["ssim"].append(ssim[condition].mean(dim=1))
        if condition in out.constant:
            out.pooled[condition].append(out.constant[condition][1].repeat(images.shape[0], 1))
        else:
            out.pooled[condition].append(_pooled(encoder, images))
        if out.inception:
            out.inception[condition].update(real.flatten(0, 1), real=True)
            out.inception[condition].update(images.flatten(0, 1).clamp(0, 1), real=False)
    return ssim


def measure_batch(
    plan: FidelityPlan,
    demos: DemoFile,
    batch: dict[str, torch.Tensor],
    rows: list[int],
    encoder: nn.Module,
    generator: torch.Generator,
    out: Collected,
) -> None:
    """Predict, decode and score one batch of chosen pairs (``rows``: their positions) into ``out``."""
    config, future = plan.config, batch["future"]
    keys = [plan.episodes[int(e)].key for e in batch["episode"]]
    ts = batch["t"].tolist()
    latents = predictions(plan, batch, generator)
    decoded = {"ceiling": plan.decoder(future)}
    for c, z in latents.items():
        decoded[c] = out.constant[c][0].expand(len(ts), -1, -1, -1, -1) if c in out.constant else plan.decoder(z)
    real = _images(demos, keys, [t + plan.horizon for t in ts], config)
    ssim = _score_images(decoded, real, encoder, out)
    for condition, latent in latents.items():
        for metric, value in latent_scores(latent, future).items():
            out.per_frame[condition][metric].append(value)
    for i, r in enumerate(rows):
        if r in plan.example_rows:
            out.examples.append(
                {
                    "demo_key": keys[i],
                    "t": ts[i],
                    "images": {
                        "current": _images(demos, [keys[i]], [ts[i]], config)[0],
                        "raw": real[i],
                        **{c: decoded[c][i] for c in CONDITIONS},
                    },
                    "ssim": {c: ssim[c][i].tolist() for c in CONDITIONS},
                }
            )


def collect(plan: FidelityPlan, batch_size: int) -> Collected:
    """Every chosen pair through :func:`measure_batch`, in ``future_pairs`` order (one noise draw per batch)."""
    from eva_lab.encoders import vision_encoder

    encoder = vision_encoder(plan.config.vision.encoder)
    inception, inception_note = _inception_meters()
    generator = torch.Generator().manual_seed(plan.seed)
    out = Collected(
        per_frame={c: {"ssim": [], "cosine": [], "l1": []} for c in CONDITIONS},
        pooled={c: [] for c in ("real", *CONDITIONS)},
        examples=[],
        inception=inception,
        inception_note=inception_note,
    )
    mean_image = plan.decoder(plan.means[plan.horizon][None])
    out.constant["mean_future"] = (mean_image[0], _pooled(encoder, mean_image))
    row = 0
    with DemoFile(plan.demos) as demos:
        for batch in future_pairs(plan.episodes, plan.horizon, plan.config, plan.normalizer, batch_size):
            size = batch["current"].shape[0]
            pick = torch.tensor([i for i in range(size) if row + i in plan.keep], dtype=torch.long)
            rows = [row + i for i in pick.tolist()]
            row += size
            if len(pick) == 0:
                continue
            measure_batch(plan, demos, _picked(batch, pick), rows, encoder, generator, out)
    return out


def per_frame_values(collected: Collected) -> dict[str, dict[str, np.ndarray | None]]:
    """``{condition: {"ssim" | "cosine" | "l1": float64 per-frame values, or None}}``."""
    return {
        c: {k: torch.cat(v).double().numpy() if v else None for k, v in collected.per_frame[c].items()}
        for c in CONDITIONS
    }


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


METRICS: tuple[tuple[str, str], ...] = (("ssim", "ssim"), ("latent_l1", "l1"), ("latent_cosine", "cosine"))
"""(result name, per-frame key) of the paired metrics."""


def frame_episodes(plan: FidelityPlan) -> list[int]:
    """The episode of each measured frame, in the order every per-frame value comes in (``future_pairs``:
    episode, then time), so the intervals resample whole episodes."""
    return [episode for episode, _ in sorted(plan.frames)]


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


# -- the latent error by horizon ------------------------------------------------------------------
def horizon_values(plan: FidelityPlan, n: int, batch_size: int) -> dict[str, dict[str, np.ndarray]]:
    """Per-frame latent L1 and cosine at prefix length n of :data:`HORIZON_CONDITIONS`, on the main table's frames.

    The GT-action chunk keeps the first n expert actions, padded with the stationary action as
    Stage 1 trains it (``future_pairs``, paper Sec. 3.3), so it imagines o_{t+n}; every
    prediction is compared with E(o_{t+n}). Frames come in ``future_pairs`` order, as in the main table.
    """
    imaginer = plan.eva.imaginer
    scores: dict[str, dict[str, list[torch.Tensor]]] = {c: {"l1": [], "cosine": []} for c in HORIZON_CONDITIONS}
    for batch in future_pairs(plan.episodes, n, plan.config, plan.normalizer, batch_size):
        pairs = zip(batch["episode"].tolist(), batch["t"].tolist())
        pick = torch.tensor([i for i, pair in enumerate(pairs) if pair in plan.frames], dtype=torch.long)
        if len(pick) == 0:
            continue
        current, future = batch["current"][pick], batch["future"][pick]
        latents = {
            "gt_action": imaginer.imagine(imaginer.encode_current(current), batch["actions"][pick]),
            "copy_current": current,
            "mean_future": plan.means[n].expand_as(future),
        }
        for condition, latent in latents.items():
            for metric, value in latent_scores(latent, future).items():
                scores[condition][metric].append(value)
    return {c: {m: torch.cat(v).double().numpy() for m, v in s.items()} for c, s in scores.items()}


def horizon_row(
    n: int, values: dict[str, dict[str, np.ndarray]], episodes: list[int], n_boot: int, seed: int
) -> HorizonRow:
    """Means per condition and the paired GT-action minus copy-current difference at prefix length n
    (interval over ``episodes``, each frame's)."""
    return HorizonRow(
        n=n,
        frames=int(values["gt_action"]["l1"].size),
        latent_l1={c: float(values[c]["l1"].mean()) for c in HORIZON_CONDITIONS},
        latent_cosine={c: float(values[c]["cosine"].mean()) for c in HORIZON_CONDITIONS},
        gt_minus_copy={
            name: paired_mean_difference(
                values["copy_current"][key], values["gt_action"][key], episodes, n_boot, seed
            ).to_dict()
            for name, key in METRICS[1:]
        },
    )


def horizon_table(plan: FidelityPlan, batch_size: int, n_boot: int) -> HorizonTable:
    """The latent-error-by-horizon table for every n of :func:`horizons` (see the module docstring)."""
    horizon, training = plan.horizon, plan.training
    return HorizonTable(
        frames=f"the main table's {len(plan.keep)} frames (o_t with o_t+{horizon} observed) at every n, "
        "so each row compares the same frames; each prediction is of o_t+n",
        mean_future=f"per token and channel, the mean of E(o_t+n) over every pair of the {training['demos']} "
        f"training demonstrations ({training['source']})",
        rows=[
            horizon_row(n, horizon_values(plan, n, batch_size), frame_episodes(plan), n_boot, plan.seed)
            for n in horizons(horizon)
        ],
    )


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
