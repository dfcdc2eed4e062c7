"""Process-group setup for multi-process training (``torchrun --nproc-per-node K``).

``torchrun`` (or any launcher following its convention) sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``. When they are present, :func:`distributed` joins the process group -- NCCL
when CUDA is available, gloo otherwise -- and picks ``cuda:LOCAL_RANK`` (or the CPU). Without
them the same code runs as a single process of rank 0, on ``cuda:0`` if there is one. A
``device`` argument (``eva-lab train --device``) overrides the choice: ``cpu`` always works,
and under torchrun ``cuda`` means ``cuda:LOCAL_RANK``. Every rank trains the same model under
``DistributedDataParallel``; ranks differ only in their data shard and flow noise, drawn from
rank-offset seeds (:func:`derive_seed`). Only rank 0 writes checkpoints and logs.

Launch: ``torchrun --nproc-per-node K -m eva_lab.cli -- train --run runs/NAME --stage N``; the
``--`` matters, since torchrun's own parser would otherwise take ``--run`` for ``--run-path``.
Several machines: the usual ``--nnodes``/``--rdzv-endpoint`` torchrun flags before ``-m``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist

from eva_lab.validate import device as check_device

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistContext:
    """Where this process sits: its rank, the number of ranks and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes checkpoints, logs and progress bars."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """True when several processes train together (a process group is initialised)."""
        return self.world_size > 1

    def barrier(self) -> None:
        """Wait for every rank (no-op in a single process)."""
        if self.enabled:
            dist.barrier()

    def all_mean(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` averaged over ranks (a copy; unchanged in a single process)."""
        if not self.enabled:
            return values.clone()
        out = values.detach().to(self.device, torch.float64).clone()
        dist.all_reduce(out)
        return (out / self.world_size).to(values.device)

    def all_gather(self, tensor: torch.Tensor) -> list[torch.Tensor]:
        """One same-shaped tensor per rank, in rank order, on the CPU (``[tensor]`` in a single process)."""
        if not self.enabled:
            return [tensor.detach().cpu()]
        local = tensor.detach().to(self.device)
        out = [torch.empty_like(local) for _ in range(self.world_size)]
        dist.all_gather(out, local)
        return [t.cpu() for t in out]


def _env_int(name: str) -> int:
    value = os.environ[name]
    try:
        number = int(value)
    except ValueError:
        raise ValueError(
            f"environment variable {name}={value!r} must be a non-negative integer (set by torchrun)"
        ) from None
    if number < 0:
        raise ValueError(f"environment variable {name}={value!r} must be a non-negative integer (set by torchrun)")
    return number


def _rank_device(local_rank: int, device: str | None) -> torch.device:
    """The device of rank ``local_rank`` under torchrun: the CPU if asked or without CUDA, else ``cuda:LOCAL_RANK``."""
    wanted = torch.device(device) if device is not None else None
    if (wanted is not None and wanted.type == "cpu") or not torch.cuda.is_available():
        return torch.device("cpu")
    if wanted is not None and (wanted.type != "cuda" or wanted.index not in (None, local_rank)):
        raise ValueError(f"--device={device!r} under torchrun: each rank uses cuda:LOCAL_RANK; pass 'cuda' or 'cpu'")
    if local_rank >= torch.cuda.device_count():
        raise ValueError(f"LOCAL_RANK={local_rank} but only {torch.cuda.device_count()} CUDA device(s) are visible")
    return torch.device(f"cuda:{local_rank}")


def context_from_env(device: str | None = None) -> DistContext:
    """Rank, world size and local rank from the environment, and the device (``device`` checked). Joins nothing."""
    if device is not None:
        check_device("device", device)
    present = [name for name in ENV_VARS if name in os.environ]
    if not present:
        chosen = device if device is not None else "cuda:0" if torch.cuda.is_available() else "cpu"
        return DistContext(device=torch.device(chosen))
    missing = [name for name in ENV_VARS if name not in os.environ]
    if missing:
        raise ValueError(
            f"distributed launch needs all of {list(ENV_VARS)}; found {present} but not {missing} "
            "(launch with torchrun)"
        )
    rank, world_size, local_rank = (_env_int(name) for name in ENV_VARS)
    if world_size == 0 or rank >= world_size:
        raise ValueError(f"RANK={rank} must be < WORLD_SIZE={world_size} (and WORLD_SIZE >= 1)")
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, device=_rank_device(local_rank, device))


@contextmanager
def distributed(device: str | None = None) -> Iterator[DistContext]:
    """This process's :class:`DistContext`; joins (and finally leaves) the process group if launched by torchrun.

    ``device`` as for :func:`context_from_env`. A process group that is already initialised (an
    outer caller owns it) is reused and left open.
    """
    ctx = context_from_env(device)
    owns_group = ctx.enabled and not dist.is_initialized()
    if ctx.device.type == "cuda":
        torch.cuda.set_device(ctx.device)
    if owns_group:
        backend = "nccl" if ctx.device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, rank=ctx.rank, world_size=ctx.world_size)
    try:
        yield ctx
    finally:
        if owns_group:
            dist.destroy_process_group()


def derive_seed(seed: int, stream: str, rank: int = 0) -> int:
    """An independent 63-bit seed for random ``stream`` ("sampler", "noise", ...) of ``rank``.

    Hashing keeps streams of different seeds, ranks and purposes apart (``seed + rank`` would
    give rank 1 of seed 0 the stream of rank 0 of seed 1).
    """
    digest = hashlib.sha256(f"eva-lab/{seed}/{stream}/{rank}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)
