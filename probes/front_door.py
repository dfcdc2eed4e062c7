"""The front door of every ``eva-lab probe`` command: its request settled before any work.

:func:`front_door` turns a probe command (a function whose signature is its flags) into the command
the ``probe`` group runs: the same flags, help and defaults, and ``--overwrite``. Called, it derives
the request (:func:`probes.common.probe_request`: the resolved flags and the identities of the run's
files the probe reads) and plans it (:func:`probes.requests.plan_request`) before the probe reads
anything else. A stored result of the same settings and unchanged inputs is reused: the command
prints the output it printed when it made the result (stored in the result as ``console`` and
``console_errors``, with its exit status) and says it was reused, without measuring. Anything else
is measured under the plan (:func:`probes.requests.requested`), so the result lands in its own file
and nothing stored is replaced silently (docs/architecture.md, "Probe results").
"""

from __future__ import annotations

import importlib
import inspect
import io
import re
import sys
import typing
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from rich.console import Console

from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.vocabulary import resolved_parameters, signed_command
from probes.common import probe_request
from probes.requests import RequestPlan, plan_request, requested

OVERWRITE_HELP = (
    "Measure again although a stored result of the same settings and inputs exists (it is reused "
    "otherwise); the old file is kept beside it as NAME.replaced-TIME."
)

_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]")
"""Terminal control sequences, left out of the stored console output."""


_ELSEWHERE: dict[str, str] = {}
"""Probe -> its command's ``"module:function"``, for the probes whose command lives in their own module."""


def front_door(probe: str, command: Callable[..., int | None] | str) -> Callable[..., int] | str:
    """``command`` of probe ``probe`` with ``--overwrite`` and its request checked first (module docstring).

    A command named ``"module:function"`` stays unimported: its front door is ``"probes.front_door:<probe>"``,
    which the dispatcher loads (:func:`__getattr__`) only when that command runs.
    """
    if isinstance(command, str):
        _ELSEWHERE[probe] = command
        return f"{__name__}:{probe}"
    parameters = resolved_parameters(command)
    defaults = {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}
    overwrite = inspect.Parameter("overwrite", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=bool)

    def body(flags: dict[str, Any]) -> int:
        return measure_or_reuse(probe, command, flags.pop("overwrite"), flags, defaults)

    door = signed_command([*parameters, overwrite], body, command)
    door.__doc__ = with_flag_help(command.__doc__ or "", "overwrite", OVERWRITE_HELP)
    return door


def __getattr__(name: str) -> Callable[..., int]:
    """The front door of a probe whose command lives in its own module (:func:`front_door`), imported now."""
    if name not in _ELSEWHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, _, function = _ELSEWHERE[name].partition(":")
    return typing.cast(Callable[..., int], front_door(name, getattr(importlib.import_module(module), function)))


def with_flag_help(doc: str, name: str, text: str) -> str:
    """``doc`` with ``name: text`` added at the end of its ``Args:`` section (the last one of a command's docstring)."""
    lines = doc.rstrip().splitlines()
    heading = next((i for i, line in enumerate(lines) if line.strip() == "Args:"), None)
    if heading is None:
        return f"{doc.rstrip()}\n\nArgs:\n    {name}: {text}\n"
    following = lines[heading + 1] if heading + 1 < len(lines) else ""
    indent = following[: len(following) - len(following.lstrip())] or lines[heading][:-5] + "    "
    return "\n".join([*lines, f"{indent}{name}: {text}"]) + "\n"


def measure_or_reuse(
    probe: str, command: Callable[..., int | None], overwrite: bool, flags: dict[str, Any], defaults: dict[str, Any]
) -> int:
    """Reuse the stored result of this request, or measure it under its plan; the command's exit status."""
    run = RunDir(flags["run"])
    if not run.root.is_dir():
        return _status(command(**flags))  # the command names the missing run
    plan = plan_request(run, probe_request(run, probe, flags, defaults), overwrite)
    console = Console()
    if plan.reused is not None:
        return replay(probe, plan, console)
    for source, target, why in plan.moves:
        console.print(f"probe {probe}: measuring again ({why}); {source} is kept as {target.name}", highlight=False)
    for source, target, why in plan.deferred:
        console.print(
            f"probe {probe}: {source} is not this request's result ({why}); it moves to {target.name} "
            "when this one is written",
            highlight=False,
        )
    with requested(plan), copied_streams() as (output, errors):
        status = _status(command(**flags))
    remember_output(plan, output.getvalue(), errors.getvalue(), status)
    return status


def replay(probe: str, plan: RequestPlan, console: Console) -> int:
    """Print a reused result as its command printed it, say so, and return the exit status it had."""
    record = plan.reused or {}
    sys.stdout.write(str(record.get("console", "")))
    sys.stdout.flush()
    sys.stderr.write(str(record.get("console_errors", "")))
    sys.stderr.flush()
    created = record.get("provenance", {}).get("created", "earlier")
    console.print(
        f"probe {probe}: reused {plan.path} (made {created} with the same settings and inputs; the output above "
        "is that run's); --overwrite measures it again",
        highlight=False,
    )
    status = record.get("exit_status", 0)
    return status if isinstance(status, int) else 0


def remember_output(plan: RequestPlan, output: str, errors: str, status: int) -> None:
    """Store what the command printed (its standard error without progress bars, the lines redrawn with a
    carriage return) and its exit status in the result it wrote (for :func:`replay`)."""
    try:
        record = read_json(plan.path, "probe result")
    except (OSError, ValueError):
        return
    if not (isinstance(record, dict) and record.get("request") == plan.request.to_dict()):
        return
    lines = [line for line in _ANSI.sub("", errors).split("\n") if "\r" not in line]
    printed = {"console": _ANSI.sub("", output), "console_errors": "\n".join(lines), "exit_status": status}
    atomic_write_json(plan.path, {**record, **printed})


def _status(returned: int | None) -> int:
    return returned if isinstance(returned, int) else 0


class _Copy(io.TextIOBase):
    """A text stream that writes through to ``stream`` and keeps a copy of everything written."""

    def __init__(self, stream: typing.TextIO) -> None:
        super().__init__()
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return self.stream.isatty()

    def fileno(self) -> int:
        return self.stream.fileno()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self.stream, "encoding", None) or "utf-8"


@contextmanager
def copied_streams() -> Iterator[tuple[io.StringIO, io.StringIO]]:
    """Standard output and error written through as usual, their copies in the yielded buffers."""
    originals = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _Copy(originals[0]), _Copy(originals[1])
    copies = sys.stdout.copy, sys.stderr.copy
    try:
        yield copies
    finally:
        sys.stdout, sys.stderr = originals
