"""Reading a JSON file strictly: one reader for every configuration, sidecar and result file.

Below :mod:`eva_lab.config` and :mod:`eva_lab.run`, which both read JSON through it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class _NonFinite(ValueError):
    """A ``NaN``, ``Infinity`` or ``-Infinity`` in a JSON file (Python's parser accepts them, JSON does not)."""


def _refuse_constant(name: str) -> Any:
    raise _NonFinite(name)


class _DuplicateKey(ValueError):
    """A key named twice in one JSON object (Python's parser keeps the last silently)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    data = dict(pairs)
    if len(data) != len(pairs):
        raise _DuplicateKey(repr(next(k for i, (k, _) in enumerate(pairs) if k in dict(pairs[:i]))))
    return data


def read_json(path: Path, what: str = "file") -> Any:
    """Parse a JSON file; a ``ValueError`` naming the file (and ``what`` it should be) if it is not JSON.

    ``NaN`` and ``Infinity`` are refused as damage (no reader passes a non-finite number on to a report),
    and so is a key named twice in one object (which would silently take the last value).
    """
    path = Path(path)
    try:
        return json.loads(path.read_text(), parse_constant=_refuse_constant, object_pairs_hook=_unique_keys)
    except _NonFinite as err:
        raise ValueError(
            f"{path} holds the non-finite number {err}; expected a {what} of finite numbers -- it is damaged: "
            "delete it and rerun the step that writes it"
        ) from None
    except _DuplicateKey as err:
        raise ValueError(
            f"{path} names the key {err} twice in one object; expected a {what} with each key once -- "
            "remove the duplicate (JSON readers disagree on which one counts)"
        ) from None
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path} is not valid JSON ({err}); expected a {what} -- delete it and rerun the step that writes it"
        ) from None
    except UnicodeDecodeError:
        raise ValueError(
            f"{path} is not a text file; expected a {what} -- delete it and rerun the step that writes it"
        ) from None
