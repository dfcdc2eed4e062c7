"""LeRobot-format datasets (v2.x layout) read through the demonstration interface of ``DemoFile``.

docs/architecture.md ("Encoders and data"): LeRobot-format datasets load through the same sample interface
as the run's ``demos.h5``, so encoding and the samplers work unchanged. ``LeRobotDemos`` offers
``keys()``, ``read(key, images=True, views=None) -> Demo`` and ``read_images(key, view, frames)``
like ``eva_lab.data.demos.DemoFile``. Layout read (LeRobot ``codebase_version`` v2.0 / v2.1)::

    meta/info.json        features (dtype, shape), data_path template, chunks_size
    meta/tasks.jsonl      {"task_index": i, "task": "<instruction>"}
    meta/episodes.jsonl   {"episode_index": e, "tasks": [...], "length": T}
    data/chunk-000/episode_000000.parquet   one row per frame: action, observation.state,
                          observation.images.<camera>, episode_index, frame_index, task_index, ...

Mapping to ``Demo``: key ``episode_{e:06d}``; ``actions`` from ``action``; ``images`` from the
columns of ``dtype == "image"`` (PNG/JPEG bytes, decoded with Pillow), view ``<camera>`` unless
renamed by ``view_names``; ``task`` and ``instruction`` are the episode's task string;
``dones`` from ``next.done`` (else True on the last frame only); ``success`` from
``next.success`` (else True: recorded demonstrations). LeRobot stores no MuJoCo state and no
end-effector position, so ``states`` and ``ee_pos`` are None; ``seed`` is the LeRobot episode
index (LeRobot records no environment seed; the index keeps (task, seed) unique, so
``import_to_run`` can write the episodes with ``DemoWriter``). Cameras stored as videos
(``dtype == "video"``) cannot be decoded here: asking for their images is a ``ValueError``.
``pyarrow`` is an optional dependency (``pip install -e .[lerobot]``), imported on first use.

``import_to_run`` (``eva-lab import --lerobot DIR --run RUN``) copies a LeRobot dataset into a
run's ``demos.h5``, after which every pipeline step (``eva-lab encode``, training) reads it like
collected demonstrations.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eva_lab.data.demos import Demo, DemoWriter
from eva_lab.run import RunDir, read_json
from eva_lab.validate import is_int

SUPPORTED_VERSIONS = ("v2.0", "v2.1")
IMAGE_PREFIXES = ("observation.images.", "observation.")
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"


def _parquet() -> Any:
    try:
        import pyarrow.parquet as pq
    except ModuleNotFoundError:
        raise ImportError(
            "reading LeRobot datasets needs pyarrow; install it with `pip install -e .[lerobot]`"
        ) from None
    return pq


def _decode(data: bytes) -> np.ndarray:
    try:
        from PIL import Image
    except ModuleNotFoundError:
        raise ImportError("decoding LeRobot image columns needs Pillow; install it with `pip install pillow`") from None
    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise ValueError(
            f"{path} is missing; expected a LeRobot v2.x dataset "
            "with meta/info.json, meta/tasks.jsonl and meta/episodes.jsonl"
        )
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}, line {number}, is not JSON ({err}); expected one JSON object per line") from None
        if not isinstance(row, dict):
            raise ValueError(f"{path}, line {number}, holds {type(row).__name__}; expected one JSON object per line")
        rows.append(row)
    return rows


def _view_name(column: str) -> str:
    for prefix in IMAGE_PREFIXES:
        if column.startswith(prefix):
            return column[len(prefix) :]
    return column


class LeRobotDemos:
    """Read-only ``DemoFile`` look-alike over a LeRobot v2.x dataset folder ``root``.

    ``view_names`` renames cameras to the config's view names, e.g.
    ``{"image": "agentview", "wrist_image": "eye_in_hand"}``; unnamed cameras keep their own.
    """

    def __init__(self, root: str | Path, view_names: Mapping[str, str] | None = None) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise ValueError(f"{info_path} is missing; expected a LeRobot v2.x dataset folder at {self.root}")
        self.info: dict[str, Any] = read_json(info_path, "LeRobot dataset description (meta/info.json)")
        if not isinstance(self.info, dict):
            raise ValueError(f"{info_path} holds {type(self.info).__name__}; expected a JSON object")
        version = self.info.get("codebase_version")
        if version not in SUPPORTED_VERSIONS:
            raise ValueError(
                f"{info_path} has codebase_version {version!r}; "
                f"expected one of {SUPPORTED_VERSIONS} (the v2.x per-episode parquet layout)"
            )
        features: dict[str, dict[str, Any]] = self.info.get("features", {})
        if "action" not in features:
            raise ValueError(f"{info_path} declares no 'action' feature; expected one among {sorted(features)}")
        self.action_dim = int(np.prod(features["action"]["shape"]))
        renames = dict(view_names or {})
        cameras = {name: spec for name, spec in features.items() if spec.get("dtype") in ("image", "video")}
        unknown = sorted(set(renames) - {_view_name(c) for c in cameras})
        if unknown:
            raise ValueError(
                f"view_names renames camera(s) {unknown} that {self.root} does not have; its cameras are "
                f"{sorted(_view_name(c) for c in cameras)}"
            )
        # view name -> (column, dtype)
        self.cameras: dict[str, tuple[str, str]] = {}
        for column, spec in cameras.items():
            view = renames.get(_view_name(column), _view_name(column))
            if view in self.cameras:
                raise ValueError(
                    f"cameras {self.cameras[view][0]!r} and {column!r} both map to view {view!r}; "
                    "give them distinct view_names"
                )
            self.cameras[view] = (column, spec["dtype"])
        self.tasks = {int(row["task_index"]): str(row["task"]) for row in _jsonl(self.root / "meta" / "tasks.jsonl")}
        self.lengths = {
            int(row["episode_index"]): int(row["length"]) for row in _jsonl(self.root / "meta" / "episodes.jsonl")
        }

    def __enter__(self) -> LeRobotDemos:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def views(self, key: str) -> list[str]:
        """Camera view names (after ``view_names``) of episode ``key``, in info.json order."""
        self._index(key)
        return list(self.cameras)

    def keys(self) -> list[str]:
        """Demo keys ``episode_{index:06d}``, sorted (= episode order)."""
        return sorted(f"episode_{index:06d}" for index in self.lengths)

    def __len__(self) -> int:
        return len(self.lengths)

    def __iter__(self) -> Iterator[Demo]:
        for key in self.keys():
            yield self.read(key)

    def _index(self, key: str) -> int:
        digits = key.removeprefix("episode_")
        index = int(digits) if key.startswith("episode_") and digits.isdigit() else None
        if index not in self.lengths:
            raise ValueError(
                f"{key!r} is not an episode of {self.root}; expected one of "
                f"{self.keys()[:5]}{' ...' if len(self.lengths) > 5 else ''}"
            )
        return index

    def _table(self, index: int, columns: Sequence[str]) -> dict[str, Any]:
        """Columns of one episode's parquet file, rows in frame order."""
        template = self.info.get("data_path", DATA_PATH)
        path = self.root / template.format(
            episode_chunk=index // int(self.info.get("chunks_size", 1000)), episode_index=index
        )
        if not path.is_file():
            raise ValueError(f"episode {index} has no data file: {path} is missing")
        wanted = list(dict.fromkeys(["frame_index", "episode_index", *columns]))
        try:
            table = _parquet().read_table(path, columns=wanted)
        except (OSError, ValueError) as err:  # pyarrow's ArrowInvalid is a ValueError
            raise ValueError(
                f"{path} cannot be read as episode {index} ({' '.join(str(err).split())}); "
                f"expected a parquet file with columns {wanted} of the LeRobot v2.x dataset {self.root}"
            ) from None
        frames = table.column("frame_index").to_numpy()
        order = np.argsort(frames, kind="stable")
        if not np.array_equal(frames[order], np.arange(len(frames))) or len(frames) != self.lengths[index]:
            raise ValueError(
                f"{path}: frame_index should be 0..{self.lengths[index] - 1} (episodes.jsonl length "
                f"{self.lengths[index]}), got {len(frames)} rows"
            )
        if not (table.column("episode_index").to_numpy() == index).all():
            raise ValueError(f"{path}: rows with episode_index other than {index}")
        return {name: table.column(name).take(order) for name in columns}

    def _camera(self, view: str) -> str:
        if view not in self.cameras:
            raise ValueError(f"view {view!r} is not a camera of {self.root}; expected one of {list(self.cameras)}")
        column, dtype = self.cameras[view]
        if dtype == "video":
            raise ValueError(
                f"camera {column!r} of {self.root} is stored as video; decoding LeRobot videos is not supported -- "
                "re-export the dataset with image columns (dtype 'image') or encode the video frames yourself"
            )
        return column

    def _decode_column(self, column: Any, where: str) -> np.ndarray:
        frames = []
        for cell in column.to_pylist():
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if not isinstance(data, bytes):
                raise ValueError(
                    f"{where}: an image cell holds no encoded bytes (got {type(data).__name__}); "
                    "expected PNG/JPEG bytes"
                )
            frames.append(_decode(data))
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            raise ValueError(f"{where}: frames have different shapes {sorted(shapes)}; expected one (H, W, 3)")
        return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), dtype=np.uint8)

    def read_images(self, key: str, view: str, frames: int | slice) -> np.ndarray:
        """Frames ``frames`` (an index: ``(H, W, 3)``; a slice: ``(n, H, W, 3)``) of one view, uint8."""
        column = self._camera(view)
        index = self._index(key)
        cells = self._table(index, [column])[column]
        n = len(cells)
        if is_int(frames):
            if not -n <= frames < n:
                raise ValueError(f"frame index {frames} is out of range for {key!r} with {n} frames")
            return self._decode_column(cells.take([int(frames) % n]), f"{key}/{view}")[0]
        if not isinstance(frames, slice):
            raise ValueError(f"frames must be an int or a slice, got {frames!r}")
        return self._decode_column(cells.take(np.arange(*frames.indices(n))), f"{key}/{view}")

    def read(self, key: str, images: bool = True, views: Sequence[str] | None = None) -> Demo:
        """The episode as a ``eva_lab.data.demos.Demo`` (mapping in the module docstring)."""
        index = self._index(key)
        wanted = list(self.cameras if views is None else views) if images else []
        columns = {view: self._camera(view) for view in wanted}
        optional = [name for name in ("next.done", "next.success") if name in self.info["features"]]
        table = self._table(index, ["action", "task_index", *optional, *columns.values()])
        T = self.lengths[index]
        actions = table["action"].combine_chunks().flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        if actions.size != T * self.action_dim:
            raise ValueError(
                f"{key}: 'action' holds {actions.size} values for {T} frames; expected {self.action_dim} per frame"
            )
        task_indices = set(table["task_index"].to_pylist())
        if len(task_indices) != 1 or not task_indices <= set(self.tasks):
            raise ValueError(
                f"{key}: task_index values {sorted(task_indices)}; expected one task per episode from "
                f"meta/tasks.jsonl ({sorted(self.tasks)})"
            )
        task = self.tasks[task_indices.pop()]
        dones = (
            np.asarray(table["next.done"].to_pylist(), dtype=bool) if "next.done" in table else np.arange(T) == T - 1
        )
        success = bool(np.any(table["next.success"].to_pylist())) if "next.success" in table else True
        return Demo(
            key=key,
            actions=actions.reshape(T, self.action_dim),
            images={view: self._decode_column(table[column], f"{key}/{view}") for view, column in columns.items()},
            ee_pos=None,
            states=None,
            dones=dones,
            task=task,
            instruction=task,
            seed=index,
            success=success,
        )


def import_to_run(
    root: str | Path,
    run_dir: str | Path,
    view_names: Mapping[str, str] | None = None,
    views: Sequence[str] | None = None,
) -> Path:
    """Write every episode of the LeRobot dataset ``root`` into the run's ``demos.h5`` (:attr:`RunDir.demos`).

    ``views`` (after ``view_names``) picks the cameras to copy; None copies all of them (a
    ``ValueError`` if one is stored as video). Uses ``DemoWriter``, so the import is crash-safe
    and resumable: episodes already in the file (same task and episode index) are skipped.
    Returns the path of ``demos.h5``.
    """
    demos = LeRobotDemos(root, view_names)
    with DemoWriter(RunDir(run_dir).demos) as writer:
        for key in demos.keys():
            header = demos.read(key, images=False)
            if (header.task, header.seed) not in writer.done:
                writer.add(demos.read(key, views=views))
    return writer.path


def _renames(pairs: Sequence[str]) -> dict[str, str]:
    """``("top=agentview", ...)`` -> ``{"top": "agentview"}``; a pair without one ``=`` is a ``ValueError``."""
    renames = {}
    for pair in pairs:
        camera, sep, view = pair.partition("=")
        if not sep or not camera or not view or "=" in view:
            raise ValueError(f"--rename {pair!r} must look like CAMERA=VIEW, e.g. top=agentview")
        renames[camera] = view
    return renames


def import_command(
    lerobot: Path,
    run: Path,
    rename: tuple[str, ...] = (),
    views: tuple[str, ...] | None = None,
) -> int:
    """Import a LeRobot dataset (v2.x folder) into RUN/demos.h5, read like collected demonstrations.

    Resumable: episodes already in demos.h5 are skipped. Then `eva-lab encode --run RUN` and
    training read the episodes like the scripted expert's (``pip install -e .[lerobot]`` for pyarrow).

    Args:
        lerobot: The LeRobot dataset folder (meta/info.json, meta/*.jsonl, data/chunk-*/*.parquet).
        run: The run directory (runs/NAME) whose demos.h5 receives the episodes.
        rename: Camera renames CAMERA=VIEW, e.g. top=agentview wrist=eye_in_hand (the default views).
        views: Views to copy, after renaming; default: every camera.
    """
    path = import_to_run(lerobot, run, _renames(rename) or None, views)
    print(f"import: {len(LeRobotDemos(lerobot).keys())} LeRobot episode(s) of {lerobot} in {path}")
    return 0
