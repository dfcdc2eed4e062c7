"""What a stage trains on: the run's episodes and what a variant beyond the paper adds (paper Alg. 1).

:func:`stage_sampler` draws a stage's batches from the demonstrations (:func:`check_batch`: a batch
no larger than their frames), normalised by the run's action normaliser (:func:`shared_normalizer`:
fitted on the demonstrations only, by rank 0). :class:`TrainingData` is what a variant trains on
besides them: ``onpolicy`` the expert-labelled episodes of ``RUN/onpolicy`` (:func:`onpolicy_episodes`;
Stage 1 on their real transitions, Stage 3 on their labelled decisions), ``future-true`` /
``future-mix`` the grounded futures of :func:`eva_lab.train.grounded.ensure_grounded`. Under
``torchrun`` rank 0 writes what every rank reads (:func:`main_first`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from eva_lab.config import EvaConfig, TrainConfig
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.data.normalize import ActionNormalizer, load_or_fit
from eva_lab.data.samplers import GroundedSource, Sampler, make_sampler
from eva_lab.run import RunDir
from eva_lab.train.distributed import DistContext
from eva_lab.train.recipe import require_finished
from eva_lab.train.variants import Variant

T = TypeVar("T")


@dataclass(frozen=True)
class TrainingData:
    """What a variant trains on besides the run's demonstrations (empty for the paper's variants).

    ``onpolicy``: the episodes of ``RUN/onpolicy`` -- Stage 1 ``onpolicy`` learns from their real
    transitions (frames and executed actions), Stage 3 ``onpolicy`` from their labelled decisions.
    ``grounded``: the cached proposals and true futures of Stage 3 ``future-true`` / ``future-mix``.
    """

    onpolicy: tuple[Episode, ...] = ()
    grounded: GroundedSource | None = None

    def check(self, variant: Variant) -> None:
        """``ValueError`` unless this is exactly the data ``variant`` trains on."""
        for what, given, needed in (
            ("on-policy episodes", bool(self.onpolicy), variant.onpolicy),
            ("grounded futures", self.grounded is not None, variant.grounded),
        ):
            if given != needed:
                raise ValueError(
                    f"checkpoint {variant.checkpoint_name!r} {'needs' if needed else 'trains on no'} {what}, "
                    f"but they were {'given' if given else 'not given'}"
                )

    def metadata(self, variant: Variant) -> dict[str, Any]:
        """What the checkpoint sidecar records about this data (nothing for the paper's variants)."""
        meta: dict[str, Any] = {}
        if self.onpolicy:
            meta["onpolicy_episodes"] = len(self.onpolicy)
            if variant.stage == 1:
                meta["onpolicy_frames"] = sum(e.length for e in self.onpolicy)
            else:
                meta["onpolicy_decisions"] = sum(len(e.labels) for e in self.onpolicy if e.labels is not None)
        if self.grounded is not None:
            meta["future_source"] = variant.future_source
            meta["grounded_samples"] = self.grounded.samples
            meta["grounded_identity"] = self.grounded.identity
        return meta


def onpolicy_episodes(run_dir: RunDir, config: EvaConfig) -> list[Episode]:
    """The expert-labelled episodes of ``RUN/onpolicy`` with their features; ``ValueError`` says how to make them."""
    onpolicy = run_dir.onpolicy
    collect = f"`eva-lab collect --run {run_dir.root} --on-policy stage3`"
    encode = f"`eva-lab encode --run {run_dir.root}`"
    if not onpolicy.demos.is_file():
        raise ValueError(
            f"the onpolicy variants train on the on-policy episodes {onpolicy.demos}, which do not exist; "
            f"collect them with {collect}, then encode them with {encode}"
        )
    try:
        episodes = load_episodes(onpolicy.root, config)
    except FileNotFoundError:
        raise ValueError(
            f"the on-policy episodes {onpolicy.demos} have no {config.vision.encoder} features at "
            f"{config.vision.resolution} px; encode them with {encode}"
        ) from None
    unlabelled = [e.key for e in episodes if e.labels is None]
    if not episodes or unlabelled:
        raise ValueError(
            f"{onpolicy.demos} holds {len(episodes)} episode(s), {len(unlabelled)} without expert labels "
            f"({unlabelled[:5]}); on-policy data must come from {collect}"
        )
    return episodes


def main_first(ctx: DistContext, make: Callable[[bool], T]) -> T:
    """``make(is_main)`` on rank 0, then (after a barrier) on every other rank: rank 0 writes, the others read."""
    if ctx.is_main:
        made = make(True)
    ctx.barrier()
    if not ctx.is_main:
        made = make(False)
    return made


def _grounded(run_dir: RunDir, needed_by: str, ctx: DistContext, samples: int) -> GroundedSource:
    """The run's grounded futures with ``samples`` proposals per frame: rank 0 computes what is missing."""
    require_finished(run_dir, "stage2", needed_by)
    from eva_lab.train.grounded import ensure_grounded  # simulator and encoder imports, only when needed

    return main_first(ctx, lambda main: ensure_grounded(run_dir.root, samples=samples, progress=main))


def training_data(
    run_dir: RunDir, variant: Variant, config: EvaConfig, ctx: DistContext, grounded_samples: int = 1
) -> TrainingData:
    """The :class:`TrainingData` of ``variant``: on-policy episodes and grounded futures as it needs them.

    ``grounded_samples`` is P, the proposals per frame of the grounded futures (computed once and cached).
    """
    onpolicy = tuple(onpolicy_episodes(run_dir, config)) if variant.onpolicy else ()
    grounded = _grounded(run_dir, variant.checkpoint_name, ctx, grounded_samples) if variant.grounded else None
    return TrainingData(onpolicy=onpolicy, grounded=grounded)


def check_batch(recipe: TrainConfig, episodes: Sequence[Episode]) -> None:
    """The batch must not exceed the frames the episodes hold (every batch would repeat frames)."""
    frames = sum(e.length for e in episodes)
    if recipe.batch_size > frames:
        raise ValueError(
            f"batch size {recipe.batch_size} is larger than the {frames} frames of the run's {len(episodes)} "
            f"episode(s); pass --batch-size {frames} or less, or collect more episodes"
        )


def shared_normalizer(run_dir: RunDir, episodes: Sequence[Episode], ctx: DistContext) -> ActionNormalizer:
    """The run's action normaliser: rank 0 fits and writes it if absent, then every other rank reads it."""
    return main_first(ctx, lambda main: load_or_fit(run_dir.root, [e.actions for e in episodes]))


def stage_sampler(
    variant: Variant,
    episodes: Sequence[Episode],
    data: TrainingData,
    config: EvaConfig,
    normalizer: ActionNormalizer,
    seed: int,
) -> Sampler:
    """The stage sampler over the demonstrations and ``data``: Stage 1 takes the on-policy episodes'
    frames as more transitions, Stage 3 their labelled decisions (or the grounded futures)."""
    frames = [*episodes, *data.onpolicy] if variant.stage == 1 else list(episodes)
    labelled = data.onpolicy if variant.stage == 3 else ()
    return make_sampler(variant.stage, frames, config, normalizer, seed, labelled=labelled, grounded=data.grounded)
