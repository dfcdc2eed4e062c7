"""A probe command's request: what makes its result, where the result is and whether a stored one is reused.

A probe's result is keyed by everything that made it (docs/architecture.md, "Probe results"), as an
evaluation's is (:mod:`eva_lab.eval.evaluate`): its :class:`ProbeRequest` holds the command's resolved flags
(``settings``) and the identities of the files it reads (``inputs``), derived at the command's front door
(:mod:`probes.front_door`) before any work. :func:`plan_request` finds the stored result of the same
settings among ``probes/<probe>.json`` and ``probes/<probe>-<key>.json``; one whose inputs are unchanged
is reused, and only ``--overwrite`` measures it again, keeping the old file beside it as
``<name>.replaced-<UTC time>``. :func:`requested` makes the probe's writer
(:func:`probes.common.write_result`) and its resume read and write the request's file.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eva_lab.run import PROBE_KEY_LENGTH, RunDir, atomic_write_json, json_text, probe_result_file, read_json

FORMAT = "eva-lab/probe/v1"
"""``format`` of every probe result record."""


def settings_key(settings: dict[str, Any]) -> str:
    """The key of a request's settings in its file name ``<probe>-<key>.json`` (hex digits of their SHA-256)."""
    return hashlib.sha256(json_text(settings).encode()).hexdigest()[:PROBE_KEY_LENGTH]


def replaced_path(path: Path) -> Path:
    """Where a replaced result is kept: ``<name>.replaced-<UTC time>`` beside it (never read as a result), with
    ``-2``, ``-3``, ... when one was kept in the same second."""
    aside = path.with_name(f"{path.name}.replaced-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
    candidates = (aside.with_name(f"{aside.name}-{n}") for n in range(2, 1000))
    return aside if not aside.exists() else next(c for c in candidates if not c.exists())


@dataclass(frozen=True)
class ProbeRequest:
    """What makes a probe command's result: its ``settings`` (every resolved flag but :data:`NOT_SETTINGS`),
    whether they are the command's defaults, and the identities of its ``inputs`` (:func:`request_inputs`)."""

    probe: str
    settings: dict[str, Any]
    inputs: dict[str, Any]
    default: bool

    def to_dict(self) -> dict[str, Any]:
        return {"settings": self.settings, "inputs": self.inputs}


@dataclass
class RequestPlan:
    """Where a request's result is (``path``), the stored record to reuse (``reused``; ``None``: measure), the
    files moved out of the way before the work (``moves``: ``(from, to, why)``) and at its first write
    (``deferred``, then ``rewrite``: a moved result written again naming its figures, which ``copies`` copied
    before the work, as the probe draws its own figures over the old ones before it writes its result)."""

    request: ProbeRequest
    path: Path
    reused: dict[str, Any] | None = None
    moves: list[tuple[Path, Path, str]] = field(default_factory=list)
    deferred: list[tuple[Path, Path, str]] = field(default_factory=list)
    rewrite: tuple[Path, dict[str, Any]] | None = None
    copies: list[tuple[Path, Path]] = field(default_factory=list)

    @property
    def key(self) -> str:
        """The key in the name of the request's file (``''`` for ``probes/<probe>.json``)."""
        return self.path.name.removeprefix(f"{self.request.probe}-").removesuffix(".json") if self.keyed else ""

    @property
    def keyed(self) -> bool:
        return self.path.name != f"{self.request.probe}.json"

    def make_deferred_moves(self) -> None:
        """Move what the first write moves (once)."""
        _move(self.deferred)
        self.deferred.clear()
        if self.rewrite is not None:
            atomic_write_json(*self.rewrite)
            self.rewrite = None


def stored_requests(run: RunDir, probe: str) -> list[tuple[Path, dict[str, Any]]]:
    """Every stored result of ``probe`` (:meth:`eva_lab.run.RunDir.probe_results`) that is a probe result record."""
    found = []
    for path in run.probe_results(probe):
        try:
            record = read_json(path, "probe result")
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and record.get("format") == FORMAT:
            found.append((path, record))
    return found


def stale_request(record: dict[str, Any], request: ProbeRequest) -> str:
    """Which of a stored result's inputs changed since it was made ('' when none did). An input the result does
    not record (it was made before that input was counted) is not compared, so no finished result is measured
    again for it alone."""
    recorded = record.get("request", {}).get("inputs", {})
    changed = [name for name in request.inputs if name in recorded and recorded[name] != request.inputs[name]]
    return "; ".join(f"{name} was {recorded.get(name)}, is now {request.inputs[name]}" for name in changed)


def plan_request(run: RunDir, request: ProbeRequest, overwrite: bool) -> RequestPlan:
    """Where ``request``'s result goes and whether a stored one is reused (docs/architecture.md, "Probe results").

    A stored result of the same settings is reused when its inputs are unchanged and it is complete,
    unless ``overwrite``; else it is measured again in the same file, the old one kept as
    ``.replaced-<UTC>`` (a partial one of the same inputs is left for the probe to resume). A request
    of other settings gets a file of its own: ``probes/<probe>.json`` for the command's defaults (a
    result of other settings there moves to its own ``<probe>-<key>.json``) or while there is none,
    else ``probes/<probe>-<key>.json``.
    """
    stored = stored_requests(run, request.probe)
    same = [(path, record) for path, record in stored if record.get("request", {}).get("settings") == request.settings]
    if same:
        path, record = same[0]
        stale = stale_request(record, request)
        partial = record.get("complete") is False
        if not (stale or overwrite or partial):
            return RequestPlan(request, path, reused=record)
        why = "--overwrite" if overwrite else f"its inputs changed ({stale})" if stale else ""
        return RequestPlan(request, path, moves=[(path, replaced_path(path), why)] if why else [])
    primary = run.probes / f"{request.probe}.json"
    if not (request.default or not primary.is_file()):
        return _keyed_plan(request, primary.with_name(f"{request.probe}-{settings_key(request.settings)}.json"))
    plan = RequestPlan(request, primary)
    if primary.is_file():
        record = dict(stored).get(primary, {})
        settings = record.get("request", {}).get("settings")
        target = None if settings is None else primary.with_name(f"{request.probe}-{settings_key(settings)}.json")
        if target is None or target.exists():
            plan.deferred.append((primary, replaced_path(primary), "it holds a result of unrecorded settings"))
        else:
            _relocate(plan, record, target, settings_key(settings))
    return plan


def _relocate(plan: RequestPlan, record: dict[str, Any], target: Path, key: str) -> None:
    """Move the result at ``plan.path`` (of other settings) to its own ``target`` with its figures, at first write."""
    moved = keyed_figures(record, plan.request.probe, key)
    folder = plan.path.parent
    figures = [(folder / old, folder / new) for old, new in _renamed(record, moved)]
    plan.copies += [(old, new) for old, new in figures if old.is_file()]
    plan.deferred.append((plan.path, target, "it holds a result of other settings"))
    plan.rewrite = (target, moved)


def _keyed_plan(request: ProbeRequest, path: Path) -> RequestPlan:
    """A request's own file ``<probe>-<key>.json``; a file there that is not its result is kept aside first."""
    plan = RequestPlan(request, path)
    if path.exists():
        plan.deferred.append((path, replaced_path(path), "it holds no result of these settings"))
    return plan


def keyed_figures(record: dict[str, Any], probe: str, key: str) -> dict[str, Any]:
    """``record`` with each figure it names by its plain name (a ``"<probe>[_<part>].png"`` at any depth of its
    objects and lists, e.g. verify's ``figures``) named as the figure of the request keyed ``key`` is
    (``<probe>[_<part>]-<key>.png``, :meth:`eva_lab.run.RunDir.probe_figure`)."""
    plain = re.compile(rf"{re.escape(probe)}(_[A-Za-z0-9_]+)?\.png")

    def renamed(value: Any) -> Any:
        if isinstance(value, dict):
            return {name: renamed(item) for name, item in value.items()}
        if isinstance(value, list):
            return [renamed(item) for item in value]
        keyed = key and isinstance(value, str) and plain.fullmatch(value)
        return f"{value.removesuffix('.png')}-{key}.png" if keyed else value

    return renamed(record)


def _renamed(old: Any, new: Any) -> Iterator[tuple[str, str]]:
    """Every ``(old name, new name)`` pair where :func:`keyed_figures` renamed a figure of ``old`` to ``new``."""
    if isinstance(old, dict):
        for name, value in old.items():
            yield from _renamed(value, new[name])
    elif isinstance(old, list):
        for value, moved in zip(old, new, strict=True):
            yield from _renamed(value, moved)
    elif old != new:
        yield old, new


def _move(moves: Sequence[tuple[Path, Path, str]]) -> None:
    for source, target, _ in moves:
        if source.exists():
            os.replace(source, target)


_ACTIVE: ContextVar[RequestPlan | None] = ContextVar("probe_request", default=None)


def active_plan(probe: str) -> RequestPlan | None:
    """The plan of the probe command now measuring ``probe`` (:func:`requested`), ``None`` outside one."""
    plan = _ACTIVE.get()
    return plan if plan is not None and plan.request.probe == probe else None


@contextmanager
def requested(plan: RequestPlan) -> Iterator[None]:
    """Measure under ``plan``: its moves and copies made now, ``run.probe_result`` of the probe at ``plan.path``
    (:func:`eva_lab.run.probe_result_file`) and :func:`probes.common.write_result` recording the request."""
    _move(plan.moves)
    for source, copy in plan.copies:
        shutil.copy2(source, copy)
    token = _ACTIVE.set(plan)
    try:
        with probe_result_file(plan.request.probe, plan.path.name):
            yield
    finally:
        _ACTIVE.reset(token)
