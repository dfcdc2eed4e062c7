"""Bad-input cases, one table per area, collected by ``tests/test_bad_input.py``.

Each area's module (``commands.py``, ``model.py``, ...) defines ``CASES``: a list of :class:`Case`.
A case is either a command line (``argv``) run in-process through ``eva_lab.cli.main``, which
must return ``code`` (2 unless said otherwise) and print no traceback, or an API call (``call``)
that must raise ``ValueError``. Either way the message must contain every string in ``names``
(the offending value or file, and what was expected).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Paths:
    """What a case may use: ``tmp`` (its own empty folder), ``run`` (the shared tiny trained run:
    never change it) and :meth:`copy` (a private copy of that run, which the case may corrupt)."""

    tmp: Path
    run: Path

    def copy(self) -> Path:
        return Path(shutil.copytree(self.run, self.tmp / "run", ignore=shutil.ignore_patterns(".tiny-run-complete")))


@dataclass(frozen=True)
class Case:
    """One bad input. ``argv(paths)`` builds a command line, or ``call(paths)`` calls the API."""

    id: str
    names: Callable[[Paths], tuple[str, ...]] | tuple[str, ...]
    argv: Callable[[Paths], list[str]] | None = None
    call: Callable[[Paths], Any] | None = None
    code: int = 2
    one_line: bool = True
    """The message is one line (tyro's own flag errors print a usage box instead)."""
    marks: tuple[Any, ...] = field(default=())

    def __post_init__(self) -> None:
        if (self.argv is None) == (self.call is None):
            raise ValueError(f"case {self.id!r} needs exactly one of argv and call")

    def expected(self, paths: Paths) -> tuple[str, ...]:
        return self.names(paths) if callable(self.names) else self.names
