"""The run directory: the unit of work every pipeline step reads and writes (docs/architecture.md).

``runs/<name>/`` holds ``config.json`` (everything needed to rebuild the models),
``demos.h5``, ``normalization.json``, ``features/``, ``checkpoints/``, ``eval/``, ``probes/``
and ``report/``. :class:`RunDir` names every path in it, so no other module joins a path
string under a run, and it owns ``config.json``: the first step that needs a configuration
writes it from a preset, and every later step reads it, so a run cannot silently mix presets.

This module also holds the one atomic write of the project (:func:`atomic_path` and the text,
bytes and JSON writers built on it): the data goes to a uniquely named temporary file in the
destination's folder, is flushed to disk with ``fsync`` and renamed over the destination, so a
reader sees the old file or the new one, never half of one, and a crash leaves no partial file
under the final name.
"""

from __future__ import annotations

import json
import os
import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.config import EvaConfig, preset
from eva_lab.json_file import read_json  # noqa: F401  (re-exported: the readers of a run's files import it here)
from eva_lab.validate import path_component

PROBE_KEY_LENGTH = 10
"""Hex digits of the key in a probe result's name ``<probe>-<key>.json`` (:meth:`RunDir.probe_results`)."""

_PROBE_FILES: ContextVar[dict[str, str] | None] = ContextVar("probe_files", default=None)
"""Probe -> the file name its result has in the command now running (:func:`probe_result_file`)."""


@contextmanager
def probe_result_file(probe: str, name: str) -> Iterator[None]:
    """While in effect, :meth:`RunDir.probe_result` of ``probe`` is ``probes/<name>`` (the file a probe command's
    request chose, :func:`probes.requests.plan_request`), so the probe's writer and its resume read that file;
    for a keyed name ``<probe>-<key>.json`` its figures are ``<figure>-<key>.png`` (:meth:`RunDir.probe_figure`)."""
    path_component("probe result", name)
    token = _PROBE_FILES.set({**(_PROBE_FILES.get() or {}), probe: name})
    try:
        yield
    finally:
        _PROBE_FILES.reset(token)


def _probe_figure_key(probe: str, figure: str) -> str:
    """``-<key>`` when ``figure`` (``<probe>`` or ``<probe>_<part>``) belongs to a keyed request in effect, else ''."""
    name = (_PROBE_FILES.get() or {}).get(probe, "")
    key = name.removeprefix(f"{probe}-").removesuffix(".json") if name != f"{probe}.json" else ""
    belongs = figure == probe or figure.startswith(f"{probe}_")
    return f"-{key}" if key and len(key) == PROBE_KEY_LENGTH and belongs else ""


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` for a writer to create; on success fsync it and rename it onto ``path``.

    The temporary name is unique (``.<name>.<uuid>.tmp`` in the same folder, so the rename
    never crosses file systems and two writers never share it). On any failure the temporary
    file is removed and ``path`` is left as it was. The writer creates the file itself, so it
    gets the usual permissions (umask applied).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    try:
        yield tmp
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    atomic_write_bytes(path, text.encode())


def json_text(data: Any) -> str:
    """The project's JSON layout: indented, sorted keys, non-JSON values as ``str``, final newline."""
    return json.dumps(data, indent=2, sort_keys=True, default=str) + "\n"


def atomic_write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON (:func:`json_text`) to ``path`` atomically."""
    atomic_write_text(path, json_text(data))


@dataclass(frozen=True)
class RunDir:
    """Paths of one run directory; creating the object creates nothing on disk.

    Every name that becomes part of a path (a checkpoint, an encoder, a probe, a result file)
    is checked with :func:`eva_lab.validate.path_component`, so no flag or file content can
    make a path that leaves the run directory.
    """

    root: Path

    def __post_init__(self) -> None:
        root = Path(self.root)
        if root.exists() and not root.is_dir():
            raise ValueError(f"run directory {root} is a file, not a directory; pass a folder such as runs/NAME")
        object.__setattr__(self, "root", root)

    def inside(self, path: Path) -> bool:
        """Whether ``path`` resolves (links followed) to a place inside this run directory."""
        return Path(path).resolve().is_relative_to(self.root.resolve())

    @property
    def name(self) -> str:
        return self.root.name

    def _folder(self, name: str) -> Path:
        """``<root>/<name>``, the one place a folder of the run is resolved: one that resolves (links followed)
        outside the run is refused, so no step reads or writes another run's files through it."""
        path = self.root / name
        if (path.is_symlink() or path.exists()) and not self.inside(path):
            raise ValueError(
                f"{path} resolves to {path.resolve()}, outside the run; a run's files stay inside it "
                "-- replace the link with a folder"
            )
        return path

    # -- files at the top ------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.root / "config.json"

    @property
    def demos(self) -> Path:
        return self.root / "demos.h5"

    @property
    def heldout(self) -> RunDir:
        """The held-out demonstration set: a run-shaped folder ``heldout/`` (its own ``demos.h5``,
        ``collect.json`` and ``features/``) with seeds from ``HELDOUT_SEED_OFFSET``, that no model trains on."""
        return RunDir(self._folder("heldout"))

    @property
    def onpolicy(self) -> RunDir:
        """On-policy correction data: a run-shaped folder ``onpolicy/`` (its own ``demos.h5`` of expert-labelled
        episodes of a checkpoint, ``collect.json`` and ``features/``), from seeds ``ONPOLICY_SEED_OFFSET`` on."""
        return RunDir(self._folder("onpolicy"))

    def grounded(self, identity: str) -> Path:
        """``grounded/<identity>/``: the grounded futures of one identity (``eva_lab.train.grounded``)."""
        return self._folder("grounded") / path_component("grounded identity", identity)

    @property
    def collect_summary(self) -> Path:
        """``collect.json``: what ``eva-lab collect`` gathered (tasks, episodes, expert successes)."""
        return self.root / "collect.json"

    @property
    def demo_summary(self) -> Path:
        """``demo.json``: the steps of the last ``eva-lab demo`` and their wall times."""
        return self.root / "demo.json"

    @property
    def normalization(self) -> Path:
        return self.root / "normalization.json"

    def train_log(self, stage_name: str) -> Path:
        return self.root / f"train_{path_component('stage name', stage_name)}.jsonl"

    # -- features --------------------------------------------------------------------------
    @property
    def features(self) -> Path:
        return self._folder("features")

    def vision_features(self, encoder: str, resolution: int) -> Path:
        """``features/<encoder>-<resolution>px/vision.h5``: the frozen vision encoder's cache."""
        return self.features / f"{path_component('vision encoder', encoder)}-{int(resolution)}px" / "vision.h5"

    def text_features(self, encoder: str) -> Path:
        """``features/text-<encoder>.h5``: the frozen text encoder's cache."""
        return self.features / f"text-{path_component('text encoder', encoder)}.h5"

    # -- checkpoints -----------------------------------------------------------------------
    @property
    def checkpoints(self) -> Path:
        return self._folder("checkpoints")

    def checkpoint(self, name: str) -> Path:
        """``checkpoints/<name>.safetensors`` for names like ``stage2`` or ``stage3-no-future``."""
        return self.checkpoints / f"{path_component('checkpoint', name)}.safetensors"

    def resume_state(self, name: str) -> Path:
        """``checkpoints/<name>.resume.safetensors``: optimizer and sampler state of an unfinished training."""
        return self.checkpoints / f"{path_component('checkpoint', name)}.resume.safetensors"

    @property
    def decoder(self) -> Path:
        """``checkpoints/decoder.safetensors``: the diagnostic decoder (analysis only, never in the policy)."""
        return self.checkpoint("decoder")

    @property
    def decoder_record(self) -> Path:
        """``decoder.json``: which diagnostic decoder the run uses -- its own or the cached one of its encoder --
        with that checkpoint's path, key and tensor hash (``decoders.cache``)."""
        return self.root / "decoder.json"

    # -- results ---------------------------------------------------------------------------
    @property
    def eval(self) -> Path:
        return self.root / "eval"

    def eval_result(self, file_name: str) -> Path:
        """``eval/<file_name>``: one evaluation's result."""
        return self.eval / path_component("evaluation file", file_name)

    def eval_partial(self, file_name: str) -> Path:
        """``eval/.<file_name>.partial``: the finished episodes of an interrupted evaluation."""
        return self.eval / f".{path_component('evaluation file', file_name)}.partial"

    def eval_videos(self, file_name: str) -> Path:
        """``eval/videos/<result stem>/``: the episode videos of one evaluation and their ``videos.json``."""
        return self.eval / "videos" / Path(path_component("evaluation file", file_name)).stem

    def episode_video(self, name: str) -> Path:
        """``videos/<name>.mp4``: an episode saved from the dashboard."""
        return self.root / "videos" / f"{path_component('episode video', name)}.mp4"

    def eval_video_index(self, file_name: str) -> Path:
        """``eval/videos/<result stem>/videos.json``: which episodes were filmed, how, and their outcomes."""
        return self.eval_videos(file_name) / "videos.json"

    def eval_video(self, file_name: str, task: str, episode: int) -> Path:
        """``eval/videos/<result stem>/<task>_<episode>.mp4``: one filmed episode (a LIBERO task
        ``libero:<suite>/<name>`` as ``libero-<suite>-<name>``)."""
        name = task.replace(":", "-").replace("/", "-") if task.startswith("libero:") else task
        return self.eval_videos(file_name) / f"{path_component('task', name)}_{int(episode)}.mp4"

    @property
    def probes(self) -> Path:
        return self.root / "probes"

    def probe_result(self, probe: str) -> Path:
        """``probes/<probe>.json``, or the file :func:`probe_result_file` names for ``probe`` while it is in effect."""
        return self.probes / (_PROBE_FILES.get() or {}).get(probe, f"{path_component('probe', probe)}.json")

    def probe_results(self, probe: str) -> list[Path]:
        """Every stored result of ``probe``: ``probes/<probe>.json`` and ``probes/<probe>-<key>.json`` (one per
        request of other settings, :func:`probes.requests.plan_request`), the first one first."""
        found = [path for path in (self.probes.glob("*.json") if self.probes.is_dir() else []) if path.is_file()]
        pattern = re.compile(rf"{re.escape(path_component('probe', probe))}(-[0-9a-f]{{{PROBE_KEY_LENGTH}}})?\.json")
        return sorted((p for p in found if pattern.fullmatch(p.name)), key=lambda p: (len(p.name), p.name))

    def probe_figure(self, name: str) -> Path:
        """``probes/<name>.png``; ``probes/<name>-<key>.png`` for a figure of a keyed request
        (:func:`probe_result_file`), so a request of other settings never draws over the report's figure."""
        key = next(filter(None, (_probe_figure_key(probe, name) for probe in _PROBE_FILES.get() or {})), "")
        return self.probes / f"{path_component('figure', name)}{key}.png"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def report_markdown(self) -> Path:
        return self.report / "report.md"

    @property
    def report_html(self) -> Path:
        return self.report / "report.html"

    # -- configuration ---------------------------------------------------------------------
    def has_config(self) -> bool:
        return self.config_path.exists()

    def config(self) -> EvaConfig:
        """The run's configuration; a clear error (naming the file) if it is missing or cannot be read."""
        if not self.config_path.exists():
            raise FileNotFoundError(
                f"{self.config_path} does not exist; create the run with a preset first "
                f"(e.g. `eva-lab train --run {self.root} --preset small ...`)"
            )
        return EvaConfig.from_file(self.config_path)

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
                    f"run {self.root} was created with preset {existing.name!r}, not {wanted!r}; "
                    f"use another --run or delete {self.config_path}"
                )
            if config is not None and config != existing:
                raise ValueError(
                    f"run {self.root} already has a different configuration in {self.config_path}; use another --run"
                )
            return existing
        chosen = config if config is not None else preset(preset_name or "small")
        atomic_write_text(self.config_path, chosen.to_json() + "\n")
        return chosen
