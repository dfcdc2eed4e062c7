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
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO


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
