"""Chained imagination measured: every chain of every trajectory scored, then summarised per r.

Per chain and r (:func:`measure_trajectory`): the latent L1, MSE and per-token cosine of the
imagination I_hat_{t+rH} and of copy-current (I_t) against the encoded frame I_{t+rH}, and the SSIM
of their decodings by the run's diagnostic decoder (and of the decoder ceiling) against the true
frame image. Per source and r (:func:`source_rows`): every metric averaged per episode, then a 95%
percentile bootstrap over episodes, the differences paired by episode. :func:`measure` returns the
:class:`DreamResult` of a :class:`DreamPlan` with the decoded filmstrips (:mod:`probes.dream`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from eva_lab.agent import EvaAgent
from eva_lab.config import EvaConfig
from eva_lab.envs import eval_seed
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir
from eva_lab.stats.resampling import cluster_bootstrap, paired_mean_difference
from probes.common import FrameSource, evaluation_demos, provenance
from probes.dream_chain import (
    SOURCE_LABELS,
    Trajectory,
    demo_trajectories,
    imagine_next,
    rollout_trajectories,
)

PREDICTIONS: tuple[str, ...] = ("dream", "copy_current")
"""The latent predictions of I_{t+rH}: the chained imagination and the current features."""
SSIM_CONDITIONS: tuple[str, ...] = ("dream", "copy_current", "ceiling")
LABELS = {"dream": "chained imagination", "copy_current": "copy-current", "ceiling": "decoder ceiling"}
METRICS: tuple[str, ...] = ("latent_l1", "latent_mse", "latent_cosine", "ssim")
N_BOOT = 10_000
FIGURE, FILMSTRIP = "dream", "dream_filmstrip"


# -- measuring one trajectory --------------------------------------------------------------------
def image_ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM (data_range=1.0) per image of ``(B, views, 3, R, R)`` images, averaged over views: ``(B,)``."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    values = structural_similarity_index_measure(
        pred.flatten(0, 1).clamp(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none"
    )
    return values.reshape(pred.shape[0], pred.shape[1]).mean(dim=1)


def latent_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, np.ndarray]:
    """Per sample: mean |pred - target|, mean squared error, and the mean per-token cosine similarity."""
    diff = pred.double() - target.double()
    return {
        "latent_l1": diff.abs().mean(dim=(1, 2)).numpy(),
        "latent_mse": (diff**2).mean(dim=(1, 2)).numpy(),
        "latent_cosine": F.cosine_similarity(pred.double(), target.double(), dim=-1).mean(dim=1).numpy(),
    }


@dataclass
class Samples:
    """Per-chain values of one source: ``episode``, ``start`` and ``r`` index them; ``values[condition][metric]``."""

    episode: list[int] = field(default_factory=list)
    start: list[int] = field(default_factory=list)
    r: list[int] = field(default_factory=list)
    values: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {c: {m: [] for m in METRICS} for c in SSIM_CONDITIONS}
    )

    def add(self, episode: int, starts: Sequence[int], r: int, scores: dict[str, dict[str, np.ndarray]]) -> None:
        self.episode += [episode] * len(starts)
        self.start += list(starts)
        self.r += [r] * len(starts)
        for condition, metrics in scores.items():
            for metric, values in metrics.items():
                self.values[condition][metric] += [float(v) for v in values]


@dataclass
class Strip:
    """A decoded filmstrip: ``imagined`` / ``real`` ``(R+1, views, 3, R_px, R_px)`` at r = 0..R, SSIM per r >= 1."""

    label: str
    imagined: torch.Tensor
    real: torch.Tensor
    ssim: list[float]


@torch.no_grad()
def measure_trajectory(
    plan: DreamPlan, trajectory: Trajectory, episode: int, out: Samples, strip: bool
) -> Strip | None:
    """Every chain of one trajectory into ``out``; the decoded chain from its first point when ``strip``."""
    from decoders.model import images_to_tensor

    config, agent = plan.config, plan.agent
    starts = list(range(min(trajectory.points - 1, plan.starts or trajectory.points)))
    if not starts:
        return None
    chunks = torch.stack([agent.prefix_chunk(c, agent.horizon) for c in trajectory.chunks]).to(agent.device)
    real = images_to_tensor(trajectory.images, config.vision.views, config.vision.resolution)
    decoded_true = plan.decoder(trajectory.features)
    current = trajectory.features[starts].to(agent.device)
    imagined, scores = [decoded_true[0]], []
    for r in range(1, plan.chains + 1):
        active = [p for p in starts if p + r < trajectory.points]
        if not active:
            break
        current = imagine_next(agent.model.imaginer, current[: len(active)], chunks[[p + r - 1 for p in active]])
        target = [p + r for p in active]
        dreamed = plan.decoder(current.cpu())
        ssim = {
            "dream": image_ssim(dreamed, real[target]),
            "copy_current": image_ssim(decoded_true[active], real[target]),
            "ceiling": image_ssim(decoded_true[target], real[target]),
        }
        latent = {
            "dream": latent_errors(current.cpu(), trajectory.features[target]),
            "copy_current": latent_errors(trajectory.features[active], trajectory.features[target]),
        }
        out.add(episode, active, r, {c: {**latent.get(c, {}), "ssim": ssim[c].double().numpy()} for c in ssim})
        imagined.append(dreamed[0])
        scores.append(float(ssim["dream"][0]))
    if not strip:
        return None
    label = f"{SOURCE_LABELS[trajectory.source]}: {trajectory.key} ({trajectory.task}), t = 0"
    return Strip(label, torch.stack(imagined), real[: len(imagined)], scores)


# -- statistics ----------------------------------------------------------------------------------
def episode_means(samples: Samples, r: int, condition: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(episode ids, the mean of ``metric`` over each episode's chains at ``r``), episodes in first-seen order."""
    rs, episodes = np.asarray(samples.r), np.asarray(samples.episode)
    values = np.asarray(samples.values[condition][metric], dtype=np.float64)
    chosen = np.flatnonzero(rs == r)
    ids = np.asarray(list(dict.fromkeys(episodes[chosen].tolist())), dtype=int)
    return ids, np.array([values[chosen][episodes[chosen] == e].mean() for e in ids])


@dataclass
class DreamRow:
    """One source at one chain length r: n, the latent metrics per prediction, SSIM per condition, and
    the chained imagination minus copy-current per metric (paired by episode)."""

    source: str
    r: int
    steps_ahead: int
    episodes: int
    chains: int
    latent_l1: dict[str, dict[str, float]]
    latent_mse: dict[str, dict[str, float]]
    latent_cosine: dict[str, dict[str, float]]
    ssim: dict[str, dict[str, float]]
    dream_minus_copy: dict[str, dict[str, float]]


def source_rows(source: str, samples: Samples, chains: int, horizon: int, seed: int) -> list[DreamRow]:
    """One :class:`DreamRow` per chain length r that has at least one chain."""
    rows = []
    for r in range(1, chains + 1):
        if r not in samples.r:
            break
        means = {
            (c, m): episode_means(samples, r, c, m)[1]
            for c in SSIM_CONDITIONS
            for m in METRICS
            if m == "ssim" or c in PREDICTIONS
        }
        boot = {"n_boot": N_BOOT, "seed": seed}
        latent = {
            m: {c: cluster_bootstrap(means[c, m], **boot).to_dict() for c in PREDICTIONS}
            for m in METRICS
            if m != "ssim"
        }
        rows.append(
            DreamRow(
                source=source,
                r=r,
                steps_ahead=r * horizon,
                episodes=int(means["dream", "ssim"].size),
                chains=samples.r.count(r),
                **latent,
                ssim={c: cluster_bootstrap(means[c, "ssim"], **boot).to_dict() for c in SSIM_CONDITIONS},
                dream_minus_copy={
                    m: paired_mean_difference(means["copy_current", m], means["dream", m], **boot).to_dict()
                    for m in METRICS
                },
            )
        )
    return rows


# -- plan, measure, write ------------------------------------------------------------------------
@dataclass
class DreamPlan:
    """What the probe measures: the agent (its world model and policy), the decoder and the settings."""

    run: RunDir
    config: EvaConfig
    checkpoint: str
    agent: EvaAgent
    decoder: Any
    sidecar: dict[str, Any]
    chains: int
    starts: int | None
    rollouts: int
    settings: DecisionSettings
    seed: int


@dataclass
class DreamResult:
    """Chained-imagination error against the number of chunks, per source (:mod:`probes.dream`).

    ``rows``: one :class:`DreamRow` per source and r; ``rollouts``: which closed-loop episodes were
    recorded (task, seed, success, points); ``figure`` / ``filmstrip``: the PNGs in ``probes/``.
    """

    frames: dict[str, Any]
    rollouts: dict[str, Any]
    horizon: int
    chains: int
    rows: list[DreamRow]
    metrics: dict[str, str]
    figure: str
    filmstrip: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def strip_choice(trajectories: Sequence[Trajectory], chains: int) -> int | None:
    """The first trajectory with the longest chain from t = 0 (up to ``chains``), or None when none has a chunk."""
    lengths = [min(chains, t.points - 1) for t in trajectories]
    return None if not lengths or max(lengths) == 0 else lengths.index(max(lengths))


def measure_source(plan: DreamPlan, trajectories: Sequence[Trajectory], progress: bool) -> tuple[Samples, Strip | None]:
    """Every chain of every trajectory of one source, and the filmstrip of the chosen trajectory."""
    samples, strip, chosen = Samples(), None, strip_choice(trajectories, plan.chains)
    label = f"dream {trajectories[0].source}" if trajectories else "dream"
    for e, trajectory in enumerate(tqdm(trajectories, desc=label, unit="episode", disable=not progress)):
        made = measure_trajectory(plan, trajectory, e, samples, strip=e == chosen)
        strip = made or strip
    return samples, strip


def _metric_notes(config: EvaConfig) -> dict[str, str]:
    horizon = config.action.horizon
    return {
        "chain": f"I_hat_t+H = W(I_t, a_t:t+H); I_hat_t+(r+1)H = W(I_hat_t+rH, a_t+rH:t+(r+1)H), H = {horizon}, "
        "under the actions actually executed (normalised with the run's normaliser)",
        "latent": "mean |pred - I_t+rH| (L1), mean squared error, and the mean per-token cosine similarity",
        "ssim": "torchmetrics SSIM, data_range=1.0, per image, mean over views; decoded by the run's decoder "
        "against the true frame image (resized to the encoder resolution)",
        "copy_current": "I_t as the prediction of I_t+rH (decoded D(I_t))",
        "ceiling": "D(I_t+rH), the decoded true features",
        "intervals": "per episode mean over its chains, then a 95% percentile bootstrap over episodes; "
        "differences (chained imagination minus copy-current) paired by episode",
    }


@torch.no_grad()
def measure(plan: DreamPlan, progress: bool) -> tuple[DreamResult, list[Strip]]:
    """The result (with the figure names run_probe writes) and the filmstrips of each source."""
    run, config = plan.run, plan.config
    demos, source = demo_trajectories(run, config)
    tasks = list(dict.fromkeys(t.task for t in demos))
    resolution = int(next(iter(demos[0].images.values())).shape[1])
    rollouts = rollout_trajectories(plan.agent, tasks, plan.rollouts, plan.settings, resolution, progress)
    rows, strips = [], []
    for name, trajectories in (("demos", demos), ("rollouts", rollouts)):
        samples, strip = measure_source(plan, trajectories, progress)
        rows += source_rows(name, samples, plan.chains, config.action.horizon, plan.seed)
        strips += [strip] if strip is not None else []
    made_by = provenance(run, config, {plan.checkpoint: plan.sidecar}, plan.seed)
    result = DreamResult(
        frames=FrameSource(source, tuple(t.key for t in demos), sum(t.points for t in demos)).to_dict(),
        rollouts={
            "split": "test",
            "episodes": [{"key": t.key, "task": t.task, "success": t.success, "points": t.points} for t in rollouts],
            "seeds": [eval_seed(i) for i in range(plan.rollouts)],
            "successes": sum(bool(t.success) for t in rollouts),
        },
        horizon=config.action.horizon,
        chains=plan.chains,
        rows=rows,
        metrics=_metric_notes(config),
        figure=f"{FIGURE}.png",
        filmstrip=f"{FILMSTRIP}.png",
        settings={
            "checkpoint": plan.checkpoint,
            "chains": plan.chains,
            "starts": plan.starts,
            "rollouts_per_task": plan.rollouts,
            "execute": plan.settings.execute,
            "max_steps": plan.settings.max_steps,
            "mode": plan.settings.mode,
            "images": str(evaluation_demos(run)),
        },
        provenance=made_by,
    )
    return result, strips
