"""One writer per run directory: the run's lock file (docs/architecture.md, "Commands and entry points").

A command that writes a run (``train``, ``collect``, ``encode``, ``eval``, ``study`` ...) holds an
exclusive ``fcntl.flock`` on ``RUN/.lock`` while it works; a second one refuses at once with one
line naming the holder (its pid, its command line and since when it holds the lock). The operating
system drops the lock when its holder exits, crashes or is killed, so a crash leaves nothing to
clean up. The holder removes the file when it is done; a process that locked a file someone
removed meanwhile takes the lock again on the new file, so two writers never hold two files. A
process that already holds a run's lock (``demo`` running its steps as commands) holds it once.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".lock"
_HELD: set[Path] = set()
"""The runs this process holds the lock of."""


class RunLocked(ValueError):
    """Another process holds the run's lock (a refusal like any bad input: exit status 2)."""


@contextmanager
def run_lock(root: Path, command: Sequence[str]) -> Iterator[None]:
    """Hold the lock of run directory ``root`` for ``command`` (its command line) while the body runs.

    Raises :class:`RunLocked` naming the holder when another process holds it.
    """
    path = Path(root).resolve() / LOCK_NAME
    if path in _HELD:
        yield
        return
    fd = _acquire(path)
    _HELD.add(path)
    try:
        holder = {"pid": os.getpid(), "command": " ".join(command), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(holder).encode())
        yield
    finally:
        _HELD.discard(path)
        path.unlink(missing_ok=True)
        os.close(fd)


def _acquire(path: Path) -> int:
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunLocked(f"run {path.parent} is being written by {_holder(path)}; wait for it to end") from None
        if _same_file(fd, path):
            return fd
        os.close(fd)  # the holder removed this file as it let go: lock the one now under that name


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def _holder(path: Path) -> str:
    try:
        holder = json.loads(path.read_text())
        return f"pid {holder['pid']} (`{holder['command']}`, since {holder['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (it has not recorded itself yet)"
