"""One training loop for all three stages (paper Alg. 1: AdamW with cosine decay).

:func:`fit` optimises a stage objective (:mod:`eva_lab.train.stages`) on batches from a stage
sampler (:mod:`eva_lab.data.samplers`), which reads the in-memory feature cache -- no encoder
runs per batch. Per step: learning rate from :func:`learning_rate` (linear warmup, then cosine
to ``min_lr``), forward under optional bfloat16 autocast, backward, gradient clipping to
``grad_clip`` (the norm is logged before clipping), AdamW step.

Choices:

* AdamW runs fused on CPU and CUDA (:data:`FUSED_ADAMW_DEVICES`).
* Weight decay applies to the weights of linear layers only; biases, norms, positional
  embeddings and learned queries are not decayed (:func:`parameter_groups`).
* ``batch_size`` is per process; under ``torchrun`` the global batch is ``batch_size x
  world_size``. Each rank draws its own shard from rank-offset sampler and noise seeds.
* Determinism: the sampler's generator and the flow-noise generator (policy time/noise,
  Stage 3 proposals) are the only randomness; both are seeded and saved.

Resuming (the default): every ``checkpoint_every`` steps rank 0 writes the training state --
trainable parameters, AdamW state, the step, every rank's generator states and the caller's
``identity`` (the effective configuration) -- with :func:`eva_lab.model.checkpoint.save_state_dict`
(safetensors + JSON with a tensor hash, no pickle), then the inference checkpoint through the
caller's ``save``. A later :func:`fit` of the same training continues from that state bit for
bit: an interrupted and resumed run ends with the same weights as an uninterrupted one. No
state, or the remains of a state save cut short, means step 0; a damaged state, or one saved
under other settings, is refused with the reason (``restart=True`` discards it and starts
over). The training state is deleted once the final checkpoint is written.

Metrics go to a JSON-lines file, one record per ``log_every`` steps: step, loss, its
components (``loss_<name>``), lr, grad norm, samples/s (all ranks) and elapsed seconds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.profiler import record_function
from tqdm.auto import tqdm

from eva_lab.config import TrainConfig, differences
from eva_lab.model.checkpoint import (
    IncompleteCheckpoint,
    flatten_optimizer_state,
    load_state_dict,
    remove_checkpoint,
    restore_optimizer_state,
    save_state_dict,
)
from eva_lab.run import atomic_write_text
from eva_lab.train.distributed import DistContext, derive_seed
from eva_lab.train.stages import Objective
from eva_lab.validate import positive_int

STATE_FORMAT = "eva-lab/train-state/v1"
RESTART_HINT = "start this stage over with --restart"
UPDATE_PHASES = ("data", "forward", "backward", "clip", "optimizer")
"""The profiler ranges one update is split into, in order (``eva-lab bench --train``)."""
FUSED_ADAMW_DEVICES = ("cpu", "cuda")
"""Devices whose AdamW step runs as one fused kernel over all parameters: the same update up to
float rounding (a few 1e-7 relative), and on a CPU over ten times faster than the per-parameter
loop, whose Python overhead dominated the optimizer phase."""


class BatchSampler(Protocol):
    generator: torch.Generator

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]: ...


@dataclass
class Summary:
    """Where a run stands: last step, mean losses over the last logging window, timing."""

    step: int
    steps: int
    loss: float = math.nan
    components: dict[str, float] = field(default_factory=dict)
    samples_per_s: float = math.nan
    elapsed_s: float = 0.0

    @property
    def complete(self) -> bool:
        return self.step == self.steps


def parameter_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups over the trainable parameters: linear weights decayed, everything else not."""
    decayed = {id(m.weight) for m in module.modules() if isinstance(m, nn.Linear)}
    decay, no_decay = [], []
    for _, p in module.named_parameters():
        if p.requires_grad:
            (decay if id(p) in decayed else no_decay).append(p)
    if not decay and not no_decay:
        raise ValueError(
            f"{type(module).__name__} has no trainable parameter; expected at least one with requires_grad=True"
        )
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def learning_rate(step: int, steps: int, recipe: TrainConfig) -> float:
    """lr of update ``step`` (0-based) of ``steps``: linear warmup to ``lr``, cosine to ``min_lr``.

    The first update after warmup uses ``lr``, the last one exactly ``min_lr``.
    """
    if step < recipe.warmup_steps:
        return recipe.lr * (step + 1) / recipe.warmup_steps
    progress = min(1.0, (step - recipe.warmup_steps) / max(1, steps - 1 - recipe.warmup_steps))
    return recipe.min_lr + 0.5 * (recipe.lr - recipe.min_lr) * (1.0 + math.cos(math.pi * progress))


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class _Metrics:
    """Sums over the current logging window, kept on the device (no sync per step)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.sums: dict[str, torch.Tensor] = {}
        self.started = time.perf_counter()

    def add(self, loss: torch.Tensor, parts: dict[str, torch.Tensor], grad_norm: torch.Tensor) -> None:
        values = {"loss": loss.detach(), **{f"loss_{k}": v for k, v in parts.items()}, "grad_norm": grad_norm.detach()}
        for name, value in values.items():
            self.sums[name] = self.sums.get(name, torch.zeros((), device=self.device)) + value.float()
        self.count += 1

    def means(self, ctx: DistContext) -> dict[str, float]:
        names = sorted(self.sums)
        stacked = torch.stack([self.sums[n] for n in names]) / self.count
        return dict(zip(names, ctx.all_mean(stacked).tolist()))


def _rng_tensors(ctx: DistContext, sampler: BatchSampler, noise: torch.Generator) -> dict[str, torch.Tensor]:
    """Every rank's generator states (collective: all ranks must call it)."""
    out: dict[str, torch.Tensor] = {}
    for name, gen in (("sampler", sampler.generator), ("noise", noise)):
        for rank, state in enumerate(ctx.all_gather(gen.get_state())):
            out[f"rng.{name}.{rank}"] = state
    return out


def _read_log(path: Path, upto: int) -> str:
    """The log's records with ``step <= upto``: steps logged after the resumed state are dropped,
    and so is a line cut short by a crash."""
    if not path.exists():
        return ""
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= upto:
                kept.append(line + "\n")
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    return "".join(kept)


class _Trainer:
    """State of one :func:`fit` call; see the module docstring."""

    def __init__(
        self,
        objective: Objective,
        sampler: BatchSampler,
        recipe: TrainConfig,
        steps: int,
        ctx: DistContext,
        state_path: Path,
        identity: Mapping[str, Any],
    ):
        self.objective, self.sampler, self.recipe, self.steps, self.ctx, self.state_path = (
            objective,
            sampler,
            recipe,
            steps,
            ctx,
            state_path,
        )
        self.identity = json.loads(json.dumps(dict(identity)))  # as it reads back from the state (tuples -> lists)
        objective.to(ctx.device).train()
        self.trainable = {name: p for name, p in objective.named_parameters() if p.requires_grad}
        self.optimizer = torch.optim.AdamW(
            parameter_groups(objective, recipe.weight_decay),
            lr=recipe.lr,
            betas=recipe.betas,
            fused=ctx.device.type in FUSED_ADAMW_DEVICES or None,
        )
        self.noise = torch.Generator(device=ctx.device).manual_seed(derive_seed(recipe.seed, "noise", ctx.rank))
        self.model: nn.Module = objective
        if ctx.enabled:
            device_ids = [ctx.device.index] if ctx.device.type == "cuda" else None
            # The graph is the same every step; DDP then also handles parameters a stage never
            # reaches (Stage 1: the last block's current branch, which only feeds c_t).
            self.model = DistributedDataParallel(objective, device_ids=device_ids, static_graph=True)
        self.step = 0
        self.elapsed_before = 0.0

    # -- training state --------------------------------------------------------------------
    def save_state(self, summary: Summary) -> None:
        rng = _rng_tensors(self.ctx, self.sampler, self.noise)
        if not self.ctx.is_main:
            return
        optim_tensors, optim_meta = flatten_optimizer_state(self.optimizer)
        tensors = {**{f"param.{n}": p for n, p in self.trainable.items()}, **optim_tensors, **rng}
        meta = {
            "format": STATE_FORMAT,
            "step": self.step,
            "steps": self.steps,
            "batch_size": self.recipe.batch_size,
            "world_size": self.ctx.world_size,
            "elapsed_s": summary.elapsed_s,
            "optimizer": optim_meta,
            "identity": self.identity,
        }
        save_state_dict(self.state_path, tensors, meta)

    def _read_state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        """The saved state's tensors and metadata; ``None`` if there is none (or only a cut-short save)."""
        try:
            return load_state_dict(self.state_path)
        except IncompleteCheckpoint:
            return None
        except ValueError as err:
            raise ValueError(f"{err} (the saved state of an unfinished training); {RESTART_HINT}") from None

    def _check_state(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        """``ValueError`` unless the saved state belongs to this very training (settings, parameters, shapes)."""
        expected = {
            "format": STATE_FORMAT,
            "steps": self.steps,
            "batch_size": self.recipe.batch_size,
            "world_size": self.ctx.world_size,
        }
        for key, want in expected.items():
            if meta.get(key) != want:
                raise ValueError(
                    f"training state {self.state_path} has {key}={meta.get(key)!r} but this run has {key}={want!r}; "
                    f"resume with the same settings, or {RESTART_HINT}"
                )
        changed = differences(meta["identity"], self.identity) if "identity" in meta else []  # none: an older state
        if changed:
            shown = "; ".join(f"{k}: saved {a!r}, now {b!r}" for k, a, b in changed)
            raise ValueError(
                f"training state {self.state_path} was saved under other settings ({shown}); "
                f"restore them (config.json, flags), or {RESTART_HINT}"
            )
        names = {k[len("param.") :]: tuple(v.shape) for k, v in tensors.items() if k.startswith("param.")}
        fits = {name: tuple(p.shape) for name, p in self.trainable.items()} == names
        if not fits:
            missing, extra = sorted(set(self.trainable) - set(names)), sorted(set(names) - set(self.trainable))
            raise ValueError(
                f"training state {self.state_path} does not fit this objective: "
                f"missing {missing[:3]}, unexpected {extra[:3]} (or other shapes); {RESTART_HINT}"
            )

    def load_state(self) -> bool:
        """Continue from the saved training state; ``False`` (nothing changed) when there is none."""
        saved = self._read_state()
        if saved is None:
            return False
        tensors, meta = saved
        self._check_state(tensors, meta)
        with torch.no_grad():
            for name, p in self.trainable.items():
                p.copy_(tensors[f"param.{name}"])
        restore_optimizer_state(
            self.optimizer, {k: v for k, v in tensors.items() if k.startswith("optimizer.")}, meta["optimizer"]
        )
        self.sampler.generator.set_state(tensors[f"rng.sampler.{self.ctx.rank}"])
        self.noise.set_state(tensors[f"rng.noise.{self.ctx.rank}"])
        self.step = int(meta["step"])
        self.elapsed_before = float(meta["elapsed_s"])
        return True

    # -- one update ------------------------------------------------------------------------
    def update(self, metrics: _Metrics) -> None:
        lr = learning_rate(self.step, self.steps, self.recipe)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        with record_function("data"):
            batch = _to_device(self.sampler.sample(self.recipe.batch_size), self.ctx.device)
        autocast = torch.autocast(self.ctx.device.type, dtype=torch.bfloat16) if self.recipe.bf16 else nullcontext()
        with record_function("forward"), autocast:
            loss, parts = self.model(batch, self.noise)
        with record_function("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with record_function("clip"):
            grad_norm = torch.nn.utils.clip_grad_norm_(list(self.trainable.values()), self.recipe.grad_clip)
        with record_function("optimizer"):
            self.optimizer.step()
        self.step += 1
        metrics.add(loss, parts, grad_norm)


def fit(
    objective: Objective,
    sampler: BatchSampler,
    recipe: TrainConfig,
    steps: int,
    *,
    ctx: DistContext,
    state_path: Path,
    log_path: Path,
    save: Callable[[Summary], None],
    restart: bool = False,
    identity: Mapping[str, Any] | None = None,
    desc: str = "train",
) -> Summary:
    """Train ``objective`` for ``steps`` updates, continuing the saved state at ``state_path`` unless ``restart``.

    ``recipe`` supplies lr, betas, weight decay, warmup, batch size, grad clip, bf16, seed,
    ``checkpoint_every`` and ``log_every``. ``save(summary)`` writes the inference checkpoint;
    rank 0 calls it every ``checkpoint_every`` steps and at the end, right after the
    training state at ``state_path``. ``identity`` (JSON values, e.g. the effective config) is
    stored with the state, and a state saved with other values is refused. Every rank
    returns the final :class:`Summary`.
    """
    positive_int("steps", steps)
    trainer = _Trainer(objective, sampler, recipe, steps, ctx, Path(state_path), identity or {})
    _start(trainer, restart, log_path, desc)
    summary = Summary(step=trainer.step, steps=steps, elapsed_s=trainer.elapsed_before)
    started = time.perf_counter()
    metrics = _Metrics(ctx.device)
    bar = tqdm(total=steps, initial=trainer.step, desc=desc, unit="step", disable=not ctx.is_main, dynamic_ncols=True)
    with bar, log_path.open("a") if ctx.is_main else nullcontext() as log:
        while trainer.step < steps:
            trainer.update(metrics)
            bar.update(1)
            step = trainer.step
            summary.step, summary.elapsed_s = step, trainer.elapsed_before + time.perf_counter() - started
            if step % recipe.log_every == 0 or step == steps:
                _log(summary, metrics, trainer, log, bar)
            if step % recipe.checkpoint_every == 0 or step == steps:
                _checkpoint(summary, metrics, trainer, save)
    if ctx.is_main:
        remove_checkpoint(trainer.state_path)
    ctx.barrier()
    return summary


def _start(trainer: _Trainer, restart: bool, log_path: Path, desc: str) -> None:
    """Continue the saved training state unless ``restart``; rank 0 clears a stale one and trims the log to the step."""
    resumed = not restart and trainer.load_state()
    if not trainer.ctx.is_main:
        return
    if resumed:
        tqdm.write(f"{desc}: resuming from step {trainer.step} ({trainer.state_path})")
    if trainer.step == 0:
        remove_checkpoint(trainer.state_path)
    atomic_write_text(log_path, _read_log(log_path, trainer.step))


def _checkpoint(summary: Summary, metrics: _Metrics, trainer: _Trainer, save: Callable[[Summary], None]) -> None:
    """The training state (unless this is the last step) and, on rank 0, the inference checkpoint."""
    paused = time.perf_counter()
    if trainer.step < trainer.steps:
        trainer.save_state(summary)
    if trainer.ctx.is_main:
        save(summary)
    metrics.started += time.perf_counter() - paused  # throughput counts training time only


def _log(summary: Summary, metrics: _Metrics, trainer: _Trainer, log, bar: tqdm) -> None:
    means = metrics.means(trainer.ctx)
    seconds = time.perf_counter() - metrics.started
    summary.samples_per_s = metrics.count * trainer.recipe.batch_size * trainer.ctx.world_size / max(seconds, 1e-9)
    summary.loss = means.pop("loss")
    grad_norm = means.pop("grad_norm")
    summary.components = {k[len("loss_") :]: v for k, v in means.items()}
    if not math.isfinite(summary.loss):
        raise FloatingPointError(
            f"training loss is {summary.loss} at step {summary.step}; lower train.lr or run with --no-bf16"
        )
    metrics.reset()
    if log is not None:
        record = {
            "step": summary.step,
            "loss": summary.loss,
            **{f"loss_{k}": v for k, v in summary.components.items()},
            "lr": trainer.optimizer.param_groups[0]["lr"],
            "grad_norm": grad_norm,
            "samples_per_s": summary.samples_per_s,
            "elapsed_s": summary.elapsed_s,
        }
        log.write(json.dumps(record) + "\n")
        log.flush()
    bar.set_postfix(loss=f"{summary.loss:.4f}", samples_s=f"{summary.samples_per_s:.0f}")
