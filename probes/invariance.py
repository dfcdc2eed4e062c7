"""Action invariance of the current representation c_t (paper Sec. 4.3, Table "Action-invariance").

Under the world model's visibility mask M the current tokens never attend to the action or
future tokens, so c_t = W^c(I_c, a) must be *bitwise* the same for every action chunk a. The
probe holds the current features fixed and runs the joint forward pass ``world_model(I_c, a)``
(the reference pass, not the fast ``encode_current`` path that skips the actions altogether)
with four action inputs:

* expert -- the frame's expert chunk a_t .. a_{t+H-1}, normalised (frames with H real actions
  ahead, i.e. t + H <= T - 1);
* dummy -- the zero chunk (``WorldModel.dummy_actions``, the input Eva uses at inference);
* random -- Gaussian N(0, I) chunks in normalised action space, seeded;
* shuffled -- the expert chunks permuted across all frames with no frame keeping its own.

The frames are the run's evaluation episodes (:func:`probes.common.evaluation_episodes`: the
held-out set ``heldout/``, which no model trained on, when collected; ``frames.source`` of the
result says which). For expert vs each of the other three it reports the mean and max absolute element-wise
difference and the cosine similarity of the flattened c_t per frame (mean and minimum), the
number of frames whose c_t differs at all, and the first such frame (demo key, t).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from eva_lab.config import EvaConfig
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import future_pairs
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.validate import flag, non_negative_int, positive_int
from probes.common import (
    FrameSource,
    checkpoint_names,
    evaluation_episodes,
    load_world_models,
    open_run,
    provenance,
    write_result,
)

COMPARISONS: tuple[str, ...] = ("dummy", "random", "shuffled")
"""The action inputs compared with the expert chunk, in the paper's row order."""


@dataclass
class OffendingFrame:
    """The first frame whose c_t changed with the action input (``index``: its position in the probe's frame order)."""

    demo_key: str
    t: int
    index: int
    comparison: str
    max_abs_diff: float


@dataclass
class ComparisonStats:
    """Expert vs one other action input over all frames of one checkpoint."""

    comparison: str
    frames: int
    mean_abs_diff: float
    max_abs_diff: float
    cosine_mean: float
    cosine_min: float
    differing_frames: int
    first_offender: OffendingFrame | None = None


@dataclass
class CheckpointInvariance:
    checkpoint: str
    comparisons: list[ComparisonStats] = field(default_factory=list)

    @property
    def first_offender(self) -> OffendingFrame | None:
        """The earliest offending frame over all comparisons (ties: the paper's row order)."""
        found = [c.first_offender for c in self.comparisons if c.first_offender is not None]
        return min(found, key=lambda f: (f.index, COMPARISONS.index(f.comparison))) if found else None


class _Accumulator:
    """Running sums of one comparison, in float64."""

    def __init__(self, name: str):
        self.name = name
        self.frames = 0
        self.abs_sum = 0.0
        self.elements = 0
        self.max_abs = 0.0
        self.cos_sum = 0.0
        self.cos_min = float("inf")
        self.differing = 0
        self.offender: OffendingFrame | None = None

    def add(
        self, reference: torch.Tensor, other: torch.Tensor, keys: Sequence[str], ts: Sequence[int], start: int
    ) -> None:
        diff = (reference.double() - other.double()).abs().flatten(1)
        a, b = reference.double().flatten(1), other.double().flatten(1)
        cosine = torch.nn.functional.cosine_similarity(a, b, dim=1, eps=1e-30).clamp(-1.0, 1.0)
        per_frame_max = diff.max(dim=1).values
        self.frames += diff.shape[0]
        self.abs_sum += float(diff.sum())
        self.elements += diff.numel()
        self.max_abs = max(self.max_abs, float(per_frame_max.max()))
        self.cos_sum += float(cosine.sum())
        self.cos_min = min(self.cos_min, float(cosine.min()))
        differs = per_frame_max > 0
        self.differing += int(differs.sum())
        if self.offender is None and bool(differs.any()):
            i = int(differs.nonzero()[0, 0])
            self.offender = OffendingFrame(keys[i], int(ts[i]), start + i, self.name, float(per_frame_max[i]))

    def stats(self) -> ComparisonStats:
        return ComparisonStats(
            comparison=self.name,
            frames=self.frames,
            mean_abs_diff=self.abs_sum / max(self.elements, 1),
            max_abs_diff=self.max_abs,
            cosine_mean=self.cos_sum / max(self.frames, 1),
            cosine_min=self.cos_min,
            differing_frames=self.differing,
            first_offender=self.offender,
        )


def derangement(n: int, generator: torch.Generator) -> torch.Tensor:
    """A random permutation of ``range(n)`` with no fixed point (n >= 2)."""
    if n < 2:
        raise ValueError(f"shuffling chunks across frames needs at least 2 frames, got {n}")
    order = torch.randperm(n, generator=generator)
    perm = torch.empty(n, dtype=torch.long)
    perm[order] = order.roll(-1)
    return perm


def expert_chunks(
    episodes: Sequence[Episode], config: EvaConfig, normalizer: ActionNormalizer, batch_size: int
) -> torch.Tensor:
    """Every frame's normalised expert chunk (frames with t + H <= T - 1), in episode-then-time order."""
    batches = [b["actions"] for b in future_pairs(episodes, config.action.horizon, config, normalizer, batch_size)]
    if not batches:
        raise ValueError(
            f"no frame has H={config.action.horizon} expert actions ahead in {len(episodes)} episode(s); "
            "use longer demonstrations"
        )
    return torch.cat(batches)


@torch.no_grad()
def measure(
    world_models: dict[str, WorldModel],
    episodes: Sequence[Episode],
    config: EvaConfig,
    normalizer: ActionNormalizer,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = False,
) -> list[CheckpointInvariance]:
    """c_t of each world model under expert vs dummy / random / shuffled chunks (joint forward pass).

    ``progress`` shows a bar over every (world model, batch) pass on stderr.
    """
    chunks = expert_chunks(episodes, config, normalizer, batch_size)
    generator = torch.Generator().manual_seed(seed)
    inputs = {
        "dummy": torch.zeros_like(chunks),
        "random": torch.randn(chunks.shape, generator=generator),
        "shuffled": chunks[derangement(len(chunks), generator)],
    }
    results = []
    batches = -(-len(chunks) // batch_size) * len(world_models)
    bar = tqdm(total=batches, desc="invariance", unit="batch", disable=not progress)
    for name, model in world_models.items():
        model.eval()
        accumulators = {c: _Accumulator(c) for c in COMPARISONS}
        start = 0
        for batch in future_pairs(episodes, config.action.horizon, config, normalizer, batch_size):
            features = batch["current"]
            rows = slice(start, start + features.shape[0])
            keys = [episodes[int(e)].key for e in batch["episode"]]
            ts = batch["t"].tolist()
            reference = model(features, chunks[rows])[1]
            for comparison in COMPARISONS:
                accumulators[comparison].add(reference, model(features, inputs[comparison][rows])[1], keys, ts, start)
            start += features.shape[0]
            bar.update()
        results.append(CheckpointInvariance(name, [accumulators[c].stats() for c in COMPARISONS]))
    bar.close()
    return results


@dataclass
class InvarianceResult:
    """The probe's JSON: per checkpoint, expert vs dummy / random / shuffled statistics."""

    frames: dict[str, Any]
    checkpoints: list[CheckpointInvariance]
    missing_checkpoints: list[str]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    @property
    def first_offender(self) -> tuple[str, OffendingFrame] | None:
        """(checkpoint, frame) of the first frame whose c_t depends on the action, if any."""
        return next(((c.checkpoint, c.first_offender) for c in self.checkpoints if c.first_offender is not None), None)


def _checked_models(
    run: RunDir, checkpoints: list[str], require_all: bool
) -> tuple[dict[str, WorldModel], dict[str, dict[str, Any]], list[str]]:
    """The world models to measure; a ``ValueError`` if none exists, or any is missing under ``require_all``."""
    models, sidecars, missing = load_world_models(run, checkpoints)
    if require_all and missing:
        raise ValueError(
            f"--assert checks every named checkpoint, but {', '.join(missing)} is missing from {run.checkpoints}; "
            f"train it (`eva-lab train --run {run.root} --stage N`) or leave it out of --checkpoints"
        )
    if not models:
        raise ValueError(
            f"none of the checkpoints {list(checkpoints)} exists in {run.checkpoints}; train stage 1 first"
        )
    return models, sidecars, missing


SETTINGS_TEXT = {
    "pass": "joint forward pass world_model(I_c, a) under the mask M",
    "comparisons": list(COMPARISONS),
    "random": "N(0, I) in normalised action space",
    "dummy": "zero chunk (normalised)",
    "shuffled": "expert chunks permuted across frames, no fixed point",
}
"""How the probe measured, recorded in every result's ``settings``."""


def run_probe(
    run_dir: Path,
    checkpoints: Sequence[str] = ("stage1", "stage2"),
    seed: int = 0,
    batch_size: int = 64,
    require_all: bool = False,
    progress: bool = False,
) -> tuple[InvarianceResult, Path]:
    """Measure the invariance of every named checkpoint of ``run_dir`` and write ``probes/invariance.json``.

    Returns the result and the JSON's path; prints nothing (``eva-lab probe invariance`` prints the
    table and turns :attr:`InvarianceResult.first_offender` into its exit status under ``--assert``).
    A missing checkpoint is listed in ``missing_checkpoints``; with ``require_all`` (what
    ``--assert`` passes) it is a ``ValueError`` before anything is measured, since an assertion
    about a checkpoint that is not there cannot pass. ``progress`` shows the measurement's bar.
    """
    checkpoints = checkpoint_names("checkpoints", checkpoints)
    non_negative_int("seed", seed)
    positive_int("batch_size", batch_size)
    flag("require_all", require_all)
    run, config = open_run(run_dir)
    models, sidecars, missing = _checked_models(run, checkpoints, require_all)
    episodes, source = evaluation_episodes(run, config)
    normalizer = ActionNormalizer.load(run.normalization)
    measured = measure(models, episodes, config, normalizer, seed=seed, batch_size=batch_size, progress=progress)
    result = InvarianceResult(
        frames=FrameSource(
            source + f"; frames with H={config.action.horizon} expert actions ahead",
            tuple(e.key for e in episodes),
            measured[0].comparisons[0].frames,
        ).to_dict(),
        checkpoints=measured,
        missing_checkpoints=missing,
        settings={"seed": seed, **SETTINGS_TEXT},
        provenance=provenance(run, config, sidecars, seed),
    )
    return result, write_result(run, "invariance", result)
