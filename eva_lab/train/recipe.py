"""A training call's recipe and the finished checkpoints it meets (docs/architecture.md, "The run directory").

:func:`recipe_for` is the run's ``TrainConfig`` with the call's overrides (``steps``, ``batch_size``,
``bf16``, ``seed``, each checked by :func:`check_overrides`), recorded in the checkpoint sidecar. A
finished checkpoint is never retrained by accident: :func:`recipe_differences` compares its recipe
with the one asked for, and :func:`recipe_refusal` is the error that keeps it. :func:`finished_sidecar`
reads the checkpoint a call would train; :func:`require_finished` refuses to build on a checkpoint
that is not finished, naming the command that trains it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from eva_lab.config import MAX_SEED, EvaConfig, TrainConfig, differences
from eva_lab.run import RunDir
from eva_lab.train.load import complete_checkpoint, train_command
from eva_lab.train.variants import Variant
from eva_lab.validate import MAX_TRAIN_STEPS, count, flag, int_in_range, positive_int


def check_overrides(steps: int | None, batch_size: int | None, bf16: bool | None, seed: int | None) -> None:
    """``ValueError`` naming the first override that is out of range (``None`` = the config's value)."""
    if steps is not None:
        count("steps", steps, MAX_TRAIN_STEPS, "MAX_TRAIN_STEPS")
    if batch_size is not None:
        positive_int("batch_size", batch_size)
    if bf16 is not None:
        flag("bf16", bf16)
    if seed is not None:
        int_in_range("seed", seed, 0, MAX_SEED, "a 63-bit torch generator seed")


def recipe_for(
    config: EvaConfig, stage: int, steps: int | None, batch_size: int | None, bf16: bool | None, seed: int | None
) -> TrainConfig:
    """The run's TrainConfig with this invocation's overrides (each checked under its own name first)."""
    check_overrides(steps, batch_size, bf16, seed)
    changes: dict[str, object] = {}
    if steps is not None:
        changes[f"stage{stage}_steps"] = steps
    for name, value in (("batch_size", batch_size), ("bf16", bf16), ("seed", seed)):
        if value is not None:
            changes[name] = value
    return dataclasses.replace(config.train, **changes)


_RECIPE_FIELDS_OF_NO_STAGE = ("checkpoint_every", "log_every")
"""Recipe fields that change how a training is saved and logged, never its weights."""


def recipe_differences(sidecar: dict[str, Any], recipe: TrainConfig, variant: Variant) -> list[tuple[str, Any, Any]]:
    """``(field, finished, requested)`` where a finished checkpoint's recipe differs from ``recipe`` for ``variant``.

    The seed compared is the variant's training seed (as :func:`eva_lab.train.pipeline.train_stage` records
    it); the other stages' step counts and the saving/logging cadence do not make this checkpoint.
    """
    others = tuple(f"stage{s}_steps" for s in (1, 2, 3) if s != variant.stage) + _RECIPE_FIELDS_OF_NO_STAGE
    saved = dict(sidecar.get("config", {}).get("train", {}))
    wanted = dataclasses.asdict(dataclasses.replace(recipe, seed=variant.training_seed(recipe.seed)))
    saved["betas"], wanted["betas"] = list(saved.get("betas", ())), list(wanted["betas"])
    return differences(saved, wanted, skip=others)


def recipe_refusal(run_dir: RunDir, name: str, differing: list[tuple[str, Any, Any]]) -> ValueError:
    shown = "; ".join(f"train.{k}: finished {a!r}, asked {b!r}" for k, a, b in differing)
    return ValueError(
        f"checkpoint {run_dir.checkpoint(name)} is finished with another recipe ({shown}); it is kept. "
        f"Train the new recipe under a new variant name (e.g. --variant seed-N), or pass --restart to move "
        f"the finished one to checkpoints/{name}.replaced-<time>/ and train it again"
    )


def finished_sidecar(run_dir: RunDir, name: str, restart: bool) -> dict[str, Any] | None:
    """The finished checkpoint's sidecar (:func:`complete_checkpoint`); with ``restart`` a damaged or contradicting
    one is no error (it is moved aside and trained again)."""
    try:
        return complete_checkpoint(run_dir.root, name)
    except ValueError:
        if not restart:
            raise
        return None


def require_finished(run_dir: RunDir, name: str, needed_by: str) -> None:
    """``ValueError`` unless checkpoint ``name`` is finished, intact and fits ``config.json`` (the error says which)."""
    if complete_checkpoint(run_dir.root, name) is None:
        raise ValueError(
            f"{needed_by} starts from checkpoint {name!r}, but {run_dir.checkpoint(name)} is missing or unfinished; "
            f"train it first with {train_command(run_dir.root, name)} (rerun it to continue an interrupted one)"
        )
