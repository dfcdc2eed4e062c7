"""Sanity checks for maps: does a map change when the model's weights stop meaning anything?

Adebayo et al. (2018), "Sanity checks for saliency maps": a map that survives the randomisation
of the parameters it is meant to explain describes the input, not the model. The check here is
their cascading randomisation: starting from the trained model, the parameters of one more
module are re-drawn at each stage, from the top block down (the refiner's last block first,
then the world model's, down to their input projections), so stage k has the top k modules
randomised (:func:`cascade`). At every stage each frame's map is compared with the trained
model's map of the same frame by Spearman rank correlation; the mean over frames carries an
interval that resamples whole episodes (``eva_lab.stats.resampling.cluster_indices``).

A re-drawn parameter keeps its tensor's mean and standard deviation (a Gaussian with the
trained tensor's moments; constant tensors such as LayerNorm gains stay constant), so the
randomised model has the trained model's scales and only its structure is lost.

Verdict (:func:`verdict`) from the fully randomised stage: ``"fails"`` when the interval's lower
bound is at least :data:`SURVIVES` (the map survives randomisation: it is about the input),
``"passes"`` when its upper bound is below it, ``"undecided"`` otherwise. A map that ignores the
model (an edge detector on the image) fails; a map computed through the model passes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn

from eva_lab.run import RunDir
from eva_lab.stats.formatting import interval_text
from eva_lab.stats.resampling import cluster_indices, resampled_interval
from eva_lab.validate import non_negative_int, positive_int
from probes.common import print_result, write_result

SURVIVES = 0.5
"""Rank correlation with the trained map above which a randomised model's map counts as unchanged."""
N_BOOT = 2_000

MapFn = Callable[[nn.Module], np.ndarray]
"""``map_fn(model) -> (frames, points)``: one map per measured frame, computed with ``model``."""


@dataclass
class StageCorrelation:
    """Stage ``stage`` (top ``stage`` modules randomised, the last one ``module``): the frames' rank correlation."""

    stage: int
    module: str
    correlation: dict[str, float]


@dataclass
class SanityCheck:
    """One map method's cascade: a correlation per stage and the verdict of the last one."""

    method: str
    stages: list[StageCorrelation]
    verdict: str
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def randomise(module: nn.Module, generator: torch.Generator) -> None:
    """Re-draw every parameter of ``module`` in place from a Gaussian with that tensor's mean and std."""
    with torch.no_grad():
        for p in module.parameters():
            mean, std = p.double().mean(), p.double().std() if p.numel() > 1 else torch.tensor(0.0)
            draw = torch.randn(p.shape, generator=generator, dtype=torch.float64)
            p.copy_((mean + std * draw).to(p.dtype))


def cascade(model: nn.Module, modules: Sequence[str], seed: int = 0) -> Iterator[tuple[str, nn.Module]]:
    """``(module, copy)`` per stage: a copy of ``model`` with ``modules[:k+1]`` randomised (top first).

    ``modules`` are qualified names of submodules (``"refiner.blocks.1"``); ``model`` is untouched.
    """
    names = dict(model.named_modules())
    unknown = [m for m in modules if m not in names]
    if unknown:
        raise ValueError(f"no module named {unknown[0]!r} to randomise; e.g. {list(names)[1:4]}")
    randomised = copy.deepcopy(model)
    generator = torch.Generator().manual_seed(non_negative_int("seed", seed))
    inside = dict(randomised.named_modules())
    for name in modules:
        randomise(inside[name], generator)
        yield name, randomised


def top_down(model: nn.Module, prefix: str, inputs: Sequence[str]) -> list[str]:
    """``prefix``'s blocks from the last to the first, then its ``inputs`` modules (the cascade order)."""
    blocks = dict(model.named_modules())[prefix].blocks
    return [f"{prefix}.blocks.{i}" for i in reversed(range(len(blocks)))] + [f"{prefix}.{name}" for name in inputs]


def rank_correlations(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Per frame, the Spearman correlation of two ``(frames, points)`` maps (a constant map correlates 0)."""
    if reference.shape != other.shape or reference.ndim != 2:
        raise ValueError(
            f"maps must be two (frames, points) arrays of one shape, got {reference.shape} and {other.shape}"
        )
    values = []
    for a, b in zip(reference, other):
        constant = np.ptp(a) == 0 or np.ptp(b) == 0
        values.append(0.0 if constant else float(spearmanr(a, b).statistic))
    return np.asarray(values)


def mean_interval(values: np.ndarray, episodes: np.ndarray, seed: int) -> dict[str, float]:
    """The mean of per-frame values with its 95% interval over episodes."""
    boot = [values[rows].mean() for rows in cluster_indices(episodes, N_BOOT, seed)]
    return resampled_interval(float(values.mean()), boot, values.size, len(set(episodes.tolist()))).to_dict()


def verdict(last: dict[str, float]) -> str:
    """``fails`` / ``passes`` / ``undecided`` from the fully randomised stage's interval (module docstring)."""
    if last["low"] >= SURVIVES:
        return "fails"
    return "passes" if last["high"] < SURVIVES else "undecided"


def check_map(
    method: str,
    map_fn: MapFn,
    model: nn.Module,
    modules: Sequence[str],
    episodes: Sequence | np.ndarray,
    seed: int = 0,
) -> SanityCheck:
    """The cascading randomisation check of one map method (module docstring)."""
    positive_int("modules", len(modules))
    owners = np.asarray(episodes)
    trained = np.asarray(map_fn(model), dtype=np.float64)
    if trained.ndim != 2 or trained.shape[0] != owners.size:
        raise ValueError(f"map {method!r} must give (frames={owners.size}, points) values, got {trained.shape}")
    stages = []
    for k, (name, randomised) in enumerate(cascade(model, modules, seed), start=1):
        rho = rank_correlations(trained, np.asarray(map_fn(randomised), dtype=np.float64))
        stages.append(StageCorrelation(k, name, mean_interval(rho, owners, seed)))
    settings = {"modules": list(modules), "seed": seed, "survives": SURVIVES, "n_boot": N_BOOT}
    return SanityCheck(method, stages, verdict(stages[-1].correlation), settings)


# -- the probe: the run's maps on held-out decisions ----------------------------------------------
@dataclass
class SanityResult:
    """Every map method's cascade, the encoder-only control and the methods that failed."""

    frames: dict
    episodes: int
    checks: dict[str, SanityCheck]
    encoder_control: dict[str, float]
    flagged: list[str]
    settings: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)


MAPS = {
    "patch_norm": "patch-norm map of c_t",
    "attention": "attention of the proposal queries (last refiner layer)",
    "integrated_gradients": "integrated gradients per token",
    "saliency": "saliency per token",
}


def _patch_norm(batches) -> MapFn:
    """Per decision, ||c_t||_2 per current token (probes/patch_norm.py's quantity) from the model's world model."""

    def map_fn(model: nn.Module) -> np.ndarray:
        with torch.no_grad():
            c_t = [model.world_model.encode_current(b.features).c_t for b in batches]
        return torch.cat(c_t).double().norm(dim=-1).numpy()

    return map_fn


def _attention(batches) -> MapFn:
    """Per decision, the last refiner block's attention of the proposal queries on each key token."""
    from eva_lab.model.hooks import capture

    def map_fn(model: nn.Module) -> np.ndarray:
        rows = []
        last = f"refiner.blocks.{len(model.refiner.blocks) - 1}.attn_weights"
        for b in batches:
            with torch.no_grad(), capture(model, [last]) as cache:
                model.refiner(b.c_t, b.future, b.proposal)
            rows.append(cache[last][0][:, :, -b.proposal.shape[1] :, :].double().mean(dim=(1, 2)))
        return torch.cat(rows).numpy()

    return map_fn


def _gradients(batches, method: str, steps: int) -> MapFn:
    """Per decision, the absolute attribution of every refiner input token (probes/gradients.py)."""
    from probes.gradients import attribute

    def map_fn(model: nn.Module) -> np.ndarray:
        rows = []
        for b in batches:
            found = attribute(model.refiner, b.c_t, b.future, b.proposal, method, steps)
            rows.append(np.abs(np.concatenate(list(found.tokens.values()), axis=1)))
        return np.concatenate(rows)

    return map_fn


def refiner_cascade(model: nn.Module) -> list[str]:
    """The refiner's output head, its blocks top-down, then its input projections (the cascade order)."""
    refiner = model.refiner
    inputs = [name for name in ("proj_current", "proj_future", "proj_proposal") if hasattr(refiner, name)]
    return ["refiner.head", *top_down(model, "refiner", inputs)]


def world_model_cascade(model: nn.Module) -> list[str]:
    """The world-model blocks c_t = C^{L-1} reads (the last block's current branch is context-only), top-down,
    then the input projection P_v."""
    blocks = len(model.world_model.blocks)
    return [f"world_model.blocks.{i}" for i in reversed(range(blocks - 1))] + ["world_model.proj_vision"]


def encoder_control(batches, model: nn.Module, episodes: np.ndarray, seed: int) -> dict[str, float]:
    """Rank correlation of the c_t patch-norm map with the encoder features' own patch-norm map."""
    features = torch.cat([b.features for b in batches]).double().norm(dim=-1).numpy()
    return mean_interval(rank_correlations(_patch_norm(batches)(model), features), episodes, seed)


def measure_sanity(
    run_dir, checkpoint: str = "stage3", max_frames: int = 16, seed: int = 0, steps: int = 16
) -> SanityResult:
    """The cascading randomisation check of every map method on held-out decisions (module docstring)."""
    from probes.decisions import held_out_decisions

    positive_int("steps", steps)
    held = held_out_decisions(run_dir, checkpoint, max_frames, seed)
    model, batches, owners = held.model, held.batches, held.episodes
    plans = {
        "patch_norm": (_patch_norm(batches), world_model_cascade(model)),
        "attention": (_attention(batches), refiner_cascade(model)),
        "integrated_gradients": (_gradients(batches, "integrated_gradients", steps), refiner_cascade(model)),
        "saliency": (_gradients(batches, "saliency", steps), refiner_cascade(model)),
    }
    checks = {name: check_map(name, fn, model, modules, owners, seed) for name, (fn, modules) in plans.items()}
    return SanityResult(
        frames=held.frames,
        episodes=len(set(owners.tolist())),
        checks=checks,
        encoder_control=encoder_control(batches, model, owners, seed),
        flagged=[name for name, check in checks.items() if check.verdict == "fails"],
        settings={"checkpoint": checkpoint, "max_frames": max_frames, "seed": seed, "steps": steps},
        provenance=held.provenance,
    )


def run_probe(run_dir, **settings) -> tuple[SanityResult, Path]:
    """:func:`measure_sanity`, written to ``probes/sanity.json``."""
    result = measure_sanity(run_dir, **settings)
    return result, write_result(RunDir(run_dir), "sanity", result)


def sanity_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Table: one row per map method and cascade stage: the rank correlation with the trained map."""
    headers = ["map", "stage", "randomised down to", "rank correlation with the trained map", "verdict"]
    rows = []
    for name, check in data["checks"].items():
        for stage in check["stages"]:
            last = stage is check["stages"][-1]
            cells = [str(stage["stage"]), stage["module"], interval_text(stage["correlation"], digits=3)]
            rows.append([MAPS[name], *cells, check["verdict"] if last else ""])
    control = data["encoder_control"]
    rows.append([MAPS["patch_norm"], "-", "encoder features' own patch norms", interval_text(control, digits=3), ""])
    return headers, rows


def sanity_reading(data: dict) -> str:
    """Which maps survive the randomisation of every module they read, and the encoder-only control."""
    checks, flagged = data["checks"], data["flagged"]
    last = {name: check["stages"][-1]["correlation"]["mean"] for name, check in checks.items()}
    passed = [MAPS[n] for n, c in checks.items() if c["verdict"] == "passes"]
    text = (
        f"Flagged (rank correlation >= {SURVIVES} with every module they read randomised): "
        + (", ".join(f"{MAPS[n]} ({last[n]:.2f})" for n in flagged) if flagged else "none")
        + "; passed: "
        + (", ".join(passed) if passed else "none")
    )
    control = data["encoder_control"]["mean"]
    return text + f". The c_t patch-norm map correlates {control:.2f} with the encoder features' own patch norms."


def command(run: Path, checkpoint: str = "stage3", frames: int = 16, ig_steps: int = 16, seed: int = 0) -> int:
    """Sanity checks of the maps: cascading parameter randomisation (Adebayo et al. 2018).

    Re-draws the parameters of one more module at a time, from the top down, and compares each
    held-out frame's map (patch norms of c_t, the refiner's attention, integrated gradients,
    saliency) with the trained model's by rank correlation (95% intervals over episodes). A map
    that stays correlated with everything randomised is flagged. Writes probes/sanity.json.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: A Stage 3 checkpoint (with a refiner).
        frames: Held-out frames measured (>= 1).
        ig_steps: Integration steps of integrated gradients (>= 1).
        seed: Seed of the flow noise, the re-drawn parameters and the bootstrap (>= 0).
    """
    result, path = run_probe(run, checkpoint=checkpoint, max_frames=frames, steps=ig_steps, seed=seed)
    data = asdict(result)
    headers, rows = sanity_rows(data)
    print_result(
        f"map sanity checks ({result.frames['frames']} held-out frames)",
        headers,
        rows,
        sanity_reading(data),
        f"probe sanity: wrote {path}",
    )
    return 0
