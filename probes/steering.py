"""Steering c_t along a linear probe's direction: does the policy use what the probes find?

The linear probes (probes/linear.py) read the end-effector, object and goal positions from c_t.
Here a probe is fitted in c_t's own space -- ridge regression from the flattened N x d tokens
(centred on the training frames) to the quantity in cm, alpha by cross-validation over training
episodes (:func:`probes.ridge.episode_folds`) -- so that its weights W (D x 3) name directions of
c_t. Moving c_t by the least-norm offset with W^T offset = delta (:func:`steering_offset`) tells
the probe the quantity moved by delta cm along one axis; the offset is added at the hook point
``world_model.current_out`` (``eva_lab.model.hooks.run_with_patches``), so the flow policy and the
refiner read the steered c_t (the imagination attends to the world model's own cached current
tokens, unchanged).

At each held-out decision (probes/decisions.py) and dose delta in :data:`DOSES` (cm) the first
action of the proposal and of the refined chunk is recorded; its response is the change of the
action's component along the steered axis (normalised action units) from the unsteered decision.
The dose-response slope (units per cm, pooled least squares through the doses) carries a 95%
interval that resamples held-out episodes; the control steers along a random direction of the
same norm at every dose. Steering by zero changes nothing (bitwise).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.model.eva import Eva
from eva_lab.model.hooks import run_with_patches
from eva_lab.run import RunDir
from eva_lab.stats.formatting import interval_text
from eva_lab.stats.resampling import cluster_indices, resampled_interval
from eva_lab.validate import int_at_least
from probes.common import print_result, write_result
from probes.ridge import DEFAULT_ALPHAS, episode_folds
from probes.steering_loop import DOSE as CLOSED_LOOP_DOSE
from probes.steering_loop import closed_loop_slopes

DOSES = (-4.0, -2.0, 0.0, 2.0, 4.0)
QUANTITIES = ("goal", "ee", "object1")
AXES = ("x", "y", "z")
HOOK = "world_model.current_out"
N_BOOT = 2_000


def _dual_ridge(x: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge weights ``(D, C)`` of centred ``x`` ``(F, D)`` and ``y`` ``(F, C)`` in the dual (F x F) form."""
    gram = x @ x.T
    return x.T @ np.linalg.solve(gram + alpha * np.eye(len(x)), y)


def fit_direction(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0):
    """``(weights (D, C), alpha)``: the probe in c_t's space (module docstring), alpha by episode CV."""
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    fold = episode_folds(groups, folds, seed)
    errors = []
    for alpha in DEFAULT_ALPHAS:
        error = 0.0
        for k in np.unique(fold):
            held = fold == k
            w = _dual_ridge(xc[~held], yc[~held], alpha)
            error += float(((xc[held] @ w - yc[held]) ** 2).sum())
        errors.append(error)
    alpha = DEFAULT_ALPHAS[int(np.argmin(errors))]
    return _dual_ridge(xc, yc, alpha), alpha


def steering_offset(weights: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The least-norm ``(D,)`` offset whose probe reading moves by ``shift`` ``(C,)``: W (W^T W)^-1 shift."""
    return weights @ np.linalg.solve(weights.T @ weights, shift)


def first_actions(model: Eva, batch, offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The proposal's and the refined chunk's first actions ``(B, d_a)`` with ``offset`` added to c_t."""

    def decide():
        return model.act(batch.features, batch.text, batch.mask, noise=batch.noise)

    decision = run_with_patches(model, decide, {HOOK: lambda c_t: c_t + offset.to(c_t)})
    return decision.proposal[:, 0], decision.refined[:, 0]


def dose_slope(doses: np.ndarray, responses: np.ndarray, episodes: np.ndarray, seed: int) -> dict[str, float]:
    """Least-squares slope through the origin of response on dose, with its interval over episodes."""

    def slope(rows: np.ndarray) -> float:
        return float((doses[rows] * responses[rows]).sum() / max((doses[rows] ** 2).sum(), 1e-12))

    boot = [slope(rows) for rows in cluster_indices(episodes, N_BOOT, seed)]
    every = np.arange(len(doses))
    return resampled_interval(slope(every), boot, len(doses), len(set(episodes.tolist()))).to_dict()


@dataclass
class SteeringResult:
    """``quantities[q]``: the probe's alpha, the offset's norm per cm and per axis the four slopes
    (``proposal``, ``refined``, ``random_proposal``, ``random_refined``: {mean, low, high, ...})."""

    frames: dict[str, Any]
    episodes: int
    train_frames: int
    quantities: dict[str, dict[str, Any]]
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def _responses(model: Eva, batches, offsets: dict[str, np.ndarray], axis: int, seed: int) -> dict[str, dict]:
    """The four dose-response slopes of one axis (module docstring); ``offsets``: steered / random, per cm."""
    shape = batches[0].c_t.shape[1:]
    doses, owners, found = [], [], {k: [] for k in ("proposal", "refined", "random_proposal", "random_refined")}
    for b in batches:
        base = first_actions(model, b, torch.zeros(shape))
        for dose in (d for d in DOSES if d != 0):
            for kind, prefix in (("steered", ""), ("random", "random_")):
                offset = torch.from_numpy(dose * offsets[kind]).reshape(shape).float()
                moved = first_actions(model, b, offset)
                for name, now, then in zip(("proposal", "refined"), moved, base):
                    found[prefix + name].append((now - then)[:, axis].double().numpy())
            doses.append(np.full(len(b.episodes), dose))
            owners.append(b.episodes)
    dose, owner = np.concatenate(doses), np.concatenate(owners)
    return {k: dose_slope(dose, np.concatenate(v), owner, seed) for k, v in found.items()}


@dataclass(frozen=True)
class ProbeFit:
    """The linear probes a steering direction comes from, fitted on a run's training frames."""

    weights: dict[str, tuple[np.ndarray, float]]
    """Per quantity of :data:`QUANTITIES` that at least two training episodes have: its ridge weights and alpha."""
    train_frames: int
    task: str
    """The task of the first training episode (the closed-loop check's)."""


def fit_probes(run_dir: str | Path, world_model, max_train_frames: int, seed: int) -> ProbeFit:
    """Ridge probes of each quantity on c_t (``world_model``'s current tokens) over up to ``max_train_frames``
    training frames, with episode cross-validation (:func:`fit_direction`); the steering probe and the
    dashboard's Patch/Steer tab read their directions from here."""
    from probes.common import open_run
    from probes.linear_frames import frame_set, representation_rows, simulator_targets, split_episodes

    run, config = open_run(run_dir)
    train, _, _ = split_episodes(run, config)
    truth = simulator_targets(run.demos, [e.key for e in train], config.action.horizon, config.vision.resolution)
    frames = frame_set(train, truth, max_train_frames)
    x = representation_rows(frames, world_model).double().numpy()
    weights = {}
    for q in QUANTITIES:
        y = frames.targets[q]
        rows = ~np.isnan(y).any(axis=1)
        if np.unique(frames.episode[rows]).size >= 2:
            weights[q] = fit_direction(x[rows], y[rows], frames.episode[rows], seed=seed)
    return ProbeFit(weights=weights, train_frames=int(len(frames.t)), task=train[0].task)


def measure_steering(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    max_frames: int = 16,
    max_train_frames: int = 512,
    seed: int = 0,
    starts: int = 2,
    max_steps: int = 60,
) -> SteeringResult:
    """Dose-response slopes of the first actions for steering c_t along each probe's axes (module docstring)."""
    from probes.decisions import held_out_decisions

    int_at_least("max_train_frames", max_train_frames, 2, "an integer >= 2 (training frames of the probes)")
    int_at_least("starts", starts, 0, "an integer >= 0 (closed-loop starts; 0 skips them)")
    held = held_out_decisions(run_dir, checkpoint, max_frames, seed)
    fit = fit_probes(run_dir, held.model.world_model, max_train_frames, seed)
    rng, quantities = np.random.default_rng(seed), {}
    for q, (weights, alpha) in fit.weights.items():
        axes = {}
        for i, axis in enumerate(AXES):
            steered = steering_offset(weights, np.eye(len(AXES))[i])
            random = rng.standard_normal(steered.shape)
            random *= np.linalg.norm(steered) / np.linalg.norm(random)
            axes[axis] = _responses(held.model, held.batches, {"steered": steered, "random": random}, i, seed)
        norm = float(np.linalg.norm(steering_offset(weights, np.ones(len(AXES)) / np.sqrt(len(AXES)))))
        quantities[q] = {"alpha": float(alpha), "offset_norm_per_cm": norm, "axes": axes}
        if q == "goal" and starts:
            planar = {a: steering_offset(weights, np.eye(len(AXES))[i]) for i, a in enumerate(AXES[:2])}
            quantities[q]["closed_loop"] = closed_loop_slopes(
                run_dir, checkpoint, fit.task, planar, starts, max_steps, seed
            )
    return SteeringResult(
        frames=held.frames,
        episodes=len(set(held.episodes.tolist())),
        train_frames=fit.train_frames,
        quantities=quantities,
        settings={
            "checkpoint": checkpoint,
            "max_frames": max_frames,
            "doses_cm": list(DOSES),
            "seed": seed,
            "closed_loop": {"starts": starts, "max_steps": max_steps, "dose_cm": CLOSED_LOOP_DOSE},
        },
        provenance=held.provenance,
    )


def run_probe(run_dir: str | Path, **settings: Any) -> tuple[SteeringResult, Path]:
    """:func:`measure_steering`, written to ``probes/steering.json``."""
    result = measure_steering(run_dir, **settings)
    return result, write_result(RunDir(run_dir), "steering", result)


LABELS = {"goal": "goal position", "ee": "end-effector position", "object1": "object 1 position"}


def steering_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table: per probe and axis, the slopes (action units per cm) of the steered and the random direction."""
    headers = ["probe", "axis", "proposal", "refined", "random: proposal", "random: refined", "n"]
    rows = []
    for q, part in data["quantities"].items():
        for axis, slopes in part["axes"].items():
            keys = ("proposal", "refined", "random_proposal", "random_refined")
            cells = [interval_text(slopes[k], digits=4, sign=True) for k in keys]
            rows.append([LABELS[q], axis, *cells, str(slopes["proposal"]["n"])])
    return headers, rows


def steering_reading(data: dict[str, Any]) -> str:
    """Per probe, on which axes the refined chunk's first action follows the steering beyond the random control."""
    if data["episodes"] < 2:
        return (
            "One held-out episode: its slopes have no interval, so no steering effect is claimed (n = 1 episode)."
            + closed_loop_reading(data)
        )
    parts = []
    for q, part in data["quantities"].items():
        moved = []
        for axis, slopes in part["axes"].items():
            s, r = slopes["refined"], slopes["random_refined"]
            apart = s["low"] > r["high"] or s["high"] < r["low"]
            if apart and (s["low"] > 0 or s["high"] < 0):
                moved.append(f"{axis} ({s['mean']:+.3g} per cm)")
        found = ", ".join(moved) if moved else "no axis, beyond the random direction of the same norm"
        parts.append(f"steering the {LABELS[q]} probe moves the refined chunk's first action along {found}")
    if not parts:
        return "No probe could be fitted (fewer than 2 training episodes have the quantity)."
    return "; ".join(parts).capitalize() + "." + closed_loop_reading(data)


def closed_loop_reading(data: dict[str, Any]) -> str:
    """In closed loop: how far the end effector ends up moved per cm of steered goal, per axis."""
    loop = data["quantities"].get("goal", {}).get("closed_loop")
    if not loop:
        return ""
    moved = ", ".join(f"{axis} {interval_text(s, digits=2, sign=True)} cm per cm" for axis, s in loop.items())
    n = next(iter(loop.values()))["n"]
    return f" In closed loop ({n} evaluation starts), steering the goal probe moves the final end effector: {moved}."


def command(
    run: Path,
    checkpoint: str = "stage3",
    frames: int = 16,
    train_frames: int = 512,
    starts: int = 2,
    max_steps: int = 60,
    seed: int = 0,
) -> int:
    """Steering c_t along linear probe directions: dose-response of the first actions, against a random direction.

    Fits ridge probes of the goal, end-effector and object positions in c_t's own space on training
    frames, moves c_t of held-out decisions by calibrated amounts (cm of the probe's target) along
    each axis and measures how the proposal's and the refined chunk's first actions move (slope with
    95% intervals over episodes; control: a random direction of the same norm), and in closed loop
    where the end effector ends up with the goal probe steered. Writes probes/steering.json.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: A Stage 3 checkpoint (with a refiner).
        frames: Held-out frames steered (>= 1).
        train_frames: Training frames the probes are fitted on, evenly spaced (>= 2).
        starts: Evaluation starts run in closed loop with the goal probe steered (0 skips them).
        max_steps: Simulator steps of each closed-loop episode (>= 1).
        seed: Seed of the flow noise, the folds, the random direction and the bootstrap (>= 0).
    """
    result, path = run_probe(
        run,
        checkpoint=checkpoint,
        max_frames=frames,
        max_train_frames=train_frames,
        seed=seed,
        starts=starts,
        max_steps=max_steps,
    )
    data = asdict(result)
    headers, rows = steering_rows(data)
    print_result(
        f"steering c_t ({result.frames['frames']} held-out frames; slopes in action units per cm)",
        headers,
        rows,
        steering_reading(data),
        f"probe steering: wrote {path}",
    )
    return 0
