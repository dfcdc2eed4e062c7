"""``eva-lab bench --train --stage N``: where one training update's time goes (paper Alg. 1).

:func:`profile_training` builds a stage objective of random-initialised modules of a preset
(random weights time the same arithmetic as trained ones), a real stage :class:`Sampler` over
synthetic episodes of the preset's shapes, and runs :class:`~eva_lab.train.loop._Trainer`'s
update -- the very code :func:`~eva_lab.train.loop.fit` runs -- under ``torch.profiler``. Each
update is split into the ranges the trainer marks (:data:`~eva_lab.train.loop.UPDATE_PHASES`);
``python`` is the time inside those ranges that no operator accounts for (interpreter, module
calls, dispatch). The result is per-phase milliseconds per update, medians of separately timed
updates for samples/s, and the losses of every update (for a fixed seed they repeat exactly).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from eva_lab.config import EvaConfig
from eva_lab.config import preset as load_preset
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import Sampler
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel
from eva_lab.provenance import device_name
from eva_lab.train.distributed import DistContext
from eva_lab.train.loop import UPDATE_PHASES, _Metrics, _Trainer
from eva_lab.train.stages import Objective, PolicyObjective, RefinerObjective, WorldModelObjective
from eva_lab.validate import non_negative_int, positive_int

EPISODES = 8
"""Synthetic episodes in the profiled sampler's cache."""

EPISODE_LENGTH = 40
"""Frames per synthetic episode (longer than any preset's horizon, so every chunk length occurs)."""

TRAIN_PHASES = (*UPDATE_PHASES, "python")
"""Phases of one update, in order; ``python`` is the un-attributed time inside the others."""


def synthetic_episodes(config: EvaConfig, seed: int = 0) -> list[Episode]:
    """:data:`EPISODES` random episodes with the preset's feature, action and text shapes."""
    gen = torch.Generator().manual_seed(seed)
    vision, text, action = config.vision, config.text, config.action
    episodes = []
    for i in range(EPISODES):
        mask = torch.arange(text.max_tokens) < 1 + i % text.max_tokens
        episodes.append(
            Episode(
                key=f"synthetic-{i}",
                task="synthetic",
                instruction="synthetic",
                features=torch.randn(EPISODE_LENGTH, vision.num_tokens, vision.feature_dim, generator=gen).half(),
                actions=torch.randn(EPISODE_LENGTH, action.dim, generator=gen),
                text_tokens=torch.randn(text.max_tokens, text.dim, generator=gen).half(),
                text_mask=mask,
            )
        )
    return episodes


def stage_objective(config: EvaConfig, stage: int, episodes: list[Episode], seed: int = 0) -> Objective:
    """The paper variant's objective of ``stage`` (1, 2 or 3), every module random-initialised from ``seed``."""
    torch.manual_seed(seed)
    world_model = WorldModel(config)
    world_model.feature_norm.fit(e.features for e in episodes)
    if stage == 1:
        return WorldModelObjective(world_model)
    policy = FlowPolicy(config)
    if stage == 2:
        return PolicyObjective(config, world_model, policy, config.train.lambda_wm)
    return RefinerObjective(config, world_model, policy, Refiner(config), config.policy.euler_steps)


def _trainer(config: EvaConfig, stage: int, steps: int, scratch: Path, seed: int) -> _Trainer:
    episodes = synthetic_episodes(config, seed)
    normalizer = ActionNormalizer.fit([e.actions.numpy() for e in episodes])
    sampler = Sampler(stage, episodes, config, normalizer, seed)
    objective = stage_objective(config, stage, episodes, seed)
    return _Trainer(objective, sampler, config.train, steps, DistContext(), scratch / "state", {})


@dataclass(frozen=True)
class TrainBench:
    """One profiled training: the setting, samples/s, per-phase ms per update and every update's loss."""

    preset: str
    stage: int
    batch: int
    bf16: bool
    steps: int
    warmup: int
    threads: int
    parameters: int
    trainable: int
    device: str
    torch: str
    samples_per_s: float
    update_ms: float
    phase_ms: dict[str, float]
    losses: list[float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _phase_ms(prof: profile, updates: int) -> dict[str, float]:
    """Per-update ms of each marked range (its total CPU time) plus ``python``: their self time summed."""
    events = {e.key: e for e in prof.key_averages() if e.key in UPDATE_PHASES}
    total = {name: events[name].cpu_time_total / 1e3 / updates if name in events else 0.0 for name in UPDATE_PHASES}
    total["python"] = sum(e.self_cpu_time_total for e in events.values()) / 1e3 / updates
    return total


def _timed(update: Callable[[], None], steps: int) -> list[float]:
    times = []
    for _ in range(steps):
        tick = time.perf_counter()
        update()
        times.append(time.perf_counter() - tick)
    return times


def profile_training(
    stage: int = 1,
    preset: str = "small",
    steps: int = 20,
    warmup: int = 3,
    threads: int = 1,
    batch: int | None = None,
    seed: int = 0,
) -> TrainBench:
    """Profile ``steps`` updates of ``stage`` after ``warmup`` untimed ones; prints nothing.

    The timed updates give samples/s (median update); the profiled ones, run after them, the
    per-phase breakdown. ``batch`` overrides the preset's ``train.batch_size``.
    """
    if stage not in (1, 2, 3):
        raise ValueError(f"stage must be 1, 2 or 3, got {stage!r}")
    positive_int("steps", steps)
    non_negative_int("warmup", warmup)
    positive_int("threads", threads)
    config = load_preset(preset)
    if batch is not None:
        config = config.replace(train=config.train.replace(batch_size=positive_int("batch", batch)))
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with tempfile.TemporaryDirectory(prefix="eva-train-bench-") as scratch:
            trainer = _trainer(config, stage, warmup + 2 * steps, Path(scratch), seed)
            metrics = _Metrics(trainer.ctx.device)
            losses: list[float] = []

            def update() -> None:
                metrics.reset()
                trainer.update(metrics)
                losses.append(float(metrics.sums["loss"]))

            _timed(update, warmup)
            times = _timed(update, steps)
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                _timed(update, steps)
    finally:
        torch.set_num_threads(previous)
    update_s = statistics.median(times)
    return TrainBench(
        preset=preset,
        stage=stage,
        batch=config.train.batch_size,
        bf16=config.train.bf16,
        steps=steps,
        warmup=warmup,
        threads=threads,
        parameters=sum(p.numel() for p in trainer.objective.parameters()),
        trainable=sum(p.numel() for p in trainer.trainable.values()),
        device=device_name(torch.device("cpu")),
        torch=torch.__version__,
        samples_per_s=config.train.batch_size / update_s,
        update_ms=update_s * 1e3,
        phase_ms=_phase_ms(prof, steps),
        losses=losses,
    )
