"""Training seeds as replicates: which checkpoints replicate a stage, and training them (docs/architecture.md,
"Training seeds as replicates").

A closed-loop interval over test starts holds episode noise only; retraining the same stage with
another seed moves a success rate too. A *replicate* is one training of the compared models:

* seed 0 is the run's own checkpoints (``stage2``, ``stage3``, ``stage3-no-future``, ...);
* a Stage 3 seed k >= 1 retrains every compared Stage 3 variant with ``seed-k`` on the run's
  ``stage2`` (``stage3-seed-k``, ``stage3-no-future+seed-k``);
* a Stage 2 seed j >= 1 retrains Stage 2 (``stage2-seed-j``) and, on it, every compared Stage 3
  variant with seed j (``stage3-seed-j+stage2-seed-j``), so the whole pipeline above Stage 1 is new.

:func:`replicates` names them, :func:`replicate_checkpoints` lists the checkpoints to train and
:func:`train_replicate_checkpoint` trains one (through :func:`eva_lab.train.pipeline.train_checkpoint`: a
finished one is skipped, an interrupted one resumes from its saved state; ``eva-lab replicate`` runs
them as units of the study engine, in-process or on Ray); :func:`found_replicates`
lists the replicates whose checkpoints are all finished, whatever call trained them.
Every replicate repeats the recipe of its stage's main checkpoint (steps, batch size, bf16, base seed).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.run import RunDir
from eva_lab.train.load import complete_checkpoint, stale_inputs, train_command
from eva_lab.train.variants import Variant, parse_variant
from eva_lab.validate import choice, int_in_range

MAX_SEEDS = 100
"""The most replicates (seed 0 included) one call trains."""


@dataclass(frozen=True)
class Replicate:
    """One training of the compared models: its Stage 2 and Stage 3 seeds (0: the run's own) and checkpoints.

    ``stage2`` is the Stage 2 checkpoint whose proposal is the Stage 2 row; ``stage3`` maps each compared
    Stage 3 variant (``''``: the main model) to its checkpoint in this replicate.
    """

    stage2_seed: int
    stage3_seed: int
    stage2: str
    stage3: dict[str, str]

    @property
    def label(self) -> str:
        """``stage2 seed 0 / stage3 seed 2``: which training this is."""
        return f"stage2 seed {self.stage2_seed} / stage3 seed {self.stage3_seed}"

    @property
    def checkpoints(self) -> list[str]:
        """Every checkpoint of the replicate, Stage 2 first (the order they train in)."""
        return [self.stage2, *self.stage3.values()]


def _stage3(variant: str, seed: int, stage2_seed: int) -> str:
    """The checkpoint of Stage 3 ``variant`` with these seeds (the combination checked by :func:`parse_variant`)."""
    base = parse_variant(3, variant)
    if base.seed is not None or base.stage2_seed is not None:
        raise ValueError(f"compared variant {variant!r} must not name a seed; the replicates add seed-N themselves")
    seeds = [f"seed-{seed}"] * bool(seed) + [f"stage2-seed-{stage2_seed}"] * bool(stage2_seed)
    return parse_variant(3, "+".join([*base.tokens, *seeds])).checkpoint_name


def replicate(stage2_seed: int, stage3_seed: int, variants: Sequence[str] = ("",)) -> Replicate:
    """The replicate with these seeds of the Stage 3 ``variants`` (``''``: the main model); ``ValueError`` for a
    variant that names a seed itself or is unknown."""
    stage2 = "stage2" if not stage2_seed else Variant(stage=2, seed=stage2_seed).checkpoint_name
    return Replicate(
        stage2_seed, stage3_seed, stage2, {v: _stage3(v, stage3_seed, stage2_seed) for v in dict.fromkeys(variants)}
    )


def replicates(stage: int, seeds: int, variants: Sequence[str] = ("",)) -> list[Replicate]:
    """Seeds 0 .. ``seeds`` - 1 of ``stage`` (3: Stage 3 seeds on the run's Stage 2; 2: Stage 2 seeds, each with
    its own Stage 3 of the same seed), for the Stage 3 ``variants``; seed 0 is the run's own checkpoints."""
    choice("stage", stage, (2, 3))
    int_in_range("seeds", seeds, 1, MAX_SEEDS, "replicates, the run's own checkpoints counted as seed 0")
    if isinstance(variants, str) or not variants:
        raise ValueError(f"variants must name at least one Stage 3 variant ('' = the main model), got {variants!r}")
    return [replicate(k if stage == 2 else 0, k, variants) for k in range(seeds)]


@dataclass(frozen=True)
class TrainedCheckpoint:
    """One checkpoint of a replicate: whether this call trained it (else it was finished) and its wall time."""

    name: str
    trained: bool
    wall_s: float


def replicate_recipe(run: RunDir, variant: Variant) -> dict[str, Any]:
    """The recipe (steps, batch size, bf16, base seed) seed 0 of ``variant`` was trained with, which its every seed
    repeats: seed 0's own checkpoint's when finished (e.g. ``stage3-no-future`` as the study trained it), else
    the stage's main checkpoint's; ``ValueError`` saying how to train the main checkpoint when it is not finished."""
    for name in (variant.replicate.checkpoint_name, f"stage{variant.stage}"):
        sidecar = complete_checkpoint(run.root, name)
        if sidecar is not None:
            train = sidecar["config"]["train"]
            steps = int(train[f"stage{variant.stage}_steps"])
            return {"steps": steps, **{k: train[k] for k in ("batch_size", "bf16", "seed")}}
    raise ValueError(
        f"the replicates repeat the training of checkpoint {name!r}, but {run.checkpoint(name)} "
        f"is missing or unfinished; train it first with {train_command(run.root, name)}"
    )


def check_main_checkpoints(run: RunDir) -> None:
    """``ValueError`` saying how to train ``stage2`` or ``stage3`` unless both are finished (seed 0 of every
    replicate; checked before any training or evaluation)."""
    for stage in (2, 3):
        replicate_recipe(run, Variant(stage=stage))


def replicate_checkpoints(stage: int, seeds: int, variants: Sequence[str] = ("",)) -> list[str]:
    """Every checkpoint of :func:`replicates` besides ``stage2`` and ``stage3``, each once, in training order."""
    wanted = replicates(stage, seeds, variants)
    return [n for n in dict.fromkeys(n for r in wanted for n in r.checkpoints) if n not in ("stage2", "stage3")]


def train_replicate_checkpoint(run: RunDir, name: str, device: str | None = None) -> TrainedCheckpoint:
    """Train replicate checkpoint ``name`` with its seed 0's recipe (:func:`replicate_recipe`); a finished one is
    skipped, an interrupted one continues from its saved state."""
    from eva_lab.train.pipeline import train_checkpoint

    start = time.perf_counter()
    stage = int(name[len("stage")])
    variant = parse_variant(stage, name.split("-", 1)[1])
    recipe = replicate_recipe(run, variant)
    result = train_checkpoint(run.root, stage=stage, variant=variant.name, device=device, **recipe)
    return TrainedCheckpoint(name, not result.skipped, time.perf_counter() - start)


def found_replicates(run: str | Path, variants: Sequence[str] = ("",)) -> list[Replicate]:
    """Every replicate of the Stage 3 ``variants`` whose checkpoints are all finished on disk and current (none
    trained on a save that has been replaced since, :func:`~eva_lab.train.load.stale_inputs`), seed 0 first.

    A Stage 3 seed k counts on the run's Stage 2 (``stage3-seed-k``), a Stage 2 seed j with its own Stage 3
    of seed j (``stage3-seed-j+stage2-seed-j``); other combinations are not replicates of this design.
    """
    run_dir = RunDir(run)
    seeds: set[tuple[int, int]] = {(0, 0)}
    for sidecar in sorted(run_dir.checkpoints.glob("stage3-*.json")) if run_dir.checkpoints.is_dir() else []:
        try:
            chosen = parse_variant(3, sidecar.stem[len("stage3-") :])
        except ValueError:
            continue  # not a training checkpoint name
        if chosen.seed is not None and chosen.stage2_seed in (None, chosen.seed):
            seeds.add((chosen.stage2_seed or 0, chosen.seed))
    found = [replicate(j, k, variants) for j, k in sorted(seeds)]
    return [r for r in found if all(current_checkpoint(run_dir, name) for name in r.checkpoints)]


def current_checkpoint(run: RunDir, name: str) -> bool:
    """Whether checkpoint ``name`` is finished and was trained on the saves now on disk."""
    sidecar = complete_checkpoint(run.root, name)
    if sidecar is None:
        return False
    stage, _, variant = name[len("stage") :].partition("-")
    return not stale_inputs(run, parse_variant(int(stage), variant), sidecar)
