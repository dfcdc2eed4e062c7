"""Demonstrations on disk in the LIBERO/robomimic HDF5 layout, written crash-safely.

Layout (one file, ``runs/<name>/demos.h5``)::

    data/                      attrs: images_upright=True, num_demos, total, failed_episodes
                                      (JSON [[task, seed, length], ...]) and the writer's own
      demo_<i>/                attrs: task, instruction, seed, success, length, num_samples
        actions   (T, d_a)     float32
        dones     (T,)         uint8, 1 on the last step
        states    (T, S)       float64 flattened MuJoCo state (``Env.set_state`` restores it)
        obs/agentview_rgb      (T, H, W, 3) uint8
        obs/eye_in_hand_rgb    (T, H, W, 3) uint8
        obs/ee_pos             (T, 3)
        labels/                on-policy episodes only: the expert's chunk at each decision state
                               (:mod:`eva_lab.data.labels`)

Frame ``t`` is the observation the action ``actions[t]`` was chosen from. Our files store
images upright and say so (``images_upright=True`` on ``data``). Files from LIBERO itself carry
no such mark and store images bottom-up (robosuite's OpenGL row order,
``macros_image_convention="opengl"``); :class:`DemoFile` flips them upright on read and takes the
instruction from ``data.attrs["problem_info"]`` (JSON, ``"language_instruction"``) and the task
from ``bddl_file_name`` (as ``"libero:<suite>/<task>"``).

Crash safety of :class:`DemoWriter`: each finished episode is first committed on its own to
``demos.h5.parts/`` through the project's atomic write (:func:`eva_lab.run.atomic_path`: a
uniquely named temporary file, flushed to disk, then renamed, so a part either exists complete
or not at all). :meth:`DemoWriter.close` merges the parts into a copy of ``demos.h5`` written the
same way, then deletes the merged parts. A crash at any moment therefore leaves the last complete
``demos.h5`` plus whole parts; reopening the writer resumes from both (parts already contained in
``demos.h5`` are recognised by (task, seed)) and deletes the temporaries a crash left behind.
See docs/architecture.md, "The run directory".
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import shutil
import warnings
from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from eva_lab.data.hdf5 import damaged, open_hdf5
from eva_lab.data.labels import DecisionLabels, read_labels, write_labels
from eva_lab.run import atomic_path, atomic_write_text, read_json
from eva_lab.validate import is_int, non_empty_str

IMAGE_SUFFIX = "_rgb"
COMPRESSION = {"compression": "gzip", "compression_opts": 4}
"""Images are gzip-compressed one frame per chunk, so a single frame reads cheaply."""
PARTS_SETTINGS = "settings.json"
"""In ``<path>.parts/``: the writer's file-level settings, so parts are never merged under other settings."""
_DEMO_KEY = re.compile(r"^demo_(\d+)$")


@dataclass
class Demo:
    """One episode: T actions and the T observations they were chosen from.

    ``images`` maps view name (``"agentview"``, ``"eye_in_hand"``) to an upright uint8
    ``(T, H, W, 3)`` array; ``dones`` is a bool ``(T,)`` array, True on the last step.
    """

    key: str
    actions: np.ndarray
    images: dict[str, np.ndarray]
    ee_pos: np.ndarray | None
    states: np.ndarray | None
    dones: np.ndarray
    task: str
    instruction: str
    seed: int | None
    success: bool
    labels: DecisionLabels | None = None
    """The expert's chunks at the decision states of an on-policy episode (:mod:`eva_lab.data.labels`)."""

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def _python(value: Any) -> Any:
    """An HDF5 attribute as a plain Python value (bytes -> str, numpy scalars -> Python)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _demo_keys(group: h5py.Group) -> list[str]:
    return sorted((k for k in group.keys() if _DEMO_KEY.match(k)), key=lambda k: int(k[5:]))


def recollect(path: Path) -> str:
    """How to recover a damaged demonstration file: a run's ``demos.h5`` is rebuilt by ``eva-lab collect``."""
    path = Path(path)
    if path.name == "demos.h5":
        return f"delete it and rerun `eva-lab collect --run {path.parent}`"
    return "replace it with a demonstration file in the LIBERO/robomimic HDF5 layout"


def _libero_task(bddl_file_name: str) -> str:
    """``.../libero_10/KITCHEN_SCENE3_x.bddl`` -> ``libero:libero_10/KITCHEN_SCENE3_x``."""
    path = Path(bddl_file_name)
    return f"libero:{path.parent.name}/{path.stem}" if path.parent.name else f"libero:{path.stem}"


class DemoFile:
    """Read-only access to a demonstration file (ours or LIBERO's); a context manager.

    ``keys()`` are sorted numerically; ``read(key)`` loads one :class:`Demo`;
    ``read_images(key, view, frames)`` loads a few frames; iterating yields every demo.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no demonstration file at {self.path}")
        self._file = open_hdf5(self.path, "a demonstration file (LIBERO/robomimic layout)", recollect(self.path))
        if "data" not in self._file or not isinstance(self._file["data"], h5py.Group):
            self._file.close()
            raise ValueError(
                f"{self.path} is not a demonstration file: expected a top-level 'data' group -- {recollect(self.path)}"
            )
        self._data: h5py.Group = self._file["data"]
        self.attrs: dict[str, Any] = {k: _python(v) for k, v in self._data.attrs.items()}
        """File-level metadata (the attributes of ``data``)."""
        self._keys = _demo_keys(self._data)
        convention = self.attrs.get("macros_image_convention", "opengl")
        self.upright = bool(self.attrs.get("images_upright", False)) or convention == "opencv"
        """Whether images are stored upright; if not, they are flipped on read."""
        problem = self.attrs.get("problem_info")
        self._file_instruction = json.loads(problem).get("language_instruction", "") if isinstance(problem, str) else ""
        bddl = self.attrs.get("bddl_file_name")
        self._file_task = _libero_task(bddl) if isinstance(bddl, str) and bddl else ""

    def keys(self) -> list[str]:
        return list(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[Demo]:
        for key in self._keys:
            yield self.read(key)

    def _group(self, key: str) -> h5py.Group:
        if key not in self._keys:
            more = " ..." if len(self._keys) > 5 else ""
            raise ValueError(f"no demo {key!r} in {self.path}; expected one of {self._keys[:5]}{more}")
        return self._data[key]

    def views(self, key: str) -> list[str]:
        """The image views stored for demo ``key``."""
        obs = self._group(key).get("obs")
        return (
            sorted(k[: -len(IMAGE_SUFFIX)] for k in obs.keys() if k.endswith(IMAGE_SUFFIX)) if obs is not None else []
        )

    def _upright(self, frames: np.ndarray) -> np.ndarray:
        return frames if self.upright else np.ascontiguousarray(frames[..., ::-1, :, :])

    def read_images(self, key: str, view: str, frames: int | slice) -> np.ndarray:
        """Upright frames ``frames`` (an index or a slice) of one view, without loading the rest."""
        available = self.views(key)
        if view not in available:
            raise ValueError(f"demo {key!r} has no view {view!r}; expected one of {available}")
        with self._damaged(key):
            dataset = self._group(key)["obs"][view + IMAGE_SUFFIX]
            n = dataset.shape[0]
        if is_int(frames):
            if not -n <= frames < n:
                raise ValueError(f"frame index {frames} is out of range for {key!r} with {n} frames")
            index: int | slice = int(frames) % n
        elif isinstance(frames, slice):
            start, stop, step = frames.indices(n)
            if step <= 0:
                raise ValueError(f"frame slice must have a positive step, got {frames}")
            index = slice(start, max(start, stop), step)
        else:
            raise ValueError(f"frames must be an int or a slice, got {frames!r}")
        with self._damaged(key):
            return self._upright(dataset[index])

    def _damaged(self, key: str) -> AbstractContextManager[None]:
        """A read of demo ``key`` that fails on a damaged file names the file and how to rebuild it."""
        return damaged(self.path, f"demo {key!r}", recollect(self.path))

    def read(self, key: str, images: bool = True, views: list[str] | tuple[str, ...] | None = None) -> Demo:
        """Demo ``key``; ``images=False`` skips the images, ``views`` picks some of them."""
        with self._damaged(key):
            return self._read(key, images, views)

    def _read(self, key: str, images: bool, views: list[str] | tuple[str, ...] | None) -> Demo:
        group = self._group(key)
        attrs = {k: _python(v) for k, v in group.attrs.items()}
        available = self.views(key)
        wanted = available if views is None else list(views)
        missing = [v for v in wanted if v not in available]
        if missing:
            raise ValueError(f"demo {key!r} has no view(s) {missing}; expected some of {available}")
        obs = group.get("obs")
        dones = np.asarray(group["dones"][()], dtype=bool) if "dones" in group else None
        actions = np.asarray(group["actions"][()], dtype=np.float32)
        if dones is None:
            dones = np.zeros(len(actions), dtype=bool)
            dones[-1:] = True
        seed = attrs.get("seed")
        return Demo(
            key=key,
            actions=actions,
            images={v: self._upright(obs[v + IMAGE_SUFFIX][()]) for v in wanted} if images else {},
            ee_pos=obs["ee_pos"][()] if obs is not None and "ee_pos" in obs else None,
            states=group["states"][()] if "states" in group else None,
            dones=dones,
            task=str(attrs.get("task", self._file_task)),
            instruction=str(attrs.get("instruction", self._file_instruction)),
            seed=None if seed is None else int(seed),
            success=bool(attrs["success"]) if "success" in attrs else bool(dones[-1]),
            labels=read_labels(group),
        )

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _check_demo(demo: Demo) -> None:
    """ValueError unless ``demo`` is a consistent, writable episode."""
    actions = np.asarray(demo.actions)
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise ValueError(f"actions must be a non-empty (T, d_a) array, got shape {actions.shape}")
    length = actions.shape[0]
    for view, frames in demo.images.items():
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != length or frames.shape[-1] != 3:
            raise ValueError(f"images[{view!r}] must be uint8 ({length}, H, W, 3), got {frames.dtype} {frames.shape}")
    for name in ("ee_pos", "states", "dones"):
        value = getattr(demo, name)
        if value is not None and np.shape(value)[0] != length:
            raise ValueError(f"{name} must have {length} rows like actions, got shape {np.shape(value)}")
    if demo.ee_pos is not None and np.shape(demo.ee_pos) != (length, 3):
        raise ValueError(f"ee_pos must have shape ({length}, 3), got {np.shape(demo.ee_pos)}")
    if demo.labels is not None:
        demo.labels.check_length(length, actions.shape[1])
    non_empty_str("task", demo.task)
    if not is_int(demo.seed):
        raise ValueError(f"seed must be an integer so the episode can be resumed, got {demo.seed!r}")


def _stale_temporaries(path: Path) -> Iterable[Path]:
    """Temporary files an interrupted write of ``path`` left next to it.

    :func:`eva_lab.run.atomic_path` names them ``.<name>.<uuid>.tmp``; the fixed ``<name>.tmp``
    of earlier versions is matched as well.
    """
    name = glob.escape(path.name)
    return [*path.parent.glob(f".{name}.*.tmp"), *path.parent.glob(f"{name}.tmp")]


def _write_demo(group: h5py.Group, demo: Demo) -> None:
    """Datasets and attributes of one episode into an empty ``demo_<i>`` group."""
    group.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float32))
    group.create_dataset("dones", data=np.asarray(demo.dones, dtype=np.uint8))
    if demo.states is not None:
        group.create_dataset("states", data=np.asarray(demo.states, dtype=np.float64))
    obs = group.create_group("obs")
    for view, frames in demo.images.items():
        obs.create_dataset(view + IMAGE_SUFFIX, data=frames, chunks=(1, *frames.shape[1:]), **COMPRESSION)
    if demo.ee_pos is not None:
        obs.create_dataset("ee_pos", data=np.asarray(demo.ee_pos, dtype=np.float64))
    if demo.labels is not None:
        write_labels(group, demo.labels)
    group.attrs.update(
        task=demo.task,
        instruction=demo.instruction,
        seed=int(demo.seed),
        success=bool(demo.success),
        length=demo.length,
        num_samples=demo.length,
    )


class DemoWriter:
    """Appends episodes to a demonstration file so that a crash never loses or corrupts one.

    ``DemoWriter(path, attrs)`` resumes whatever ``path`` and its committed parts already hold;
    ``done`` and ``failed`` say which (task, seed) episodes exist, so a collector skips them.
    ``add(demo)`` commits an episode durably at once; ``record_failure`` remembers a dropped
    attempt; ``close()`` (or leaving the ``with`` block normally) merges everything into ``path``.
    Leaving the block with an exception merges nothing: the committed parts stay in
    ``<path>.parts/`` for the next writer to resume, and ``path`` is never (re)written by a step
    that failed. ``attrs`` are file-level settings (e.g. resolution), also kept with the parts
    (``settings.json``): resuming a file or parts written with other values raises ValueError
    rather than mixing incompatible episodes. One writer per file.
    """

    def __init__(self, path: str | os.PathLike[str], attrs: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.parts = self.path.with_name(self.path.name + ".parts")
        self._attrs = dict(attrs or {})
        for key, value in self._attrs.items():
            if not isinstance(value, (str, int, float, bool)):
                raise ValueError(f"file attribute {key}={value!r} must be a str, int, float or bool")
        self._done: dict[tuple[str, int], Path | None] = {}
        self._failed: dict[tuple[str, int], int] = {}
        self._settings_written = False
        if self.path.exists():
            self._resume_file()
        self._check_parts_settings()
        for stale in _stale_temporaries(self.path):
            stale.unlink()  # an interrupted merge
        self._scan_parts()

    def _resume_file(self) -> None:
        """The episodes and failures ``path`` already holds, if it was written with the same settings."""
        with DemoFile(self.path) as existing:
            if not existing.upright:
                raise ValueError(
                    f"{self.path} was not written by DemoWriter (no images_upright mark); choose a new path"
                )
            for key, value in self._attrs.items():
                if key in existing.attrs and existing.attrs[key] != value:
                    raise ValueError(
                        f"{self.path} was written with {key}={existing.attrs[key]!r}, not {value!r}; "
                        "use a new run directory or the same settings"
                    )
            with damaged(self.path, "the episode index", recollect(self.path)):
                for key in existing.keys():
                    attrs = existing._group(key).attrs
                    self._done[(str(_python(attrs["task"])), int(attrs["seed"]))] = None
            failed = json.loads(existing.attrs.get("failed_episodes", "[]"))
            self._failed.update({(task, int(seed)): int(length) for task, seed, length in failed})

    def _check_parts_settings(self) -> None:
        """Parts committed with other settings are refused, like a ``path`` written with them."""
        settings = self.parts / PARTS_SETTINGS
        pending = self.parts.is_dir() and any(p.name != PARTS_SETTINGS for p in self.parts.iterdir())
        if not (pending and settings.is_file()):
            return
        stored = read_json(settings, "record of the settings the unmerged episodes were collected with")
        for key, value in self._attrs.items():
            if isinstance(stored, dict) and key in stored and stored[key] != value:
                raise ValueError(
                    f"{self.parts} holds unmerged episodes collected with {key}={stored[key]!r}, not {value!r}; "
                    f"rerun with {key}={stored[key]!r} to finish that collection, or delete {self.parts}"
                )

    def _ensure_parts(self) -> None:
        """Create ``<path>.parts/`` and record this writer's settings there (once per writer)."""
        self.parts.mkdir(parents=True, exist_ok=True)
        if not self._settings_written:
            atomic_write_text(self.parts / PARTS_SETTINGS, json.dumps(self._attrs, sort_keys=True))
            self._settings_written = True

    # --- what exists ---------------------------------------------------------------------------
    @property
    def done(self) -> set[tuple[str, int]]:
        """(task, seed) of every stored episode, merged or still in parts."""
        return set(self._done)

    @property
    def failed(self) -> set[tuple[str, int]]:
        """(task, seed) of every attempt recorded as failed (and dropped)."""
        return set(self._failed)

    def _part_name(self, task: str, seed: int) -> str:
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", task)[:80]
        digest = hashlib.sha1(task.encode()).hexdigest()[:8]
        return f"{slug}-{digest}-{seed}"

    def _scan_parts(self) -> None:
        if not self.parts.is_dir():
            return
        for stale in self.parts.glob("*.tmp"):  # only temporaries end in .tmp (see _stale_temporaries)
            stale.unlink()  # an episode or failure being written when a previous run stopped
        for part in sorted(self.parts.glob("*.h5")):
            try:
                with h5py.File(part, "r") as f:
                    task, seed = str(_python(f.attrs["task"])), int(f.attrs["seed"])
            except (OSError, KeyError) as err:
                warnings.warn(f"ignoring unreadable demo part {part} ({err}); its episode will be redone", stacklevel=2)
                part.unlink()
                continue
            if (task, seed) in self._done:
                part.unlink()  # merged just before a previous run stopped, not yet deleted
            else:
                self._done[(task, seed)] = part
        for marker in sorted(self.parts.glob("*.failed.json")):
            try:
                task, seed, length = json.loads(marker.read_text())
                self._failed.setdefault((str(task), int(seed)), int(length))
            except (ValueError, TypeError) as err:
                warnings.warn(f"ignoring unreadable failure record {marker} ({err}); it will be redone", stacklevel=2)
                marker.unlink()

    def _check_new(self, task: str, seed: int) -> None:
        if (task, seed) in self._done or (task, seed) in self._failed:
            raise ValueError(f"episode (task={task!r}, seed={seed}) is already recorded in {self.path}")

    # --- committing ----------------------------------------------------------------------------
    def add(self, demo: Demo) -> None:
        """Commit one finished episode durably (its ``key`` is ignored; keys are assigned on merge)."""
        _check_demo(demo)
        seed = int(demo.seed)
        self._check_new(demo.task, seed)
        self._ensure_parts()
        final = self.parts / f"{self._part_name(demo.task, seed)}.h5"
        with atomic_path(final) as temp, h5py.File(temp, "w") as f:
            _write_demo(f, demo)
        self._done[(demo.task, seed)] = final

    def record_failure(self, task: str, seed: int, length: int) -> None:
        """Remember that the attempt (task, seed) failed after ``length`` steps and was dropped."""
        if not (isinstance(task, str) and task and is_int(seed)):
            raise ValueError(f"a failure needs a task name and an integer seed, got task={task!r} seed={seed!r}")
        self._check_new(task, int(seed))
        self._ensure_parts()
        final = self.parts / f"{self._part_name(task, int(seed))}.failed.json"
        atomic_write_text(final, json.dumps([task, int(seed), int(length)]))
        self._failed[(task, int(seed))] = int(length)

    def close(self) -> Path:
        """Merge committed parts into ``path`` atomically and delete them; returns ``path``."""
        pending = sorted((key, part) for key, part in self._done.items() if part is not None)
        markers = sorted(self.parts.glob("*.failed.json")) if self.parts.is_dir() else []
        if pending or markers or not self.path.exists():
            self._merge([part for _, part in pending])
            for key, part in pending:
                part.unlink()
                self._done[key] = None
            for marker in markers:
                marker.unlink()
        if self.parts.is_dir() and all(p.name == PARTS_SETTINGS for p in self.parts.iterdir()):
            (self.parts / PARTS_SETTINGS).unlink(missing_ok=True)
            self.parts.rmdir()
        return self.path

    def _merge(self, parts: list[Path]) -> None:
        """``path`` plus ``parts`` (as new ``demo_<i>``) into a temporary copy, swapped in atomically."""
        existing = self.path.exists()
        with atomic_path(self.path) as temp:
            if existing:
                shutil.copyfile(self.path, temp)
            with h5py.File(temp, "a" if existing else "w") as f:
                self._append(f, parts)

    def _append(self, f: h5py.File, parts: list[Path]) -> None:
        """``parts`` as new ``demo_<i>`` groups of ``f`` and the file-level attributes."""
        data = f.require_group("data")
        keys = _demo_keys(data)
        next_index = int(keys[-1][5:]) + 1 if keys else 0
        for part in parts:
            with damaged(part, "a collected episode not yet merged", recollect(self.path)):
                with h5py.File(part, "r") as source:
                    group = data.create_group(f"demo_{next_index}")
                    for name in source:
                        source.copy(source[name], group, name=name)
                    group.attrs.update(dict(source.attrs))
            next_index += 1
        data.attrs.update(self._attrs)
        data.attrs["images_upright"] = True
        data.attrs["failed_episodes"] = json.dumps(sorted([t, s, n] for (t, s), n in self._failed.items()))
        data.attrs["num_demos"] = next_index
        data.attrs["total"] = int(sum(int(data[k].attrs["length"]) for k in _demo_keys(data)))

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
