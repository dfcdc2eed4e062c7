"""Rollout processes: how many a machine allows, their initializer, their pool and the in-process executor.

Shared by the expert's collection (:mod:`eva_lab.data.collect`), the on-policy collection
(:mod:`eva_lab.data.onpolicy`), evaluation roll-outs and grounding. A worker ignores Ctrl-C: the
parent alone is interrupted, ends its workers (:func:`process_pool`) and prints the one line
that says how to resume; the workers' GL contexts close at their exit
(:class:`eva_lab.envs.base.Renderer`).
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing.context import BaseContext
from typing import Any

from eva_lab.validate import positive_int


def init_rollout_worker() -> None:
    """A worker process's first call: one rasteriser thread (the pool already keeps every core busy), no Ctrl-C.

    The terminal sends Ctrl-C to every process of the command; the parent handles it
    (:func:`process_pool`), so a worker's own ``KeyboardInterrupt`` would only print its traceback.
    """
    os.environ.setdefault("LP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked since its spawn (:class:`_Pool`)


class _Pool(ProcessPoolExecutor):
    """A pool whose workers are born with Ctrl-C blocked: the executor spawns them inside ``submit``, and a
    process starts with its parent's signal mask, so a Ctrl-C that arrives while a worker is still importing
    stays pending until :func:`init_rollout_worker` ignores it (instead of a ``KeyboardInterrupt`` traceback)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return super().submit(fn, *args, **kwargs)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


@contextmanager
def process_pool(
    workers: int, context: BaseContext, initializer: Callable[..., None], initargs: tuple[Any, ...] = ()
) -> Iterator[ProcessPoolExecutor]:
    """A process pool whose workers are ended at once when the body raises (Ctrl-C included).

    ``initializer`` must call :func:`init_rollout_worker`. On success the pool shuts down as
    ``with ProcessPoolExecutor(...)`` does; on an exception the running workers are terminated
    and the queued calls cancelled, instead of waiting for every running episode to finish.
    """
    pool = _Pool(workers, mp_context=context, initializer=initializer, initargs=initargs)
    try:
        yield pool
    except BaseException:
        _end(pool)
        raise
    pool.shutdown()


def _end(pool: ProcessPoolExecutor) -> None:
    # The executor offers no public way to stop a running call; its process table is the only handle.
    for process in list((pool._processes or {}).values()):
        process.terminate()
    pool.shutdown(cancel_futures=True)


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
