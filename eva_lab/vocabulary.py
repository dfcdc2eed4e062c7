"""One name per concept across every command, and the old names that still work.

The vocabulary is documented in docs/architecture.md, "One vocabulary".

Every command spells a concept the same way with the same default:

- ``--execute K``: actions executed of each chunk before the next decision (paper Sec. 3.6);
- ``--chunk refined|proposal``: which chunk is executed (the Stage 3 refinement or the Stage 2 proposal);
- ``--euler-steps S``: Euler steps of the flow policy's proposal (default: the checkpoint's own);
- ``--train-steps N``: optimiser steps of a training (default: the config's);
- ``--ig-steps``: integration steps of integrated gradients;
- ``--start-seed``: the environment seed of the first episode; ``--seed``: the seed of a random draw (default 0);
- ``--device``: the torch device, ``cpu`` unless given.

A flag renamed to this vocabulary keeps its old name as a deprecated alias: :func:`translate` rewrites
it before the command's flags are parsed and says the new name on one line of stderr.

A command whose library takes a settings dataclass is built from it (:func:`settings_command`): its flags
are the dataclass's fields, with their defaults, under this vocabulary's names where the library's
differ (``EvalRequest.steps`` is ``--euler-steps``), so a setting's default is written once.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TextIO


@dataclass(frozen=True)
class Alias:
    """An old flag of one command, the flag it now is, and (when the old name is reused) the values that select it."""

    old: str
    new: str
    values: tuple[str, ...] = ()

    def matches(self, flag: str, value: str | None) -> bool:
        return flag == self.old and (not self.values or value in self.values)


DEPRECATED: dict[str, tuple[Alias, ...]] = {
    "bench": (Alias("--steps", "--euler-steps"),),
    "eval": (Alias("--steps", "--euler-steps"),),
    "train": (Alias("--steps", "--train-steps"),),
    "decoder train": (Alias("--steps", "--train-steps"),),
    "decoder curve": (Alias("--steps", "--train-steps"),),
    "probe ablate": (Alias("--steps", "--train-steps"),),
    "probe gradients": (Alias("--steps", "--ig-steps"),),
    "probe sanity": (Alias("--steps", "--ig-steps"),),
    "dashboard": (Alias("--k", "--execute"), Alias("--seed", "--start-seed")),
    "record": (
        Alias("--k", "--execute"),
        Alias("--execute", "--chunk", ("refined", "proposal")),
        Alias("--steps", "--euler-steps"),
        Alias("--seed", "--start-seed"),
    ),
}
"""Per command (``"probe ablate"`` for a group's member), its old flag names."""


def _split(token: str, following: str | None) -> tuple[str, str | None, bool]:
    """The flag of ``token``, its value (inline ``--flag=value`` or the next token) and whether it was inline."""
    if "=" in token:
        flag, value = token.split("=", 1)
        return flag, value, True
    return token, following, False


def translate(command: str, args: Sequence[str], stderr: TextIO | None = None) -> list[str]:
    """``args`` with ``command``'s deprecated flags renamed, each rename said once on ``stderr``."""
    aliases = DEPRECATED.get(command, ())
    out, said = [], set()
    for i, token in enumerate(args):
        following = args[i + 1] if i + 1 < len(args) else None
        flag, value, inline = _split(token, following)
        alias = next((a for a in aliases if token.startswith("--") and a.matches(flag, value)), None)
        if alias is None:
            out.append(token)
            continue
        out.append(f"{alias.new}={value}" if inline else alias.new)
        if alias not in said:
            said.add(alias)
            print(
                f"eva-lab {command}: {alias.old} is deprecated; use {alias.new}", file=stderr or sys.stderr, flush=True
            )
    return out


def settings_flags(
    settings: type, renamed: Mapping[str, str] | None = None, typed: Mapping[str, Any] | None = None
) -> list[inspect.Parameter]:
    """A command's flags from settings dataclass ``settings``: one per field, in field order, with its default.

    ``renamed`` maps a field to its flag's name where the vocabulary names it otherwise; ``typed`` a field to
    the annotation its flag has instead of the field's (a ``Literal`` of the choices a field checks itself).
    """
    renamed, typed = renamed or {}, typed or {}
    hints = typing.get_type_hints(settings, include_extras=True)
    flags = []
    for field in dataclasses.fields(settings):
        if field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        else:
            default = inspect.Parameter.empty
        name, annotation = renamed.get(field.name, field.name), typed.get(field.name, hints[field.name])
        kind = inspect.Parameter.POSITIONAL_OR_KEYWORD
        flags.append(inspect.Parameter(name, kind, default=default, annotation=annotation))
    return flags


def resolved_parameters(function: Callable[..., Any]) -> list[inspect.Parameter]:
    """``function``'s parameters with their annotations resolved (tyro reads the objects, not the strings)."""
    hints = typing.get_type_hints(function, include_extras=True)
    return [
        p.replace(annotation=hints.get(p.name, p.annotation)) for p in inspect.signature(function).parameters.values()
    ]


def signed_command(
    parameters: Sequence[inspect.Parameter], body: Callable[[dict[str, Any]], int], like: Callable[..., Any]
) -> Callable[..., int]:
    """A command whose flags are ``parameters``: called, it passes ``body`` every flag's value by name (defaults
    filled in); its docstring, name and module are ``like``'s (tyro reads the flags' help from the docstring)."""
    signature = inspect.Signature(list(parameters), return_annotation=int)

    def command(*args: Any, **kwargs: Any) -> int:
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        return body(dict(bound.arguments))

    command.__signature__ = signature  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in parameters} | {"return": int}
    for attribute in ("__doc__", "__name__", "__qualname__", "__module__"):
        setattr(command, attribute, getattr(like, attribute))
    return command


def settings_command(
    settings: type, renamed: Mapping[str, str] | None = None, typed: Mapping[str, Any] | None = None
) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Make ``command(leading..., request: settings) -> int`` a command whose flags are its leading parameters
    then the fields of ``settings`` (:func:`settings_flags`); called with them, it builds the dataclass (which
    checks them) and passes it on. The command's docstring documents every flag (tyro reads its ``Args:``)."""
    back = {flag: field for field, flag in (renamed or {}).items()}

    def decorate(command: Callable[..., int]) -> Callable[..., int]:
        *leading, request = resolved_parameters(command)

        def body(values: dict[str, Any]) -> int:
            first = {p.name: values.pop(p.name) for p in leading}
            return command(**first, **{request.name: settings(**{back.get(k, k): v for k, v in values.items()})})

        return signed_command([*leading, *settings_flags(settings, renamed, typed)], body, command)

    return decorate
