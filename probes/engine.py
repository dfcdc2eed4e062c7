"""The resumable study engine: units of work, their dependencies, marking what is done, the record, execution.

A study (``eva-lab study``, :mod:`probes.study`; the on-policy study, :mod:`probes.onpolicy`) is a
plan of units, each with an ``id``, a ``kind``, an ``estimate_s`` (seconds, from the run's own cost
rates), ``after`` (the ids of the units whose output it reads) and ``done`` (its work found on disk
when planned). The engine holds what every study shares:

* :func:`mark` -- each unit done when its own check says so and nothing it reads is about to run;
* :class:`StudyLog` -- the study's record in ``probes/<name>.json``, rewritten atomically after every
  unit (each unit's status, wall seconds, the seconds of the call that did it, its result), so a kill
  loses at most the units in flight; :func:`stored_study` reads an earlier call's record;
* :class:`Progress` -- a bar on stderr weighted by the units' estimates, with an ETA (:func:`eta_s`);
* :func:`execute` -- the pending units through an executor: :class:`InProcess` (the default: one
  after the other, in plan order) or :class:`OnRay` (every unit a Ray task, started as soon as the
  units it reads have finished; ``--ray ADDRESS`` or ``--ray auto`` of the study commands).

On Ray the driver is the one owner of the record: a task does its unit (its own output files: a
checkpoint, an evaluation file) and returns its result, which the driver writes into the record. A
unit's result depends on its inputs and seeds only, so a study on Ray ends with the results of the
in-process one; it resumes the same way, from what is on disk. Workers on the driver's machine share
its file system; a cluster of several machines needs the run directory on a file system every node
mounts at the same path. Kinds named ``alone`` (measured times: decision timings) run with no other
unit in flight.
"""

from __future__ import annotations

import importlib.util
import platform
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from tqdm.auto import tqdm

from eva_lab.run import RunDir
from eva_lab.validate import is_number
from probes.common import stored_record, write_result


class Unit(Protocol):
    """What the engine reads of a study's unit (each study's own dataclass adds what its work needs)."""

    id: str
    kind: str
    estimate_s: float
    after: tuple[str, ...]
    done: bool


@dataclass(frozen=True)
class Status:
    """Whether a unit's work is on disk, what a reader should know, and (when done) its result."""

    done: bool
    note: str = ""
    result: dict[str, Any] | None = None


def mark(
    units: Sequence[Any], status: Callable[[Any], Status], held: Callable[[Any], str] = lambda unit: ""
) -> tuple[list[Any], dict[str, Any]]:
    """Each unit with ``done`` and ``note`` set: done when ``status(unit)`` says so and no unit it reads is pending.

    ``held(unit)``, when not empty, is the note of a unit not done (why this call will not run it).
    Returns the marked units and the result of every unit found done.
    """
    pending: set[str] = set()
    marked, found = [], {}
    for unit in units:
        waiting = [dep for dep in unit.after if dep in pending]
        state = Status(False, f"after {waiting[0]}") if waiting else status(unit)
        if not state.done and held(unit):
            state = Status(False, held(unit))
        if state.done:
            found[unit.id] = state.result
        else:
            pending.add(unit.id)
        marked.append(replace(unit, done=state.done, note=state.note))
    return marked, found


def stored_study(run: RunDir, name: str, what: str, command: str) -> dict[str, Any]:
    """``probes/<name>.json`` of an earlier call (empty if absent); a ``ValueError`` naming it if it is broken."""
    rerun = f"`{command} --run {run.root}` (trained variants and evaluations are reused)"
    return stored_record(run, name, "units", what, rerun)


def machine() -> str:
    """This machine, as every study's provenance names it."""
    return f"{platform.node()} ({platform.platform()}, Python {platform.python_version()})"


class StudyLog:
    """A study's record ``probes/<name>.json`` while it runs: each unit's record, rewritten atomically.

    A subclass builds :attr:`units` (one record per unit, ``status`` skipped / pending / ...) and
    :meth:`content` (the rest of the record).
    """

    def __init__(self, run: RunDir, name: str):
        self.run, self.name, self.started = run, name, time.perf_counter()
        self.units: dict[str, dict[str, Any]] = {}

    def ran(self, unit: Unit, wall_s: float, result: dict[str, Any] | None) -> None:
        self.units[unit.id].update(status="ran", wall_s=wall_s, work_s=wall_s)
        if result is not None:
            self.units[unit.id]["result"] = result
        self.write()

    def results(self) -> dict[str, dict[str, Any] | None]:
        """Each finished unit's result (skipped ones: as recorded or found on disk)."""
        return {uid: r.get("result") for uid, r in self.units.items() if r["status"] in ("ran", "skipped")}

    def content(self, complete: bool) -> dict[str, Any]:
        raise NotImplementedError

    def write(self, complete: bool = False) -> Path:
        return write_result(self.run, self.name, self.content(complete))


def eta_s(remaining: dict[str, float], estimated: dict[str, float], observed: dict[str, float]) -> float:
    """Seconds left: each kind's remaining estimate times that kind's observed / estimated seconds so far.

    A kind with no finished unit yet takes the ratio of all finished units (1 before any finished).
    """
    total = sum(estimated.values())
    overall = sum(observed.values()) / total if total > 0 else 1.0
    return sum(
        left * (observed.get(kind, 0.0) / estimated[kind] if estimated.get(kind, 0.0) > 0 else overall)
        for kind, left in remaining.items()
    )


def clock(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"


class Progress:
    """A bar on stderr over a plan's pending units, weighted by their estimated seconds, with an ETA (:func:`eta_s`).

    ``name`` starts the bar; ``note`` ends every description (the study: its training fraction).
    """

    def __init__(
        self, pending: Sequence[Any], kinds: Sequence[str], enabled: bool, name: str = "study", note: str = ""
    ):
        self.count, self.index, self.note = len(pending), 0, note
        self.remaining = {kind: sum(u.estimate_s for u in pending if u.kind == kind) for kind in kinds}
        self.estimated: dict[str, float] = {}
        self.observed: dict[str, float] = {}
        self.bar = tqdm(
            total=max(sum(self.remaining.values()), 1e-9),
            bar_format=name + " {percentage:3.0f}%|{bar:20}| {desc}",
            file=sys.stderr,
            disable=not enabled,
            dynamic_ncols=True,
        )
        self._show("starting")

    def _show(self, doing: str) -> None:
        self.bar.set_description_str(f"[{self.index}/{self.count}] {doing}; ETA {clock(self.eta)}{self.note}")

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()

    @property
    def eta(self) -> float:
        return eta_s(self.remaining, self.estimated, self.observed)

    def start(self, unit: Any) -> None:
        self.index += 1
        self._show(unit.id)

    def finish(self, unit: Any, wall_s: float) -> None:
        self.remaining[unit.kind] -= unit.estimate_s
        self.estimated[unit.kind] = self.estimated.get(unit.kind, 0.0) + unit.estimate_s
        self.observed[unit.kind] = self.observed.get(unit.kind, 0.0) + wall_s
        self.bar.update(unit.estimate_s)
        self._show("done" if self.index == self.count else unit.id + " done")


# -- execution --------------------------------------------------------------------------------------
Call = Callable[[Any, bool], Any]
"""Does one unit: ``call(unit, restart)`` (``restart``: a unit it reads ran in this call) -> its result."""

Started = Callable[[Any], bool]
"""Takes a unit about to start; whether it restarts (a unit it reads ran in this call)."""

Finished = Callable[[Any, float, Any], None]
"""Takes a finished unit, its wall seconds and its result (the driver records it)."""


def timed(call: Call, unit: Any, restart: bool) -> tuple[float, Any]:
    """``call(unit, restart)`` and its wall seconds."""
    started = time.perf_counter()
    result = call(unit, restart)
    return time.perf_counter() - started, result


def on_worker(call: Call, unit: Any, restart: bool, threads: int) -> tuple[float, Any]:
    """:func:`timed` in a Ray worker with ``threads`` torch threads (the CPUs its task holds)."""
    import torch

    torch.set_num_threads(threads)
    return timed(call, unit, restart)


class Executor(Protocol):
    def run(self, units: Sequence[Any], call: Call, started: Started, finished: Finished) -> None: ...


class InProcess:
    """Every unit in this process, one after the other, in plan order."""

    def run(self, units: Sequence[Any], call: Call, started: Started, finished: Finished) -> None:
        for unit in units:
            wall_s, result = timed(call, unit, started(unit))
            finished(unit, wall_s, result)


@dataclass(frozen=True)
class OnRay:
    """Every unit a Ray task of ``cpus`` CPUs (as many torch threads) on the cluster at ``address`` (``auto``: the
    running one; ``local``: a new instance on this machine), started once the units it reads (``after``) have
    finished, and no more at once than the cluster's CPUs hold (:meth:`slots`); a unit of a kind in ``alone`` runs
    with nothing else in flight. An already initialised Ray is used as it is."""

    address: str = "auto"
    cpus: float = 1.0
    alone: Collection[str] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.address, str) or not self.address:
            raise ValueError(f"ray address must be 'auto', 'local' or host:port, got {self.address!r}")
        if not (is_number(self.cpus) and self.cpus >= 1):
            raise ValueError(f"cpus per Ray task must be a number >= 1, got {self.cpus!r}")
        if importlib.util.find_spec("ray") is None:
            raise ValueError(f"--ray {self.address} needs the ray extra: pip install 'eva-lab[ray]' (make setup-ray)")

    def _ray(self) -> Any:
        import ray

        if not ray.is_initialized():
            ray.init(address=None if self.address == "local" else self.address, log_to_driver=False)
        return ray

    def _ready(self, unit: Any, units: Sequence[Any], finished: set[str], flying: Collection[Any]) -> bool:
        planned = {u.id for u in units}
        if any(dep in planned and dep not in finished for dep in unit.after):
            return False
        return not flying or (unit.kind not in self.alone and all(u.kind not in self.alone for u in flying))

    def run(self, units: Sequence[Any], call: Call, started: Started, finished: Finished) -> None:
        ray = self._ray()
        task = ray.remote(num_cpus=self.cpus, max_retries=0)(on_worker)
        threads = max(1, int(self.cpus))
        slots = self.slots(ray)
        waiting, flying, done = list(units), {}, set()
        try:
            while waiting or flying:
                for unit in [u for u in waiting if self._ready(u, units, done, flying.values())]:
                    if len(flying) >= slots or not self._ready(unit, units, done, flying.values()):
                        break  # the cluster is full, an alone unit just started, or one must wait for those in flight
                    flying[task.remote(call, unit, started(unit), threads)] = unit
                    waiting.remove(unit)
                (ref,), _ = ray.wait(list(flying), num_returns=1)
                unit = flying.pop(ref)
                wall_s, result = self._get(ray, ref)
                done.add(unit.id)
                finished(unit, wall_s, result)
        finally:
            for ref in flying:
                ray.cancel(ref)

    def slots(self, ray: Any) -> int:
        """Units in flight at once: as many as the cluster's CPUs hold (at least one), so that a unit is started,
        and shown started, when a CPU is free for it rather than queued inside Ray."""
        return max(1, int(ray.cluster_resources().get("CPU", 1) // self.cpus))

    @staticmethod
    def _get(ray: Any, ref: Any) -> Any:
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as error:
            raise error.as_instanceof_cause() from None


def executor(ray: str | None, alone: Collection[str] = ()) -> Executor:
    """In-process without ``ray``, else on the Ray cluster at ``ray`` (``auto``, ``local`` or host:port)."""
    return InProcess() if ray is None else OnRay(ray, alone=alone)


def execute(
    units: Sequence[Any], call: Call, log: StudyLog, bar: Progress, runner: Executor | None = None
) -> list[str]:
    """Run ``units`` (pending, in plan order) through ``runner`` (default in-process), recording each as it
    finishes (:meth:`StudyLog.ran`) and showing it on ``bar``; the ids in the order they finished.

    A unit restarts (``call(unit, True)``) when a unit it reads ran earlier in this call (its data changed).
    """
    order: list[str] = []

    def started(unit: Any) -> bool:
        bar.start(unit)
        return any(log.units.get(dep, {}).get("status") == "ran" for dep in unit.after)

    def finished(unit: Any, wall_s: float, result: Any) -> None:
        order.append(unit.id)
        log.ran(unit, wall_s, result)
        bar.finish(unit, wall_s)

    (runner or InProcess()).run(units, call, started, finished)
    return order
