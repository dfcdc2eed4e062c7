"""Rollout processes: how many a machine allows, their initializer, and the in-process executor.

Shared by the expert's collection (:mod:`eva_lab.data.collect`) and the on-policy collection
(:mod:`eva_lab.data.onpolicy`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

from eva_lab.validate import positive_int


def one_rasteriser_thread() -> None:
    """A worker process's initializer: one rasteriser thread, since the pool already keeps every core busy."""
    os.environ.setdefault("LP_NUM_THREADS", "1")


class InlineExecutor(Executor):
    """Runs each submitted call at once in this process (``workers=1``)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as err:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(err)
        return future


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity set where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_workers(workers: int) -> int:
    """Rollout processes: a positive integer, at most the machine's CPU cores."""
    positive_int("workers", workers)
    if workers > cpu_cores():
        raise ValueError(
            f"workers must be at most the {cpu_cores()} CPU core(s) of this machine (rollouts are CPU bound, "
            f"extra processes only slow each other down), got {workers}"
        )
    return workers
