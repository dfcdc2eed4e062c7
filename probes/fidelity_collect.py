"""The fidelity probe's pass over the chosen pairs (:mod:`probes.fidelity`): predict, decode, score.

One batch of pairs (o_t, o_t+H) at a time: the latent prediction of every condition, decoded by
the diagnostic decoder and scored against the raw future image (SSIM, pooled features for FD and
KID, Inception FID where it can run) and in latent space; the figure's examples kept on the way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.data.demos import DemoFile
from eva_lab.data.samplers import future_pairs
from probes.fidelity_metrics import image_ssim, inception_status, latent_scores, pooled_features
from probes.fidelity_plan import CONDITIONS, FidelityPlan


def _images(demos: DemoFile, keys: list[str], ts: list[int], config: EvaConfig) -> torch.Tensor:
    from decoders.model import images_to_tensor

    frames = {view: np.stack([demos.read_images(k, view, t) for k, t in zip(keys, ts)]) for view in config.vision.views}
    return images_to_tensor(frames, config.vision.views, config.vision.resolution)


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
    out.pooled["real"].append(pooled_features(encoder, real))
    ssim = {condition: image_ssim(images, real) for condition, images in decoded.items()}
    for condition, images in decoded.items():
        out.per_frame[condition]["ssim"].append(ssim[condition].mean(dim=1))
        if condition in out.constant:
            out.pooled[condition].append(out.constant[condition][1].repeat(images.shape[0], 1))
        else:
            out.pooled[condition].append(pooled_features(encoder, images))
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
    out.constant["mean_future"] = (mean_image[0], pooled_features(encoder, mean_image))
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
