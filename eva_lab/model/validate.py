"""Input checks shared by the model's public entry points.

Every check raises ``ValueError`` naming the tensor, the shape received and the shape expected,
so a wrong feature width or action dimension is caught at the boundary instead of surfacing
as an opaque matmul error deep inside a block.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

Dim = int | str | None
"""An expected dimension: an exact size, or a symbolic name / ``None`` for "any size"."""


def _describe(expected: Sequence[Dim]) -> str:
    return "(" + ", ".join("*" if d is None else str(d) for d in expected) + ")"


def check_tensor(
    name: str, x: object, expected: Sequence[Dim], *, finite: bool = True, dtype_kind: str = "float"
) -> torch.Tensor:
    """Check that ``x`` is a tensor of the ``expected`` shape (and finite, non-empty batch).

    Symbolic dimensions (strings) are documentation only; integers must match exactly.
    Returns ``x`` so callers can write ``x = check_tensor(...)``.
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
                f"{name} has shape {shape}; expected {_describe(expected)} (dimension {axis} should be {want}, got {got})"
            )
    if shape and shape[0] == 0:
        raise ValueError(
            f"{name} has an empty batch: shape {shape}; expected at least one sample in {_describe(expected)}"
        )
    if dtype_kind == "float":
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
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
