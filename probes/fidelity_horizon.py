"""The fidelity probe's latent error by horizon (:mod:`probes.fidelity`, ``by_horizon``).

For every prefix length n of :func:`probes.fidelity_plan.horizons`, the GT-action imagination of
the n-action prefix against E(o_t+n), next to copy-current and the training set's mean of
E(o_t+n), with the paired GT-action minus copy-current difference, on the main table's frames.
"""

from __future__ import annotations

import numpy as np
import torch

from eva_lab.data.samplers import future_pairs
from eva_lab.stats.resampling import paired_mean_difference
from probes.fidelity_metrics import latent_scores
from probes.fidelity_plan import (
    HORIZON_CONDITIONS,
    METRICS,
    FidelityPlan,
    HorizonRow,
    HorizonTable,
    frame_episodes,
    horizons,
)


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
