"""Per-dimension action normalisation, fitted once per dataset and stored with the run.

The policy's flow matching (paper Sec. 3.4) draws noise eps ~ N(0, I) "with the same shape as
the normalized expert chunk", so every learned module sees normalised actions and the robot
executes their inverse. The statistics are fitted on a run's demonstrations and written to
``runs/NAME/normalization.json``; every later stage and the evaluator load that file, so the
transform is the same everywhere. When the demonstrations change (``eva-lab collect`` added
episodes), the first training after it refits the file: a run grown to N episodes then trains as one
collected with N from the start, and every checkpoint fitted with the old statistics is stale
(``eva_lab.train.load.stale_inputs``: its recorded ``normalization.json`` id no longer matches).

Choice: mean / standard deviation per action dimension, ``x_n = (x - mean) / scale`` with
``scale = std``. A dimension whose standard deviation is below ``min_std`` (a constant gripper
command, a joint that never moves in the data) is centred but not scaled (``scale = 1``):
dividing by a near-zero spread would send any value off the data -- in particular the raw
stationary action -- to a huge normalised number. No clipping, so the transform is exactly
invertible.

Padding is defined in RAW space (paper Sec. 3.3: raw zeros for delta actions, the last valid
raw action for absolute actions) and then normalised: a raw zero is generally *not* a
normalised zero. ``ActionNormalizer.stationary`` gives that normalised image.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from eva_lab.config import ActionKind
from eva_lab.run import RunDir, atomic_write_text, read_json

FORMAT = "eva-lab/action-normalization/mean-std/v1"

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


@dataclass(frozen=True, eq=False)
class ActionNormalizer:
    """Affine per-dimension map between raw and normalised actions (see module docstring).

    ``mean``, ``std`` are float64 arrays of shape (d_a,); ``frames`` is the number of action
    rows they were fitted on.
    """

    mean: np.ndarray
    std: np.ndarray
    min_std: float = 1e-4
    frames: int = 0

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64)
        std = np.asarray(self.std, dtype=np.float64)
        if mean.ndim != 1 or mean.size == 0:
            raise ValueError(f"ActionNormalizer.mean must have shape (d_a,) with d_a >= 1, got shape {mean.shape}")
        if std.shape != mean.shape:
            raise ValueError(f"ActionNormalizer.std has shape {std.shape}; expected {mean.shape} to match mean")
        if not (np.isfinite(mean).all() and np.isfinite(std).all()) or (std < 0).any():
            raise ValueError(
                f"ActionNormalizer needs finite mean and std >= 0, got mean={mean.tolist()} std={std.tolist()}"
            )
        if not self.min_std > 0:
            raise ValueError(f"ActionNormalizer.min_std must be > 0, got {self.min_std!r}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def dim(self) -> int:
        """d_a, the action dimension the statistics were fitted on."""
        return int(self.mean.shape[0])

    @property
    def scale(self) -> np.ndarray:
        """Divisor per dimension: ``std``, or 1 where ``std < min_std`` (centred only)."""
        return np.where(self.std < self.min_std, 1.0, self.std)

    @classmethod
    def fit(cls, actions_list: Sequence[np.ndarray | torch.Tensor], min_std: float = 1e-4) -> ActionNormalizer:
        """Statistics over all rows of all raw action arrays, each of shape (T_i, d_a)."""
        arrays = [
            np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=np.float64) for a in actions_list
        ]
        if not arrays:
            raise ValueError("ActionNormalizer.fit needs at least one action array, got an empty list")
        dims = {a.shape[1] if a.ndim == 2 else None for a in arrays}
        if len(dims) != 1 or None in dims:
            raise ValueError(
                "ActionNormalizer.fit expects arrays of shape (T, d_a) with one d_a, "
                f"got shapes {sorted({a.shape for a in arrays})}"
            )
        rows = np.concatenate(arrays, axis=0)
        if rows.shape[0] == 0:
            raise ValueError("ActionNormalizer.fit got only empty action arrays; expected at least one action row")
        if not np.isfinite(rows).all():
            raise ValueError(
                f"ActionNormalizer.fit got {int((~np.isfinite(rows)).sum())} NaN/inf action value(s); "
                "expected finite actions"
            )
        return cls(mean=rows.mean(axis=0), std=rows.std(axis=0), min_std=min_std, frames=int(rows.shape[0]))

    def _check(self, x: np.ndarray | torch.Tensor) -> None:
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"action array has shape {tuple(x.shape)}; expected (..., {self.dim}) for this normaliser")

    def _params(self, x: ArrayT) -> tuple[ArrayT, ArrayT]:
        if isinstance(x, torch.Tensor):
            dtype = x.dtype if x.is_floating_point() else torch.float32
            return (
                torch.as_tensor(self.mean, dtype=dtype, device=x.device),
                torch.as_tensor(self.scale, dtype=dtype, device=x.device),
            )
        dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32
        return self.mean.astype(dtype), self.scale.astype(dtype)

    def normalize(self, x: ArrayT) -> ArrayT:
        """Raw (..., d_a) -> normalised, same array type, floating dtype kept."""
        self._check(x)
        mean, scale = self._params(x)
        return (x - mean) / scale

    def unnormalize(self, x: ArrayT) -> ArrayT:
        """Normalised (..., d_a) -> raw; the exact inverse of ``normalize``."""
        self._check(x)
        mean, scale = self._params(x)
        return x * scale + mean

    def stationary(self, kind: ActionKind, last_valid: ArrayT) -> ArrayT:
        """Normalised image of the raw stationary action (paper Sec. 3.3), shaped like ``last_valid``.

        ``last_valid`` holds RAW actions (..., d_a). For ``delta`` actions the stationary action
        is a raw zero (no motion) and ``last_valid`` only supplies shape, type and device; for
        ``absolute`` actions it is ``last_valid`` itself (hold the last pose).
        """
        if kind == "delta":
            zeros = torch.zeros_like(last_valid) if isinstance(last_valid, torch.Tensor) else np.zeros_like(last_valid)
            return self.normalize(zeros)
        if kind == "absolute":
            return self.normalize(last_valid)
        raise ValueError(f"action kind must be 'delta' or 'absolute', got {kind!r}")

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min_std": self.min_std,
            "frames": self.frames,
        }

    @classmethod
    def from_dict(cls, data: dict) -> ActionNormalizer:
        if data.get("format") != FORMAT:
            raise ValueError(f"normalisation statistics have format {data.get('format')!r}; expected {FORMAT!r}")
        return cls(
            mean=np.asarray(data["mean"]),
            std=np.asarray(data["std"]),
            min_std=float(data["min_std"]),
            frames=int(data["frames"]),
        )

    def save(self, path: str | Path) -> Path:
        """Write the statistics as JSON atomically (:func:`eva_lab.run.atomic_write_text`); returns ``path``.

        The layout (indent 2, keys in :meth:`to_dict` order) is the one every run has used.
        """
        path = Path(path)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    def save_to(self, path: str | Path) -> ActionNormalizer:
        """:meth:`save` at ``path``, returning this normaliser."""
        self.save(path)
        return self

    @classmethod
    def load(cls, path: str | Path) -> ActionNormalizer:
        """The statistics saved at ``path``; a ``ValueError`` naming the file if it is missing or damaged."""
        path = Path(path)
        refit = (
            f"delete it; the next `eva-lab train --run {path.parent}` that trains a stage refits the same "
            "statistics from the run's demonstrations"
        )
        if not path.is_file():
            raise ValueError(
                f"no action normalisation statistics at {path}; expected a file written by ActionNormalizer.save "
                "(Stage 1 training writes the run's)"
            )
        data = read_json(path, "file of action normalisation statistics")
        try:
            return cls.from_dict(data)
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            reason = f"missing field {err}" if isinstance(err, KeyError) else " ".join(str(err).split())
            raise ValueError(f"{path} holds no valid action normalisation statistics ({reason}) -- {refit}") from None


def load_or_fit(run_dir: str | Path, actions_list: Sequence[np.ndarray | torch.Tensor]) -> ActionNormalizer:
    """The run's normaliser for these actions: :attr:`RunDir.normalization` when it holds their statistics, else
    fitted on them and saved there (the file untouched when it holds them already, so its id stays).

    Every stage and the evaluator share the one transform. Other statistics than the actions give (the run's
    demonstrations changed since the file was fitted) are replaced by theirs, which makes every checkpoint
    trained with the old ones stale (the module docstring). A stored file whose action dimension differs from
    the given actions is an error, not a silent refit.
    """
    path = RunDir(run_dir).normalization
    if not path.is_file():
        return ActionNormalizer.fit(actions_list).save_to(path)
    stored = ActionNormalizer.load(path)
    dims = {int(a.shape[-1]) for a in actions_list}
    if dims and dims != {stored.dim}:
        raise ValueError(
            f"{path} holds statistics for d_a={stored.dim}, but the actions have d_a={sorted(dims)}; delete it to refit"
        )
    fitted = ActionNormalizer.fit(actions_list)
    same = (fitted.frames, fitted.min_std) == (stored.frames, stored.min_std)
    if same and np.array_equal(fitted.mean, stored.mean) and np.array_equal(fitted.std, stored.std):
        return stored
    return fitted.save_to(path)
