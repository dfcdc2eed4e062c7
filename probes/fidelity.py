"""Action-conditioned latent future fidelity (paper Sec. 4.3, Table "latent fidelity", Figure 4).

Every evaluation frame o_t is paired with o_{t+H}, the observation after one complete chunk
(frames whose episode ends sooner are discarded). The full chunk imagines o_{t+H} (docs/architecture.md,
"Horizon of an imagination"), so each imagination below is compared with that observation.
Four conditions, all rendered by the same diagnostic decoder D:

* ``ceiling`` -- D(E(o_{t+H})), the true future features decoded: what D can show at best;
* ``gt_action`` -- W(I_c, a_{t:t+H}), the world model imagining the expert chunk;
* ``stage2_proposal`` -- W(I_c, a^0), the Stage 2 proposal's imagined future;
* ``stage3_refined`` -- W(I_c, a_hat), the future of the Stage 3 refined chunk.

W is the imagination world model of the Stage 3 checkpoint (the co-trained Stage 2 WM, or the
Stage 1 WM for ``wm-stage1`` variants); proposals start from seeded noise. Metrics against the
raw future image: SSIM (torchmetrics, data_range=1.0, per image, averaged over views per frame);
a Frechet distance on the offline encoder's mean-pooled patch features of the images, labelled
with the extractor's name (real Inception FID only when torch-fidelity and its Inception weights
are on disk -- nothing is downloaded); KID on the same features with subsets no larger than the
sample; and, in latent space, the per-token cosine similarity and the L1 distance to the true
future features E(o_{t+H}). The Stage 2 -> Stage 3 change of the per-frame SSIM and latent
distances gets a paired bootstrap interval.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import future_pairs
from probes.common import (
    FrameSource,
    evaluation_episodes,
    open_run,
    paired_mean_difference,
    provenance,
    save_figure,
    short_commit,
    write_result,
)

CONDITIONS: tuple[str, ...] = ("ceiling", "gt_action", "stage2_proposal", "stage3_refined")
LABELS = {
    "ceiling": "Decoder ceiling D(E(o_t+H))",
    "gt_action": "GT-action imagination",
    "stage2_proposal": "Stage 2 proposal imagination",
    "stage3_refined": "Stage 3 refined-action imagination",
}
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
        warnings.filterwarnings(
            "ignore", message=".*will save all extracted features in buffer"
        )  # a few hundred rows here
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
class FidelityResult:
    frames: dict[str, Any]
    horizon: int
    conditions: list[ConditionMetrics]
    stage2_to_stage3: dict[str, dict[str, float]]
    metrics: dict[str, Any]
    figure: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def selected_rows(total: int, max_frames: int | None) -> np.ndarray:
    """Indices of at most ``max_frames`` pairs, evenly spaced over ``total``."""
    if max_frames is None or max_frames >= total:
        return np.arange(total)
    if max_frames <= 0:
        raise ValueError(f"max_frames must be a positive count or None, got {max_frames!r}")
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


@torch.no_grad()
def run_probe(
    run_dir: Path,
    checkpoint: str = "stage3",
    max_frames: int | None = 512,
    examples: int = 2,
    seed: int = 0,
    batch_size: int = 64,
    n_boot: int = 10_000,
) -> tuple[FidelityResult, Path]:
    """Decode the four conditions for the run's evaluation pairs (o_t, o_t+H); writes ``probes/fidelity.json`` + ``fidelity.png``."""
    from decoders import load_decoder
    from eva_lab.encoders import vision_encoder
    from eva_lab.train.load import load_eva

    if examples < 1:
        raise ValueError(f"examples must be at least 1 (rows of the decoded-future figure), got {examples!r}")
    run, config = open_run(run_dir)
    decoder = load_decoder(run.root)
    if decoder is None:
        raise ValueError(
            f"{run.root} has no diagnostic decoder; train it with `eva-lab decoder train --run {run.root}`"
        )
    eva, sidecar = load_eva(run.root, checkpoint)
    if eva.refiner is None:
        raise ValueError(
            f"checkpoint {checkpoint!r} has no refiner; the fidelity probe needs a Stage 3 checkpoint (e.g. stage3)"
        )
    horizon = config.action.horizon
    episodes, source = evaluation_episodes(run, config)
    normalizer = ActionNormalizer.load(run.normalization)
    total = sum(max(0, e.length - horizon) for e in episodes)
    if total == 0:
        raise ValueError(f"no evaluation frame has an observation {horizon} steps later; the episodes are too short")
    keep = set(selected_rows(total, max_frames).tolist())
    ordered = sorted(keep)
    example_rows = {ordered[int((k + 0.5) * len(ordered) / examples)] for k in range(examples)}
    encoder = vision_encoder(config.vision.encoder)
    inception_ok, inception_note = inception_status()
    inception = {}
    if inception_ok:
        from torchmetrics.image.fid import FrechetInceptionDistance

        inception = {c: FrechetInceptionDistance(feature=2048, normalize=True) for c in CONDITIONS}
    generator = torch.Generator().manual_seed(seed)
    per_frame: dict[str, dict[str, list[torch.Tensor]]] = {c: {"ssim": [], "cosine": [], "l1": []} for c in CONDITIONS}
    pooled: dict[str, list[torch.Tensor]] = {c: [] for c in ("real", *CONDITIONS)}
    figure_examples: list[dict[str, Any]] = []
    row = 0
    with DemoFile(run.demos) as demos:
        for batch in future_pairs(episodes, horizon, config, normalizer, batch_size):
            size = batch["current"].shape[0]
            pick = torch.tensor([i for i in range(size) if row + i in keep], dtype=torch.long)
            rows = [row + i for i in pick.tolist()]
            row += size
            if len(pick) == 0:
                continue
            features, future, actions = batch["current"][pick], batch["future"][pick], batch["actions"][pick]
            text, text_mask = batch["text"][pick], batch["text_mask"][pick]
            keys = [episodes[int(e)].key for e in batch["episode"][pick]]
            ts = batch["t"][pick].tolist()
            noise = torch.randn(len(pick), horizon, config.action.dim, generator=generator)
            decision = eva.act(features, text, text_mask, noise=noise, mode="refined")
            state = eva.imaginer.encode_current(features)
            latents = {
                "gt_action": eva.imaginer.imagine(state, actions),
                "stage2_proposal": decision.proposal_future,
                "stage3_refined": eva.imaginer.imagine(state, decision.refined),
            }
            decoded = {"ceiling": decoder(future), **{c: decoder(z) for c, z in latents.items()}}
            real = _images(demos, keys, [t + horizon for t in ts], config)
            pooled["real"].append(_pooled(encoder, real))
            ssim = {condition: _ssim(images, real) for condition, images in decoded.items()}
            for condition, images in decoded.items():
                per_frame[condition]["ssim"].append(ssim[condition].mean(dim=1))
                pooled[condition].append(_pooled(encoder, images))
                if inception:
                    inception[condition].update(real.flatten(0, 1), real=True)
                    inception[condition].update(images.flatten(0, 1).clamp(0, 1), real=False)
            for condition, latent in latents.items():
                per_frame[condition]["cosine"].append(F.cosine_similarity(latent, future, dim=-1).mean(dim=1))
                per_frame[condition]["l1"].append((latent - future).abs().mean(dim=(1, 2)))
            for i, r in enumerate(rows):
                if r in example_rows:
                    current = _images(demos, [keys[i]], [ts[i]], config)[0]
                    figure_examples.append(
                        {
                            "demo_key": keys[i],
                            "t": ts[i],
                            "images": {"current": current, "raw": real[i], **{c: decoded[c][i] for c in CONDITIONS}},
                            "ssim": {c: ssim[c][i].tolist() for c in CONDITIONS},
                        }
                    )

    real_features = torch.cat(pooled["real"])
    conditions = []
    values = {c: {k: torch.cat(v).double().numpy() if v else None for k, v in per_frame[c].items()} for c in CONDITIONS}
    for c in CONDITIONS:
        fake = torch.cat(pooled[c])
        kid, kid_std, subset = kernel_distance(real_features, fake, seed)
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
                inception_fid=float(inception[c].compute()) if inception else None,
                latent_cosine=None if values[c]["cosine"] is None else float(values[c]["cosine"].mean()),
                latent_l1=None if values[c]["l1"] is None else float(values[c]["l1"].mean()),
            )
        )
    change = {
        metric: paired_mean_difference(
            values["stage2_proposal"][metric], values["stage3_refined"][metric], n_boot=n_boot, seed=seed
        )
        for metric in ("ssim", "l1", "cosine")
    }
    made_by = provenance(run, config, {checkpoint: sidecar}, seed)
    figure_path = run.probes / "fidelity.png"
    title = f"run {run.name} | preset {config.name} | {checkpoint} | {config.vision.encoder} | seed {seed} | commit {short_commit(made_by['commit'])}"
    save_figure(draw_figure(figure_examples, config.vision.views, horizon, title), figure_path)
    result = FidelityResult(
        frames=FrameSource(
            source
            + f"; pairs (o_t, o_t+{horizon}), tails shorter than {horizon} discarded, {len(keep)} of {total} pairs evenly spaced",
            tuple(e.key for e in episodes),
            len(keep),
        ).to_dict(),
        horizon=horizon,
        conditions=conditions,
        stage2_to_stage3={"ssim": change["ssim"], "latent_l1": change["l1"], "latent_cosine": change["cosine"]},
        metrics={
            "ssim": "torchmetrics SSIM, data_range=1.0, per image; mean over views per frame",
            "fd_label": f"FD ({config.vision.encoder} pooled)",
            "fd": f"Frechet distance on mean-pooled {config.vision.encoder} patch features, one sample per view image",
            "kid": f"torchmetrics KID on the same features, {KID_SUBSETS} subsets of {min(KID_MAX_SUBSET, real_features.shape[0])}",
            "inception_fid": inception_note if inception_ok else f"not computed: {inception_note}",
            "latent": "per-token cosine similarity (mean over tokens) and mean |z - E(o_t+H)| to the true future features",
            "change": "Stage 3 minus Stage 2, per frame, paired bootstrap 95% interval (frames within an episode are correlated)",
        },
        figure=figure_path.name,
        settings={
            "checkpoint": checkpoint,
            "imagination_world_model": "stage1"
            if eva.imagine_world_model is not None
            else "checkpoint's own (stage 2 co-trained)",
            "proposal_steps": eva.config.policy.euler_steps,
            "seed": seed,
            "max_frames": max_frames,
            "decoder": "checkpoints/decoder.safetensors",
        },
        provenance=made_by,
    )
    return result, write_result(run, "fidelity", result)
