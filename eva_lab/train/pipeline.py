"""Train one stage of a run: the library behind ``eva-lab train`` (paper Alg. 1).

:func:`train_checkpoint` trains checkpoint ``stage[-variant]`` of a run directory and returns a
:class:`TrainResult`; it prints nothing but the progress bar. The ``eva-lab train`` command
(:mod:`eva_lab.train.cli`), probes and study runners call it. :func:`train_stage` is the same for
a caller that already holds episodes and a recipe (tests, multi-process harnesses).

The run's ``config.json`` is authoritative (written from ``preset`` on first use, but only
once every argument is checked and the episodes are loaded, so a call that fails leaves no
configuration behind); the overrides (``steps``, ``batch_size``, ``bf16``, ``seed``) change only
this call's training recipe and are recorded in the checkpoint sidecar. Under ``torchrun``
every rank calls it (see :mod:`eva_lab.train.distributed`); only rank 0 writes.

Resume by default: a training that was interrupted continues from its last saved state
(``checkpoints/<name>.resume.safetensors``) and ends with the same weights as an uninterrupted
one; ``restart=True`` discards that state and also retrains a finished checkpoint. Every
checkpoint training accepts -- a finished one it skips, a previous stage's it builds on -- is
verified (tensor hash) and checked against ``config.json``; so is the saved state it resumes.

Variants beyond the paper train on more than the demonstrations (:class:`TrainingData`, in
:mod:`eva_lab.train.training_data`): ``onpolicy`` on the expert-labelled episodes of ``RUN/onpolicy`` (Stage 1
on their real transitions, starting from the Stage 2 world model; Stage 3 on their labelled
decisions), ``future-true`` / ``future-mix`` on the grounded futures of
:func:`eva_lab.train.grounded.ensure_grounded`. The action normaliser stays the run's, fitted on
the demonstrations only. Stage 3 ``finetune`` starts the refiner from the trained ``stage3``'s.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig, TrainConfig
from eva_lab.config import preset as load_preset
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.model.checkpoint import remove_checkpoint, save_checkpoint, set_aside
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.train.distributed import DistContext, derive_seed, distributed
from eva_lab.train.load import inputs, load_eva, run_config, stale_inputs, start_point
from eva_lab.train.loop import Summary, fit
from eva_lab.train.raw_features import RawFeatureEncoder
from eva_lab.train.recipe import (
    check_overrides,
    finished_sidecar,
    recipe_differences,
    recipe_for,
    recipe_refusal,
    require_finished,
)
from eva_lab.train.stages import Objective, PolicyObjective, RefinerObjective, WorldModelObjective
from eva_lab.train.training_data import TrainingData, check_batch, shared_normalizer, stage_sampler, training_data
from eva_lab.train.variants import Variant, parse_variant
from eva_lab.validate import device as check_device
from eva_lab.validate import flag, positive_int


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train_checkpoint` did, as seen by one rank.

    ``summary`` is ``None`` when the checkpoint was already trained to ``steps`` and nothing ran.
    """

    checkpoint: Path
    steps: int
    summary: Summary | None
    rank: int = 0

    @property
    def skipped(self) -> bool:
        return self.summary is None


def _planned_config(run_dir: RunDir, preset_name: str | None) -> EvaConfig:
    """The run's ``config.json``, or for a new run the preset's configuration (written only once training starts)."""
    chosen = load_preset(preset_name) if preset_name is not None else None  # checks the name first
    existing = run_config(run_dir)
    if existing is None:
        return _with_demonstrated_actions(run_dir, chosen if chosen is not None else load_preset("small"))
    if chosen is not None and chosen.name != existing.name:
        raise ValueError(
            f"run {run_dir.root} was created with preset {existing.name!r}, not {chosen.name!r}; "
            f"use another --run or delete {run_dir.config_path}"
        )
    return existing


def _with_demonstrated_actions(run_dir: RunDir, config: EvaConfig) -> EvaConfig:
    """A new run's configuration with the action dimension d_a of its demonstrations (LIBERO's 7, Meta-World's 4):
    a preset names a model's shape, the data names what it acts in. Without a readable demonstration the preset's
    d_a stays, and loading the demonstrations names what is wrong."""
    try:
        with DemoFile(run_dir.demos) as demos:
            keys = demos.keys()
            width = demos.read(keys[0], images=False).actions.shape[1] if keys else config.action.dim
    except (OSError, ValueError):
        return config
    if width == config.action.dim:
        return config
    return config.replace(action=dataclasses.replace(config.action, dim=width))


def build_objective(
    run_dir: RunDir, config: EvaConfig, variant: Variant, recipe: TrainConfig, episodes: Sequence[Episode]
) -> Objective:
    """The objective of ``variant``'s stage, its frozen parts loaded from earlier checkpoints.

    New modules are initialised after seeding the global RNG with ``recipe.seed``, so every
    rank (and every resumed process) starts from the same weights. Stage 1 fits the world
    model's feature statistics on the training episodes; later stages inherit them. Stage 1
    ``onpolicy`` fine-tunes the Stage 2 checkpoint's world model, its feature statistics kept.
    Stage 3 ``finetune`` starts the refiner from :data:`~eva_lab.train.variants.FINETUNE_FROM`'s; Stage 3
    trains on :attr:`~eva_lab.train.variants.Variant.upstream_checkpoint` (``stage2``, or a Stage 2 seed's).
    """
    name = variant.checkpoint_name
    if variant.stage == 1 and variant.onpolicy:
        require_finished(run_dir, variant.init_checkpoint, name)
        return WorldModelObjective(load_eva(run_dir.root, variant.init_checkpoint)[0].world_model)
    if variant.stage == 1:
        torch.manual_seed(recipe.seed)
        world_model = WorldModel(config)
        world_model.feature_norm.fit(e.features for e in episodes)
        return WorldModelObjective(world_model)
    if variant.stage == 2:
        require_finished(run_dir, "stage1", name)
        world_model = load_eva(run_dir.root, "stage1")[0].world_model
        torch.manual_seed(recipe.seed)
        policy = FlowPolicy(config)
        if variant.raw_features:
            raw = RawFeatureEncoder(config)
            raw.feature_norm.load_state_dict(world_model.feature_norm.state_dict())
            return PolicyObjective(config, raw, policy, recipe.lambda_wm, imagine_world_model=world_model)
        return PolicyObjective(config, world_model, policy, recipe.lambda_wm, freeze_world_model=variant.wm_frozen)
    require_finished(run_dir, variant.upstream_checkpoint, name)
    stage2 = load_eva(run_dir.root, variant.upstream_checkpoint)[0]
    imagine = None
    source = variant.imagination_checkpoint
    if source is not None:
        require_finished(run_dir, source, name)
        imagine = load_eva(run_dir.root, source)[0].world_model
    effective = variant.apply(config)
    torch.manual_seed(recipe.seed)
    refiner = Refiner(effective)
    if effective.refiner.use_future:
        refiner.feature_norm.load_state_dict(stage2.world_model.feature_norm.state_dict())
    if variant.init_checkpoint is not None:
        require_finished(run_dir, variant.init_checkpoint, name)
        refiner.load_state_dict(load_eva(run_dir.root, variant.init_checkpoint)[0].refiner.state_dict())
    steps = variant.proposal_budget(config)
    return RefinerObjective(
        effective, stage2.world_model, stage2.policy, refiner, steps, imagine, future_source=variant.future_source
    )


def _run_metadata(
    variant: Variant, config: EvaConfig, recipe: TrainConfig, ctx: DistContext, episodes: Sequence[Episode]
) -> dict[str, Any]:
    """The sidecar metadata fixed for the whole training of ``variant`` (before any step)."""
    stage = variant.stage
    co_trained = stage == 2 and not (variant.wm_frozen or variant.raw_features)
    return {
        "stage": stage,
        "variant": variant.name,
        "name": variant.checkpoint_name,
        "proposal_steps": variant.proposal_budget(config),
        "batch_size": recipe.batch_size,
        "world_size": ctx.world_size,
        "bf16": recipe.bf16,
        "seed": recipe.seed,
        "replicate": variant.seed or 0,
        "lambda_wm": recipe.lambda_wm if co_trained else None,
        "episodes": len(episodes),
    }


def _checkpoint_writer(
    path: Path, objective: Objective, config: EvaConfig, metadata: dict[str, Any]
) -> Callable[[Summary], None]:
    """``save(summary)`` for :func:`fit`: the exported inference modules with the run's and the step's metadata."""

    def save(summary: Summary) -> None:
        module = objective.export()
        save_checkpoint(
            path,
            module,
            config,
            {
                **metadata,
                "modules": sorted({key.split(".", 1)[0] for key in module.state_dict()}),
                "step": summary.step,
                "steps": summary.steps,
                "final_loss": summary.loss,
                "loss_components": summary.components,
                "samples_per_s": summary.samples_per_s,
                "wall_time_s": summary.elapsed_s,
            },
        )

    return save


def train_stage(
    run_dir: RunDir,
    variant: Variant,
    recipe: TrainConfig,
    episodes: Sequence[Episode],
    ctx: DistContext,
    restart: bool = False,
    data: TrainingData | None = None,
) -> Summary:
    """Train ``variant``'s stage of ``run_dir`` on ``episodes`` and write its checkpoint (rank 0).

    Continues the stage's saved training state unless ``restart``. The action normaliser is
    the run's ``normalization.json``, fitted on ``episodes`` by the first stage that needs it.
    ``data`` is what the variant trains on besides ``episodes`` (default: :func:`training_data`
    loads it from the run). The checkpoint sidecar records the effective config (variant switches
    applied, ``train`` = ``recipe`` with the variant's training seed), stage, variant, proposal steps, step,
    final loss, wall time, the replicate (its ``seed-N``, 0 without), :meth:`TrainingData.metadata`,
    ``init_from`` (the checkpoint and save a fine-tune started from) and ``inputs`` (every checkpoint it reads,
    upstream and start point included, by save, and ``normalization.json``: :func:`~eva_lab.train.load.inputs`).
    """
    config = run_config(run_dir)
    if config is None:
        raise ValueError(f"{run_dir.config_path} does not exist; create the run with a preset first")
    recipe = dataclasses.replace(recipe, seed=variant.training_seed(recipe.seed))
    check_batch(recipe, episodes)
    normalizer = shared_normalizer(run_dir, episodes, ctx)
    stage, name = variant.stage, variant.checkpoint_name
    data = training_data(run_dir, variant, config, ctx) if data is None else data
    data.check(variant)
    sampler = stage_sampler(
        variant, episodes, data, config, normalizer, seed=derive_seed(recipe.seed, "sampler", ctx.rank)
    )
    objective = build_objective(run_dir, config, variant, recipe, episodes)
    effective = variant.apply(config).replace(train=recipe)  # what this checkpoint was trained with
    metadata = {**_run_metadata(variant, config, recipe, ctx, episodes), **data.metadata(variant)}
    init = start_point(run_dir, variant)
    if init is not None:  # in the identity too: a resume after that checkpoint changed is refused
        metadata["init_from"] = init
    metadata["inputs"] = inputs(run_dir, variant)  # every checkpoint it reads and normalization.json, by content
    return fit(
        objective,
        sampler,
        recipe,
        recipe.steps_for(stage),
        ctx=ctx,
        state_path=run_dir.resume_state(name),
        log_path=run_dir.train_log(name),
        save=_checkpoint_writer(run_dir.checkpoint(name), objective, effective, metadata),
        restart=restart,
        identity={"config": effective.to_dict(), "run": metadata},
        desc=name,
    )


def train_checkpoint(
    run: str | Path,
    stage: int,
    variant: str = "",
    preset: str | None = None,
    restart: bool = False,
    steps: int | None = None,
    batch_size: int | None = None,
    bf16: bool | None = None,
    seed: int | None = None,
    device: str | None = None,
    grounded_samples: int = 1,
    replace: bool = False,
) -> TrainResult:
    """Train checkpoint ``stage[-variant]`` of run directory ``run`` on its episodes; see :func:`train_stage`.

    A checkpoint already trained with this recipe is kept and nothing runs (``result.skipped``).
    A finished checkpoint is never overwritten by accident: one of another recipe (e.g. other
    steps) is refused, naming the difference, unless ``restart`` (or ``replace``, for a study that
    announced the retraining); one whose inputs changed since it trained (a checkpoint it read has
    another save now, or ``normalization.json`` other statistics:
    :func:`~eva_lab.train.load.stale_inputs`) is retrained. Whenever a finished checkpoint is
    retrained it is first moved to ``checkpoints/<name>.replaced-<UTC time>/``. An interrupted
    training continues from its saved state. Every argument is checked before anything is
    written. Arguments as for ``eva-lab train`` (:func:`eva_lab.train.cli.train`); ``device``
    defaults to ``cuda:0`` if present, else the CPU.
    ``grounded_samples``: P, the cached proposals per frame the ``future-*`` variants train on.
    """
    chosen = parse_variant(stage, variant)
    flag("restart", restart)
    flag("replace", replace)
    check_overrides(steps, batch_size, bf16, seed)
    positive_int("grounded_samples", grounded_samples)
    if device is not None:
        check_device("device", device)
    run_dir = RunDir(run)
    config = _planned_config(run_dir, preset)
    recipe = recipe_for(config, stage, steps, batch_size, bf16, seed)
    total = recipe.steps_for(stage)
    path = run_dir.checkpoint(chosen.checkpoint_name)
    with distributed(device) as ctx:
        finished = finished_sidecar(run_dir, chosen.checkpoint_name, restart)
        if finished is not None and not (restart or stale_inputs(run_dir, chosen, finished)):
            differing = recipe_differences(finished, recipe, chosen)
            if not differing:
                if ctx.is_main:  # a finished training needs no saved state (one left by a kill after the last save)
                    remove_checkpoint(run_dir.resume_state(chosen.checkpoint_name))
                return TrainResult(checkpoint=path, steps=total, summary=None, rank=ctx.rank)
            if not replace:
                raise recipe_refusal(run_dir, chosen.checkpoint_name, differing)
        restart = restart or finished is not None
        episodes = load_episodes(run_dir.root, config)
        check_batch(recipe, episodes)
        data = training_data(run_dir, chosen, config, ctx, grounded_samples)
        if ctx.is_main:
            run_dir.ensure_config(config=config)
            if restart and path.exists():  # kept: a finished (or damaged) checkpoint is never overwritten
                set_aside(path, time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
        ctx.barrier()
        summary = train_stage(run_dir, chosen, recipe, episodes, ctx, restart=restart, data=data)
    return TrainResult(checkpoint=path, steps=total, summary=summary, rank=ctx.rank)
