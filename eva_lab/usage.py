"""The ``eva-lab --help`` page: one line per command, grouped the way a user works.

Each command's line is the first line of its docstring (for a group such as ``probe``, one line
per sub-command), read from the module's source with :mod:`ast` rather than by importing it, so
the page stays instant and names no import path. :data:`GROUPS` orders the project's commands by
the step they serve; a command another package registers is listed under ``other``.
"""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Iterator, Mapping
from functools import cache
from importlib.metadata import EntryPoint
from pathlib import Path

GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("start", ("demo", "info")),
    ("get data", ("collect", "import", "encode")),
    ("train", ("train", "replicate", "decoder")),
    ("evaluate", ("eval", "plan")),
    ("look", ("dashboard", "record")),
    ("measure", ("probe", "study", "bench")),
    ("report", ("report",)),
)
"""The project's commands by the step of the work they serve, in the order a user meets them."""

OTHER = "other"
"""The group of commands that :data:`GROUPS` does not name (another package's)."""


def _source(module: str) -> Path | None:
    """The file of ``module``, found without importing it or its packages (None when not a plain file)."""
    top, *inner = module.split(".")
    spec = importlib.util.find_spec(top)
    if spec is None:
        return None
    if not inner:
        return Path(spec.origin) if spec.origin and spec.origin.endswith(".py") else None
    for base in spec.submodule_search_locations or ():
        for candidate in (Path(base, *inner).with_suffix(".py"), Path(base, *inner, "__init__.py")):
            if candidate.is_file():
                return candidate
    return None


@cache
def _tree(module: str) -> ast.Module | None:
    path = _source(module)
    return ast.parse(path.read_text(encoding="utf-8")) if path is not None else None


def _first_line(node: ast.Module | ast.FunctionDef | ast.ClassDef) -> str:
    doc = ast.get_docstring(node)
    return doc.strip().splitlines()[0] if doc else ""


def _definition(module: str, name: str, hops: int = 2) -> ast.FunctionDef | ast.ClassDef | ast.Assign | None:
    """The top-level definition of ``name`` in ``module``, following ``from X import y as name`` ``hops`` times."""
    tree = _tree(module)
    for node in tree.body if tree is not None else ():
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name == name:
            return node
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == name for t in node.targets):
            return node
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and hops > 0:
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    return _definition(node.module, alias.name, hops - 1)
    return None


def _line(module: str, name: str) -> str:
    node = _definition(module, name)
    return _first_line(node) if isinstance(node, (ast.FunctionDef, ast.ClassDef)) else ""


def _member_line(module: str, value: ast.expr) -> str:
    """A group member's line: a function of ``module`` by name, or one named ``"module:function"``, or the member a
    call wraps (its last argument)."""
    if isinstance(value, ast.Name):
        return _line(module, value.id)
    if isinstance(value, ast.Constant) and isinstance(value.value, str) and ":" in value.value:
        return _line(*value.value.split(":", 1))
    if isinstance(value, ast.Call) and value.args:  # a wrapped member, e.g. front_door("heatmap", heatmap)
        return _member_line(module, value.args[-1])
    return ""


def describe(entry: EntryPoint) -> dict[str, str]:
    """Command (or ``command sub-command``) -> its one line, from the source of ``entry``'s target.

    A function's line is its docstring's first; a literal ``{"name": function or "module:function"}``
    group gives one line per sub-command; anything else is described by its module's docstring, else
    by the entry point.
    """
    node = _definition(entry.module, entry.attr)
    if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
        return {entry.name: _first_line(node) or entry.value}
    if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict):
        keys, values = node.value.keys, node.value.values
        members = {k.value: _member_line(entry.module, v) for k, v in zip(keys, values) if isinstance(k, ast.Constant)}
        if len(members) == len(keys) and all(members.values()):
            return {f"{entry.name} {sub}": line for sub, line in members.items()}
    tree = _tree(entry.module)
    return {entry.name: (_first_line(tree) if tree is not None else "") or entry.value}


def grouped(available: Mapping[str, EntryPoint]) -> Iterator[tuple[str, list[str]]]:
    """Each group with commands, in :data:`GROUPS` order then ``other``, as its command names."""
    named = {name for _, names in GROUPS for name in names}
    for group, names in GROUPS:
        present = [name for name in names if name in available]
        if present:
            yield group, present
    others = sorted(name for name in available if name not in named)
    if others:
        yield OTHER, others


def usage(available: Mapping[str, EntryPoint]) -> str:
    """The help page of the commands in ``available`` (name -> entry point)."""
    lines = ["usage: eva-lab COMMAND [ARGS...]"]
    for group, names in grouped(available):
        lines += ["", f"{group}:"]
        for name in names:
            lines += [f"  {command:<18} {line}" for command, line in describe(available[name]).items()]
    lines += ["", "Run `eva-lab COMMAND --help` for a command's flags."]
    return "\n".join(lines)
