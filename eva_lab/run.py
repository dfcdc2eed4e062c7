"""The run directory: the unit of work every pipeline step reads and writes (DESIGN.md).

``runs/<name>/`` holds ``config.json`` (everything needed to rebuild the models),
``demos.h5``, ``normalization.json``, ``features/``, ``checkpoints/``, ``eval/``, ``probes/``
and ``report/``. :class:`RunDir` names those paths in one place and owns ``config.json``: the
first step that needs a configuration writes it from a preset, and every later step reads it,
so a run cannot silently mix presets.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig, preset


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


@dataclass(frozen=True)
class RunDir:
    """Paths of one run directory; creating the object touches nothing on disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def config_path(self) -> Path:
        return self.root / "config.json"

    @property
    def demos(self) -> Path:
        return self.root / "demos.h5"

    @property
    def normalization(self) -> Path:
        return self.root / "normalization.json"

    @property
    def features(self) -> Path:
        return self.root / "features"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def eval(self) -> Path:
        return self.root / "eval"

    @property
    def probes(self) -> Path:
        return self.root / "probes"

    @property
    def report(self) -> Path:
        return self.root / "report"

    def checkpoint(self, name: str) -> Path:
        """``checkpoints/<name>.safetensors`` for names like ``stage2`` or ``stage3-no-future``."""
        return self.checkpoints / f"{name}.safetensors"

    def train_log(self, stage_name: str) -> Path:
        return self.root / f"train_{stage_name}.jsonl"

    def has_config(self) -> bool:
        return self.config_path.exists()

    def config(self) -> EvaConfig:
        """The run's configuration; a clear error if no step has written it yet."""
        if not self.config_path.exists():
            raise FileNotFoundError(
                f"{self.config_path} does not exist; create the run with a preset first (e.g. `eva-lab train --run {self.root} --preset small ...`)"
            )
        return EvaConfig.from_json(self.config_path.read_text())

    def ensure_config(self, preset_name: str | None = None, config: EvaConfig | None = None) -> EvaConfig:
        """Read ``config.json``, or write it from ``config`` / the named preset if absent.

        A run that already has a configuration refuses a different preset instead of mixing
        two model shapes in one folder.
        """
        if self.config_path.exists():
            existing = self.config()
            wanted = config.name if config is not None else preset_name
            if wanted is not None and wanted != existing.name:
                raise ValueError(
                    f"run {self.root} was created with preset {existing.name!r}, not {wanted!r}; use another --run or delete {self.config_path}"
                )
            if config is not None and config != existing:
                raise ValueError(
                    f"run {self.root} already has a different configuration in {self.config_path}; use another --run"
                )
            return existing
        chosen = config if config is not None else preset(preset_name or "small")
        atomic_write_text(self.config_path, chosen.to_json() + "\n")
        return chosen
