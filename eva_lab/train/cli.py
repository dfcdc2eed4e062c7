"""``eva-lab train``: one stage of the three-stage recipe on a run directory (paper Alg. 1).

The run's ``config.json`` is authoritative (written from ``--preset`` on first use); command-line
overrides (``--steps``, ``--batch-size``, ``--no-bf16``, ``--seed``) change only this invocation's
training recipe and are recorded in the checkpoint sidecar. The same command runs under
``torchrun --nproc-per-node K -m eva_lab.cli -- train ...`` (see :mod:`eva_lab.train.distributed`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import torch
import tyro
from tqdm.auto import tqdm

from eva_lab.config import EvaConfig, TrainConfig
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.data.normalize import load_or_fit
from eva_lab.data.samplers import make_sampler
from eva_lab.model.checkpoint import save_checkpoint
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.train.distributed import DistContext, derive_seed, distributed
from eva_lab.train.load import complete_checkpoint, load_eva
from eva_lab.train.loop import Summary, fit
from eva_lab.train.stages import (
    Objective,
    PolicyObjective,
    RawFeatureEncoder,
    RefinerObjective,
    Variant,
    WorldModelObjective,
    parse_variant,
)


def recipe_for(
    config: EvaConfig, stage: int, steps: int | None, batch_size: int | None, bf16: bool | None, seed: int | None
) -> TrainConfig:
    """The run's TrainConfig with this invocation's overrides (validated by TrainConfig)."""
    changes: dict[str, object] = {}
    if steps is not None:
        changes[f"stage{stage}_steps"] = steps
    for name, value in (("batch_size", batch_size), ("bf16", bf16), ("seed", seed)):
        if value is not None:
            changes[name] = value
    return dataclasses.replace(config.train, **changes)


def _require_finished(run_dir: RunDir, name: str, needed_by: str) -> None:
    if complete_checkpoint(run_dir.root, name) is None:
        raise ValueError(
            f"{needed_by} starts from checkpoint {name!r}, but {run_dir.checkpoint(name)} is missing or unfinished; "
            f"train it first (`eva-lab train --run {run_dir.root} --stage {name[len('stage')]}`, add --resume to continue)"
        )


def build_objective(
    run_dir: RunDir, config: EvaConfig, variant: Variant, recipe: TrainConfig, episodes: Sequence[Episode]
) -> Objective:
    """The objective of ``variant``'s stage, its frozen parts loaded from earlier checkpoints.

    New modules are initialised after seeding the global RNG with ``recipe.seed``, so every
    rank (and every resumed process) starts from the same weights. Stage 1 fits the world
    model's feature statistics on the training episodes; later stages inherit them.
    """
    name = variant.checkpoint_name
    if variant.stage == 1:
        torch.manual_seed(recipe.seed)
        world_model = WorldModel(config)
        world_model.feature_norm.fit(e.features for e in episodes)
        return WorldModelObjective(world_model)
    if variant.stage == 2:
        _require_finished(run_dir, "stage1", name)
        world_model = load_eva(run_dir.root, "stage1")[0].world_model
        torch.manual_seed(recipe.seed)
        policy = FlowPolicy(config)
        if variant.raw_features:
            raw = RawFeatureEncoder(config)
            raw.feature_norm.load_state_dict(world_model.feature_norm.state_dict())
            return PolicyObjective(config, raw, policy, recipe.lambda_wm, imagine_world_model=world_model)
        return PolicyObjective(config, world_model, policy, recipe.lambda_wm, freeze_world_model=variant.wm_frozen)
    _require_finished(run_dir, "stage2", name)
    stage2 = load_eva(run_dir.root, "stage2")[0]
    imagine = None
    if variant.wm_stage1:
        _require_finished(run_dir, "stage1", name)
        imagine = load_eva(run_dir.root, "stage1")[0].world_model
    effective = variant.apply(config)
    torch.manual_seed(recipe.seed)
    refiner = Refiner(effective)
    if effective.refiner.use_future:
        refiner.feature_norm.load_state_dict(stage2.world_model.feature_norm.state_dict())
    return RefinerObjective(
        effective, stage2.world_model, stage2.policy, refiner, variant.proposal_budget(config), imagine
    )


def _message(ctx: DistContext, text: str) -> None:
    if ctx.is_main:
        tqdm.write(text)


def train_stage(
    run_dir: RunDir,
    variant: Variant,
    recipe: TrainConfig,
    episodes: Sequence[Episode],
    ctx: DistContext,
    resume: bool = False,
) -> Summary:
    """Train ``variant``'s stage of ``run_dir`` on ``episodes`` and write its checkpoint (rank 0).

    The action normaliser is the run's ``normalization.json``, fitted on ``episodes`` by the
    first stage that needs it. The checkpoint sidecar records the effective config (variant
    switches applied, ``train`` = ``recipe``), stage, variant, proposal steps, step, final loss
    and wall time.
    """
    config = run_dir.config()
    if ctx.is_main:
        normalizer = load_or_fit(run_dir.root, [e.actions for e in episodes])
    ctx.barrier()
    if not ctx.is_main:
        normalizer = load_or_fit(run_dir.root, [e.actions for e in episodes])
    stage, name = variant.stage, variant.checkpoint_name
    sampler = make_sampler(stage, episodes, config, normalizer, seed=derive_seed(recipe.seed, "sampler", ctx.rank))
    objective = build_objective(run_dir, config, variant, recipe, episodes)
    effective = variant.apply(config).replace(train=recipe)  # what this checkpoint was trained with
    metadata = {
        "stage": stage,
        "variant": variant.name,
        "name": name,
        "proposal_steps": variant.proposal_budget(config),
        "batch_size": recipe.batch_size,
        "world_size": ctx.world_size,
        "bf16": recipe.bf16,
        "seed": recipe.seed,
        "lambda_wm": recipe.lambda_wm if stage == 2 and not (variant.wm_frozen or variant.raw_features) else None,
        "episodes": len(episodes),
    }

    def save(summary: Summary) -> None:
        module = objective.export()
        save_checkpoint(
            run_dir.checkpoint(name),
            module,
            effective,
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

    return fit(
        objective,
        sampler,
        recipe,
        recipe.steps_for(stage),
        ctx=ctx,
        state_path=run_dir.checkpoints / f"{name}.resume.safetensors",
        log_path=run_dir.train_log(name),
        save=save,
        resume=resume,
        desc=name,
    )


def train(
    run: Path,
    stage: int,
    variant: str = "",
    preset: str | None = None,
    resume: bool = False,
    steps: int | None = None,
    batch_size: int | None = None,
    bf16: Annotated[bool | None, tyro.conf.DisallowNone] = None,
    seed: int | None = None,
) -> int:
    """Train one ω-EVA stage on a run's feature cache and write checkpoints/<stage[-variant]>.safetensors.

    Stage 1: world model, variable-horizon L1 (L_wm). Stage 2: flow policy on c_t and text, the
    world model (from stage1) co-trained with lambda_wm * L_wm. Stage 3: refiner with masked L1
    on proposals imagined by the frozen stage2 world model and policy. A checkpoint already
    trained to the configured steps is kept and the command returns at once.

    Variants ('+'-joined): stage 2 'wm-frozen' (only the policy trains) or 'raw-features' (the
    policy reads the frozen encoder features); stage 3 'no-future', 'no-proposal', 'steps-N'
    (train with N-step proposals), 'wm-stage1' (imagine with the Stage 1 world model), e.g.
    'steps-1+wm-stage1'. Metrics go to runs/NAME/train_<checkpoint>.jsonl. Multi-process:
    torchrun --nproc-per-node K -m eva_lab.cli -- train --run ... (the '--' keeps torchrun from
    reading --run as its own --run-path; --batch-size is per process).

    Args:
        run: The run directory (runs/NAME) holding demos.h5 and the feature cache.
        stage: Training stage: 1, 2 or 3.
        variant: Ablation variant tokens joined by '+' (empty: the main model).
        preset: Config preset for a new run (tiny, small, paper); default: the run's, or small for a new run.
        resume: Continue from the last saved training state of this checkpoint, if any.
        steps: Training steps for this stage (default: the config's stageN_steps).
        batch_size: Samples per step and process (default: the config's).
        bf16: bfloat16 autocast on or off (default: the config's).
        seed: Seed of initialisation, sampling and flow noise (default: the config's).
    """
    chosen = parse_variant(stage, variant)
    run_dir = RunDir(run)
    with distributed() as ctx:
        if ctx.is_main:
            run_dir.ensure_config(preset)
        ctx.barrier()
        config = run_dir.ensure_config(preset)
        recipe = recipe_for(config, stage, steps, batch_size, bf16, seed)
        total = recipe.steps_for(stage)
        name = chosen.checkpoint_name
        path = run_dir.checkpoint(name)
        if complete_checkpoint(run_dir.root, name, steps=total) is not None:
            _message(ctx, f"train: {path} is already trained to {total} steps; skipping")
            return 0

        summary = train_stage(run_dir, chosen, recipe, load_episodes(run_dir.root, config), ctx, resume=resume)
        _message(
            ctx,
            f"train: {path} at step {summary.step}, loss {summary.loss:.4f}, {summary.samples_per_s:.0f} samples/s, {summary.elapsed_s:.0f} s",
        )
    return 0
