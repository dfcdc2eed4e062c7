"""The ``eva-lab`` command: the dispatcher (docs/architecture.md, "Commands and entry points").

Subcommands are contributed by packages through the ``eva_lab.commands`` entry-point group
(``pyproject.toml``), so ``eva_lab`` never imports the diagnostic packages above it and a
user's own package can add a command the same way. An entry point names either a function,
whose typed signature becomes the command's flags through tyro, or a ``dict`` of such
functions, which becomes a group of sub-subcommands (``eva-lab probe heatmap ...``).

Only the chosen command's module is imported, so ``eva-lab --help`` stays instant: it lists each
command's one line, grouped the way a user works (:mod:`eva_lab.usage`). A command
that rejects its input with ``ValueError`` (the project's convention for bad values and bad
files: the message names the value or file, what was expected and how to recover) or meets an
``OSError`` (an unreadable or unwritable path) ends with that message on one line of stderr and
exit status 2, like a bad flag, instead of a traceback; an interrupt ends with status 130 and
the advice to rerun, since every step resumes. A flag's old name (:mod:`eva_lab.vocabulary`) is
renamed before parsing, with the new name said on stderr. An unknown command name is bad input too (status
2, one line naming it and the known ones). Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import inspect
import os
import sys
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

from eva_lab.lock import run_lock
from eva_lab.usage import usage
from eva_lab.vocabulary import translate

GROUP = "eva_lab.commands"
READERS = frozenset({"info", "bench", "plan", "report", "dashboard"})
"""Commands that only read a run's results; every other command with ``--run`` holds the run's lock."""


def commands() -> dict[str, EntryPoint]:
    """All registered subcommands by name."""
    return {ep.name: ep for ep in entry_points(group=GROUP)}


class CommandUnavailable(RuntimeError):
    """A registered command whose package (or one of its dependencies) is not importable."""


class UnknownCommand(ValueError):
    """A command name no package registers (exit status 2, like any bad input)."""


Member = Callable | str
"""A group's sub-command: the function, or ``"module:function"`` imported only when it runs."""


def load(name: str) -> Callable | dict[str, Member]:
    available = commands()
    if name not in available:
        raise UnknownCommand(f"unknown command {name!r}; expected one of: {', '.join(sorted(available))}")
    try:
        return available[name].load()
    except (ImportError, AttributeError) as err:
        raise CommandUnavailable(f"command {name!r} is registered but cannot be loaded: {err}") from err


def member(name: str, sub: str, target: Member) -> Callable:
    """A group's sub-command as a function, importing its module if the group names it by ``"module:function"``."""
    if callable(target):
        return target
    try:
        return EntryPoint(name=sub, value=target, group=GROUP).load()
    except (ImportError, AttributeError) as err:
        raise CommandUnavailable(f"command '{name} {sub}' is registered but cannot be loaded: {err}") from err


def run(name: str, args: Sequence[str]) -> object:
    """Run subcommand ``name`` with command-line ``args`` and return its result.

    In a group, a named sub-command loads alone (``eva-lab probe heatmap`` imports no other probe);
    the group's own help loads them all.
    """
    import tyro

    target = load(name)
    prog = f"eva-lab {name}"
    if isinstance(target, dict) and args and args[0] in target:
        flags = translate(f"{name} {args[0]}", args[1:])
        function = member(name, args[0], target[args[0]])
        with _writer(name, function, flags, args):
            return tyro.cli(function, args=flags, prog=f"{prog} {args[0]}")
    if isinstance(target, dict):
        functions = {sub: member(name, sub, value) for sub, value in target.items()}
        return tyro.extras.subcommand_cli_from_dict(functions, args=list(args), prog=prog)
    flags = translate(name, args)
    with _writer(name, target, flags, args):
        return tyro.cli(target, args=flags, prog=prog)


def _writer(name: str, function: Callable, flags: Sequence[str], args: Sequence[str]) -> AbstractContextManager:
    """The run's lock (:mod:`eva_lab.lock`) for a writing command on an existing run; nothing otherwise.

    A run that does not exist yet has nothing to protect; under torchrun rank 0 holds it for all.
    """
    root = None if name in READERS or os.environ.get("RANK", "0") != "0" else _run_flag(function, flags)
    if root is None or not root.is_dir():
        return nullcontext()
    return run_lock(root, ["eva-lab", name, *args])


def _run_flag(function: Callable, flags: Sequence[str]) -> Path | None:
    """The ``--run`` a command line gives, else the command's default run (``None`` without either)."""
    for i, flag in enumerate(flags):
        if flag == "--run" and i + 1 < len(flags):
            return Path(flags[i + 1])
        if flag.startswith("--run="):
            return Path(flag.removeprefix("--run="))
    parameter = inspect.signature(function).parameters.get("run")
    default = None if parameter is None else parameter.default
    return default if isinstance(default, Path) else None


def _one_line(err: BaseException) -> str:
    """The error's message on one line (an OS error keeps its file name and reason)."""
    return " ".join(str(err).split())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage(commands()))
        return 0
    try:
        result = run(argv[0], argv[1:])
    except CommandUnavailable as err:
        print(f"eva-lab: {err}", file=sys.stderr)
        return 3
    except UnknownCommand as err:
        print(f"eva-lab: {err} (see `eva-lab --help`)", file=sys.stderr)
        return 2
    except (ValueError, OSError) as err:
        print(f"eva-lab {argv[0]}: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"eva-lab {argv[0]}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
