"""Validation in one place: value checks for configs, settings and arguments, and tensor checks for the model.

Every check raises ``ValueError`` naming the field (``name``, e.g. ``"policy.euler_steps"`` or
``"--episodes-per-task"``), the value received and what was expected, and returns the value so
callers can write ``k = positive_int("execute", k)``. ``bool`` is never accepted as an integer
(``True`` is an ``int`` in Python, never a count here); NumPy integers are. Configs call these
checks from ``__post_init__`` (the LeRobot configuration style); commands and library entry
points call them before any work. Tensor checks catch a wrong feature width or action dimension
at the model's boundary instead of surfacing as an opaque matmul error deep inside a block.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from typing import Any, TypeVar

import numpy as np
import torch

T = TypeVar("T")


def is_int(value: Any) -> bool:
    """An integer (Python or NumPy), not a ``bool``."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """A finite real number (int or float, Python or NumPy), not a ``bool``."""
    return (is_int(value) or isinstance(value, (float, np.floating))) and math.isfinite(value)


def int_at_least(name: str, value: Any, low: int, expected: str = "") -> int:
    """``value`` as an ``int`` if it is an integer >= ``low``; ``expected`` replaces the default wording."""
    if not (is_int(value) and value >= low):
        raise ValueError(f"{name} must be {expected or f'an integer >= {low}'}, got {value!r}")
    return int(value)


def int_in_range(name: str, value: Any, low: int, high: int, why: str = "") -> int:
    """An integer in ``[low, high]``; ``why`` says where the upper limit comes from."""
    if not (is_int(value) and low <= value <= high):
        reason = f" ({why})" if why else ""
        raise ValueError(f"{name} must be an integer from {low} to {high}{reason}, got {value!r}")
    return int(value)


MAX_EULER_STEPS = 1000
"""Euler steps of one proposal (``--euler-steps``, ``steps-N`` variants, ``policy.euler_steps``); the paper: 1-10."""

MAX_ROUNDS = 100
"""Imagine-refine rounds per decision (``--rounds``): each costs one world-model and one refiner pass."""

MAX_EPISODE_STEPS = 100_000
"""A time limit per episode (``--max-steps``, horizons): Meta-World's own is 500."""

MAX_WORKERS = 1024
"""Parallel processes of any command (``--workers``), before the per-command limit (e.g. the episodes)."""

MAX_TRAIN_STEPS = 10_000_000
"""Optimiser steps of one training stage (``--train-steps``, ``train.stageN_steps``): the paper's longest is 100 000."""

MAX_REPEATS = 10_000
"""Repeats of a timing measurement."""


def count(name: str, value: Any, high: int, why: str) -> int:
    """An integer from 1 to ``high``; ``why`` names the bound (e.g. ``"MAX_ROUNDS"``)."""
    return int_in_range(name, value, 1, high, why)


def positive_int(name: str, value: Any) -> int:
    """An integer >= 1 (counts, sizes, steps)."""
    return int_at_least(name, value, 1, "a positive integer")


def non_negative_int(name: str, value: Any) -> int:
    """An integer >= 0 (seeds, indices, optional step counts)."""
    return int_at_least(name, value, 0, "an integer >= 0")


def optional_positive_int(name: str, value: Any, none_means: str) -> int | None:
    """``None`` (meaning ``none_means``) or a positive integer."""
    if value is None:
        return None
    return int_at_least(name, value, 1, f"None ({none_means}) or a positive integer")


def finite_number(name: str, value: Any, *, low: float | None = None, strict: bool = False) -> float:
    """A finite number, optionally bounded below by ``low`` (``strict``: ``> low``, else ``>= low``)."""
    ok = is_number(value) and (low is None or (value > low if strict else value >= low))
    if not ok:
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return float(value)


def probability(name: str, value: Any) -> float:
    """A number in [0, 1]."""
    if not (is_number(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


def flag(name: str, value: Any) -> bool:
    """``True`` or ``False`` (not 0/1, not a string)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return bool(value)


def choice(name: str, value: T, options: Collection[T]) -> T:
    """One of ``options``."""
    if value not in options:
        raise ValueError(f"{name} must be one of {tuple(options)}, got {value!r}")
    return value


def non_empty_str(name: str, value: Any, what: str = "a non-empty string") -> str:
    """A non-empty ``str``; ``what`` describes it in the message (e.g. ``"a registry name"``)."""
    if not (isinstance(value, str) and value):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return value


def path_component(name: str, value: Any, what: str = "a name") -> str:
    """A name that becomes one file or folder name: non-empty, no path separator, not ``.``/``..``, no NUL.

    Every name read from a flag or a file that ends up in a path (a checkpoint, an encoder, a
    probe) passes here first, so it can never point outside the folder it is joined to.
    """
    if not (isinstance(value, str) and value and value not in (".", "..")) or any(c in value for c in "/\\\0"):
        raise ValueError(
            f"{name} must be {what} without path separators (letters, digits, '-', '_', '+', '.'), got {value!r}"
        )
    return value


def device(name: str, value: Any) -> str:
    """A torch device string this machine has (``cpu``, ``cuda``, ``cuda:1``, ``mps``)."""
    try:
        parsed = torch.device(value)
    except (RuntimeError, TypeError):
        raise ValueError(f"{name} must be a torch device such as 'cpu' or 'cuda', got {value!r}") from None
    available = {"cpu": True, "cuda": torch.cuda.is_available(), "mps": torch.backends.mps.is_available()}
    if not available.get(parsed.type, False):
        raise ValueError(f"{name}={value!r}: this machine has no {parsed.type} device; expected 'cpu'")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise ValueError(f"{name}={value!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return str(value)


# -- tensors -------------------------------------------------------------------------------------
Dim = int | str | None
"""An expected dimension: an exact size, or a symbolic name / ``None`` for "any size"."""


def _describe(expected: Sequence[Dim]) -> str:
    return "(" + ", ".join("*" if d is None else str(d) for d in expected) + ")"


DTypes = torch.dtype | Sequence[torch.dtype] | None
"""The accepted dtype(s) of a tensor; ``None`` for any floating-point dtype."""

_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def accepted_dtypes(weight: torch.Tensor, promoted_by: torch.Tensor | None = None) -> tuple[torch.dtype, ...]:
    """The dtypes a layer with parameter ``weight`` accepts as input.

    The weight's own dtype, and under autocast on the weight's device also the autocast dtype
    (layers then compute in it). With ``promoted_by`` (a buffer the input is first combined
    with, e.g. the feature standardisation's mean) every float dtype that this promotes to an
    accepted one is accepted too (float16 features meet a float32 mean and become float32).
    """
    accepted = [weight.dtype]
    kind = weight.device.type
    if kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind):
        accepted.append(torch.get_autocast_dtype(kind))
    if promoted_by is not None:
        accepted += [d for d in _FLOATS if torch.promote_types(d, promoted_by.dtype) in accepted]
    return tuple(dict.fromkeys(accepted))


def _check_dtype(name: str, x: torch.Tensor, dtype: DTypes) -> None:
    allowed = (dtype,) if isinstance(dtype, torch.dtype) else tuple(dtype or ())
    if allowed and x.dtype not in allowed:
        wanted = " or ".join(str(d) for d in allowed)
        raise ValueError(
            f"{name} has dtype {x.dtype}; expected {wanted} (the model computes in {allowed[0]}) "
            f"-- convert it with .to({allowed[0]})"
        )
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def check_tensor(
    name: str,
    x: object,
    expected: Sequence[Dim],
    *,
    finite: bool = True,
    dtype_kind: str = "float",
    dtype: DTypes = None,
) -> torch.Tensor:
    """Check that ``x`` is a tensor of the ``expected`` shape (and finite, non-empty batch).

    Symbolic dimensions (strings) are documentation only; integers must match exactly. For
    ``dtype_kind="float"`` the tensor must be floating point, and of ``dtype`` when given (one
    dtype or several, e.g. :func:`accepted_dtypes`), so a float64 or integer input is named
    here instead of failing inside a matmul. Returns ``x`` so callers can write ``x = check_tensor(...)``.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {_describe(expected)}, got {type(x).__name__}")
    shape = tuple(x.shape)
    if len(shape) != len(expected):
        raise ValueError(
            f"{name} has shape {shape} (rank {len(shape)}); expected rank {len(expected)} shape {_describe(expected)}"
        )
    for axis, (got, want) in enumerate(zip(shape, expected)):
        if isinstance(want, int) and got != want:
            raise ValueError(
                f"{name} has shape {shape}; expected {_describe(expected)} "
                f"(dimension {axis} should be {want}, got {got})"
            )
    if shape and shape[0] == 0:
        raise ValueError(
            f"{name} has an empty batch: shape {shape}; expected at least one sample in {_describe(expected)}"
        )
    if dtype_kind == "float":
        _check_dtype(name, x, dtype)
        if finite and x.device.type != "meta" and not bool(torch.isfinite(x).all()):
            bad = int((~torch.isfinite(x)).sum())
            raise ValueError(
                f"{name} contains {bad} NaN/inf value(s); expected finite values of shape {_describe(expected)}"
            )
    elif dtype_kind == "bool" and x.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor of shape {_describe(expected)}, got dtype {x.dtype}")
    return x


def check_same_batch(**tensors: torch.Tensor) -> int:
    """All tensors share the leading (batch) dimension; returns it."""
    sizes = {name: t.shape[0] for name, t in tensors.items()}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch sizes differ: {sizes}; expected one batch size for all inputs")
    return next(iter(sizes.values()))
