"""The decoder's training loop: one session of AdamW on :func:`decoders.model.reconstruction_loss`.

:func:`fit` trains until the session's steps or seconds end (:class:`FitPlan`), with warm-up then
cosine decay of the learning rate over the session (:func:`lr_factor`), tqdm progress with an ETA,
and a save every :data:`SAVE_EVERY_S` seconds for an interrupted session to resume from. Both the
run's own decoder (:mod:`decoders.train`) and the cached one (:mod:`decoders.sessions`) train with it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch
from tqdm import tqdm

from decoders.frames import FrameSet
from decoders.model import FeatureDecoder, reconstruction_loss
from eva_lab.model.checkpoint import restore_optimizer_state

SAVE_EVERY_S = 60.0
"""Seconds between saves of an unfinished cached training (what an interrupted one resumes from)."""


@dataclass(frozen=True)
class FitPlan:
    """One training session: at most ``steps`` steps and at most ``seconds`` of wall time (None: no bound)."""

    steps: int | None
    seconds: float | None
    batch_size: int
    lr: float
    ssim_weight: float
    bf16: bool
    seed: int

    def __post_init__(self) -> None:
        if self.steps is None and self.seconds is None:
            raise ValueError("a decoder training session needs a step bound, a time bound, or both")

    def progress(self, step: int, elapsed: float) -> float:
        """How far through the session (0 to 1): by steps or by time, whichever is further."""
        by_steps = step / self.steps if self.steps else 0.0
        by_time = elapsed / self.seconds if self.seconds else 0.0
        return min(1.0, max(by_steps, by_time))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FitState:
    """Where a session is: steps taken, training seconds spent, the last loss."""

    step: int = 0
    elapsed: float = 0.0
    loss: float = math.nan


def lr_factor(progress: float, warmup: float = 0.05) -> float:
    """Learning-rate factor at ``progress`` (0 to 1): linear warm-up over ``warmup``, then cosine decay to 0 at 1."""
    return min(1.0, (progress + 1e-3) / warmup) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def _estimated_total(plan: FitPlan, state: FitState) -> int | None:
    """The session's steps when it ends (for the progress bar's ETA): its step bound, or what the time allows."""
    if plan.seconds is None or state.step == 0:
        return plan.steps
    by_time = int(state.step * plan.seconds / max(state.elapsed, 1e-9))
    return min(plan.steps, by_time) if plan.steps else by_time


def fit(
    decoder: FeatureDecoder,
    frames: FrameSet,
    plan: FitPlan,
    state: FitState | None = None,
    optimizer_state: tuple[dict[str, torch.Tensor], dict[str, Any]] | None = None,
    save: Callable[[FitState, torch.optim.Optimizer], None] | None = None,
    progress: bool = True,
) -> FitState:
    """AdamW on :func:`reconstruction_loss` over random batches of ``frames`` until the plan's steps or seconds end.

    ``state`` and ``optimizer_state`` continue an interrupted session; ``save(state, optimizer)`` is
    called every :data:`SAVE_EVERY_S` seconds. Batches come from a generator seeded by (seed, step).
    """
    state = state or FitState()
    optimizer = torch.optim.AdamW(decoder.parameters(), lr=plan.lr, weight_decay=1e-4)
    if optimizer_state is not None:
        restore_optimizer_state(optimizer, *optimizer_state)
    generator = torch.Generator().manual_seed(plan.seed * 1_000_003 + state.step)
    last_save = time.monotonic()
    total = _estimated_total(plan, state)
    bar = tqdm(total=total, initial=state.step, desc="decoder", unit="step", disable=not progress)
    while plan.progress(state.step, state.elapsed) < 1.0:
        start = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = plan.lr * lr_factor(plan.progress(state.step, state.elapsed))
        decoder.train()
        feats, target = frames.batch(torch.randint(len(frames), (plan.batch_size,), generator=generator))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=plan.bf16):
            pred = decoder(feats)
        loss = reconstruction_loss(pred.float(), target, ssim_weight=plan.ssim_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        state.step, state.elapsed, state.loss = state.step + 1, state.elapsed + time.perf_counter() - start, loss.item()
        bar.total = _estimated_total(plan, state)
        bar.set_postfix(loss=f"{state.loss:.4f}")
        bar.update(1)
        if save is not None and time.monotonic() - last_save >= SAVE_EVERY_S:
            save(state, optimizer)
            last_save = time.monotonic()
    bar.close()
    return state
